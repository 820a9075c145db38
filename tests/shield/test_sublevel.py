"""Sublevel tightening: each direction's MILP over the slice ``c . Δ <= v`` below its start, with
the first layer's bounds tightened there, gives the offsets of the MILP over the whole set."""

from __future__ import annotations

import numpy as np
import pytest

from rebar_env.geometry import unit_directions
from shield.verify.options import HIGHS_MIP_OPTIONS, MIP_ABS_GAP, MIP_REL_GAP
from shield.verify.search import SUBLEVEL_MIN_BINARIES, DirectionSolver

from .test_search import _assert_member, _small_model

_OPTIONS = {**HIGHS_MIP_OPTIONS, "mip_rel_gap": MIP_REL_GAP, "mip_abs_gap": MIP_ABS_GAP}


def _solve_all(model, D, sublevel, forge=None, min_binaries=0):
    """Every direction of ``D`` by one solver (these small models have fewer binaries than
    :data:`SUBLEVEL_MIN_BINARIES`: ``min_binaries=0`` slices them all the same)."""
    solver = DirectionSolver(model, _OPTIONS, sublevel=sublevel,
                             sublevel_min_binaries=min_binaries)  # fmt: skip
    solver.seed(D[0])
    if forge is not None:
        forge(solver)
    return solver, [solver.solve(c) for c in D]


@pytest.mark.parametrize("seed", [8, 3, 5])
def test_sublevel_offsets_equal_the_whole_set_milps(seed):
    """Small random policies: every direction's dual bound over its slice equals the one over
    the whole set (both are exact minima here), the slices were used (every direction has a
    start), and the points they add to the pool are members of the whole set's model. A model
    of no more binaries than the threshold is never sliced."""
    system, nets, model = _small_model(seed)
    D = unit_directions(12)
    _, whole = _solve_all(model, D, sublevel=False)
    solver, sliced = _solve_all(model, D, sublevel=True)
    assert all(o.status == "optimal" for o in whole + sliced)
    assert sum(o.sublevel for o in sliced) == len(D)
    _, easy = _solve_all(model, D[:3], sublevel=True, min_binaries=model.n_binaries)
    assert model.n_binaries <= SUBLEVEL_MIN_BINARIES and not DirectionSolver(model, {}).sublevel
    assert not any(o.sublevel for o in easy)
    np.testing.assert_allclose([o.dual_bound for o in sliced], [o.dual_bound for o in whole],
                               atol=1e-6)  # fmt: skip
    for o, c in zip(sliced, D, strict=True):
        assert o.solution is not None
        value = float(c @ (o.witness[0][1, :2] - o.witness[0][0, :2]))
        assert value >= o.dual_bound - 1e-6
        _assert_member(system, nets, model, o.solution, value, c)


def test_sublevel_falls_back_when_the_start_is_no_member():
    """A pool point below the minimum (here: a real point moved 0.5 further along every
    direction's decrease, so no longer feasible) makes the slice empty: the direction is solved
    over the whole set and its offset is still the exact one."""
    _, _, model = _small_model(8)
    D = unit_directions(12)
    _, whole = _solve_all(model, D, sublevel=False)
    cols = model.objective_columns()

    def forge(solver):
        x = solver.pool_x[0].copy()
        x[cols[2:]] -= 10.0  # p_j far below: c . (p_j - p_i) drops for most directions
        solver.pool_x[0], solver.pool_rel[0] = x, x[cols[2:]] - x[cols[:2]]

    _, out = _solve_all(model, D[:4], sublevel=True, forge=forge)
    fell_back = [o for o in out if not o.sublevel]
    assert fell_back  # the forged start was taken and its slice found empty
    np.testing.assert_allclose([o.dual_bound for o in out], [o.dual_bound for o in whole[:4]],
                               atol=1e-6)  # fmt: skip
