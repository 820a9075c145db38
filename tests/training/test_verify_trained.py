"""Soundness on policies the verifier was never tuned on: trained inside the test, verified on
worker processes (the scheduler's path), then falsified with the real numpy and torch policies."""

from __future__ import annotations

import numpy as np
import pytest

from rebar_env.geometry import unit_directions
from rebar_env.scenarios import make_scenario
from shield.certificate import Witness
from shield.verify.backends import verify_pairs
from training.bc import BCConfig, train_bc
from training.datasets import collect_uniform

from ..shield.test_reference import falsify


@pytest.mark.slow
@pytest.mark.parametrize(("scenario", "seed"), [("rvo-pair-di", 5), ("rvo-pair-si", 6)])
def test_policies_trained_here_have_no_member_outside_their_rbpoa(scenario, seed):
    scen = make_scenario(scenario)
    system = scen.system
    data = collect_uniform(scen, "rvo", 20_000, seed=seed, progress=False)
    cfg = BCConfig(hidden_sizes=[8, 8], epochs=6, seed=seed, progress=False)
    nets = list(train_bc(scen, data, cfg).policies.networks)
    D = unit_directions(12)
    out = verify_pairs(system, nets, D, backend="process", workers=2)
    step = out[(0, 1)].steps[0]
    assert not step.empty and step.profile is not None and step.profile.processes == 2
    assert all(isinstance(w, Witness) for w in step.witnesses)
    hits, viol, _ = falsify(system, nets, D, step.offsets, np.random.default_rng(seed), 400_000,
                            next_state_in_domain=False, witnesses=step.witnesses)  # fmt: skip
    print(f"\n{scenario}: {hits} sampled states collide next step, {viol} outside the RBPOA")
    assert hits >= 5_000
    assert viol == 0
