"""The cell verifier (``method="cells"``) and the linear bound propagation under it."""

from __future__ import annotations

import time

import numpy as np
import pytest

from rebar_env.geometry import Polygon, unit_directions
from rebar_env.scenarios import make_scenario
from shield.certificate import STATUS_CELL_BOUND
from shield.network import ReLUNetwork, load_network
from shield.verify import cells as cell_search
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


def test_the_time_limit_counts_the_cpu_seconds_of_the_thread_not_the_wall(reference, monkeypatch):
    """Wall time in which the search's thread does not run (another job holding the core; here a
    sleep past the whole time limit in the first split) does not count toward the refinement's
    seconds: it still runs its rounds. With the wall clock it stopped at its time limit after
    the first round."""
    system, nets, D, _ = reference_case(reference, "double_integrator_epoch15")
    time_limit, slept = 4.0, []
    split = cell_search._PairNodes.split

    def blocked_once(self, nodes):
        if not slept:
            time.sleep(time_limit + 0.2)
            slept.append(True)
        return split(self, nodes)

    monkeypatch.setattr(cell_search._PairNodes, "split", blocked_once)
    res = cell_offsets(system, nets, 0, 1, D, (system.collision.H, system.collision.d),
                       time_limit=time_limit, samples=20_000, max_rounds=3)  # fmt: skip
    assert slept and res.seconds > time_limit
    assert res.rounds == 3 and res.stopped_by in ("rounds", "gap"), (res.rounds, res.stopped_by)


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


def _sampled_nodes(system, nets, D, width: float, apart: tuple[float, float], count: int,
                   seed: int):
    """``count`` random nodes of a first grid of cells of ``width`` whose cells' centres lie
    ``apart`` (open range) apart, each as ``(cells, a, b, c, s, e, Δ, violation)``: the two
    agents' :class:`AgentCells`, the node's cells, a random unit direction, 40,000 true states
    and errors with agents 0 and 1 in the cells (every other agent anywhere) and what the real
    policies make of them (:func:`shield.verify.cell_members.step_violation`)."""
    from shield.verify.cell_boxes import AgentCells
    from shield.verify.cell_members import step_violation

    nx, n = system.state_dim, 40_000
    cells = [AgentCells(system, nets[a], a, D) for a in (0, 1)]
    grid = [c.initial(width) for c in cells]
    centre = [0.5 * (c.lo[g, :2] + c.hi[g, :2]) for c, g in zip(cells, grid, strict=True)]
    dist = np.linalg.norm(centre[1][None] - centre[0][:, None], axis=2)
    near = np.argwhere((dist > apart[0]) & (dist < apart[1]))
    rng = np.random.default_rng(seed)
    for a, b in near[rng.choice(len(near), size=count, replace=False)]:
        a, b = int(grid[0][a]), int(grid[1][b])
        c = rng.normal(size=2)
        c /= np.linalg.norm(c)
        st = rng.uniform(system.x_low, system.x_high, size=(n, *system.x_low.shape))
        er = rng.uniform(-1.0, 1.0, size=st.shape) * system.eps
        for agent, cell, k in ((0, cells[0], a), (1, cells[1], b)):
            st[:, agent] = rng.uniform(cell.lo[k, :nx], cell.hi[k, :nx], size=(n, nx))
            er[:, agent] = np.clip(rng.uniform(cell.lo[k, nx:], cell.hi[k, nx:], size=(n, nx)),
                                   -system.eps[agent], system.eps[agent])  # fmt: skip
        target = Polygon(system.collision.H, system.collision.d)
        yield (cells, a, b, c, st, er, *step_violation(system, nets, 0, 1, st, er, target))


def test_leaf_model_cuts_keep_every_state_that_reaches_the_target(vf_pair):
    """The node model's position boxes, cut by the target (``Δ + w_j - w_i`` in its box) and
    by a cutoff ``c . Δ <= v``, hold every sampled state of the node that the real policies take
    into the target (and that keeps ``c . Δ <= v``, ``v`` among theirs), on ``vector-field-10``
    grid nodes whose cells lie 1.2-2.5 m apart; and each cut leaves the boxes smaller than the
    cells in some of them."""
    from shield.verify.cell_leaves import LeafLPs

    system, nets = vf_pair
    nx, D = system.state_dim, unit_directions(8)
    H, d = system.collision.H, system.collision.d
    leaves = LeafLPs(system, nets, 0, 1, (H, d))
    reached, shrunk = {False: 0, True: 0}, {False: 0, True: 0}
    for cells, a, b, c, st, _, rel, viol in _sampled_nodes(system, nets, D, 1.0, (1.2, 2.5), 8, 5):
        rel_lo = cells[1].lo[b, :2] - cells[0].hi[a, :2]
        rel_hi = cells[1].hi[b, :2] - cells[0].lo[a, :2]
        ends = [f(c * rel_lo, c * rel_hi).sum() for f in (np.minimum, np.maximum)]
        members = rel[viol <= 0.0] @ c  # the cutoff among them, or a quarter across the node
        v = float(np.quantile(members, 0.3) if len(members) else np.dot(ends, [0.75, 0.25]))
        own = np.concatenate([np.arange(2), nx + np.arange(2)])
        cell_width = np.concatenate([cells[0].hi[a, :2] - cells[0].lo[a, :2],
                                     cells[1].hi[b, :2] - cells[1].lo[b, :2]])  # fmt: skip
        for cut in (False, True):
            model = leaves.node_model(cells[0], cells[1], a, b, relax=False,
                                      cutoff=(c, v) if cut else None)  # fmt: skip
            lo, hi = model.arrays["col_lo"][model.s], model.arrays["col_hi"][model.s]
            keep = (viol <= 0.0) & ((rel @ c <= v) if cut else True)
            flat = st[keep].reshape(int(keep.sum()), st[0].size)
            assert np.all(flat >= lo) and np.all(flat <= hi), cut
            reached[cut] += int(keep.sum())
            shrunk[cut] += bool(np.sum(hi[own] - lo[own]) < np.sum(cell_width) - 1e-6)
    assert min(reached.values()) > 100 and min(shrunk.values()) >= 4, (reached, shrunk)


def _pre_activations(net: ReLUNetwork, y: np.ndarray) -> list[np.ndarray]:
    """Every layer's pre-activations of ``net`` at inputs ``y`` (``(n, in)``), the raw outputs
    last."""
    out, h = [], y
    for k, (W, bias) in enumerate(zip(net.weights, net.biases, strict=True)):
        z = h @ W.T + bias
        out.append(z)
        h = np.maximum(z, 0.0) if k < len(net.weights) - 1 else z
    return out


def test_tightened_leaf_milp_keeps_every_state_that_reaches_the_target(vf_pair):
    """A node MILP whose neuron bounds were tightened by LPs (``obbt_binaries=0``) on
    ``vector-field-10`` grid nodes with a cutoff ``c . Δ <= v``: every sampled state of the node
    that the real policies take into the target and that keeps the cutoff has all its
    pre-activations, in both policies, inside the tightened bounds (and the tightening never
    calls such a node empty); the tightening removes binaries; and the MILP's minimum is the
    untightened MILP's."""
    from shield.verify.cell_leaves import LeafLPs
    from shield.verify.options import LEAF_MIP_OPTIONS
    from shield.verify.search import DirectionSolver

    system, nets = vf_pair
    D = unit_directions(8)
    H, d = system.collision.H, system.collision.d
    leaves = LeafLPs(system, nets, 0, 1, (H, d))
    checked = fewer = solved = 0
    nodes = _sampled_nodes(system, nets, D, 2.0, (-1.0, 2.5), 6, 11)
    for cells, a, b, c, st, er, rel, viol in nodes:
        members = rel[viol <= 0.0] @ c
        if len(members) < 50:
            continue
        v = float(np.quantile(members, 0.5))
        keep = (viol <= 0.0) & (rel @ c <= v)
        plain = leaves.node_model(cells[0], cells[1], a, b, relax=False, cutoff=(c, v))
        tight = leaves.node_model(cells[0], cells[1], a, b, relax=False, cutoff=(c, v),
                                  obbt_binaries=0)  # fmt: skip
        assert tight is not None, "the node holds sampled states that keep the cutoff"
        y = system.clip_state(st[keep] + er[keep]).reshape(int(keep.sum()), -1)
        for agent in (0, 1):
            for z, (lo, hi) in zip(_pre_activations(nets[agent], y), tight.bounds[agent],
                                   strict=True):  # fmt: skip
                assert np.all(z >= lo - 1e-9) and np.all(z <= hi + 1e-9)
        checked += int(keep.sum())
        fewer += tight.n_binaries < plain.n_binaries
        if solved < 2:
            options = {**LEAF_MIP_OPTIONS, "mip_rel_gap": 1e-6, "mip_abs_gap": 1e-7}
            got = [DirectionSolver(m, options, sublevel=False).solve(c) for m in (plain, tight)]
            assert [o.status for o in got] == ["optimal", "optimal"]
            assert got[1].dual_bound == pytest.approx(got[0].dual_bound, abs=1e-5)
            assert got[1].dual_bound <= members.min() + 1e-6
            solved += 1
    assert checked > 1_000 and fewer >= 2 and solved == 2, (checked, fewer, solved)


@pytest.mark.parametrize(("measurement", "cut"),
                         [("shared", False), ("independent", False), ("shared", True)])
def test_lp_leaf_model_holds_every_state_of_its_node(reference, measurement, cut):
    """The node LP (:mod:`shield.verify.cell_leaves`) is a relaxation of its node: for true
    states and errors in the node's cells, measured as the system measures them (with
    independent measurements, each policy's view of its partner has a noise draw no cell
    bounds), the true and measured states lie in the model's columns and the first layer's
    pre-activations in its neuron bounds. With a cutoff ``c . Δ <= v`` (``v`` a quarter of the
    way across the node), the same for every state that keeps it (the model's boxes are cut
    first, and smaller)."""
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
    # a target every next state reaches, so the model keeps every state of the node (the cut
    # by the target itself is tested on states that reach it, above)
    far = (np.vstack([np.eye(2), -np.eye(2)]), np.full(4, 1e3))
    leaves = LeafLPs(system, nets, i, j, far)
    checked = shrunk = 0
    for a, b in zip(range(6), range(6), strict=True):
        cutoff = None
        if cut:
            c = rng.normal(size=2)
            c /= np.linalg.norm(c)
            rel_lo = cells[1].lo[b, :2] - cells[0].hi[a, :2]
            rel_hi = cells[1].hi[b, :2] - cells[0].lo[a, :2]
            ends = [f(c * rel_lo, c * rel_hi).sum() for f in (np.minimum, np.maximum)]
            cutoff = (c, float(ends[0] + 0.25 * (ends[1] - ends[0])))
        model = leaves.node_model(cells[0], cells[1], int(a), int(b), cutoff=cutoff)
        lo, hi = model.arrays["col_lo"], model.arrays["col_hi"]
        pos = np.concatenate([model.s[i * nx : i * nx + 2], model.s[j * nx : j * nx + 2]])
        cell_box = np.concatenate([cells[0].hi[a, :2] - cells[0].lo[a, :2],
                                   cells[1].hi[b, :2] - cells[1].lo[b, :2]])  # fmt: skip
        shrunk += bool(np.sum(hi[pos] - lo[pos]) < np.sum(cell_box) - 1e-6)
        kept = 0
        while kept < 200:
            s = rng.uniform(system.x_low, system.x_high)
            e = [rng.uniform(-1.0, 1.0, size=s.shape) * system.eps for _ in "ij"]
            for slot, (agent, cell, c) in enumerate(((i, cells[0], a), (j, cells[1], b))):
                s[agent] = rng.uniform(cell.lo[c, :nx], cell.hi[c, :nx])
                own = rng.uniform(cell.lo[c, nx:], cell.hi[c, nx:])
                for view in (e if measurement == "shared" else e[slot : slot + 1]):
                    view[agent] = np.clip(own, -system.eps[agent], system.eps[agent])
            if cutoff is not None and cutoff[0] @ (s[j, :2] - s[i, :2]) > cutoff[1]:
                continue
            kept += 1
            assert np.all(lo[model.s] <= s.reshape(-1)) and np.all(s.reshape(-1) <= hi[model.s])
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
    assert shrunk == (6 if cut else 0)  # the cut leaves each node's position boxes smaller
