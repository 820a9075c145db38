"""Witnesses in certificates: every direction's best true member, checked with the real policies
when the policies meet the certificate; a forged one is refused."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

import rebar_env
from rebar_env.scenarios import make_scenario
from shield.certificate import Certificate, Witness, is_member, load_certificate, load_policies
from shield.certificate.witness import member_refusal
from shield.runtime.wrapper import ShieldWrapper
from shield.verify.milp import PairModel
from shield.verify.pair_bounds import interval_pair_bounds
from shield.verify.uncertainty import full_region, noise_radius
from shield.verify.witnesses import from_model_point, member_witness

from .conftest import reference_case, reference_result
from .test_search import _small_nets

# Positions of X = [-10, 10] whose noise box's lower end rounds outside the box: clipping the
# measurement to ``s - eps`` gives ``|y - s| > eps`` by an ulp (``s - 0.5`` crosses -8).
_ROUNDS_OUT = (-7.561955573293875, -7.5114280353130125, -7.525894900810459, -7.765043693939115)


@pytest.mark.parametrize("case", ["double_integrator_epoch15", "single_integrator_epoch19"])
def test_reference_witnesses_are_members_close_to_the_exact_minima(reference, case):
    """On the reference pairs every direction has a witness, each a member, each at most 1e-4
    above the published exact minimum and not below it: the offsets are within that of the
    exact values, seen without trusting the solver. (On the single integrator, a witness whose
    control is saturated has its next velocity on X's side: a margin inside X there left 10 of
    40 directions without a witness.)"""
    system, nets, D, ref_min = reference_case(reference, case)
    step = reference_result(reference, case).steps[0]
    assert all(w is not None for w in step.witnesses)
    values = np.array([w.value for w in step.witnesses])
    assert np.all(values >= ref_min - 1e-9)  # a member cannot beat the exact minimum
    assert np.all(values <= ref_min + 1e-4)
    gaps = np.array(step.entry().gaps())
    assert np.all(gaps >= 0) and np.all(gaps <= 2e-4)


def test_forged_witnesses_and_offsets_are_refused(si_certificate, tmp_path):
    cert = load_certificate(si_certificate)
    step = cert.entries[0].steps[0]
    assert step.witnesses is not None and any(w is not None for w in step.witnesses)
    load_policies(cert)  # the real certificate passes its own audit
    k = next(k for k, w in enumerate(step.witnesses) if w is not None)
    data = json.loads(si_certificate.read_text())
    # an offset raised above its witness's value: a contradiction, refused on load
    raised = copy.deepcopy(data)
    w = raised["pairs"][0]["steps"][0]["witnesses"][k]
    raised["pairs"][0]["steps"][0]["offsets"][k] = w["value"] + 0.5
    with pytest.raises(ValueError, match="above its witness"):
        Certificate.from_dict(raised)
    # a witness moved far from the set (agents 8 apart: no step brings them together): it
    # loads, but the policies refuse it
    moved = copy.deepcopy(data)
    w = moved["pairs"][0]["steps"][0]["witnesses"][k]
    w["state"] = [[1.0, 1.0, 0.0, 0.0], [9.0, 9.0, 0.0, 0.0]]
    w["measurements"] = [w["state"]]
    w["value"] = 1e9  # keeps the offset below it
    path = tmp_path / "forged.json"
    path.write_text(json.dumps(moved))
    forged = load_certificate(path)  # well-formed: only the policies can tell
    with pytest.raises(ValueError, match=f"pair \\(0, 1\\) step 1 direction {k}.*not a member"):
        load_policies(forged)
    with pytest.raises(ValueError, match="not a member"):
        ShieldWrapper(rebar_env.parallel_env("rvo-pair-si"), forged, mode="shield")
    # a witness whose measurement is further than eps from its state is no member either
    noisy = copy.deepcopy(data)
    w = noisy["pairs"][0]["steps"][0]["witnesses"][k]
    w["measurements"][0][1][0] = w["state"][1][0] + 0.6  # eps is 0.5
    with pytest.raises(ValueError, match="not a member"):
        load_policies(Certificate.from_dict(noisy, source=si_certificate))


def test_witness_measurements_at_the_noise_bound_are_members():
    """A model point whose measurement sits at the model's noise bound below the true state (the
    float32-widened radius, where the MILPs' minima put it) becomes a witness whose measurement
    passes the member check's own ``|y - s| <= eps``, at positions where clipping to ``s - eps``
    rounds outside; so does a cell member with its error at ``-eps``. (Clipped to ``s - eps``
    alone, such candidates were refused: directions of ``vector-field-10`` had no witness or a
    worse one, docs/benchmarks.md.)"""
    system = make_scenario("vector-field-10").system
    nets = _small_nets(np.random.default_rng(0), system.joint_state_dim, n=system.n_agents)
    target = (system.collision.H, system.collision.d)
    region = full_region(system, 0, 1, target)
    model = PairModel(system, nets, 0, 1, target, interval_pair_bounds(system, nets, 0, 1, region),
                      region=region)  # fmt: skip
    s = np.zeros((system.n_agents, system.state_dim))
    s[:, :2] = np.resize(_ROUNDS_OUT, (system.n_agents, 2))
    eps = system.eps
    naive = Witness(s, (np.clip(s - 1.0, s - eps, s + eps),), 0.0)  # the premise: refused
    anywhere = (np.zeros((0, 2)), np.zeros(0))  # every next state is in this target
    why = member_refusal(system, nets, (0, 1), naive, anywhere)
    assert why is not None and "outside the eps box" in why
    x = np.zeros(model.n_col)
    x[model.s] = s.reshape(-1)
    x[model.y[0]] = s.reshape(-1) - noise_radius(system)
    c = np.array([1.0, 0.0])
    w = from_model_point(model, x, c)
    assert np.all(np.abs(w.measurements[0] - w.state) <= eps)
    assert np.max(np.abs(w.measurements[0] - (s - eps))) <= 1e-14  # moved by ulps only
    assert is_member(system, nets, (0, 1), w, anywhere)
    m = member_witness(system, nets, 0, 1, c, s, -np.broadcast_to(eps, s.shape), anywhere)
    assert m is not None and is_member(system, nets, (0, 1), m, anywhere)
