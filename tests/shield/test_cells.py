"""The cell verifier (``method="cells"``) and the linear bound propagation under it."""

from __future__ import annotations

import numpy as np
import pytest

from rebar_env.geometry import unit_directions
from rebar_env.scenarios import make_scenario
from shield.certificate import STATUS_CELL_BOUND
from shield.network import ReLUNetwork, load_network
from shield.verify.bounds import interval_bounds
from shield.verify.cell_boxes import clipped_support_network
from shield.verify.cells import cell_offsets
from shield.verify.crown import linear_bounds
from shield.verify.rbpua import rbpua_samples
from shield.verify.rebar import verify_pair

from .conftest import REFERENCE, reference_case

VF_POLICIES = REFERENCE / "rebar-policies" / "potential_field_10_agent_20"


def _random_net(rng, sizes):
    ws = [rng.normal(size=(b, a)) / np.sqrt(a) for a, b in zip(sizes[:-1], sizes[1:], strict=False)]
    bs = [rng.normal(size=b) * 0.3 for b in sizes[1:]]
    return ReLUNetwork(tuple(ws), tuple(bs))


@pytest.mark.parametrize("seed", range(5))
def test_linear_bounds_contain_every_sampled_output(seed):
    rng = np.random.default_rng(seed)
    net = _random_net(rng, [6, 12, 9, 3])
    centre = rng.uniform(-2, 2, size=(20, 6))
    half = rng.uniform(0.0, 1.5, size=(20, 6))
    lo, hi = centre - half, centre + half
    bounds = linear_bounds(net, lo, hi)
    assert [b[0].shape for b in bounds] == [(20, 12), (20, 9), (20, 3)]
    x = rng.uniform(lo[:, None, :], hi[:, None, :], size=(20, 2000, 6))
    corners = np.where(rng.random((20, 64, 6)) < 0.5, lo[:, None, :], hi[:, None, :])
    x = np.concatenate([x, corners], axis=1)
    out = net(x)
    v_lo, v_hi = bounds[-1]
    assert np.all(out >= v_lo[:, None, :]) and np.all(out <= v_hi[:, None, :])
    # and the propagation is not vacuous: never looser than interval arithmetic by much
    ibp = [interval_bounds(net.weights, net.biases, a, b)[-1] for a, b in zip(lo, hi, strict=False)]
    ibp_width = np.array([b - a for a, b in ibp])
    assert np.mean(v_hi - v_lo) <= np.mean(ibp_width) + 1e-9


def test_linear_bounds_reject_bad_boxes():
    net = _random_net(np.random.default_rng(0), [3, 4, 2])
    with pytest.raises(ValueError, match="shape"):
        linear_bounds(net, np.zeros((2, 4)), np.ones((2, 4)))
    with pytest.raises(ValueError, match="lo > hi"):
        linear_bounds(net, np.ones((1, 3)), np.zeros((1, 3)))


def test_clipped_support_network_is_exact():
    rng = np.random.default_rng(3)
    net = _random_net(rng, [4, 8, 2])
    S = rng.normal(size=(5, 2))
    lo, hi = np.array([-0.7, -1.0]), np.array([0.4, 1.0])
    aug = clipped_support_network(net, lo, hi, S)
    y = rng.normal(size=(1000, 4)) * 3
    np.testing.assert_allclose(aug(y), np.clip(net(y), lo, hi) @ S.T, atol=1e-12)


@pytest.mark.parametrize("case", ["single_integrator_epoch19", "double_integrator_epoch15"])
def test_cell_offsets_never_exceed_the_exact_reference(reference, case):
    """The cell bound is a relaxation: every offset lies below the exact MILP minimum. The
    members found lie above the exact minimum of the set the cells bound (no next-state rows,
    unlike the reference), and the local search over linear pieces reaches it."""
    system, nets, D, ref_min = reference_case(reference, case)
    res = cell_offsets(system, nets, 0, 1, D, (system.collision.H, system.collision.d),
                       time_limit=3.0, samples=100_000)  # fmt: skip
    assert not res.empty and res.rounds > 0
    assert np.all(res.offsets <= ref_min + 1e-6), np.max(res.offsets - ref_min)
    ks = [13, 19, 21, 29]
    exact = np.array(verify_pair(system, nets, 0, 1, D[ks]).steps[0].offsets)
    members = res.members_min[ks]
    assert np.all(np.isfinite(members)) and np.all(members >= exact - 1e-6), members - exact
    assert np.any(members <= exact + 1e-4), members - exact


def test_cell_members_without_their_local_search(reference):
    """``polish=False`` keeps only the sampled members: never better than with the search."""
    system, nets, D, _ = reference_case(reference, "double_integrator_epoch15")
    target = (system.collision.H, system.collision.d)
    kw = dict(time_limit=1.0, samples=50_000, max_rounds=3)
    plain = cell_offsets(system, nets, 0, 1, D, target, polish=False, **kw)
    searched = cell_offsets(system, nets, 0, 1, D, target, **kw)
    assert np.all(searched.members_min <= plain.members_min + 1e-12)
    assert np.sum(searched.members_min < plain.members_min - 1e-3) >= 5


@pytest.fixture(scope="module")
def vf_pair():
    if not VF_POLICIES.is_dir():
        pytest.skip(f"shared policies not found at {VF_POLICIES}")
    system = make_scenario("vector-field-10").system
    nets = [load_network(VF_POLICIES / f"avoid_agent_{k}.npz") for k in range(1, 11)]
    return system, nets


def test_vector_field_cells_contain_every_sampled_member(vf_pair):
    """Falsification: states sampled in X, measured with noise, stepped by the real policies;
    every one that reaches the collision set lies inside the cell RBPOA."""
    system, nets = vf_pair
    D = unit_directions(24)
    res = verify_pair(system, nets, 0, 1, D, method="cells", time_limit=6.0)
    step = res.steps[0]
    assert step.status == [STATUS_CELL_BOUND] * len(D) and not step.empty
    off = np.array(step.offsets)
    assert np.all(off >= -3.0 * np.abs(D).sum(axis=1) - 1e-5)  # within the trivial box
    pts = rbpua_samples(system, nets, 0, 1, 300_000, np.random.default_rng(11))
    assert len(pts) > 1_000
    assert np.all(pts @ D.T >= off - 1e-9)
    members = np.array([np.inf if m is None else m for m in step.profile.members_min])
    assert np.all(members >= off)
    # better than the trivial relative-displacement box in most directions (the MILP's result)
    trivial = -np.max(np.abs(D) @ np.array([3.0, 3.0])[:, None], axis=1)
    assert np.mean(off > trivial + 0.05) > 0.5


def test_cells_two_steps_nest(vf_pair):
    system, nets = vf_pair
    D = unit_directions(12)
    ticks: list[int] = []
    res = verify_pair(system, nets, 2, 5, D, steps=2, method="cells", time_limit=2.0,
                      progress=ticks.append)  # fmt: skip
    assert sum(ticks) == 2 * len(D) and len(ticks) > 2  # the bar moves during the search
    one, two = (st.polygon for st in res.steps)
    assert one is not None and two is not None
    # the second step bounds the states whose next relative position lies in the first RBPOA
    pts = rbpua_samples(system, nets, 2, 5, 200_000, np.random.default_rng(5), target=one)
    assert len(pts) > 100
    assert np.all(two.contains(pts, tol=1e-9))


def test_method_is_checked(vf_pair):
    system, nets = vf_pair
    D = unit_directions(8)
    with pytest.raises(ValueError, match="method"):
        verify_pair(system, nets, 0, 1, D, method="lp")
    with pytest.raises(ValueError, match="time_limit"):
        verify_pair(system, nets, 0, 1, D, method="cells", time_limit=-1.0)


def test_members_are_true_states_of_X_with_errors_within_eps():
    """A state the policies take into the target is a member only if it lies in X and its
    measurement error within ``eps`` (a point a hair outside, as an LP may return, is not)."""
    from rebar_env.geometry import Polygon
    from shield.verify.cell_members import Members

    system = make_scenario("rvo-pair-si").system
    zero = ReLUNetwork((np.zeros((3, 8)), np.zeros((2, 3))), (np.ones(3), np.zeros(2)))
    D = unit_directions(4)
    members = Members(system, [zero, zero], 0, 1, D, Polygon(system.collision.H,
                                                                 system.collision.d))  # fmt: skip
    s = np.zeros((1, 2, 4))
    s[0, 0, :2] = system.x_high[0, :2]  # agent 0 in a corner of X
    s[0, 1, :2] = system.x_high[1, :2] - 0.5  # agent 1 inside the collision box of it
    e = np.zeros_like(s)
    outside = s.copy()
    outside[0, 0, 0] += 1e-9
    too_noisy = e.copy()
    too_noisy[0, 1, 0] = system.eps[1, 0] * (1 + 1e-9)
    members.offer(outside, e)
    members.offer(s, too_noisy)
    assert np.all(np.isinf(members.value))
    members.offer(s, e)
    np.testing.assert_allclose(members.value, D @ (s[0, 1, :2] - s[0, 0, :2]))


def test_lp_leaves_raise_offsets_and_stay_below_the_exact_reference(reference):
    """The LP phase on the deciding nodes (:mod:`shield.verify.cell_leaves`) raises offsets over
    the same rounds of splitting, and every offset stays below the exact MILP minimum."""
    system, nets, D, ref_min = reference_case(reference, "double_integrator_epoch15")
    target = (system.collision.H, system.collision.d)
    kw = dict(time_limit=60.0, samples=50_000, max_rounds=6, polish=False)
    plain = cell_offsets(system, nets, 0, 1, D, target, **kw)
    lp = cell_offsets(system, nets, 0, 1, D, target, lp_leaves=True, lp_share=0.9, **kw)
    assert plain.leaves is None and lp.leaves is not None and lp.leaves.lps > 0
    assert lp.leaves.raised + lp.leaves.infeasible > 0
    assert np.all(lp.offsets <= ref_min + 1e-6), np.max(lp.offsets - ref_min)
    assert np.sum(lp.offsets > plain.offsets + 1e-4) >= 1, lp.offsets - plain.offsets


def test_vector_field_lp_leaves_contain_every_sampled_member(vf_pair):
    """Falsification with the LP phase on: every sampled state that the real policies take into
    the collision set lies inside the RBPOA (nodes dropped as LP-infeasible included)."""
    system, nets = vf_pair
    D = unit_directions(16)
    res = cell_offsets(system, nets, 0, 1, D, (system.collision.H, system.collision.d),
                       time_limit=5.0, samples=100_000, lp_leaves=True)  # fmt: skip
    assert not res.empty and res.leaves is not None and res.leaves.lps > 0
    pts = rbpua_samples(system, nets, 0, 1, 300_000, np.random.default_rng(12))
    assert len(pts) > 1_000
    assert np.all(pts @ D.T >= res.offsets - 1e-9)
    assert np.all(res.members_min >= res.offsets)


@pytest.mark.parametrize("measurement", ["shared", "independent"])
def test_lp_leaf_model_holds_every_state_of_its_node(reference, measurement):
    """The node LP (:mod:`shield.verify.cell_leaves`) is a relaxation of its node: for true
    states and errors in the node's cells, measured as the system measures them (with
    independent measurements, each policy's view of its partner has a noise draw no cell
    bounds), the measured inputs lie in the model's measured columns and the first layer's
    pre-activations in its neuron bounds."""
    from dataclasses import replace

    from shield.verify.cell_boxes import AgentCells
    from shield.verify.cell_leaves import LeafLPs
    from shield.verify.uncertainty import noise_radius

    system, nets, D, _ = reference_case(reference, "double_integrator_epoch15")
    system = replace(system, measurement=measurement)
    nx, i, j = system.state_dim, 0, 1
    cells = [AgentCells(system, nets[a], a, D) for a in (i, j)]
    rng = np.random.default_rng(3)
    r = noise_radius(system).reshape(system.n_agents, nx)
    for a, cell in zip((i, j), cells, strict=True):  # cells with narrow error boxes (split ones)
        centre = rng.uniform(system.x_low[a] + 0.5, system.x_high[a] - 0.5, size=(6, nx))
        sign = rng.choice([-1.0, 1.0], size=(6, nx))
        e_lo = np.where(r[a] > 1e-6, sign * 0.2 * r[a], -r[a])
        e_hi = np.where(r[a] > 1e-6, e_lo + 0.1 * r[a], r[a])
        cell.add(np.hstack([centre - 0.25, e_lo]), np.hstack([centre + 0.25, e_hi]))
    leaves = LeafLPs(system, nets, i, j, (system.collision.H, system.collision.d))
    checked = 0
    for a, b in zip(range(6), range(6), strict=True):
        model = leaves.node_model(cells[0], cells[1], int(a), int(b))
        lo, hi = model.arrays["col_lo"], model.arrays["col_hi"]
        for _ in range(200):
            s = rng.uniform(system.x_low, system.x_high)
            e = [rng.uniform(-1.0, 1.0, size=s.shape) * system.eps for _ in "ij"]
            for slot, (agent, cell, c) in enumerate(((i, cells[0], a), (j, cells[1], b))):
                s[agent] = rng.uniform(cell.lo[c, :nx], cell.hi[c, :nx])
                own = rng.uniform(cell.lo[c, nx:], cell.hi[c, nx:])
                for view in (e if measurement == "shared" else e[slot : slot + 1]):
                    view[agent] = np.clip(own, -system.eps[agent], system.eps[agent])
            views = [system.clip_state(s + ev).reshape(-1) for ev in e]
            if measurement == "shared":
                views = [views[0], views[0]]
            for slot, agent in enumerate((i, j)):
                cols = model.y[min(slot, len(model.y) - 1)]
                y = views[slot]
                assert np.all(lo[cols] <= y) and np.all(y <= hi[cols]), (measurement, slot)
                pre = nets[agent].weights[0] @ y + nets[agent].biases[0]
                z = model.nets[agent].z[0]
                assert np.all(lo[z] - 1e-9 <= pre) and np.all(pre <= hi[z] + 1e-9)
            checked += 1
    assert checked == 1200
