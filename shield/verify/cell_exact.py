"""Exact leaves for the cell search: per direction, a best-first search over the cell pairs whose
leaves are the pair's MILP restricted to one node (``method="leaves"`` of
:func:`shield.verify.rebar.verify_pair`).

The cell bound of :mod:`shield.verify.cells` gives up the correlation between the two policies
(each sees the partner anywhere), so on ``vector-field-10`` it stays 0.1-0.6 below the best
member found, while the whole pair's MILP (88 binaries for the paper's [20, 20] policies) does
not close in minutes with HiGHS. Over one node (both agents' own states in cells of side about
1 m, every other agent anywhere in X) the same MILP has about 20 binaries and closes in a
fraction of a second (:meth:`shield.verify.cell_leaves.LeafLPs.node_model`). Per direction
``c``, :func:`close_directions` takes the open node of lowest bound and

* raises its bound by the node's LP (:meth:`~shield.verify.cell_leaves.LeafLPs.bound`, shared by
  all directions; infeasible: the node is closed for every direction);
* solves its MILP over ``c . Δ <= v + m`` (``v`` the best member's value, ``m`` the proof
  margin :data:`PROOF_MARGIN`, ``0`` in the first two directions, plus ``1e-6 (1 + |v|)``; the
  whole node while no member is known), at most ``leaf_seconds``: *infeasible*, no state of the
  node comes within ``m`` of the member, so its bound becomes ``v + m``; *optimal*, its bound
  is the MIP dual bound and the node is exact for ``c`` (when the MILP's point beats the
  member, it and the best point of its linear piece are offered as members: the real policies
  decide); *stopped*, its bound is the dual bound and the node is split. A MILP of
  :data:`~shield.verify.options.LEAF_OBBT_BINARIES` binaries or more first tightens its neuron
  bounds by LPs over its own relaxation; when those LPs are infeasible, so is the MILP.

A direction ends when every open node that is not exact lies within ``gap`` of the best member,
or when it has used its seconds: CPU seconds of the thread that runs the search and its MILPs
(``time.thread_time``; HiGHS runs in it, with one thread). Other jobs on the machine then do
not change where a direction stops (by the wall clock, two runs side by side on 2 cores made
``method="auto"`` give up on pairs that close alone; docs/benchmarks.md), and numpy's BLAS
threads do not count. The directions go in :func:`direction_order` (the ends of the run, then
halving), and before each one every node's bound is raised by what the done
directions proved about it (:func:`implied_node_bounds`: a node that could not beat the member
at 0 and 18 degrees rarely can at 9), so most nodes never need a MILP twice. All done directions
count, not only the nearest on each side: a farther one's proof above its member can bound a
node more (1.5% fewer node MILPs on pair (0, 1) of ``vector-field-10``, docs/benchmarks.md).

Each step raises a node's bound to another sound bound only, so the offset, the smallest bound
over the open nodes, is sound whenever the search stops;
HiGHS's infeasibility is trusted as everywhere else in the verifier, and the MIP dual bound is
what a MILP offset is. Nodes are named by their two cells (cell indices never change), so the
exact ones survive the search's compaction and splits.

Measured on pair (0, 1) of ``vector-field-10`` (paper's policies, 8 directions, one core,
``benchmarks/probe_exact_leaves.py search --width 1 --lp --leaf-seconds 10``): directions 0 and
3 close to 9.4e-4 and 1.6e-5 in 51 s and 65 s (141 and 64 MILPs, none stopped), against 134 s
and more than 300 s with leaves of 1 s that split when they stop (docs/benchmarks.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from shield.certificate import offset_margin
from shield.verify.cell_leaves import LeafLPs
from shield.verify.cell_members import Members
from shield.verify.options import (
    LEAF_MIP_OPTIONS,
    LEAF_OBBT_BINARIES,
    LEAF_SECONDS,
    LEAVES_GAP,
    MIP_ABS_GAP,
    MIP_REL_GAP,
)
from shield.verify.pieces import PieceSearch
from shield.verify.search import DirectionSolver

__all__ = [
    "PROOF_MARGIN",
    "ExactReport",
    "close_directions",
    "direction_order",
    "implied_node_bounds",
]

CUTOFF_SLACK = 1e-6
"""The node MILP keeps ``c . Δ <= v + m + 1e-6 (1 + |v|)`` (``v`` the best member's value, ``m``
the proof margin)."""

PROOF_MARGIN = 0.1
"""How far above the best member a node's MILP proves its bound (:func:`close_directions`).

A proof at the member's value itself leaves a node's bound exactly there, and the bound it
implies in a direction between two such proofs (:func:`implied_node_bounds`) then lies below
that direction's member by the set's curvature, so the node needs a MILP again. On
``vector-field-10`` the nodes that need MILPs in most directions lie well inside the set: over
a part's directions, 3 of 30 such nodes hold no colliding state and the others' minima lie a
median 0.006-1.43 above the members (docs/benchmarks.md). Asking for ``v + 0.1`` proves that
much more where it holds, and gives the node's exact minimum where it does not. A proof above
the member costs more than one at it (the cutoff prunes less), so the first two directions of
:func:`direction_order`, where every node near the member needs a MILP and no done neighbour
helps, prove at the member. Measured on the whole command: 0.83-0.87x with the ends at the
member (two rounds), 0.95x with the margin everywhere (one). On a part of the directions 0.05
needed more MILPs (1,487 against 1,308) and 0.2 ran a direction into its time limit."""


@dataclass
class ExactReport:
    """What :func:`close_directions` did: MILPs solved, of which infeasible (the node cannot come
    within the proof margin of the member), optimal (an exact leaf) and stopped (split); node
    LPs; directions closed to
    ``gap``; (node, direction) bounds raised by the done neighbours
    (:func:`implied_node_bounds`); seconds; whether it gave up (``give_up``) and left
    directions undone."""

    milps: int = 0
    infeasible: int = 0
    obbt_infeasible: int = 0
    exact: int = 0
    stopped: int = 0
    lps: int = 0
    closed: int = 0
    implied: int = 0
    seconds: float = 0.0
    gave_up: bool = False


def close_directions(
    pairs: Any,
    leaves: LeafLPs,
    members: Members,
    pieces: PieceSearch | None,
    seconds: float,
    *,
    leaf_seconds: float = LEAF_SECONDS,
    gap: float = LEAVES_GAP,
    margin: float = PROOF_MARGIN,
    obbt_binaries: int | None = LEAF_OBBT_BINARIES,
    give_up: bool = False,
    progress: Callable[[int], Any] | None = None,
) -> ExactReport:
    """Raise the bounds of ``pairs`` (the open nodes of :func:`shield.verify.cells.cell_offsets`)
    direction by direction until each offset is within ``gap`` of its best member (see the
    module docstring).

    :param pairs: the search's node store (``lb``, ``pi``, ``pj``, ``ci``, ``cj``, ``D``,
        ``upper``, ``close``, ``split``, ``prune``).
    :param leaves: the node LPs and models of the search.
    :param members: the best true member per direction (new members are offered to it).
    :param pieces: the pair's linear pieces (:func:`shield.verify.cell_members.member_pieces`)
        to polish each exact leaf's point into a member; ``None``: offer the point only.
    :param seconds: CPU seconds of this thread per direction (``time.thread_time``; a node
        MILP's own limit, ``leaf_seconds`` or what is left of these, is HiGHS's wall time).
    :param leaf_seconds: seconds of each node's MILP
        (:data:`~shield.verify.options.LEAF_SECONDS`).
    :param gap: a direction ends when no open node that is not exact lies more than this below
        its best member, less twice :func:`~shield.certificate.offset_margin`, so that the
        recorded offset lies within ``gap`` of its witness.
    :param margin: how far above the best member a node's MILP proves its bound, after the
        first two directions (:data:`PROOF_MARGIN`; ``0``: at the member everywhere).
    :param obbt_binaries: a node MILP of at least this many binaries first has its neuron
        bounds tightened by LPs (:data:`~shield.verify.options.LEAF_OBBT_BINARIES`; ``None``:
        never).
    :param give_up: stop after the first direction that ends at its time limit more than ``gap``
        below its member (``method="auto"``: the search is not going to close these policies'
        directions in time; the directions left keep their bounds so far, sound as ever, and
        :attr:`ExactReport.gave_up` says so).
    :param progress: called with ``1`` after each direction.
    """
    report = ExactReport()
    t_all = time.perf_counter()
    D = pairs.D
    system = members.system
    finished: list[int] = []
    order = direction_order(D)
    for k in order:
        c, t0 = D[k], time.thread_time()
        # the two ends come first, with no done neighbour: a proof above the member costs
        # every node near it there more than the margin saves later (module docstring)
        m_k = 0.0 if k in order[:2] else margin
        exact: set[tuple[int, int]] = set()
        if finished and pairs.n_alive:  # what the done directions proved about each node
            pi, pj = pairs.pi, pairs.pj
            implied = implied_node_bounds(
                pairs.cj.lo[pj, :2] - pairs.ci.hi[pi, :2],
                pairs.cj.hi[pj, :2] - pairs.ci.lo[pi, :2],
                c, [(D[m], pairs.lb[:, m]) for m in finished],
            )  # fmt: skip
            report.implied += int(np.sum(implied > pairs.lb[:, k]))
            pairs.lb[:, k] = np.maximum(pairs.lb[:, k], implied)
        while pairs.n_alive and time.thread_time() - t0 < seconds:
            lb, best = pairs.lb[:, k], float(members.value[k])
            close = _closing_gap(gap, best)
            n = _lowest_open(lb, pairs.pi, pairs.pj, exact)
            if n is None or not np.isfinite(lb[n]) or lb[n] >= best - close:
                break
            a, b = int(pairs.pi[n]), int(pairs.pj[n])
            got = leaves.bound(pairs.ci, pairs.cj, a, b, D, np.array([k]))
            report.lps += 1
            if got is None:  # no state of the node reaches the target
                pairs.close(np.array([n]))
                continue
            if got[0] > lb[n]:
                lb[n] = got[0]
                if got[0] >= best - close:
                    continue
            left = seconds - (time.thread_time() - t0)
            if left <= 0.0:
                break
            # no member yet: the node's whole MILP (infeasible then means the node is empty)
            goal = best + m_k
            cut = (c, goal + CUTOFF_SLACK * (1.0 + abs(best))) if np.isfinite(best) else None
            model = leaves.node_model(pairs.ci, pairs.cj, a, b, relax=False, cutoff=cut,
                                      obbt_binaries=obbt_binaries)  # fmt: skip
            if model is None:  # the bound tightening's LPs proved the MILP infeasible: as below
                lb[n] = max(lb[n], goal)
                report.obbt_infeasible += 1
                continue
            options = {**LEAF_MIP_OPTIONS, "mip_rel_gap": MIP_REL_GAP, "mip_abs_gap": MIP_ABS_GAP,
                       "time_limit": max(0.05, min(leaf_seconds, left))}  # fmt: skip
            out = DirectionSolver(model, options, sublevel=False).solve(c)
            report.milps += 1
            if out.status == "infeasible":  # nothing of the node lies below the member + margin
                lb[n] = max(lb[n], goal)
                report.infeasible += 1
            elif out.status == "optimal":
                lb[n] = max(lb[n], out.dual_bound)
                exact.add((a, b))
                report.exact += 1
                near = out.dual_bound <= best + CUTOFF_SLACK * (1.0 + abs(best))
                if out.witness is not None and near:  # the point, and the best of its piece
                    s, ys = out.witness
                    members.offer(s[None], np.clip(ys[0] - s, -system.eps, system.eps)[None])
                    if pieces is not None:
                        members.polish_from(pieces, ys[0].reshape(-1), c)
            else:  # stopped (its dual bound holds) or failed (nothing learnt): split
                if out.status == "time_limit" and np.isfinite(out.dual_bound):
                    lb[n] = max(lb[n], out.dual_bound)
                report.stopped += 1
                if not pairs.split(np.array([n])):
                    exact.add((a, b))  # tiny cells: nothing more to do here
        low = float(pairs.lb[:, k].min()) if pairs.n_alive else np.inf
        closed = members.value[k] - low <= _closing_gap(gap, float(members.value[k]))
        report.closed += int(closed)
        if np.any(members.value < pairs.upper):
            pairs.upper = np.minimum(pairs.upper, members.value)
            pairs.prune()
        finished.append(k)
        if progress is not None:
            progress(1)
        if give_up and not closed and time.thread_time() - t0 >= seconds:
            report.gave_up = True
            break
    report.seconds = time.perf_counter() - t_all
    return report


def direction_order(D: NDArray[np.float64]) -> list[int]:
    """The order in which :func:`close_directions` takes the directions ``D`` (an angular run,
    as a step's part is): its two ends, then each gap's middle, halving, so that every later
    direction lies between two done ones and inherits their node bounds
    (:func:`implied_node_bounds`)."""
    K = len(D)
    if K <= 2:
        return list(range(K))
    order, gaps = [0, K - 1], [(0, K - 1)]
    while gaps:
        nxt = []
        for a, b in gaps:
            if b - a < 2:
                continue
            m = (a + b) // 2
            order.append(m)
            nxt += [(a, m), (m, b)]
        gaps = nxt
    return order


def implied_node_bounds(
    rel_lo: NDArray[np.float64],
    rel_hi: NDArray[np.float64],
    c: NDArray[np.float64],
    done: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
) -> NDArray[np.float64]:
    """Lower bounds on ``c . Δ`` over nodes from bounds already proved in other directions.

    Every feasible ``Δ`` of node ``n`` lies in its box ``[rel_lo[n], rel_hi[n]]`` and satisfies
    ``g . Δ >= v[n]`` for each ``(g, v)`` of ``done`` (the node's sound bound in direction ``g``).
    Two bounds follow, and the larger is returned per node (``-inf``: none):

    * per ``(g, v)``: the minimum of ``c . Δ`` over the box cut by ``g . Δ >= v``, at a vertex
      of that polygon (a box corner on the kept side, or where the line crosses a box edge);
      ``-inf`` where the cut leaves nothing (that node is left to the search);
    * for two of them with ``c = α g_a + β g_b``, ``α, β >= 0``: ``α v_a + β v_b``.

    Each is lowered by ``1e-9 (1 + |b|)`` for rounding.

    :param rel_lo: ``(P, 2)`` lower corners of the nodes' boxes of ``Δ``.
    :param rel_hi: ``(P, 2)`` upper corners.
    :param c: the direction.
    :param done: ``(g, v)`` pairs: a direction ``(2,)`` and ``(P,)`` bounds (``inf`` rows are
        closed nodes and ``-inf`` rows carry nothing; both give ``-inf`` here).
    """
    P = len(rel_lo)
    out = np.full(P, -np.inf)
    corners = np.stack([np.stack([rel_lo[:, 0], rel_lo[:, 1]], 1),
                        np.stack([rel_lo[:, 0], rel_hi[:, 1]], 1),
                        np.stack([rel_hi[:, 0], rel_lo[:, 1]], 1),
                        np.stack([rel_hi[:, 0], rel_hi[:, 1]], 1)], 1)  # fmt: skip
    for g, v in done:
        ok = np.isfinite(v)
        if not np.any(ok):
            continue
        # the tests below err on the side of more candidates (points of the box slightly on
        # the cut-off side): a minimum over more points of the box can only be lower
        scale = 1.0 + np.abs(np.where(ok, v, 0.0)) + np.abs(corners).max(axis=(1, 2))
        tol = 1e-9 * scale
        cand = [np.where(corners[:, q] @ g >= v - tol, corners[:, q] @ c, np.inf)
                for q in range(4)]  # fmt: skip
        for axis in (0, 1):  # the line g . Δ = v on the edges Δ[axis] = lo or hi
            other = 1 - axis
            if abs(g[other]) < 1e-12:
                continue
            for edge in (rel_lo[:, axis], rel_hi[:, axis]):
                with np.errstate(invalid="ignore"):
                    t = (v - g[axis] * edge) / g[other]
                inside = (t >= rel_lo[:, other] - tol) & (t <= rel_hi[:, other] + tol)
                point = np.empty((P, 2))
                point[:, axis] = edge
                point[:, other] = np.clip(np.nan_to_num(t), rel_lo[:, other], rel_hi[:, other])
                cand.append(np.where(inside, point @ c, np.inf))
        low = np.min(np.stack(cand), axis=0)
        with np.errstate(invalid="ignore"):
            low = np.where(ok & np.isfinite(low), low - 1e-9 * (1.0 + np.abs(low)), -np.inf)
        out = np.maximum(out, low)
    for a in range(len(done)):
        for b in range(a + 1, len(done)):
            (ga, va), (gb, vb) = done[a], done[b]
            M = np.array([ga, gb]).T
            if abs(np.linalg.det(M)) < 1e-9:
                continue
            alpha, beta = np.linalg.solve(M, c)
            if alpha < 0.0 or beta < 0.0:
                continue
            with np.errstate(invalid="ignore"):
                comb = alpha * va + beta * vb
                comb = np.where(np.isfinite(comb), comb - 1e-9 * (1.0 + np.abs(comb)), -np.inf)
            out = np.maximum(out, comb)
    return out


def _closing_gap(gap: float, best: float) -> float:
    """How close to the member ``best`` a direction's bound must come so that its recorded
    offset (the bound less :func:`~shield.certificate.offset_margin`) lies within ``gap`` of it:
    ``gap`` less twice that margin."""
    return gap - 2.0 * offset_margin(best) if np.isfinite(best) else gap


def _lowest_open(
    lb: NDArray[np.float64], pi: NDArray[np.int64], pj: NDArray[np.int64],
    exact: set[tuple[int, int]],
) -> int | None:  # fmt: skip
    """The row of lowest ``lb`` whose node is not exact (``None``: all are)."""
    if not exact:
        return int(np.argmin(lb)) if len(lb) else None
    for n in np.argsort(lb, kind="stable"):
        if (int(pi[n]), int(pj[n])) not in exact:
            return int(n)
    return None

