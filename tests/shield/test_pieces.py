"""The local search over the linear pieces of a pair model (``shield.pieces``)."""

from __future__ import annotations

import numpy as np
import pytest

from rebar_env.geometry import unit_directions
from rebar_env.scenarios import make_scenario
from shield.verify.milp import PairModel
from shield.verify.pair_bounds import interval_pair_bounds
from shield.verify.pieces import PieceSearch
from shield.verify.search import DirectionSolver
from shield.verify.uncertainty import full_region

from .test_search import _small_model, _small_nets


def _rel_next(system, nets, x, model):
    """``p'_j - p'_i`` of the model point ``x``, stepped by the real policies."""
    s, y = x[model.s].reshape(2, -1), x[model.y[0]]
    nxt = []
    for agent in (0, 1):
        u = np.clip(nets[agent](y[None])[0], system.u_low[agent], system.u_high[agent])
        nxt.append(system.A[agent] @ s[agent] + system.B[agent] @ u + system.c[agent])
    return nxt[1][:2] - nxt[0][:2]


def _member_patterns(model, directions):
    """Patterns of the pieces of sampled members of the set (one per direction that has one)."""
    solver = DirectionSolver(model, {})
    binary = solver.pieces.binary
    out = []
    for k, c in enumerate(directions):
        if np.isfinite(solver.seed(c, seed=k)):
            out.append((c, np.round(solver.pool_x[-1][binary])))
    return out


def test_pattern_of_a_point_is_its_piece():
    """The pattern of a piece's own point is that piece (up to neurons on their threshold)."""
    system, nets, model = _small_model()
    pieces = PieceSearch(model)
    cases = _member_patterns(model, unit_directions(8))
    assert len(cases) >= 4
    for c, pattern in cases:
        value, x = pieces.solve(pattern, c)
        assert x is not None
        again = pieces.pattern([x[model.y[0]], x[model.y[0]]])
        off_edge = np.abs(x[pieces.pre] - pieces.threshold) > 1e-6
        assert np.array_equal(again[off_edge], pattern[off_edge])
        assert pieces.solve(again, c)[0] <= value + 1e-7


def test_target_margin_keeps_points_inside_the_target():
    """With a margin, the points found lie that far inside the target under the real policies;
    the shrunk target can only make the best value worse."""
    system, nets, model = _small_model()
    plain, shrunk = PieceSearch(model), PieceSearch(model, target_margin=0.05)
    H, d = system.collision.H, system.collision.d
    moved = 0
    for c, pattern in _member_patterns(model, unit_directions(12)):
        v0, x0 = plain.polish(pattern, c)
        v1, x1 = shrunk.polish(pattern, c)
        assert x0 is not None
        assert np.all(H @ _rel_next(system, nets, x0, model) <= d + 1e-6)
        if x1 is None:
            continue
        moved += 1
        assert np.all(H @ _rel_next(system, nets, x1, model) <= d - 0.05 + 1e-6)
        assert v1 >= plain.solve(np.round(x1[plain.binary]), c)[0] - 1e-7
    assert moved >= 3
    with pytest.raises(ValueError, match="target_margin"):
        PieceSearch(model, target_margin=-1.0)


def test_true_noise_keeps_measurements_in_the_eps_box():
    """With ``true_noise`` the points found have their measurement within ``eps`` of the true
    state and in X (to the LP's tolerance), where the model's own box is wider by the float32
    slack and the plain LP's points use it; the true box can only make the best value worse."""
    system, nets, model = _small_model()
    plain = PieceSearch(model, target_margin=1e-5)
    true = PieceSearch(model, target_margin=1e-5, true_noise=True)
    eps = np.broadcast_to(system.eps, system.x_low.shape).reshape(-1)
    lo, hi = system.x_low.reshape(-1), system.x_high.reshape(-1)
    widest = solved = 0.0
    for c, pattern in _member_patterns(model, unit_directions(12)):
        v0, x0 = plain.solve(pattern, c)
        v1, x1 = true.solve(pattern, c)
        if x0 is None or x1 is None:
            continue
        solved += 1
        widest = max(widest, np.max(np.abs(x0[model.y[0]] - x0[model.s]) - eps))
        y, s = x1[model.y[0]], x1[model.s]
        assert np.all(np.abs(y - s) <= eps + 1e-9)
        assert np.all((y >= lo - 1e-9) & (y <= hi + 1e-9))
        assert v1 >= v0 - 1e-9
    assert solved >= 3
    assert widest > 1e-7  # the plain LP's points use the float32 slack


def test_target_margin_keeps_next_states_inside_x():
    """With the next states required in X, the margin keeps the points' next states that far
    inside X too (a minimum steps a state onto a side of X, where the float32 input of the real
    policies would put it just outside)."""
    system = make_scenario("rvo-pair-di").system
    nets = _small_nets(np.random.default_rng(2), system.joint_state_dim)
    target = (system.collision.H, system.collision.d)
    region = full_region(system, 0, 1, target)
    bounds = interval_pair_bounds(system, nets, 0, 1, region)
    model = PairModel(system, nets, 0, 1, target, bounds, region=region, next_state_in_domain=True)
    plain, shrunk = PieceSearch(model), PieceSearch(model, target_margin=1e-3)
    on_side = solved = 0
    for c, pattern in _member_patterns(model, unit_directions(12)):
        _, x0 = plain.solve(pattern, c)
        _, x1 = shrunk.solve(pattern, c)
        if x0 is None or x1 is None:
            continue
        solved += 1
        for a in (0, 1):
            n0, n1 = x0[model.next[a]], x1[model.next[a]]
            on_side += np.any((n0 <= system.x_low[a] + 1e-9) | (n0 >= system.x_high[a] - 1e-9))
            assert np.all(n1 >= system.x_low[a] + 1e-3 - 1e-9)
            assert np.all(n1 <= system.x_high[a] - 1e-3 + 1e-9)
    assert solved >= 3 and on_side >= 1  # the plain LP's points do reach a side of X
