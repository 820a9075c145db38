"""Behavior cloning trained for verification (``BCConfig.verifiable``, issue 18): the stability
term lowers the verifier's unstable neurons, pruned weights stay exactly zero, the exported
network is the torch module, and the certificate of such a pair passes the falsification test."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rebar_env.geometry import unit_directions
from rebar_env.scenarios import make_scenario
from shield.certificate import Witness
from shield.verify.backends import verify_pairs
from training.bc import BCConfig, stability_loss, train_bc
from training.datasets import collect_uniform
from training.stability import verifier_binaries

from ..shield.test_reference import falsify

SMALL = dict(hidden_sizes=[8, 8], epochs=4, batch_size=512, progress=False)


@pytest.fixture(scope="module")
def si():
    scen = make_scenario("rvo-pair-si")
    return scen, collect_uniform(scen, "rvo", 6_000, seed=3, progress=False)


@pytest.fixture(scope="module")
def pruned(si):
    scen, data = si
    cfg = BCConfig(**SMALL, seed=3, verifiable=True, prune_fraction=0.5, finetune_epochs=3)
    return train_bc(scen, data, cfg)


def _unstable(result) -> int:
    return sum(b["unstable"][0] + b["unstable"][1] for b in result.summary["verifier_binaries"])


def test_stability_term_lowers_the_verifiers_unstable_neurons(si):
    """Same data, seed and sizes, no L1, no pruning: only the stability weight differs, and the
    verifier's own bound tightening finds fewer unstable neurons with it."""
    scen, data = si
    base = dict(**SMALL, seed=3, verifiable=True, l1_weight=0.0, prune_fraction=0.0)
    base.update(stability_box_fraction=0.3, epochs=10, batch_size=256)
    off = train_bc(scen, data, BCConfig(**base, stability_weight=0.0))
    on = train_bc(scen, data, BCConfig(**base, stability_weight=1.0))
    n_off, n_on = _unstable(off), _unstable(on)
    print(f"\nunstable neurons after tightening: {n_off} without the term, {n_on} with it")
    assert n_on <= n_off // 2
    # the recorded count is the verifier's own: recount from the networks
    again = verifier_binaries(scen.system, on.policies.networks)
    assert [b.to_dict() for b in again] == on.summary["verifier_binaries"]


def test_stability_loss_is_low_for_stable_neurons_and_high_for_straddling_ones():
    lin = torch.nn.Linear(1, 2, dtype=torch.float64)
    with torch.no_grad():
        lin.weight.copy_(torch.tensor([[1.0], [1.0]]))
        lin.bias.copy_(torch.tensor([5.0, 0.0]))  # neuron 0 stable on [-1, 1], neuron 1 not
    net = torch.nn.Sequential(lin, torch.nn.ReLU(), torch.nn.Linear(2, 1, dtype=torch.float64))
    lo, hi = torch.tensor([[-1.0]], dtype=torch.float64), torch.tensor([[1.0]], dtype=torch.float64)
    loss = stability_loss(net, lo, hi)
    expected = (-np.tanh(1 + 4 * 6) - np.tanh(1 - 1)) / 2
    assert float(loss.detach()) == pytest.approx(expected)
    loss.backward()
    assert lin.weight.grad is not None and float(lin.weight.grad.abs().sum()) > 0


def test_pruned_weights_stay_exactly_zero_after_fine_tuning(pruned):
    for fit in pruned.fits:
        assert fit.pruned == fit.n_weights // 2
        assert any(h["finetune"] for h in fit.history)  # the fine-tune ran
        w = [m.weight.detach() for m in fit.module if isinstance(m, torch.nn.Linear)]
        assert sum(int((x == 0).sum()) for x in w) == fit.pruned
        # the export folds a diagonal scaling into layer 0: the zeros stay zeros
        assert sum(int((x == 0).sum()) for x in fit.network.weights) == fit.pruned
        # the network kept is a fine-tuned one (pruning alone is not what is checked)
        assert fit.best_epoch >= min(h["epoch"] for h in fit.history if h["finetune"])


def test_exported_network_equals_the_torch_module(pruned, si):
    scen, _ = si
    sys_ = scen.system
    rng = np.random.default_rng(0)
    x = rng.uniform(sys_.x_low.reshape(-1), sys_.x_high.reshape(-1), size=(2_000, 8))
    for fit in pruned.fits:
        with torch.no_grad():
            xs = (torch.as_tensor(x) - torch.as_tensor(fit.input_mean)) / torch.as_tensor(
                fit.input_std
            )
            want = fit.module(xs).numpy()
        assert np.max(np.abs(fit.network(x) - want)) <= 1e-6


@pytest.mark.slow
def test_verifiable_pair_has_no_member_outside_its_rbpoa():
    """As tests/training/test_verify_trained.py, with a pair trained for verification."""
    scen = make_scenario("rvo-pair-di")
    system = scen.system
    data = collect_uniform(scen, "rvo", 20_000, seed=7, progress=False)
    cfg = BCConfig(hidden_sizes=[8, 8], epochs=6, seed=7, progress=False, verifiable=True)
    nets = list(train_bc(scen, data, cfg).policies.networks)
    D = unit_directions(12)
    out = verify_pairs(system, nets, D, backend="process", workers=2)
    step = out[(0, 1)].steps[0]
    assert not step.empty
    assert all(isinstance(w, Witness) for w in step.witnesses)
    hits, viol, _ = falsify(system, nets, D, step.offsets, np.random.default_rng(7), 200_000,
                            next_state_in_domain=False, witnesses=step.witnesses)  # fmt: skip
    print(f"\nverifiable rvo-pair-di: {hits} sampled states collide next step, {viol} outside")
    assert hits >= 2_500
    assert viol == 0


def test_train_bc_verifiable_flag_records_settings_and_prints_binaries(tmp_path, capsys):
    from training.cli import main

    out = tmp_path / "bc"
    args = ["train-bc", "--scenario", "rvo-pair-si", "--samples", "2000", "--epochs", "1",
            "--finetune-epochs", "1", "--prune-fraction", "0.25", "--eval-episodes", "0",
            "--out", str(out), "--no-progress", "--verifiable"]  # fmt: skip
    assert main(args) == 0
    text = capsys.readouterr().out
    meta = json.loads((out / "agent_0.json").read_text())
    assert meta["training_for_verification"]["verifiable"] is True
    assert meta["training_for_verification"]["prune_fraction"] == 0.25
    assert meta["pruned_weights"] == meta["weights"] // 4
    (pair,) = meta["verifier_binaries"]
    assert f"verifier binaries, pair 0-1 (verifiable)  {pair['binaries']} " in text


def test_last_pass_stabilises_neurons_within_its_tolerance(si):
    """The last tightening pass: fewer neurons are unstable under the verifier's bounds
    afterwards and the binaries fall, the validation MSE stays within the tolerance, only biases
    and the output layer change, and tolerance 0 never raises the MSE."""
    from training.stability import pair_neuron_bounds, stabilise_neurons

    scen, data = si
    sys_ = scen.system
    cfg = BCConfig(**SMALL, seed=3, verifiable=True, stabilise_tolerance=0.0)
    plain_pass = train_bc(scen, data, cfg)
    assert plain_pass.summary["stabilised"] is None
    nets = list(plain_pass.policies.networks)
    rng = np.random.default_rng(5)
    idx = rng.permutation(len(data))
    val = [tuple(np.asarray(a[idx[:1500]], np.float64) for a in data.agent_data(i)) for i in (0, 1)]
    fit = [tuple(np.asarray(a[idx[1500:]], np.float64) for a in data.agent_data(i)) for i in (0, 1)]
    _, free = stabilise_neurons(sys_, nets, val, 0.0, fit_data=fit)  # moves that cost nothing
    assert all(a <= b for a, b in zip(free.val_after, free.val_before, strict=True))
    _, free = stabilise_neurons(sys_, nets, val, 0.0)  # without the refit
    assert all(a <= b for a, b in zip(free.val_after, free.val_before, strict=True))
    new, rep = stabilise_neurons(sys_, nets, val, 5.0, fit_data=fit)
    assert rep.neurons, "a generous tolerance moves at least one neuron"

    def unstable(ns) -> int:
        layers = pair_neuron_bounds(sys_, ns, [(0, 1)])[(0, 1)]
        return sum(int(np.sum((lo < 0) & (hi > 0))) for a in (0, 1) for lo, hi in layers[a])

    assert unstable(new) < unstable(nets)
    before = sum(b.binaries for b in verifier_binaries(sys_, nets))
    assert sum(b.binaries for b in verifier_binaries(sys_, new)) < before
    for a in (0, 1):
        assert rep.val_after[a] <= rep.val_before[a] * 6.0
        assert rep.val_after[a] == pytest.approx(
            float(np.mean((new[a](val[a][0]) - val[a][1]) ** 2))
        )
        for k, (w0, w1) in enumerate(zip(nets[a].weights, new[a].weights, strict=True)):
            if k < len(w0) and k < len(nets[a].weights) - 1:
                assert np.array_equal(w0, w1)  # hidden weights untouched
            assert np.array_equal(w0 == 0, w1 == 0) or k == len(nets[a].weights) - 1
        assert int((new[a].weights[-1] == 0).sum()) >= int((nets[a].weights[-1] == 0).sum())
