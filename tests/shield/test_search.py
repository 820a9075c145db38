"""The float32 noise box, the relative-position box, regions, and MILPs over worker processes."""

from __future__ import annotations

import numpy as np
import pytest

from rebar_env.geometry import unit_directions
from rebar_env.scenarios import make_scenario
from shield.network import ReLUNetwork
from shield.verify.milp import PairModel
from shield.verify.pair_bounds import interval_pair_bounds
from shield.verify.rbpua import rbpua_samples
from shield.verify.rebar import verify_pair
from shield.verify.scheduler import drive_here, run_pair_jobs
from shield.verify.search import (
    IMPLIED_TOL,
    DirectionOutcome,
    DirectionSolver,
    StepSearch,
    StepSpec,
    _Schedule,
)
from shield.verify.uncertainty import Region, full_region, measurement_box, noise_radius

from .test_encoding import _check_fixed_inputs, _random_nets


def _small_nets(rng, n_in, n=2):
    """Small random policies (6 and 4 hidden neurons): MILPs of a fraction of a second."""
    nets = []
    for _ in range(n):
        sizes = (n_in, 6, 4, 2)
        ws = [rng.normal(size=(o, i)) * 0.7 for i, o in zip(sizes[:-1], sizes[1:], strict=True)]
        bs = [rng.normal(size=o) for o in sizes[1:]]
        nets.append(ReLUNetwork(tuple(ws), tuple(bs)))
    return nets


@pytest.mark.parametrize("scenario", ["rvo-pair-si", "vector-field-10"])
def test_float32_observation_inside_modelled_noise_box(scenario):
    """What a policy sees, ``float32(clip(s + e, X))``, lies in the modelled box of y."""
    system = make_scenario(scenario).system
    rng = np.random.default_rng(0)
    lo, hi = system.x_low.reshape(-1), system.x_high.reshape(-1)
    eps = system.eps.reshape(-1)
    n = 200_000
    s = rng.uniform(lo, hi, size=(n, lo.size))
    # noise at the extremes of the eps box half of the time (where the rounding shows)
    e = rng.uniform(-1, 1, size=s.shape) * eps
    e[: n // 2] = np.sign(e[: n // 2]) * eps
    y = np.clip(s + e, lo, hi).astype(np.float32).astype(np.float64)
    r = noise_radius(system)
    y_lo, y_hi = measurement_box(system)
    assert np.all(np.abs(y - s) <= r)
    assert np.all((y >= y_lo) & (y <= y_hi))
    # the widening is needed: the bare eps box misses some float32 observations
    assert np.any(np.abs(y - s) > eps)
    # and per cell: the box of a region holds the observations of its states
    cell = Region(lo, (lo + hi) / 2, np.full(2, -np.inf), np.full(2, np.inf))
    inside = np.all(s <= cell.s_high, axis=1)
    c_lo, c_hi = measurement_box(system, cell)
    assert np.all((y[inside] >= c_lo) & (y[inside] <= c_hi))


def test_relative_box_keeps_every_state_that_reaches_the_target(reference):
    """Sampled states whose next relative position is in the collision set lie in the box."""
    from .conftest import reference_case

    system, nets, _, _ = reference_case(reference, "double_integrator_epoch15")
    region = full_region(system, 0, 1, (system.collision.H, system.collision.d))
    pts = rbpua_samples(system, nets, 0, 1, 300_000, np.random.default_rng(4))
    assert len(pts) > 1000
    assert np.all((pts >= region.rel_low) & (pts <= region.rel_high))
    # the box is not vacuous: it is a strict part of the differences of positions in X
    assert np.all(region.rel_high < 10.0) and np.all(region.rel_low > -10.0)
    # and tight for arbitrary controls: bang-bang controls from the box's corner states reach it
    s = np.zeros((1, 2, 4))
    s[0, 0, :2], s[0, 1, :2] = 1.0, 1.0 + region.rel_high - 1e-6
    s[0, 0, 2:], s[0, 1, 2:] = 1.0, -1.0
    u = np.stack([system.u_high[0], system.u_low[1]])[None]
    nxt = system.step(s, u)
    assert system.collision.contains(nxt[:, 1, :2] - nxt[:, 0, :2], tol=1e-5).all()


def test_region_tightened_is_consistent_and_detects_empty():
    system = make_scenario("rvo-pair-si").system
    root = full_region(system, 0, 1, (system.collision.H, system.collision.d))
    s_lo, s_hi = root.s_low.copy(), root.s_high.copy()
    s_lo[0:2], s_hi[0:2] = 0.0, 1.0  # agent 0 in [0, 1]^2
    cell = Region(s_lo, s_hi, root.rel_low, root.rel_high).tightened(0, 1, 4)
    assert cell is not None
    np.testing.assert_allclose(cell.s_high[4:6], 1.0 + root.rel_high)  # p_1 <= p_0 + rel_high
    s_lo[4:6], s_hi[4:6] = 9.0, 10.0  # agent 1 too far away to be within the relative box
    assert Region(s_lo, s_hi, root.rel_low, root.rel_high).tightened(0, 1, 4) is None


def test_encoding_in_a_region_matches_forward_passes():
    """The region-restricted model still computes the networks exactly (fixed inputs)."""
    rng = np.random.default_rng(5)
    system = make_scenario("rvo-pair-di").system
    nets = _random_nets(rng, system.joint_state_dim)
    region = full_region(system, 0, 1, None)
    bounds = interval_pair_bounds(system, nets, 0, 1, region)
    model = PairModel(system, nets, 0, 1, None, bounds, region=region)
    assert model.n_binaries > 0
    _check_fixed_inputs(system, nets, rng, bounds=bounds)


def test_workers_give_the_serial_offsets():
    """Two worker processes and one process solve the same MILPs: offsets agree to the gap."""
    system = make_scenario("rvo-pair-si").system
    nets = _small_nets(np.random.default_rng(8), system.joint_state_dim)
    D = unit_directions(6)
    serial = verify_pair(system, nets, 0, 1, D, workers=1)
    calls = []
    par = verify_pair(system, nets, 0, 1, D, workers=2, progress=calls.append)
    assert sum(calls) == len(D)
    a, b = serial.steps[0], par.steps[0]
    assert a.status == b.status and not a.empty
    np.testing.assert_allclose(np.array(a.offsets, float), np.array(b.offsets, float), atol=1e-5)
    assert a.profile.binaries == b.profile.binaries


def test_relative_box_does_not_change_offsets():
    """The relative box is a valid constraint: the offsets with and without it agree."""
    system = make_scenario("rvo-pair-si").system
    nets = _small_nets(np.random.default_rng(9), system.joint_state_dim)
    D = unit_directions(5)
    with_box = verify_pair(system, nets, 0, 1, D, relative_box=True)
    without = verify_pair(system, nets, 0, 1, D, relative_box=False)
    np.testing.assert_allclose(
        np.array(with_box.steps[0].offsets, float),
        np.array(without.steps[0].offsets, float),
        atol=1e-5,
    )


def _constant_nets(system, controls):
    """Policies that ignore their input: ``u_a = controls[a]`` (no binaries: fast MILPs)."""
    n_in = system.joint_state_dim
    return [ReLUNetwork((np.zeros((3, n_in)), np.zeros((2, 3))), (np.ones(3), np.asarray(u, float)))
            for u in controls]  # fmt: skip


def test_schedule_gives_every_later_direction_both_neighbours_first():
    D = unit_directions(40)[np.random.default_rng(0).permutation(40)]  # any row order
    sched = _Schedule(D, IMPLIED_TOL)
    assert sorted(sched.pending) == list(range(40))
    assert len(sched.brackets) == 30  # all but every fourth direction
    seen: set[int] = set()
    for k in sched.pending:
        if k in sched.brackets:
            a, b, alpha, beta = sched.brackets[k]
            assert a in seen and b in seen  # solved (or implied) before k
            assert alpha > 0 and beta > 0
            np.testing.assert_allclose(alpha * D[a] + beta * D[b], D[k], atol=1e-12)
            angle = np.degrees(np.arccos(np.clip(D[a] @ D[b], -1, 1)))
            assert angle == pytest.approx(18.0) or angle == pytest.approx(36.0)
        seen.add(k)
    assert _Schedule(unit_directions(6), IMPLIED_TOL).brackets == {}  # too few directions


def _solve_step(spec, D, tol, workers):
    """The outcomes of one step's directions, in this process or on ``workers`` processes."""

    def job():
        search = StepSearch(spec, D, implied_tol=tol, seeds=workers)
        yield search
        return search.outcomes

    if workers == 1:
        return drive_here(job())
    out = {}
    run_pair_jobs([("step", job)], workers, out.__setitem__)
    return out["step"]


@pytest.mark.parametrize("workers", [1, 2])
def test_implied_offsets_are_sound_and_within_the_tolerance(workers):
    """A set whose support points are few vertices: most directions are implied by their
    neighbours, and every implied offset lies in [exact - IMPLIED_TOL, exact]."""
    system = make_scenario("rvo-pair-si").system
    nets = _constant_nets(system, [(0.3, -0.2), (-0.5, 0.1)])
    target = (system.collision.H, system.collision.d)
    region = full_region(system, 0, 1, target)
    bounds = interval_pair_bounds(system, nets, 0, 1, region)
    D = unit_directions(16)
    spec = StepSpec(system, nets, 0, 1, target, bounds, region, False, {})
    exact = _solve_step(spec, D, None, 1)
    fast = _solve_step(spec, D, IMPLIED_TOL, workers)
    assert all(exact[k].status == "optimal" for k in range(16))
    implied = [k for k in range(16) if fast[k].status == "implied"]
    assert len(implied) >= 4
    for k in range(16):
        if fast[k].status == "implied":
            assert fast[k].nodes == 0 and fast[k].witness is not None
            assert fast[k].dual_bound <= exact[k].dual_bound + 1e-9  # sound
            assert fast[k].dual_bound >= exact[k].dual_bound - IMPLIED_TOL - 1e-5
        else:
            assert fast[k].dual_bound == pytest.approx(exact[k].dual_bound, abs=1e-6)
    # the true set: Δ' = Δ + (u_1 - u_0) in the unit box, so h(c) = min over the shifted box
    shifted = system.collision.vertices - np.array([-0.8, 0.3])
    np.testing.assert_allclose([exact[k].dual_bound for k in range(16)],
                               (shifted @ D.T).min(axis=0), atol=1e-6)  # fmt: skip


def _assert_member(system, nets, model, x, value, c):
    """``x`` is a point of the MILP (integral binaries, rows and bounds within the LP tolerance)
    and a true member: the real policies give its controls, which take it into the target."""
    a = model.arrays
    A = np.zeros((model.n_row, model.n_col))
    for r in range(model.n_row):
        A[r, a["idx"][a["ptr"][r] : a["ptr"][r + 1]]] = a["val"][a["ptr"][r] : a["ptr"][r + 1]]
    assert np.all(np.isin(x[a["integer"].astype(bool)], (0.0, 1.0)))
    act = A @ x
    assert np.all(act >= a["row_lo"] - 1e-6) and np.all(act <= a["row_hi"] + 1e-6)
    assert np.all(x >= a["col_lo"] - 1e-6) and np.all(x <= a["col_hi"] + 1e-6)
    s, y = x[model.s].reshape(2, 4), x[model.y[0]]
    nxt = []
    for agent in (0, 1):
        u = np.clip(nets[agent](y[None])[0], system.u_low[agent], system.u_high[agent])
        np.testing.assert_allclose(x[model.nets[agent].u], u, atol=1e-6)
        nxt.append(system.A[agent] @ s[agent] + system.B[agent] @ u + system.c[agent])
    rel = nxt[1][:2] - nxt[0][:2]
    assert np.all(system.collision.H @ rel <= system.collision.d + 1e-6)
    assert float(c @ (s[1, :2] - s[0, :2])) == pytest.approx(value, abs=1e-6)


def _small_model(seed=8):
    system = make_scenario("rvo-pair-si").system
    nets = _small_nets(np.random.default_rng(seed), system.joint_state_dim)
    target = (system.collision.H, system.collision.d)
    region = full_region(system, 0, 1, target)
    bounds = interval_pair_bounds(system, nets, 0, 1, region)
    model = PairModel(system, nets, 0, 1, target, bounds, region=region)
    assert model.n_binaries > 0
    return system, nets, model


def test_polish_finds_true_members_no_worse_than_its_start():
    """The local search over linear pieces returns true members of the set, never worse than
    the point it started from; the seed from sampled states is a true member too."""
    system, nets, model = _small_model()
    solver = DirectionSolver(model, {})
    D = unit_directions(12)
    value = solver.seed(D[0])
    assert np.isfinite(value) and len(solver.pool_x) == 1
    _assert_member(system, nets, model, solver.pool_x[0], value, D[0])
    out = solver.solve(D[0])
    assert out.status == "optimal" and out.dual_bound <= value + 1e-9
    moved = 0
    for c in D[1:]:
        value, start = solver.best_start(c)
        better, x = solver.polish(start, c)
        assert x is not None and better <= value + 1e-9
        moved += better < value - 1e-9
        _assert_member(system, nets, model, x, better, c)
    assert moved >= 3  # it does find better points than the pool's


@pytest.mark.parametrize("second", ["time_limit", "optimal"])
def test_give_up_waits_for_the_milps_in_flight(second):
    """With two MILPs in flight and ``give_up=2``, the first stopped at its limit holds back new
    directions until the second reports: it either completes the give-up (no direction started
    in between, none wasted) or resets the count (directions handed out again). Without
    ``give_up`` nothing is held back."""
    system = make_scenario("rvo-pair-si").system
    nets = _constant_nets(system, [(0.3, -0.2), (-0.5, 0.1)])
    target = (system.collision.H, system.collision.d)
    region = full_region(system, 0, 1, target)
    bounds = interval_pair_bounds(system, nets, 0, 1, region)
    spec = StepSpec(system, nets, 0, 1, target, bounds, region, False, {})
    D = unit_directions(8)

    def outcome(status):
        return DirectionOutcome(status, -3.0, 1.0, 10, None)

    search = StepSearch(spec, D, implied_tol=None, give_up=2)
    k1, k2 = search.next_job()[0], search.next_job()[0]
    search.deliver(k1, outcome("time_limit"))
    assert search.next_job() is None and not search.done  # the second MILP decides
    search.deliver(k2, outcome(second))
    if second == "time_limit":
        assert search.abandoned and search.done and search.next_job() is None
    else:
        assert not search.abandoned and search.next_job() is not None
    free = StepSearch(spec, D, implied_tol=None)
    k1, _ = free.next_job()[0], free.next_job()[0]
    free.deliver(k1, outcome("time_limit"))
    assert free.next_job() is not None
