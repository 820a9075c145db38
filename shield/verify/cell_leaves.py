"""LP bounds on the deciding nodes of the cell search (:mod:`shield.verify.cells`), shared by
all directions.

A node of the cell search is a pair of cells ``(Q_i, Q_j)`` (boxes of each agent's own true state
and measurement error). Its cell bound treats the two displacements as independent boxes. Over
the node, the pair model of :mod:`shield.verify.milp` is much tighter: both policies in one LP,
each seeing the other agent's measured box, and the target on the exact next relative position.
:class:`LeafLPs` builds, per node, the LP relaxation of :class:`~shield.verify.milp.PairModel`
restricted to the node (true states of ``i`` and ``j`` in their cells, every other agent anywhere
in X, ``p_j - p_i`` in the node's relative box, the measured columns of ``i`` and ``j`` boxed to
``clip(s + e)`` over the cell, every neuron bounded by the tighter of interval arithmetic and
linear bound propagation over those measured boxes, after cutting the two position boxes by
what the target implies for ``Δ``, :func:`cut_positions`: a superset of the node's states that
reach the target, so sound)
and passes it to one HiGHS model, cached, so every direction reuses it by changing its costs only.

* **Infeasible LP**: the node cannot reach the target for any direction and is closed for all of
  them. This trusts HiGHS's infeasibility verdict, the same rule as the verifier's bound
  tightening (:func:`shield.verify.pair_bounds.tighten_bounds`) and its empty-set step.
* **Optimal LP**: the bound for direction ``c_k`` is the rigorous weak-duality bound
  :meth:`~shield.verify.milp.PairModel.lp_bound` at HiGHS's row duals (never the LP objective
  itself), widened by ``BOUND_ABS_TOL + BOUND_REL_TOL |b|``; it only ever raises the node's bound.
* Any other status leaves the node's bound as it was.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass

import highspy
import numpy as np
from numpy.typing import NDArray

from rebar_env.geometry import Polygon
from shield.highs import new_highs
from shield.verify.bounds import BOUND_ABS_TOL, BOUND_REL_TOL, interval_bounds
from shield.verify.crown import linear_bounds
from shield.verify.milp import PairModel
from shield.verify.pair_bounds import tighten_bounds
from shield.verify.uncertainty import Region, measurement_domain

__all__ = ["LeafLPs", "LeafReport", "cut_positions", "target_box"]


@dataclass
class LeafReport:
    """What the LP phase did over a search: LPs solved, node models built, nodes proved empty,
    (node, direction) bounds raised, and raised to the best member known or above (``closed``),
    CPU seconds of the thread (``time.thread_time``); LPs of the node MILPs' bound tightening
    (``obbt_lps``)."""

    lps: int = 0
    models: int = 0
    infeasible: int = 0
    raised: int = 0
    closed: int = 0
    seconds: float = 0.0
    obbt_lps: int = 0


def target_box(
    H: NDArray[np.float64], d: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The box of the target ``{Δ' : H Δ' <= d}`` (from its vertices, each side moved outwards
    by ``1e-9 (1 + |side|)``): where the cell search and the node models look for ``Δ'``."""
    v = Polygon(H, d).vertices
    lo, hi = v.min(axis=0), v.max(axis=0)
    return lo - 1e-9 * (1.0 + np.abs(lo)), hi + 1e-9 * (1.0 + np.abs(hi))


def cut_positions(
    pi_lo: NDArray[np.float64],
    pi_hi: NDArray[np.float64],
    pj_lo: NDArray[np.float64],
    pj_hi: NDArray[np.float64],
    c: NDArray[np.float64],
    g: float,
) -> tuple[tuple[NDArray[np.float64], NDArray[np.float64]], ...] | None:
    """The boxes of two agents' positions cut by ``c . (p_j - p_i) <= g``: boxes ``(lo, hi)`` of
    ``p_i`` and of ``p_j`` that hold every point of ``[pi_lo, pi_hi] x [pj_lo, pj_hi]`` keeping
    the cut, each bound moved outwards by ``1e-9 (1 + |bound|)`` for rounding (``None``: the cut
    leaves nothing of the boxes).

    From ``c . p_j <= g + max c . p_i`` and ``-c . p_i <= g - min c . p_j`` over the boxes, each
    axis's bound is what the halfspace leaves once the other axes take their least share. Where
    the cut passes near a corner of the node's box of ``Δ = p_j - p_i``, both agents keep a
    strip only as wide as the cut leaves of ``Δ``.
    """
    c = np.asarray(c, dtype=np.float64)
    out = []
    for lo, hi, w, rhs in (
        (pi_lo, pi_hi, -c, g - float(np.minimum(c * pj_lo, c * pj_hi).sum())),
        (pj_lo, pj_hi, c, g + float(np.maximum(c * pi_lo, c * pi_hi).sum())),
    ):
        lo = np.array(lo, dtype=np.float64)
        hi = np.array(hi, dtype=np.float64)
        least = np.minimum(w * lo, w * hi)  # each axis's least share of w . p over the box
        for ax in np.nonzero(np.abs(w) > 1e-12)[0]:
            bound = (rhs - (least.sum() - least[ax])) / w[ax]  # w[ax] p[ax] <= the rest's room
            if w[ax] > 0:
                hi[ax] = min(hi[ax], bound + 1e-9 * (1.0 + abs(bound)))
            else:
                lo[ax] = max(lo[ax], bound - 1e-9 * (1.0 + abs(bound)))
        if np.any(lo > hi):
            return None
        out.append((lo, hi))
    return tuple(out)


class LeafLPs:
    """The node LPs of one cell search (see the module docstring), cached by cell pair.

    :param system: the system.
    :param networks: one policy per agent.
    :param i: first agent of the pair.
    :param j: second agent.
    :param target: ``(H, d)`` of the target.
    :param cache_size: node models kept (least recently used dropped first; a split node's
        model is never asked for again, its children being new cell pairs). A node proved empty
        is closed by the search, so dropping its entry loses nothing.
    """

    def __init__(self, system, networks, i: int, j: int, target, cache_size: int = 512) -> None:
        self.system, self.networks, self.i, self.j = system, list(networks), i, j
        self.target = (np.asarray(target[0], float), np.asarray(target[1], float))
        self.dlo, self.dhi = measurement_domain(system)
        self.t_lo, self.t_hi = target_box(*self.target)
        self.cache_size = int(cache_size)
        # (cell of i, cell of j) -> (model, highs, directions done) or None: proved empty
        self._cache: OrderedDict[tuple[int, int], tuple | None] = OrderedDict()
        self.report = LeafReport()

    def node_model(
        self,
        ci,
        cj,
        a: int,
        b: int,
        *,
        relax: bool = True,
        cutoff: tuple[NDArray[np.float64], float] | None = None,
        obbt_binaries: int | None = None,
    ) -> PairModel | None:
        """The pair model over node ``(a, b)`` (a superset of its states): its LP relaxation, or
        with ``relax=False`` the MILP (``ci``, ``cj``: the search's
        :class:`~shield.verify.cell_boxes.AgentCells`; ``cutoff``: :class:`PairModel`'s, the
        node's states with ``c . Δ <= v`` only).

        The two agents' position boxes are first cut (:func:`cut_positions`) by what every state
        of the node that reaches the target keeps: ``Δ + (w_j - w_i)`` lies in the target, so
        ``Δ`` in the target's box less the cells' box of ``w_j - w_i``, and with a cutoff,
        ``c . Δ <= v``. The policies' bounds then hold over the cut boxes, which is all the
        model needs: they hold every state it keeps.

        A cell bounds its agent's own measurement error, so the measured box of a policy's input
        is the cells' ``clip(s + e)`` on the components whose error a cell bounds and the whole
        measurement domain elsewhere: with one shared measurement, the own components of both
        ``i`` and ``j``; with independent measurements, each policy's own agent only (its view of
        the partner has a noise draw of its own, which no cell bounds).

        With ``obbt_binaries``, a MILP of at least that many binaries first has its neuron bounds
        tightened by LPs over its own relaxation, cutoff and measured boxes included
        (:func:`shield.verify.pair_bounds.tighten_bounds`; see :data:`~shield.verify.options.
        LEAF_OBBT_BINARIES`); ``None`` is returned when those LPs prove that no state of the node
        is kept (the MILP would be infeasible)."""
        system, nx = self.system, self.system.state_dim
        s_lo, s_hi = system.x_low.reshape(-1).copy(), system.x_high.reshape(-1).copy()
        box = {self.i: (ci.lo[a].copy(), ci.hi[a].copy()),
               self.j: (cj.lo[b].copy(), cj.hi[b].copy())}  # fmt: skip
        rel_lo = self.t_lo - (cj.w_hi[b] - ci.w_lo[a])  # Δ = Δ' - (w_j - w_i), Δ' in the target
        rel_hi = self.t_hi - (cj.w_lo[b] - ci.w_hi[a])
        cuts = [(axis, rel_hi[k]) for k, axis in enumerate(np.eye(2))]
        cuts += [(-axis, -rel_lo[k]) for k, axis in enumerate(np.eye(2))]
        for cut in cuts if cutoff is None else [*cuts, cutoff]:
            kept = cut_positions(box[self.i][0][:2], box[self.i][1][:2], box[self.j][0][:2],
                                 box[self.j][1][:2], *cut)  # fmt: skip
            if kept is not None:  # (None: nothing is left, which the LP/MILP finds infeasible)
                for agent, (lo, hi) in zip((self.i, self.j), kept, strict=True):
                    box[agent][0][:2], box[agent][1][:2] = lo, hi
        own_box = {}
        for agent, (lo, hi) in box.items():
            own = slice(agent * nx, (agent + 1) * nx)
            s_lo[own], s_hi[own] = lo[:nx], hi[:nx]
            own_box[agent] = (
                own,
                np.clip(lo[:nx] + lo[nx:], self.dlo[own], self.dhi[own]),
                np.clip(hi[:nx] + hi[nx:], self.dlo[own], self.dhi[own]),
            )
        shared = system.measurement == "shared"
        seen = {}  # agent -> the box of its policy's input
        for ag in (self.i, self.j):
            y_lo, y_hi = self.dlo.copy(), self.dhi.copy()
            for other in (self.i, self.j) if shared else (ag,):
                own, lo, hi = own_box[other]
                y_lo[own], y_hi[own] = lo, hi
            y_lo -= 1e-12 * (1 + np.abs(y_lo))  # the rounding of s + e
            y_hi += 1e-12 * (1 + np.abs(y_hi))
            seen[ag] = (y_lo, y_hi)
        (i_lo, i_hi), (j_lo, j_hi) = box[self.i], box[self.j]
        region = Region(s_lo, s_hi, j_lo[:2] - i_hi[:2], j_hi[:2] - i_lo[:2])
        bounds = {}
        for ag in (self.i, self.j):
            net = self.networks[ag]
            y_lo, y_hi = seen[ag]
            ib = interval_bounds(net.weights, net.biases, y_lo, y_hi)
            lb = linear_bounds(net, y_lo[None], y_hi[None])
            bounds[ag] = [(np.maximum(lo, cl[0]), np.maximum(np.minimum(hi, ch[0]),
                                                             np.maximum(lo, cl[0])))
                          for (lo, hi), (cl, ch) in zip(ib, lb, strict=True)]  # fmt: skip

        def measured(model: PairModel) -> None:
            # the measured boxes (the bounds above hold only there): one measurement seen by
            # both policies, or the measurement of i then that of j (PairModel's order)
            for y, ag in zip(model.y, (self.i, self.j), strict=False):
                y_lo, y_hi = seen[ag]
                model.arrays["col_lo"][y] = np.maximum(model.arrays["col_lo"][y], y_lo)
                model.arrays["col_hi"][y] = np.minimum(model.arrays["col_hi"][y], y_hi)

        model = PairModel(system, self.networks, self.i, self.j, self.target, bounds,
                          relax=relax, region=region, cutoff=cutoff)  # fmt: skip
        if not relax and obbt_binaries is not None and model.n_binaries >= obbt_binaries:
            bounds, rep = tighten_bounds(system, self.networks, self.i, self.j, self.target,
                                         bounds, region=region, cutoff=cutoff,
                                         adjust=measured)  # fmt: skip
            self.report.obbt_lps += rep.lps
            if rep.infeasible:
                return None
            model = PairModel(system, self.networks, self.i, self.j, self.target, bounds,
                              relax=False, region=region, cutoff=cutoff)  # fmt: skip
        measured(model)
        return model

    def _entry(self, ci, cj, a: int, b: int, K: int):
        key = (int(a), int(b))
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        model = self.node_model(ci, cj, a, b)
        h = new_highs()
        model.attach(h)
        self.report.models += 1
        entry = (model, h, np.zeros(K, dtype=bool))
        self._cache[key] = entry
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return entry

    def bound(
        self, ci, cj, a: int, b: int, D: NDArray[np.float64], ks: NDArray[np.int64]
    ) -> NDArray[np.float64] | None:
        """Sound lower bounds on ``min c_k . (p_j - p_i)`` over node ``(a, b)`` for the
        directions ``ks`` (``-inf`` where the LP gave none), or ``None``: the node's LP is
        infeasible, so no state of the node reaches the target (in any direction)."""
        t0 = time.thread_time()
        entry = self._entry(ci, cj, a, b, len(D))
        out = np.full(len(ks), -np.inf)
        if entry is None:
            return None
        model, h, done = entry
        cols = model.objective_columns().astype(np.int32)
        cost = np.zeros(model.n_col)
        for n, k in enumerate(ks):
            c = model.direction_cost(D[k])
            h.changeColsCost(len(cols), cols, c)
            h.run()
            self.report.lps += 1
            status = h.getModelStatus()
            if status == highspy.HighsModelStatus.kInfeasible:
                self._cache[(int(a), int(b))] = None
                self.report.infeasible += 1
                self.report.seconds += time.thread_time() - t0
                return None
            done[k] = True
            if status != highspy.HighsModelStatus.kOptimal:
                continue
            cost[cols] = c
            bnd = model.lp_bound(cost, h.getSolution().row_dual)
            cost[cols] = 0.0
            if np.isfinite(bnd):
                out[n] = bnd - (BOUND_ABS_TOL + BOUND_REL_TOL * abs(bnd))
        self.report.seconds += time.thread_time() - t0
        return out

    def done(self, a: int, b: int, K: int) -> NDArray[np.bool_]:
        """Directions already bounded by the LP of node ``(a, b)`` (all: it is proved empty)."""
        key = (int(a), int(b))
        if key not in self._cache:
            return np.zeros(K, dtype=bool)
        entry = self._cache[key]
        return np.ones(K, dtype=bool) if entry is None else entry[2]

    def tighten(
        self, pairs, deadline: float, level: NDArray[np.float64], useful: bool = False
    ) -> int:
        """One pass over the deciding nodes of ``pairs`` (a :class:`shield.verify.cells.
        _PairNodes`): the nodes whose bound lies at or below ``level`` in some direction (the
        ones the next round would split), most deciding first, each bounded by its LP in those
        directions (the ones not bounded by it yet); raise their bounds, close the empty ones.

        :param deadline: ``time.thread_time()`` value to stop at (the bounds stay sound).
        :param level: ``(K,)`` per direction, the bound at or below which a node decides.
        :param useful: bound each chosen node in every direction where it can still beat the
            best member known (``lb <= pairs.upper``), so that a node closed in all of them is
            pruned, not only in the directions it decides.
        :return: number of nodes whose LP was solved (0: nothing left to do).
        """
        if not pairs.n_alive:
            return 0
        lb = pairs.lb
        K = lb.shape[1]
        below = lb <= level
        cand = np.nonzero(np.any(below, axis=1))[0]
        cand = cand[np.argsort(np.min(lb[cand] - level, axis=1))]
        solved, empty = 0, []
        for n in cand:
            if time.thread_time() > deadline:
                break
            a, b = int(pairs.pi[n]), int(pairs.pj[n])
            want = (lb[n] <= pairs.upper) if useful else below[n]
            ks = np.nonzero(want & ~self.done(a, b, K))[0]
            if not len(ks):
                continue
            got = self.bound(pairs.ci, pairs.cj, a, b, pairs.D, ks)
            solved += 1
            if got is None:
                empty.append(n)
                continue
            up = got > lb[n, ks]
            if np.any(up):
                lb[n, ks[up]] = got[up]
                self.report.raised += int(up.sum())
                self.report.closed += int(np.sum(got >= pairs.upper[ks]))
        if empty:
            pairs.close(np.array(empty, dtype=np.int64))
        return solved
