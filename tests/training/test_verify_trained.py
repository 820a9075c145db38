"""Soundness on policies the verifier was never tuned on: trained inside the test, verified on
worker processes (the scheduler's path), then falsified with the real numpy and torch policies.

The [8, 8] pairs have 34-35 binaries, so their MILPs are over the whole set; the [12, 12] pair
has more than :data:`shield.verify.search.SUBLEVEL_MIN_BINARIES`, so its MILPs are over each
direction's sublevel set (the profile says how many were), and the falsifier checks those."""

from __future__ import annotations

import numpy as np
import pytest

from rebar_env.geometry import unit_directions
from rebar_env.scenarios import make_scenario
from shield.certificate import Witness
from shield.verify.backends import verify_pairs
from shield.verify.search import SUBLEVEL_MIN_BINARIES
from training.bc import BCConfig, train_bc
from training.datasets import collect_uniform

from ..shield.test_reference import falsify


@pytest.mark.slow
@pytest.mark.parametrize(
    ("scenario", "seed", "hidden"),
    [("rvo-pair-di", 5, [8, 8]), ("rvo-pair-si", 6, [8, 8]), ("rvo-pair-di", 5, [12, 12])],
    ids=["di-8x8", "si-8x8", "di-12x12-sliced"],
)
def test_policies_trained_here_have_no_member_outside_their_rbpoa(scenario, seed, hidden):
    scen = make_scenario(scenario)
    system = scen.system
    data = collect_uniform(scen, "rvo", 20_000, seed=seed, progress=False)
    cfg = BCConfig(hidden_sizes=hidden, epochs=6, seed=seed, progress=False)
    nets = list(train_bc(scen, data, cfg).policies.networks)
    D = unit_directions(12)
    out = verify_pairs(system, nets, D, backend="process", workers=2)
    step = out[(0, 1)].steps[0]
    assert not step.empty and step.profile is not None and step.profile.processes == 2
    assert all(isinstance(w, Witness) for w in step.witnesses)
    sliced = step.profile.binaries > SUBLEVEL_MIN_BINARIES
    assert (step.profile.sublevel > 0) == sliced  # the slices are what the falsifier checks
    assert sliced == (hidden == [12, 12])
    hits, viol, _ = falsify(system, nets, D, step.offsets, np.random.default_rng(seed), 400_000,
                            next_state_in_domain=False, witnesses=step.witnesses)  # fmt: skip
    print(f"\n{scenario} {hidden}: {step.profile.binaries} binaries, {step.profile.sublevel} "
          f"sliced, {hits} sampled states collide next step, {viol} outside the RBPOA")
    assert hits >= 5_000
    assert viol == 0
