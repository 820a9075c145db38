"""``method="leaves"``: the cell search's nodes closed per direction by exact MILPs over single
nodes (:mod:`shield.verify.cell_exact`)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from rebar_env.geometry import unit_directions
from rebar_env.scenarios import make_scenario
from shield.certificate import STATUS_CELL_BOUND, offset_margin
from shield.network import ReLUNetwork
from shield.verify import cells
from shield.verify.cell_exact import PROOF_MARGIN
from shield.verify.cell_leaves import LeafLPs
from shield.verify.cells import cell_offsets
from shield.verify.rbpua import rbpua_samples
from shield.verify.rebar import pair_job, verify_pair
from shield.verify.scheduler import drive_here, run_pair_jobs

from .test_cells import vf_pair  # noqa: F401  (the fixture)
from .test_search import _small_nets

GAP = 1e-3


def _own_agent_nets(seed: int, partner_scale: float = 0.1) -> list[ReLUNetwork]:
    """Small random policies of a two-agent single integrator that mostly look at their own
    agent (the first layer's weights on the partner's state scaled down), as the vector-field
    policies do: the cells are tight enough that a direction closes in seconds."""
    nets = []
    for a, net in enumerate(_small_nets(np.random.default_rng(seed), 8)):
        W0 = net.weights[0].copy()
        W0[:, slice(4, 8) if a == 0 else slice(0, 4)] *= partner_scale
        nets.append(ReLUNetwork((W0, *net.weights[1:]), net.biases))
    return nets


@pytest.mark.slow
@pytest.mark.parametrize("seed", [5, 8])
def test_leaves_close_to_the_exact_milp_offsets(seed):
    """Small random policies, where the whole pair's MILP is exact: every offset of the search
    with exact leaves lies below the MILP's minimum (sound, up to the two offsets' 1e-6
    margins) and within the 1e-3 gap of it (the leaves close it), and each direction's witness,
    a true member, lies at or above the MILP's minimum."""
    system = make_scenario("rvo-pair-si").system
    nets = _own_agent_nets(seed)
    D = unit_directions(8)
    exact = np.array(verify_pair(system, nets, 0, 1, D, method="milp").steps[0].offsets)
    ticks: list[int] = []
    step = verify_pair(system, nets, 0, 1, D, method="leaves", time_limit=60.0,
                       progress=ticks.append).steps[0]  # fmt: skip
    assert sum(ticks) == len(D) and len(ticks) > 1  # the bar moves direction by direction
    assert step.status == [STATUS_CELL_BOUND] * len(D)
    off = np.array(step.offsets)
    assert np.all(off <= exact + 2e-6), off - exact
    assert np.all(off >= exact - GAP - 1e-5), off - exact
    witness = np.array([w.value for w in step.witnesses])
    assert np.all(witness >= exact - 1e-6) and np.all(witness - off <= GAP)


@pytest.mark.slow
def test_leaves_with_a_large_proof_margin_stay_below_the_exact_milp_offsets():
    """A node's MILP proves its bound a margin above the best member (infeasible) or gives the
    node's exact minimum (optimal): with a margin five times the default, every offset of the
    search still lies below the whole pair's MILP minimum (both with their 1e-6 margins) and
    within the gap of it, and the margin is proved on some nodes while others get their exact
    minimum."""
    system = make_scenario("rvo-pair-si").system
    nets = _own_agent_nets(8)
    D = unit_directions(8)
    exact = np.array(verify_pair(system, nets, 0, 1, D, method="milp").steps[0].offsets)
    target = (system.collision.H, system.collision.d)
    res = cell_offsets(system, nets, 0, 1, D, target, max_rounds=0, exact_seconds=30.0,
                       proof_margin=5 * PROOF_MARGIN)  # fmt: skip
    assert res.exact is not None and res.exact.closed == len(D)
    assert res.exact.infeasible > 0 and res.exact.exact > 0
    off = np.array([b - offset_margin(b) for b in res.offsets])
    assert np.all(off <= exact + 2e-6), off - exact
    assert np.all(off >= exact - GAP - 1e-5), off - exact
    assert np.all(res.members_min >= exact - 1e-6)


def test_leaves_give_up_at_the_first_direction_that_does_not_close():
    """``exact_give_up`` (``method="auto"``): with no time a direction, the search stops after
    the first direction that ends open and says so, while without it every direction runs; the
    progress still counts every direction, and the offsets stay the grid's sound bounds."""
    system = make_scenario("rvo-pair-si").system
    nets = _own_agent_nets(5)
    D = unit_directions(8)
    target = (system.collision.H, system.collision.d)
    runs = {}
    for give_up in (True, False):
        ticks: list[int] = []
        runs[give_up] = cell_offsets(system, nets, 0, 1, D, target, max_rounds=0,
                                     exact_seconds=0.0, exact_give_up=give_up,
                                     progress=ticks.append)  # fmt: skip
        assert sum(ticks) == len(D)
    assert runs[True].exact.gave_up and not runs[False].exact.gave_up
    # the grid alone closes a few directions: those before the first open one, and no more
    assert runs[True].exact.closed <= runs[False].exact.closed < len(D)
    exact = np.array(verify_pair(system, nets, 0, 1, D, method="milp").steps[0].offsets)
    for res in runs.values():
        off = np.array([b - offset_margin(b) for b in res.offsets])
        assert res.stopped_by == "time_limit" and np.all(off <= exact + 2e-6), off - exact


def test_a_direction_counts_the_cpu_seconds_of_its_thread_not_the_wall(monkeypatch):
    """Wall time in which the search's thread does not run (another job holding the core; here a
    sleep longer than a direction's whole budget, in the first node LP) does not count toward a
    direction's seconds: every direction still closes and the search does not give up. With the
    wall clock it gave up at the first direction."""
    system = make_scenario("rvo-pair-si").system
    nets = _own_agent_nets(5)
    D = unit_directions(4)
    target = (system.collision.H, system.collision.d)
    seconds, slept = 4.0, []

    class BlockedOnce(LeafLPs):
        def bound(self, *args, **kwargs):
            if not slept:
                time.sleep(seconds + 0.2)
                slept.append(True)
            return super().bound(*args, **kwargs)

    monkeypatch.setattr(cells, "LeafLPs", BlockedOnce)
    res = cell_offsets(system, nets, 0, 1, D, target, max_rounds=0, exact_seconds=seconds,
                       exact_give_up=True)  # fmt: skip
    assert slept and not res.exact.gave_up and res.exact.closed == len(D)


@pytest.mark.slow
def test_vector_field_leaves_raise_the_grid_bound_and_contain_every_sampled_member(vf_pair):  # noqa: F811
    """The paper's ``vector-field-10`` policies, a few seconds a direction: the exact leaves
    raise the grid's cell bound, and every sampled state that the real policies take into the
    collision set still lies inside the RBPOA (falsification)."""
    system, nets = vf_pair
    D = unit_directions(8)
    target = (system.collision.H, system.collision.d)
    grid = cell_offsets(system, nets, 0, 1, D, target, max_rounds=0)
    res = cell_offsets(system, nets, 0, 1, D, target, max_rounds=0, exact_seconds=4.0)
    assert res.exact is not None and res.exact.milps > 0 and res.exact.exact > 0
    assert np.all(res.offsets >= grid.offsets - 1e-12)
    assert np.sum(res.offsets > grid.offsets + 0.05) >= 4, res.offsets - grid.offsets
    assert np.all(res.members_min >= res.offsets)
    pts = rbpua_samples(system, nets, 0, 1, 300_000, np.random.default_rng(13))
    assert len(pts) > 1_000
    assert np.all(pts @ D.T >= res.offsets - 1e-9), np.min(pts @ D.T - res.offsets)


@pytest.mark.slow
def test_leaves_use_every_worker_on_one_pair():
    """One pair's directions go to the workers in parts (the scheduler's record: two processes
    did the work; the step's profile says so too, and one when run here), and the parts give the
    offsets the same parts give in this process."""
    system = make_scenario("rvo-pair-si").system
    nets = _own_agent_nets(5)
    D = unit_directions(8)
    kw = dict(method="leaves", time_limit=60.0, seeds=2)

    here = drive_here(pair_job(system, nets, 0, 1, D, **kw))
    out: dict = {}
    stats = run_pair_jobs([((0, 1), lambda: pair_job(system, nets, 0, 1, D, **kw))], 2,
                          out.__setitem__, start_here=False)  # fmt: skip
    assert stats.processes == 2 and stats.jobs == 2
    assert out[(0, 1)].steps[0].profile.processes == 2
    assert here.steps[0].profile.processes == 1
    assert out[(0, 1)].steps[0].offsets == here.steps[0].offsets
    assert [w.value for w in out[(0, 1)].steps[0].witnesses] == [
        w.value for w in here.steps[0].witnesses]


def test_implied_node_bounds_hold_on_a_fine_grid_and_are_tight():
    """Random boxes of Δ with bounds proved in two directions: the implied bound on a third lies
    below ``c . Δ`` at every grid point of the box that keeps both bounds (sound), and within
    the grid's resolution of their minimum (tight); closed (``inf``) and unbounded (``-inf``)
    rows give ``-inf``."""
    from shield.verify.cell_exact import direction_order, implied_node_bounds

    rng = np.random.default_rng(0)
    P, n = 40, 201
    lo = rng.uniform(-3, 1, size=(P, 2))
    hi = lo + rng.uniform(0.2, 2.0, size=(P, 2))
    D = unit_directions(40)
    ga, gb, c = D[3], D[5], D[4]
    u = np.linspace(0.0, 1.0, n)
    grid = lo[:, None, None, :] + (hi - lo)[:, None, None, :] * np.stack(
        np.meshgrid(u, u, indexing="ij"), axis=-1)[None]
    grid = grid.reshape(P, -1, 2)
    # bounds that cut each box: a value between its min and max in that direction
    qa, qb = rng.uniform(0, 0.9, P), rng.uniform(0, 0.9, P)
    va = np.array([np.quantile(grid[p] @ ga, qa[p]) for p in range(P)])
    vb = np.array([np.quantile(grid[p] @ gb, qb[p]) for p in range(P)])
    va[0], vb[1] = np.inf, -np.inf  # a closed row and a row without a bound: those carry nothing
    got = implied_node_bounds(lo, hi, c, [(ga, va), (gb, vb)])
    keep = np.ones(grid.shape[:2], dtype=bool)
    for g, v in ((ga, va), (gb, vb)):
        keep &= ~np.isfinite(v)[:, None] | (grid @ g >= v[:, None])
    values = np.where(keep, grid @ c, np.inf).min(axis=1)
    assert np.all(got <= values + 1e-12), np.max(got - values)
    step = np.max(hi - lo, axis=1) / (n - 1) * 2.0
    assert np.all(got >= values - step), np.min(got - values)
    assert np.all(got >= implied_node_bounds(lo, hi, c, [(ga, va)]))  # two bounds, no looser
    for other in (D[0], D[20], D[25]):  # outside the cone of ga, gb: sound all the same
        low = implied_node_bounds(lo, hi, other, [(ga, va), (gb, vb)])
        assert np.all(low <= np.where(keep, grid @ other, np.inf).min(axis=1) + 1e-12)
    assert np.all(implied_node_bounds(lo, hi, c, [(ga, np.full(P, np.inf))]) == -np.inf)
    assert direction_order(D[:9]) == [0, 8, 4, 2, 6, 1, 3, 5, 7]
