"""The online check: the exact and HiGHS backends agree, and neither certifies a meeting set."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rebar_env import Polygon, make_scenario, unit_directions
from shield.certificate import PairSets
from shield.runtime.online import OnlineChecker


def random_rbpoa(rng: np.random.Generator, k: int) -> tuple[np.ndarray, np.ndarray]:
    """A random bounded RBPOA: the support of a random convex polygon in ``k`` directions."""
    center = rng.uniform(-3, 3, size=2)
    pts = center + rng.normal(scale=rng.uniform(0.5, 3.0), size=(rng.integers(3, 12), 2))
    poly = Polygon.from_vertices(pts)
    dirs = unit_directions(k) if rng.random() < 0.5 else _random_unit(rng, k)
    return dirs, poly.support(dirs)


def _random_unit(rng: np.random.Generator, k: int) -> np.ndarray:
    angles = np.sort(rng.uniform(0, 2 * np.pi, size=k))
    angles[: 3] = [0.0, 2.1, 4.2]  # keep it bounded
    return np.stack([np.cos(angles), np.sin(angles)], axis=1)


def checker_for(system, rng, k=16, steps=1, empty_share=0.0):
    sets = []
    for i, j in system.pairs:
        dirs, offs = zip(*(random_rbpoa(rng, k) for _ in range(steps)), strict=True)
        empty = tuple(bool(rng.random() < empty_share) for _ in range(steps))
        sets.append(PairSets((i, j), dirs, offs, empty))
    return OnlineChecker(system, sets)


def random_measurements(system, rng, batch):
    lo, hi = system.x_low, system.x_high
    return rng.uniform(lo, hi, size=(batch, *lo.shape))


def test_backends_agree_on_100k_random_cases():
    system = make_scenario("circle-swap", n_agents=3, eps=[0.7, 0.4, 0.0, 0.0]).system
    rng = np.random.default_rng(0)
    total, disagreements = 0, 0
    for _ in range(12):
        chk = checker_for(system, rng, k=int(rng.integers(4, 40)), empty_share=0.1)
        y = random_measurements(system, rng, 3000)
        # concentrate relative positions near the RBPOAs so both outcomes are common
        y[:, :, :2] = rng.uniform(-4, 4, size=(3000, 3, 2))
        exact = chk.check(y, assume_in_domain=True)
        highs = chk.check(y, backend="highs", assume_in_domain=True)
        total += exact.certified.size
        disagreements += int(np.sum(exact.certified != highs.certified))
        assert 0.05 < exact.certified.mean() < 0.95
    assert total >= 100_000
    assert disagreements == 0


def test_touching_sets_are_not_certified_by_either_backend():
    system = make_scenario("rvo-pair-si").system  # eps 0.5 on positions: box radius 1
    dirs = unit_directions(8)
    rbpoa = Polygon.box(2.0)
    chk = OnlineChecker(system, [PairSets((0, 1), (dirs,), (rbpoa.support(dirs),), (False,))])
    y = np.zeros((4, 2, 4))
    y[:, 0, :2] = 5.0
    # box of radius 1 around the relative position; RBPOA is |Delta|_inf <= 2
    y[0, 1, :2] = [5.0 + 3.0, 5.0]  # touches the right edge exactly
    y[1, 1, :2] = [5.0 + 3.0, 5.0 + 3.0]  # corner touches corner
    y[2, 1, :2] = [5.0 + 3.0 + 1e-3, 5.0]  # just apart
    y[3, 1, :2] = [5.0 + 3.0 + 1e-3, 5.0 + 3.0 + 1e-3]  # just apart on the diagonal
    for backend in ("exact", "highs"):
        res = chk.check(y, backend=backend)
        assert res.certified[:, 0].tolist() == [False, False, True, True], backend


@settings(max_examples=300, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    k=st.integers(3, 40),
    rx=st.floats(0.0, 2.0),
    ry=st.floats(0.0, 2.0),
)
def test_exact_never_certifies_a_box_that_meets_the_rbpoa(seed, k, rx, ry):
    rng = np.random.default_rng(seed)
    system = make_scenario("circle-swap", n_agents=2, eps=[rx / 2, ry / 2, 0.0, 0.0]).system
    dirs, offs = random_rbpoa(rng, k)
    chk = OnlineChecker(system, [PairSets((0, 1), (dirs,), (offs,), (False,))])
    y = np.zeros((64, 2, 4))
    y[:, 1, :2] = rng.uniform(-6, 6, size=(64, 2))
    res = chk.check(y, assume_in_domain=True)
    # brute force: points of each box inside the RBPOA prove the sets meet
    samples = rng.uniform(-1, 1, size=(400, 2)) * [rx, ry]
    corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1], [0, 0]]) * [rx, ry]
    pts = y[:, 1, None, :2] + np.concatenate([samples, corners])
    meets = np.any(np.all(pts @ dirs.T >= offs, axis=-1), axis=1)
    assert not np.any(res.certified[:, 0] & meets)


def test_empty_backprojection_set_is_always_certified_inside_the_domain():
    system = make_scenario("rvo-pair-si").system
    dirs = unit_directions(8)
    chk = OnlineChecker(system, [PairSets((0, 1), (dirs,), (np.zeros(8),), (True,))])
    y = np.full((1, 2, 4), 5.0)
    y[..., 2:] = 0.0
    assert chk.check(y).certified.all()


def test_measurements_near_the_domain_boundary_are_not_certified():
    system = make_scenario("rvo-pair-si").system  # positions [0, 10], eps 0.5
    dirs = unit_directions(8)
    chk = OnlineChecker(system, [PairSets((0, 1), (dirs,), (np.full(8, 100.0),), (False,))])
    # an RBPOA far away: everything inside the domain is certified
    y = np.zeros((4, 2, 4))
    y[:, :, :2] = 5.0
    y[1, 0, 0] = 0.4  # box reaches x < 0
    y[2, 1, 1] = 9.6  # box reaches y > 10
    y[3, 0, 2] = 1.0  # single-integrator velocity on its limit: set by the control, in X
    res = chk.check(y)
    assert res.certified[:, 0].tolist() == [True, False, False, True]
    assert res.outside_domain[:, 0].tolist() == [False, True, True, False]
    assert chk.check(y, assume_in_domain=True).certified.all()


def test_double_integrator_velocity_on_the_boundary_is_outside_domain():
    system = make_scenario("rvo-pair-di").system  # v' = v + u can leave [-1, 1]
    dirs = unit_directions(8)
    chk = OnlineChecker(system, [PairSets((0, 1), (dirs,), (np.full(8, 100.0),), (False,))])
    y = np.zeros((2, 2, 4))
    y[:, :, :2] = 5.0
    y[1, 1, 3] = -1.0  # a clipped measurement: the true velocity may be below -1
    assert chk.check(y).outside_domain[:, 0].tolist() == [False, True]


def test_single_state_batch_and_pair_order():
    system = make_scenario("circle-swap", n_agents=4).system
    rng = np.random.default_rng(3)
    chk = checker_for(system, rng, steps=2)
    assert chk.pairs == system.pairs
    y = random_measurements(system, rng, 50)
    batch = chk.check(y.reshape(50, -1), steps=2)
    assert batch.certified.shape == (50, len(system.pairs))
    for b in (0, 17, 49):
        single = chk.check(y[b].reshape(-1), steps=2)
        assert np.array_equal(single.certified[0], batch.certified[b])
    one = chk.check(y, steps=1)
    assert np.all(batch.certified <= one.certified)  # two steps certify no more than one


def test_polytope_uncertainty_matches_box():
    system = make_scenario("rvo-pair-si").system
    rng = np.random.default_rng(5)
    dirs, offs = random_rbpoa(rng, 20)
    chk = OnlineChecker(system, [PairSets((0, 1), (dirs,), (offs,), (False,))])
    y = np.zeros((200, 2, 4))
    y[:, :, :2] = 5.0
    y[:, 1, :2] += rng.uniform(-5, 5, size=(200, 2))
    res = chk.check(y, assume_in_domain=True)
    for b in range(200):
        box = Polygon.box(1.0, center=y[b, 1, :2] - y[b, 0, :2])
        assert chk.check_polytope(0, box.H, box.d) == bool(res.certified[b, 0])


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros(7), "measured joint state"),
        (np.full(8, np.nan), "NaN"),
        (np.zeros((3, 9)), "measured joint state"),
    ],
)
def test_bad_measurements_raise(bad, match):
    system = make_scenario("rvo-pair-si").system
    dirs = unit_directions(4)
    chk = OnlineChecker(system, [PairSets((0, 1), (dirs,), (np.zeros(4),), (False,))])
    with pytest.raises(ValueError, match=match):
        chk.check(bad)


def test_bad_backend_and_steps_raise():
    system = make_scenario("rvo-pair-si").system
    dirs = unit_directions(4)
    chk = OnlineChecker(system, [PairSets((0, 1), (dirs,), (np.zeros(4),), (False,))])
    with pytest.raises(ValueError, match="backend"):
        chk.check(np.zeros(8), backend="gurobi")
    with pytest.raises(ValueError, match="steps"):
        chk.check(np.zeros(8), steps=2)


def test_box_tester_matches_intersects_box():
    system = make_scenario("circle-swap", n_agents=4).system
    rng = np.random.default_rng(11)
    chk = checker_for(system, rng, steps=2)
    radius = rng.uniform(0.0, 1.0, size=(len(system.pairs), 2))
    center = rng.uniform(-5, 5, size=(500, len(system.pairs), 2))
    for steps in (1, 2):
        fast = chk.box_tester(radius, steps=steps)(center)
        assert np.array_equal(fast, chk.intersects_box(center, radius, steps=steps))
        assert 0 < fast.mean() < 1


def test_check_one_matches_check():
    system = make_scenario("circle-swap", n_agents=5).system
    rng = np.random.default_rng(12)
    chk = checker_for(system, rng, steps=3, empty_share=0.2)
    y = random_measurements(system, rng, 300)
    for steps in (1, 2, 3):
        batch = chk.check(y, steps=steps)
        for b in range(0, 300, 7):
            certified, outside = chk.check_one(y[b], steps=steps)
            assert np.array_equal(certified, batch.certified[b])
            assert outside == bool(batch.outside_domain[b].any())
    # the compiled loop does not check indices: bad shapes and horizons are refused before it
    for bad_steps in (0, 4):
        with pytest.raises(ValueError, match="steps"):
            chk.check_one(y[0], steps=bad_steps)
    with pytest.raises(ValueError, match="x must be"):
        chk.check_one(np.ascontiguousarray(y[0][:4]))
    tester = chk.box_tester(np.full((len(system.pairs), 2), 0.1))
    with pytest.raises(ValueError, match="center"):
        tester.clear(np.zeros((len(system.pairs) - 1, 2)))


def test_box_tester_single_state_and_clear_match_the_batched_test():
    """One state (P, 2), the shared-directions product and ``clear`` give the batched answer."""
    system = make_scenario("circle-swap", n_agents=5).system
    rng = np.random.default_rng(13)
    dirs = unit_directions(12)
    shared = [
        PairSets(p, (dirs, dirs), (Polygon.box(1.0).support(dirs), Polygon.box(2.0).support(dirs)),
                 (False, False))
        for p in system.pairs
    ]  # fmt: skip
    for chk in (checker_for(system, rng, steps=2), OnlineChecker(system, shared)):
        radius = rng.uniform(0.0, 0.5, size=(len(system.pairs), 2))
        center = rng.uniform(-4, 4, size=(400, len(system.pairs), 2))
        center[::3] *= 3.0  # far apart: every pair clear
        for steps in (1, 2):
            tester = chk.box_tester(radius, steps=steps)
            batched = tester(center)
            assert np.array_equal(batched, chk.intersects_box(center, radius, steps=steps))
            clear = 0
            for b in range(len(center)):
                assert np.array_equal(tester(center[b]), batched[b])
                assert tester.clear(center[b]) == (not batched[b].any())
                clear += tester.clear(center[b])
            assert 0 < clear < len(center)


def test_box_tester_with_padded_and_empty_steps_matches_the_batched_test():
    """Fewer facets in one step (its padding of ``-inf`` thresholds never separates) and an empty
    step: the compiled single-state test and ``clear`` give the batched answer."""
    system = make_scenario("circle-swap", n_agents=5).system
    rng = np.random.default_rng(14)
    few, many = unit_directions(4), unit_directions(20)
    for empty in ((False, False), (False, True), (True, False)):
        sets = [
            PairSets(p, (few, many),
                     (Polygon.box(0.5).support(few), Polygon.box(1.5).support(many)), empty)
            for p in system.pairs
        ]  # fmt: skip
        chk = OnlineChecker(system, sets)
        radius = rng.uniform(0.0, 0.5, size=(len(system.pairs), 2))
        center = rng.uniform(-4, 4, size=(300, len(system.pairs), 2))
        center[::3] *= 3.0
        for steps in (1, 2):
            tester = chk.box_tester(radius, steps=steps)
            batched = tester(center)
            assert np.array_equal(batched, chk.intersects_box(center, radius, steps=steps))
            for b in range(len(center)):
                assert np.array_equal(tester(center[b]), batched[b])
                assert tester.clear(center[b]) == (not batched[b].any())


def test_pair_centres_are_exact_differences():
    """The shield's pair centres (``MultiAgentSystem.relative_positions``) are ``pos[j] - pos[i]``
    bit for bit, as the check's, at any scale."""
    system = make_scenario("circle-swap", n_agents=7).system
    pi = np.array([i for i, _ in system.pairs])
    pj = np.array([j for _, j in system.pairs])
    rng = np.random.default_rng(15)
    for scale in (1e-300, 1e-8, 1.0, 1e8, 1e300):
        x = scale * rng.normal(size=(system.n_agents, 4))
        assert np.array_equal(system.relative_positions(x), x[pj, :2] - x[pi, :2])


def test_rbpoa_support_is_exact_and_never_above_the_minimum():
    """The axis supports of an RBPOA come from its vertices: at most rounding below the true
    minimum, never above it (an LP's objective can sit above it by its optimality tolerance)."""
    from shield.runtime.online import _rbpoa_support

    rng = np.random.default_rng(3)
    D = unit_directions(40)
    normals = np.vstack([np.eye(2), -np.eye(2), rng.normal(size=(6, 2))])
    for _ in range(20):
        rbpoa = Polygon.from_vertices(rng.normal(scale=3.0, size=(12, 2)))
        offsets = rbpoa.support(D)
        # every half-plane supports the convex set, so the polygon they describe has as vertices
        # the crossings of consecutive facet lines (D is in angular order): its true minima
        nxt = np.roll(np.arange(40), -1)
        corners = np.array([np.linalg.solve(D[[k, m]], offsets[[k, m]]) for k, m in
                            zip(range(40), nxt, strict=True)])  # fmt: skip
        truth = (corners @ normals.T).min(axis=0)
        got = _rbpoa_support(D, offsets, normals)
        assert np.all(got <= truth)
        np.testing.assert_allclose(got, truth, atol=1e-7)
    half = np.where(D[:, 0] > 0.1, np.inf, 1.0)  # no bound towards +x: unbounded
    assert np.all(_rbpoa_support(D, -half, normals) == -np.inf)
