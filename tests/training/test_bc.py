"""Behavior cloning: learns well below the mean baseline, files = torch, checkpoints, DAgger."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rebar_env.experts import make_expert
from rebar_env.scenarios import make_scenario
from training.bc import BCConfig, _fit, dagger, default_hidden_sizes, train_bc
from training.datasets import collect_uniform
from training.policies import load_policy_set


@pytest.fixture(scope="module")
def pair():
    return make_scenario("rvo-pair-si")


@pytest.fixture(scope="module")
def data(pair):
    return collect_uniform(pair, "rvo", 20_000, seed=0, progress=False)


@pytest.fixture(scope="module")
def trained(pair, data, tmp_path_factory):
    out = tmp_path_factory.mktemp("bc")
    result = train_bc(pair, data, BCConfig(epochs=20, progress=False), out)
    return result, out


def test_validation_loss_well_below_mean_baseline(trained):
    result, out = trained
    summary = json.loads((out / "summary.json").read_text())
    for agent in summary["agents"]:
        assert agent["val_loss"] < 0.6 * agent["baseline_val_loss"]
        assert agent["epochs"] >= 1 and agent["n_val"] == 2000
    assert summary["val_loss"] == pytest.approx(result.summary["val_loss"])
    assert summary["hidden_sizes"] == [10, 10] and summary["data_size"] == 20_000


def test_saved_files_give_the_trained_outputs(trained, pair):
    result, out = trained
    loaded = load_policy_set(out, pair.system)
    assert loaded.sha256() == result.policies.sha256()
    obs = np.random.default_rng(5).uniform(0, 10, size=(400, 2, 8))
    np.testing.assert_allclose(loaded(obs), result.policies(obs), atol=1e-12)
    for i in range(2):
        meta = json.loads((out / f"agent_{i}.json").read_text())
        assert meta["status"] == "final" and meta["agent"] == i and meta["expert"] == "rvo"
        assert meta["sha256"] == loaded.networks[i].sha256() and meta["data_size"] == 20_000
        assert {"train_loss", "val_loss", "architecture", "scenario"} <= set(meta)


def test_exported_network_equals_the_torch_module(data):
    # _fit trains on standardised inputs and folds the standardisation into layer 0
    x, y = data.agent_data(0)
    mask = np.zeros(len(x), dtype=bool)
    mask[::10] = True
    fit = _fit(x, y, mask, [10, 10], BCConfig(epochs=2, progress=False), "t")
    val_mse = float(np.mean((fit.network(x[mask]) - y[mask]) ** 2))
    assert val_mse == pytest.approx(fit.val_loss, rel=1e-9)


def test_same_seed_same_policies(pair, data):
    sub = type(data)(data.obs[:3000], data.actions[:3000], data.meta)
    cfg = BCConfig(epochs=2, progress=False, seed=3)
    a = train_bc(pair, sub, cfg).policies.sha256()
    b = train_bc(pair, sub, cfg).policies.sha256()
    c = train_bc(pair, sub, BCConfig(epochs=2, progress=False, seed=4)).policies.sha256()
    assert a == b and a != c


def test_shared_network_distinguishes_agents(pair, data, tmp_path):
    result = train_bc(pair, data, BCConfig(epochs=10, shared=True, progress=False), tmp_path)
    loaded = load_policy_set(tmp_path, pair.system)
    assert loaded.sha256() == result.policies.sha256()
    assert loaded.sha256()[0] != loaded.sha256()[1]
    assert result.summary["val_loss"] < 0.7 * result.summary["baseline_val_loss"]
    obs = np.broadcast_to(data.obs[:500], (500, 2, 8))
    u = loaded(obs)
    # one shared network, but the agents act differently on the same measurement
    assert np.mean(np.abs(u[:, 0] - u[:, 1])) > 0.1


def test_checkpoint_on_improvement_is_readable(pair, data, tmp_path, monkeypatch):
    """Interrupting after the first improvement leaves a complete, loadable checkpoint."""
    calls = {"n": 0}

    class Stop(Exception):
        pass

    import training.bc as bc

    original = bc.save_policy

    def save_then_interrupt(*args, **kwargs):
        out = original(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 3:  # initial checkpoint of agent 0, then its first improvement
            raise Stop
        return out

    monkeypatch.setattr(bc, "save_policy", save_then_interrupt)
    with pytest.raises(Stop):
        train_bc(pair, data, BCConfig(epochs=5, progress=False), tmp_path)
    meta = json.loads((tmp_path / "agent_0.json").read_text())
    assert meta["status"] == "checkpoint"
    assert not (tmp_path / "summary.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent_0.json", "agent_0.npz"]
    from training.policies import load_policy

    net, _ = load_policy(tmp_path / "agent_0.npz", input_dim=8)
    assert net.sha256() == meta["sha256"]


def test_dagger_adds_learner_states(pair, data, tmp_path):
    expert = make_expert("rvo", pair)
    sub = type(data)(data.obs[:4000], data.actions[:4000], data.meta)
    result, agg = dagger(
        pair,
        expert,
        sub,
        BCConfig(epochs=3, progress=False),
        iterations=1,
        episodes=10,
        out_dir=tmp_path,
    )
    assert len(agg) > len(sub)
    assert agg.meta["sources"][-1]["kind"] == "dagger"
    assert json.loads((tmp_path / "summary.json").read_text())["data_size"] == len(agg)
    np.testing.assert_allclose(
        load_policy_set(tmp_path, pair.system)(agg.joint_obs()[:50]),
        result.policies(agg.joint_obs()[:50]),
    )


def test_defaults_and_bad_config(pair, data):
    assert default_hidden_sizes(pair) == [10, 10]
    assert default_hidden_sizes(make_scenario("vector-field-10")) == [20, 20]
    with pytest.raises(ValueError, match="val_fraction"):
        train_bc(pair, data, BCConfig(val_fraction=1.5, progress=False))
    with pytest.raises(ValueError, match="10 with 40"):
        train_bc(make_scenario("vector-field-10"), data, BCConfig(progress=False))
