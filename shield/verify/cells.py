"""RBPOAs from cells of each agent's own state: a verifier for policies that mostly look at their
own agent (``method="cells"`` of :func:`shield.verify.rebar.verify_pair`).

The MILP of :mod:`shield.verify.milp` encodes both policies exactly over the joint state. For
policies like the paper's vector-field ones, which put almost all their weight on their own agent's
position, that exactness is costly (88 binaries for a ``vector-field-10`` pair, whose MILPs do not
close within minutes) and buys little. This module bounds each agent on its own:

* a *cell* of agent ``a`` is a box of its own true state ``s_a`` and of its measurement error
  ``e_a``. The policy's input then lies in ``clip(s_a + e_a)`` on ``a``'s own components and in
  the whole measurement domain on every other component (the partner's included: that
  correlation is given up, which only enlarges the set). Linear bound propagation
  (:func:`shield.verify.crown.linear_bounds`) through the policy with its clip as one more ReLU
  layer bounds the control and, per direction ``c_k``, the range of ``c_k . w_a`` of the one-step
  displacement ``w_a = p'_a - p_a = ((A_a - I) s_a + B_a u_a + c_a)[:2]``;
* a *node* is a pair of cells ``(Q_i, Q_j)``. It can reach the target ``H (p'_j - p'_i) <= d``
  only if ``Δ = p_j - p_i`` lies in the box ``Q_j - Q_i`` and in ``T - (W_j - W_i)`` (``T`` the
  target's bounding box, ``W`` the displacement boxes), and no row of ``H`` and no direction's
  support is violated. A surviving node contributes a lower bound on ``c_k . Δ`` over it; the
  smallest contribution over the surviving nodes is a lower bound on the true ``min c_k . Δ``,
  the RBPOA's offset;
* each round splits the nodes close to some direction's minimum (the wider of their two cells,
  along the dimension that matters most); children keep their parent's bounds where those are
  tighter. True members of the set (states stepped by the real policies into the target, from
  sampling, a local search and a walk over the linear pieces of the pair's exact model,
  :class:`shield.verify.pieces.PieceSearch`) bound every minimum from above; a node that cannot beat
  them in any direction is dropped. The search stops at the time budget, when every offset is within
  ``gap`` of a member, or when the deciding cells are tiny.

Optionally (``lp_leaves``), before each round the nodes it would split are bounded by the LP
relaxation of the pair model over the node (:mod:`shield.verify.cell_leaves`: both policies and
the target in one LP, one cached HiGHS model per node for all its directions); a node whose LP is
infeasible is dropped for every direction. It is off by default: on ``vector-field-10`` it costs
more splitting rounds than it gains (see that module and docs/verify.md).

Every step of this is a relaxation, so the offsets are sound at every moment of the search; the
constraint ``next_state_in_domain`` is not used (dropping it only enlarges the set). The bounds
are looser than the MILP's where a policy depends strongly on the other agent (the two-agent RVO
policies), and the price of this method is that gap, never soundness.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rebar_env.geometry import Polygon
from rebar_env.system import MultiAgentSystem
from shield.network import ReLUNetwork
from shield.verify.cell_boxes import AgentCells, GrowingRows
from shield.verify.cell_exact import PROOF_MARGIN, ExactReport, close_directions
from shield.verify.cell_leaves import LeafLPs, LeafReport, target_box
from shield.verify.cell_members import Members, member_pieces, sample_nodes
from shield.verify.options import LEAF_OBBT_BINARIES, LEAF_SECONDS, LEAVES_GAP
from shield.verify.rbpua import sample_states

__all__ = ["CellSearchResult", "cell_offsets"]

_PAIR_CHUNK = 50_000
_MIN_WIDTH = 1e-4


@dataclass
class CellSearchResult:
    """What one cell search found.

    :param offsets: ``(K,)`` sound lower bounds on ``min c_k . (p_j - p_i)`` over the states that
        reach the target (``+inf`` everywhere when ``empty``).
    :param members_min: ``(K,)`` the smallest ``c_k . Δ`` of a true member found (sampled and
        stepped by the real policies; ``+inf``: none): the true minimum lies in
        ``[offsets, members_min]``.
    :param empty: no pair of cells can reach the target: the backprojection set is empty.
    :param cells: number of live cells of agent ``i`` and of agent ``j`` at the end.
    :param pairs: surviving cell pairs at the end.
    :param rounds: refinement rounds.
    :param seconds: wall time.
    :param stopped_by: ``"gap"`` (every offset within ``gap`` of a member), ``"time_limit"``,
        ``"min_width"`` (the deciding cells are tiny) or ``"rounds"``.
    :param members: per direction, the best member found as ``(state, error)`` (``(N, nx)``
        each; ``None``: none found).
    :param leaves: what the LP phase on the deciding nodes did (``None``: it was off).
    :param exact: what the search with exact leaves did (``None``: it was off).
    """

    offsets: NDArray[np.float64]
    members_min: NDArray[np.float64]
    empty: bool
    cells: tuple[int, int]
    pairs: int
    rounds: int
    seconds: float
    stopped_by: str
    members: tuple[tuple[NDArray[np.float64], NDArray[np.float64]] | None, ...] = ()
    leaves: LeafReport | None = None
    exact: ExactReport | None = None


class _PairNodes:
    """The open nodes of the search: pairs of cells, with their bound per direction."""

    def __init__(self, ci: AgentCells, cj: AgentCells, H, d, t_lo, t_hi, D) -> None:
        self.ci, self.cj = ci, cj
        self.H, self.d, self.t_lo, self.t_hi, self.D = H, d, t_lo, t_hi, D
        # rows of closed (split or dropped) nodes stay in the buffers with lb = +inf until the
        # next compaction, so every query over lb ignores them without a mask
        self._cells = GrowingRows(2, np.int64)
        self._lb = GrowingRows(len(D))
        self.n_alive = 0
        self.upper = np.full(len(D), np.inf)  # c_k . Δ of sampled members of the set
        v = Polygon(H, d).vertices  # the target's support: min and max of c_k . Δ' over it
        self.t_sup_lo = (v @ D.T).min(axis=0) - 1e-9 * (1 + np.abs(v) @ np.abs(D).T).max(axis=0)
        self.t_sup_hi = (v @ D.T).max(axis=0) + 1e-9 * (1 + np.abs(v) @ np.abs(D).T).max(axis=0)

    def _evaluate(self, pi: NDArray[np.int64], pj: NDArray[np.int64], floor: NDArray | None):
        ci, cj = self.ci, self.cj
        rel_lo = cj.lo[pj, :2] - ci.hi[pi, :2]
        rel_hi = cj.hi[pj, :2] - ci.lo[pi, :2]
        dw_lo = cj.w_lo[pj] - ci.w_hi[pi]  # w_j - w_i
        dw_hi = cj.w_hi[pj] - ci.w_lo[pi]
        lo = np.maximum(rel_lo, self.t_lo - dw_hi)
        hi = np.minimum(rel_hi, self.t_hi - dw_lo)
        keep = np.all(lo <= hi, axis=1)
        # no row of H may be violated: min H_r Δ + min H_r (w_j - w_i) <= d_r
        Hp, Hn = np.maximum(self.H, 0.0), np.minimum(self.H, 0.0)
        row_min = lo @ Hp.T + hi @ Hn.T + dw_lo @ Hp.T + dw_hi @ Hn.T
        keep &= np.all(row_min <= self.d + 1e-9 * (1.0 + np.abs(self.d)), axis=1)
        pi, pj, lo, hi = pi[keep], pj[keep], lo[keep], hi[keep]
        if floor is not None:
            floor = floor[keep]
        D = self.D
        lb = np.minimum(lo[:, None, :] * D[None], hi[:, None, :] * D[None]).sum(axis=2)
        ub = np.maximum(lo[:, None, :] * D[None], hi[:, None, :] * D[None]).sum(axis=2)
        eps = 1e-12 * (1.0 + np.maximum(np.abs(lo), np.abs(hi)) @ np.abs(D).T)
        lb, ub = lb - eps, ub + eps
        # per direction: c.Δ' = c.Δ + c.w_j - c.w_i must meet [min_T c, max_T c]
        dw_min = cj.s_lo[pj] - ci.s_hi[pi]
        dw_max = cj.s_hi[pj] - ci.s_lo[pi]
        tol = 1e-9 * (1.0 + np.abs(self.t_sup_lo) + np.abs(self.t_sup_hi))
        keep = np.all((ub + dw_max >= self.t_sup_lo - tol) & (lb + dw_min <= self.t_sup_hi + tol),
                      axis=1)  # fmt: skip
        pi, pj = pi[keep], pj[keep]
        lb = np.maximum(lb[keep], self.t_sup_lo - dw_max[keep])
        if floor is not None:
            lb = np.maximum(lb, floor[keep])
        # a node that cannot beat a member of the set in any direction cannot lower any offset
        useful = np.any(lb <= self.upper, axis=1)
        return pi[useful], pj[useful], lb[useful]

    pi = property(lambda self: self._cells.view[:, 0], doc="Cell of agent i of each node.")
    pj = property(lambda self: self._cells.view[:, 1], doc="Cell of agent j of each node.")
    lb = property(lambda self: self._lb.view, doc="``(P, K)`` bounds (``inf``: closed node).")

    def add(
        self, pi: NDArray[np.int64], pj: NDArray[np.int64], floor: NDArray | None = None
    ) -> None:
        """Evaluate candidate nodes (in chunks) and keep the ones that may matter.

        :param floor: ``(len(pi), K)`` bounds known to hold already (a split node's children
            inherit the node's own); a node's bound is the larger of the two.
        """
        for s in range(0, len(pi), _PAIR_CHUNK):
            part = slice(s, s + _PAIR_CHUNK)
            a, b, lb = self._evaluate(pi[part], pj[part], None if floor is None else floor[part])
            self._cells.append(np.stack([a, b], axis=1))
            self._lb.append(lb)
            self.n_alive += len(a)

    def close(self, nodes: NDArray[np.int64]) -> None:
        """Close ``nodes`` (their bounds no longer count); compact when most rows are closed."""
        self._lb.view[nodes] = np.inf
        self.n_alive -= len(nodes)
        if self._lb.n > 4 * max(self.n_alive, 1024):
            alive = np.nonzero(np.isfinite(self._lb.view[:, 0]))[0]
            cells, lb = self._cells.view[alive].copy(), self._lb.view[alive].copy()
            self._cells.n = self._lb.n = 0
            self._cells.append(cells)
            self._lb.append(lb)

    def prune(self) -> None:
        """Close the nodes that cannot beat a known member in any direction."""
        lb = self._lb.view
        useless = np.nonzero(np.isfinite(lb[:, 0]) & np.all(lb > self.upper, axis=1))[0]
        if len(useless):
            self.close(useless)

    def split(self, nodes: NDArray[np.int64]) -> int:
        """Replace ``nodes`` by their two children (halving the wider of the two cells); return
        how many nodes were split (nodes whose cells are both tiny are kept as they are)."""
        pi, pj = self.pi[nodes], self.pj[nodes]
        wi, wj = self.ci.width(pi), self.cj.width(pj)
        side_i = wi >= wj
        ok = np.maximum(wi, wj) > _MIN_WIDTH
        nodes, pi, pj, side_i = nodes[ok], pi[ok], pj[ok], side_i[ok]
        if not len(nodes):
            return 0
        pi, pj = pi.copy(), pj.copy()
        parent_lb = self.lb[nodes].copy()
        self.close(nodes)
        li, ri = self.ci.split(pi[side_i])
        lj, rj = self.cj.split(pj[~side_i])
        new_i = np.concatenate([li, ri, pi[~side_i], pi[~side_i]])
        new_j = np.concatenate([pj[side_i], pj[side_i], lj, rj])
        floor = np.concatenate([parent_lb[side_i], parent_lb[side_i],
                                parent_lb[~side_i], parent_lb[~side_i]])  # fmt: skip
        self.add(new_i, new_j, floor)
        return len(nodes)


def cell_offsets(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    directions: NDArray[np.float64],
    target: tuple[NDArray[np.float64], NDArray[np.float64]],
    *,
    time_limit: float = 60.0,
    max_rounds: int | None = None,
    initial_width: float | None = None,
    samples: int = 500_000,
    seed: int = 0,
    level_fraction: float = 0.05,
    max_split: int = 20_000,
    attack: int = 2_000,
    attack_every: int = 5,
    gap: float = LEAVES_GAP,
    polish: bool = True,
    lp_leaves: bool = False,
    lp_share: float = 0.5,
    lp_after: int = 0,
    lp_useful: bool = False,
    exact_seconds: float | None = None,
    leaf_seconds: float = LEAF_SECONDS,
    proof_margin: float = PROOF_MARGIN,
    obbt_binaries: int | None = LEAF_OBBT_BINARIES,
    exact_give_up: bool = False,
    progress: Callable[[int], Any] | None = None,
) -> CellSearchResult:
    """Sound RBPOA offsets of the pair ``(i, j)`` by the cell search (see the module docstring).

    :param system: the system.
    :param networks: one policy per agent (agent order).
    :param i: first agent.
    :param j: second agent; ``Δ = p_j - p_i``.
    :param directions: ``(K, 2)`` directions ``c_k``.
    :param target: ``(H, d)``: the target ``H Δ' <= d`` (a bounded polygon).
    :param time_limit: CPU seconds of this thread for the refinement (``time.thread_time``, as
        :func:`~shield.verify.cell_exact.close_directions` counts its budget: other jobs on the
        machine do not change where it stops; the result is sound whenever it stops).
    :param max_rounds: stop after this many refinement rounds (``None``: no limit).
    :param initial_width: side of the first grid over the positions (default: half the width of
        the target's bounding box).
    :param samples: states sampled and stepped by the real policies (:func:`shield.verify.rbpua.
        rbpua_samples`, seeded by ``seed``); the ones that reach the target are members of the set,
        and a cell pair that cannot beat them in any direction is dropped (it cannot lower any
        offset below a true member's value). ``0``: keep every pair.
    :param seed: seed of the samples.
    :param level_fraction: each round splits the nodes whose bound is within this fraction of
        the gap (to the best sampled member) above some direction's minimum.
    :param max_split: at most this many nodes split per round (the lowest ones).
    :param attack: every ``attack_every`` rounds, states sampled in each direction's lowest node
        (this many per node) look for members of the set below the best one known; ``0``: none.
    :param attack_every: see ``attack``.
    :param gap: stop when every offset is within ``gap`` of the best member known.
    :param polish: after each search for members, also walk from each direction's best member
        over the linear pieces of the two policies (:class:`shield.verify.pieces.PieceSearch`, LPs
        of the pair's exact model). It finds members only, so it tightens ``members_min`` (and the
        pruning against it), never the offsets' soundness.
    :param lp_leaves: before each splitting round (from round ``lp_after`` on), bound the nodes
        it would split (the lowest first, in the directions they decide) by the LP relaxation of
        the pair model over the node (:class:`shield.verify.cell_leaves.LeafLPs`: one cached
        HiGHS model per node shared by its directions). A node whose LP is infeasible is dropped
        for every direction, trusting HiGHS's infeasibility as the bound tightening does;
        otherwise the rigorous weak-duality bound raises the node's bound in those directions.
        Runs under the same ``time_limit``.
    :param lp_share: the LP phase runs while its CPU seconds are below this share of the
        refinement's.
    :param lp_after: see ``lp_leaves``.
    :param lp_useful: the LP phase bounds each chosen node in every direction where it can still
        beat a member (so that it can be pruned), not only in the ones it decides.
    :param exact_seconds: after the refinement, per direction at most this many seconds of the
        best-first search with exact leaves (:func:`shield.verify.cell_exact.close_directions`:
        the pair's MILP over single nodes); ``None``: none. Its stop at ``gap`` is per direction.
    :param leaf_seconds: seconds of each node's MILP there
        (:data:`~shield.verify.options.LEAF_SECONDS`).
    :param proof_margin: how far above the best member a node's MILP proves its bound there
        (:data:`shield.verify.cell_exact.PROOF_MARGIN`).
    :param obbt_binaries: a node MILP there of at least this many binaries first tightens its
        neuron bounds by LPs (:data:`~shield.verify.options.LEAF_OBBT_BINARIES`; ``None``: never).
    :param exact_give_up: the exact search stops after the first direction that ends at its
        ``exact_seconds`` without closing (``give_up`` of
        :func:`~shield.verify.cell_exact.close_directions`).
    :param progress: called with the number of directions' worth of the time budget spent since
        the last call (``len(directions)`` in all by the end), so a progress bar counting one
        MILP per direction moves with the search; with ``exact_seconds``, one per direction
        closed by the exact search instead.
    """
    t_wall, t0 = time.perf_counter(), time.thread_time()  # the budget: this thread's CPU
    D = np.asarray(directions, dtype=np.float64)
    H, d = np.asarray(target[0], dtype=np.float64), np.asarray(target[1], dtype=np.float64)
    t_lo, t_hi = target_box(H, d)
    span = t_hi - t_lo
    width = float(initial_width) if initial_width else max(1e-3, 0.5 * float(span.min()))
    cells = [AgentCells(system, networks[a], a, D) for a in (i, j)]
    idx = [c.initial(width) for c in cells]
    pairs = _PairNodes(cells[0], cells[1], H, d, t_lo, t_hi, D)
    rng = np.random.default_rng(seed)
    target_poly = Polygon(H, d)
    members = Members(system, networks, i, j, D, target_poly)
    pieces = member_pieces(system, networks, i, j, (H, d)) if polish else None
    if samples:
        s0 = sample_states(system, i, j, int(samples), rng, target=target_poly)
        e0 = rng.uniform(-1.0, 1.0, size=s0.shape) * system.eps
        members.offer(s0, e0)
        members.search(rng)
        if pieces is not None:
            members.polish(pieces)
        pairs.upper = members.value.copy()
    pairs.add(np.repeat(idx[0], len(idx[1])), np.tile(idx[1], len(idx[0])))  # all grid pairs
    rounds, stopped_by, reported = 0, "rounds", 0
    leaves = LeafLPs(system, networks, i, j, (H, d)) if lp_leaves else None

    def report(done: int, exact_part: bool = False) -> None:
        nonlocal reported
        # with the exact leaves the bar counts their directions, not the refinement's time
        if progress is not None and done > reported and (exact_seconds is None or exact_part):
            progress(done - reported)
            reported = done

    while pairs.n_alive:
        report(min(len(D) - 1, int(len(D) * (time.thread_time() - t0) / time_limit)))
        if time.thread_time() - t0 > time_limit:
            stopped_by = "time_limit"
            break
        if max_rounds is not None and rounds >= max_rounds:
            break
        # split every node close to some direction's current minimum (those decide the offsets)
        low = pairs.lb.min(axis=0)
        level = low + level_fraction * np.maximum(0.0, np.where(
            np.isfinite(pairs.upper), pairs.upper - low, 1.0))  # fmt: skip
        if leaves is not None and rounds >= lp_after:
            # first bound the nodes the round would split by their LPs, within the LP's share
            now = time.thread_time()
            spare = (lp_share * (now - t0) - leaves.report.seconds) / max(1e-9, 1.0 - lp_share)
            if spare > 0.0:
                leaves.tighten(pairs, min(t0 + time_limit, now + max(0.2, spare)), level,
                               lp_useful)  # fmt: skip
            pairs.prune()
            if not pairs.n_alive:
                break
            low = pairs.lb.min(axis=0)
            level = low + level_fraction * np.maximum(0.0, np.where(
                np.isfinite(pairs.upper), pairs.upper - low, 1.0))  # fmt: skip
        chosen = np.nonzero(np.any(pairs.lb <= level, axis=1))[0]
        if len(chosen) > max_split:
            chosen = np.unique(np.concatenate([
                np.argmin(pairs.lb, axis=0),
                chosen[np.argsort(np.min(pairs.lb[chosen] - level, axis=1))[:max_split]],
            ]))  # fmt: skip
        if not pairs.split(chosen):
            stopped_by = "min_width"
            break
        rounds += 1
        if attack and rounds % attack_every == 0:
            best = np.unique(np.argmin(pairs.lb, axis=0))
            members.offer(*sample_nodes(system, i, j, cells, pairs.pi[best], pairs.pj[best],
                                         attack, rng))  # fmt: skip
            members.search(rng)
            if pieces is not None:
                members.polish(pieces)
            if np.any(members.value < pairs.upper):
                pairs.upper = np.minimum(pairs.upper, members.value)
                pairs.prune()
        if (attack and rounds % attack_every == 0 or leaves is not None) and pairs.n_alive \
                and np.all(pairs.upper - pairs.lb.min(axis=0) <= gap):
            stopped_by = "gap"
            break
    exact = None
    if exact_seconds is not None and pairs.n_alive:
        if leaves is None:
            leaves = LeafLPs(system, networks, i, j, (H, d))
        exact = close_directions(pairs, leaves, members, pieces, float(exact_seconds),
                                 leaf_seconds=leaf_seconds, gap=gap, margin=proof_margin,
                                 obbt_binaries=obbt_binaries,
                                 give_up=exact_give_up,
                                 progress=lambda n: report(reported + n, True))  # fmt: skip
        pairs.upper = np.minimum(pairs.upper, members.value)
        stopped_by = "gap" if exact.closed == len(D) else "time_limit"
    report(len(D), True)
    empty = pairs.n_alive == 0
    offsets = np.full(len(D), np.inf) if empty else pairs.lb.min(axis=0)
    best = tuple(None if st is None else (st, er) for st, er in zip(members.s, members.e,
                                                                       strict=True))  # fmt: skip
    return CellSearchResult(
        offsets, pairs.upper.copy(), empty, (len(cells[0]), len(cells[1])), pairs.n_alive,
        rounds, time.perf_counter() - t_wall, stopped_by, best,
        None if leaves is None else leaves.report, exact,
    )  # fmt: skip
