"""RBPOAs from cells of each agent's own state: a verifier for policies that mostly look at their
own agent (``method="cells"`` of :func:`shield.rebar.verify_pair`).

The MILP of :mod:`shield.milp` encodes both policies exactly over the joint state. For policies
like the paper's vector-field ones, which put almost all their weight on their own agent's
position, that exactness is costly (88 binaries for a ``vector-field-10`` pair, whose MILPs do not
close within minutes) and buys little. This module bounds each agent on its own:

* a *cell* of agent ``a`` is a box of its own true state ``s_a`` and of its measurement error
  ``e_a``. The policy's input then lies in ``clip(s_a + e_a)`` on ``a``'s own components and in
  the whole measurement domain on every other component (the partner's included: that
  correlation is given up, which only enlarges the set). Linear bound propagation
  (:func:`shield.crown.linear_bounds`) through the policy with its clip as one more ReLU layer
  bounds the control and, per direction ``c_k``, the range of ``c_k . w_a`` of the one-step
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
  :class:`shield.pieces.PieceSearch`) bound every minimum from above; a node that cannot beat
  them in any direction is dropped. The search stops at the time budget, when every offset is within
  ``gap`` of a member, or when the deciding cells are tiny.

Every step of this is a relaxation, so the offsets are sound at every moment of the search; the
constraint ``next_state_in_domain`` is not used (dropping it only enlarges the set). The bounds
are looser than the MILP's where a policy depends strongly on the other agent (the two-agent RVO
policies), and the price of this method is that gap, never soundness.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rebar_env.geometry import Polygon
from rebar_env.system import MultiAgentSystem
from shield.crown import linear_bounds
from shield.milp import (
    PairModel,
    full_region,
    interval_pair_bounds,
    measurement_domain,
    noise_radius,
)
from shield.network import ReLUNetwork
from shield.pieces import PieceSearch
from shield.rbpua import closed_loop_step, sample_states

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
    """

    offsets: NDArray[np.float64]
    members_min: NDArray[np.float64]
    empty: bool
    cells: tuple[int, int]
    pairs: int
    rounds: int
    seconds: float
    stopped_by: str


def clipped_support_network(
    net: ReLUNetwork, u_low: NDArray, u_high: NDArray, S: NDArray[np.float64]
) -> ReLUNetwork:
    """The network ``y -> S clip(net(y), u_low, u_high)`` (one more ReLU layer, exact).

    ``clip(v, lo, hi) = lo + relu(v - lo) - relu(v - hi)``, so the raw output layer becomes a
    hidden layer of ``2 m`` neurons and ``S`` is folded into the new output layer.
    """
    W, b = net.weights[-1], net.biases[-1]
    m = W.shape[0]
    hidden_W = np.vstack([W, W])
    hidden_b = np.concatenate([b - u_low, b - u_high])
    out_W = S @ np.hstack([np.eye(m), -np.eye(m)])
    out_b = S @ u_low
    return ReLUNetwork(net.weights[:-1] + (hidden_W, out_W), net.biases[:-1] + (hidden_b, out_b),
                       source=f"{net.source} (clipped, {len(S)} directions)")  # fmt: skip


class _Rows:
    """A growable 2-D array (amortised appends)."""

    def __init__(self, width: int, dtype=np.float64) -> None:
        self.buf = np.zeros((64, width), dtype=dtype)
        self.n = 0

    def append(self, rows: NDArray) -> NDArray[np.int64]:
        need = self.n + len(rows)
        if need > len(self.buf):
            grown = np.zeros((max(need, 2 * len(self.buf)), self.buf.shape[1]), self.buf.dtype)
            grown[: self.n] = self.buf[: self.n]
            self.buf = grown
        self.buf[self.n : need] = rows
        idx = np.arange(self.n, need)
        self.n = need
        return idx

    @property
    def view(self) -> NDArray:
        return self.buf[: self.n]


class _AgentCells:
    """The cells of one agent and what they bound.

    A cell is a box of the agent's own true state ``s_a`` and of its measurement error ``e_a``
    (``y_a = clip(s_a + e_a)``, ``|e_a| <= r``, the float32-widened noise radius); splitting the
    error as well as the state is what lets the policy bounds converge, since the noise alone
    spans a box as wide as the collision set. Per cell: the box of the one-step displacement
    ``w = p' - p`` and the range of ``c_k . w`` for every direction (linear bound propagation
    through the clipped policy, :func:`clipped_support_network`).
    """

    def __init__(
        self, system: MultiAgentSystem, net: ReLUNetwork, agent: int, D: NDArray[np.float64]
    ) -> None:
        nx = system.state_dim
        self.system, self.net, self.agent, self.nx = system, net, agent, nx
        self.y_lo, self.y_hi = measurement_domain(system)
        self.own = slice(agent * nx, (agent + 1) * nx)
        self.r = noise_radius(system)[self.own]
        self.eps = system.eps[agent]
        self.M = np.hstack([system.A[agent] - np.eye(nx), system.B[agent]])[:2]
        self.c = system.c[agent][:2]
        self.u_lo, self.u_hi = system.u_low[agent], system.u_high[agent]
        # how much a unit of width along each cell dimension can move p'_a - p_a and Δ
        lip = np.abs(net.weights[0])
        for W in net.weights[1:]:
            lip = np.abs(W) @ lip
        sens_y = np.abs(system.B[agent][:2]).sum(axis=0) @ lip[:, self.own]
        sens_s = np.abs(self.M[:, :nx]).sum(axis=0) + sens_y
        sens_s[:2] += 1.0
        self.sensitivity = np.concatenate([sens_s, sens_y])
        # c_k . w = c_k . (M_s s) + (c_k B) clip(net(y)) + c_k . c
        self.D = D
        self.Ds = D @ self.M[:, :nx]
        self.support_net = clipped_support_network(net, self.u_lo, self.u_hi, D @ self.M[:, nx:])
        self._lo, self._hi = _Rows(2 * nx), _Rows(2 * nx)
        self._w_lo, self._w_hi = _Rows(2), _Rows(2)
        self._s_lo, self._s_hi = _Rows(len(D)), _Rows(len(D))
        self._children = _Rows(2, np.int64)

    lo = property(lambda self: self._lo.view, doc="``(M, 2 nx)``: lower corners ``[s, e]``.")
    hi = property(lambda self: self._hi.view, doc="``(M, 2 nx)``: upper corners ``[s, e]``.")
    w_lo = property(lambda self: self._w_lo.view, doc="``(M, 2)``: lower corner of ``w``.")
    w_hi = property(lambda self: self._w_hi.view, doc="``(M, 2)``: upper corner of ``w``.")
    s_lo = property(lambda self: self._s_lo.view, doc="``(M, K)``: min of ``c_k . w``.")
    s_hi = property(lambda self: self._s_hi.view, doc="``(M, K)``: max of ``c_k . w``.")

    def __len__(self) -> int:
        return self._lo.n

    def initial(self, width: float) -> NDArray[np.int64]:
        """A grid of about ``width`` over the own positions (the rest of X whole, errors whole)."""
        s_lo, s_hi = _grid(self.system.x_low[self.agent], self.system.x_high[self.agent], width)
        e_lo = np.broadcast_to(-self.r, s_lo.shape)
        e_hi = np.broadcast_to(self.r, s_hi.shape)
        return self.add(np.hstack([s_lo, e_lo]), np.hstack([s_hi, e_hi]))

    def add(self, lo: NDArray[np.float64], hi: NDArray[np.float64]) -> NDArray[np.int64]:
        """Append cells ``[lo[b], hi[b]]`` (``[s, e]`` corners); return their indices."""
        nx = self.nx
        n = lo.shape[0]
        s_lo, s_hi = lo[:, :nx], hi[:, :nx]
        y_lo = np.broadcast_to(self.y_lo, (n, len(self.y_lo))).copy()
        y_hi = np.broadcast_to(self.y_hi, (n, len(self.y_hi))).copy()
        # y = clip(s + e) to the measurement domain (monotone: the box maps to a box)
        own_lo, own_hi = self.y_lo[self.own], self.y_hi[self.own]
        y_lo[:, self.own] = np.clip(s_lo + lo[:, nx:], own_lo, own_hi)
        y_hi[:, self.own] = np.clip(s_hi + hi[:, nx:], own_lo, own_hi)
        y_lo[:, self.own] -= 1e-12 * (1 + np.abs(y_lo[:, self.own]))  # rounding of the sum
        y_hi[:, self.own] += 1e-12 * (1 + np.abs(y_hi[:, self.own]))
        # one propagation through the clipped support network gives both: its clip layer's
        # pre-activations are the raw control minus u_low (and minus u_high)
        layers = linear_bounds(self.support_net, y_lo, y_hi)
        m = len(self.u_lo)
        v_lo = layers[-2][0][:, :m] + self.u_lo
        v_hi = layers[-2][1][:, :m] + self.u_lo
        v_lo = v_lo - 1e-12 * (1 + np.abs(v_lo))  # the rounding of adding u_low back
        v_hi = v_hi + 1e-12 * (1 + np.abs(v_hi))
        su_lo, su_hi = layers[-1]
        u_lo = np.clip(v_lo, self.u_lo, self.u_hi)
        u_hi = np.clip(v_hi, self.u_lo, self.u_hi)
        box_lo, box_hi = np.hstack([s_lo, u_lo]), np.hstack([s_hi, u_hi])
        Mp, Mn = np.maximum(self.M, 0.0), np.minimum(self.M, 0.0)
        mag = np.maximum(np.abs(box_lo), np.abs(box_hi)) @ np.abs(self.M).T + np.abs(self.c)
        self._w_lo.append(box_lo @ Mp.T + box_hi @ Mn.T + self.c - 1e-9 * (1 + mag))
        self._w_hi.append(box_hi @ Mp.T + box_lo @ Mn.T + self.c + 1e-9 * (1 + mag))
        Dp, Dn = np.maximum(self.Ds, 0.0), np.minimum(self.Ds, 0.0)
        ds = self.D @ self.c
        smag = np.maximum(np.abs(s_lo), np.abs(s_hi)) @ np.abs(self.Ds).T + np.abs(ds)
        self._s_lo.append(s_lo @ Dp.T + s_hi @ Dn.T + ds - 1e-9 * (1 + smag) + su_lo)
        self._s_hi.append(s_hi @ Dp.T + s_lo @ Dn.T + ds + 1e-9 * (1 + smag) + su_hi)
        self._lo.append(lo)
        self._hi.append(hi)
        return self._children.append(np.full((n, 2), -1, dtype=np.int64))

    def split(self, idx: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """The two halves of each cell ``idx`` (split along its most consequential dimension, once:
        a cell split again returns the same children)."""
        idx = np.asarray(idx, dtype=np.int64)
        children = self._children.view
        todo = np.unique(idx[children[idx, 0] < 0])
        if len(todo):
            lo, hi = self.lo[todo], self.hi[todo]
            dim = np.argmax((hi - lo) * self.sensitivity, axis=1)
            rows = np.arange(len(todo))
            mid = 0.5 * (lo[rows, dim] + hi[rows, dim])
            left_hi, right_lo = hi.copy(), lo.copy()
            left_hi[rows, dim] = mid
            right_lo[rows, dim] = mid
            kids = self.add(np.vstack([lo, right_lo]), np.vstack([left_hi, hi]))
            # a child lies inside its parent, so the parent's bounds hold for it too (the linear
            # relaxation is not monotone in the box: keep the tighter of the two)
            parent = np.concatenate([todo, todo])
            for rows, pick in ((self._w_lo, np.maximum), (self._s_lo, np.maximum),
                               (self._w_hi, np.minimum), (self._s_hi, np.minimum)):  # fmt: skip
                rows.view[kids] = pick(rows.view[kids], rows.view[parent])
            children = self._children.view
            children[todo, 0] = kids[: len(todo)]
            children[todo, 1] = kids[len(todo) :]
        children = self._children.view
        return children[idx, 0], children[idx, 1]

    def width(self, idx: NDArray[np.int64]) -> NDArray[np.float64]:
        """The largest weighted width of each cell."""
        return np.max((self.hi[idx] - self.lo[idx]) * self.sensitivity, axis=1)

    def sample(self, idx: NDArray[np.int64], rng: np.random.Generator) -> tuple[NDArray, NDArray]:
        """One true state and one measurement error (within the env's ``eps``) per cell ``idx``;
        half of the errors at a corner of their box."""
        nx = self.nx
        s = rng.uniform(self.lo[idx, :nx], self.hi[idx, :nx])
        e_lo = np.clip(self.lo[idx, nx:], -self.eps, self.eps)
        e_hi = np.clip(self.hi[idx, nx:], -self.eps, self.eps)
        e = rng.uniform(e_lo, e_hi)
        corner = rng.random(len(idx)) < 0.5
        pick = rng.random((int(corner.sum()), nx)) < 0.5
        e[corner] = np.where(pick, e_lo[corner], e_hi[corner])
        return s, e


def _grid(lo: NDArray, hi: NDArray, width: float) -> tuple[NDArray, NDArray]:
    """Boxes of a grid over the position dimensions (the others whole) of about ``width``."""
    n = np.maximum(1, np.ceil((hi[:2] - lo[:2]) / width).astype(int))
    ex = np.linspace(lo[0], hi[0], n[0] + 1)
    ey = np.linspace(lo[1], hi[1], n[1] + 1)
    gx, gy = np.meshgrid(np.arange(n[0]), np.arange(n[1]), indexing="ij")
    gx, gy = gx.ravel(), gy.ravel()
    c_lo = np.tile(lo, (len(gx), 1))
    c_hi = np.tile(hi, (len(gx), 1))
    c_lo[:, 0], c_hi[:, 0] = ex[gx], ex[gx + 1]
    c_lo[:, 1], c_hi[:, 1] = ey[gy], ey[gy + 1]
    c_hi[:, 0][gx == n[0] - 1] = hi[0]  # exact outer edges
    c_hi[:, 1][gy == n[1] - 1] = hi[1]
    return c_lo, c_hi


class _PairNodes:
    """The open nodes of the search: pairs of cells, with their bound per direction."""

    def __init__(self, ci: _AgentCells, cj: _AgentCells, H, d, t_lo, t_hi, D) -> None:
        self.ci, self.cj = ci, cj
        self.H, self.d, self.t_lo, self.t_hi, self.D = H, d, t_lo, t_hi, D
        # rows of closed (split or dropped) nodes stay in the buffers with lb = +inf until the
        # next compaction, so every query over lb ignores them without a mask
        self._cells = _Rows(2, np.int64)
        self._lb = _Rows(len(D))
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


def _violation(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    s: NDArray[np.float64],
    e: NDArray[np.float64],
    target: Polygon,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Step true states ``s`` measured with errors ``e`` (``(n, N, nx)`` each, ``|e| <= eps``) by
    the real policies and dynamics; return ``Δ = p_j - p_i`` and how far the next relative
    position is outside ``target`` (``0``: the state is a member of the set)."""
    y = system.clip_state(s + e).reshape(len(s), -1)
    nxt = closed_loop_step(system, networks, s, [y, y], (i, j))
    rel_next = nxt[:, 1, :2] - nxt[:, 0, :2]
    viol = np.maximum(0.0, np.max(rel_next @ target.H.T - target.d, axis=1))
    return s[:, j, :2] - s[:, i, :2], viol


class _Members:
    """The best true member of the set found so far per direction (state and error).

    Members come from states sampled in the deciding cell pairs and from a local search around
    them (random steps on the positions and errors of ``i`` and ``j``, kept when they lower
    ``c_k . Δ`` plus a penalty on leaving the target); only states the real policies take into
    the target count. They bound each exact minimum from above and let the search drop the nodes
    that cannot beat them.
    """

    def __init__(self, system, networks, i, j, D, target: Polygon) -> None:
        self.system, self.networks, self.i, self.j, self.D, self.target = (
            system, networks, i, j, D, target)  # fmt: skip
        self.value = np.full(len(D), np.inf)
        self.s: list[NDArray | None] = [None] * len(D)
        self.e: list[NDArray | None] = [None] * len(D)

    def offer(self, s: NDArray, e: NDArray) -> None:
        """Keep the states of ``(s, e)`` that are members and beat the best of some direction: true
        states of X, errors within ``eps``, stepped by the real policies into the target."""
        if not len(s):
            return
        sys_ = self.system
        valid = (np.all((s >= sys_.x_low) & (s <= sys_.x_high), axis=(1, 2))
                 & np.all(np.abs(e) <= sys_.eps, axis=(1, 2)))  # fmt: skip
        rel, viol = _violation(sys_, self.networks, self.i, self.j, s, e, self.target)
        ok = np.nonzero(valid & (viol <= 0.0))[0]
        if not len(ok):
            return
        vals = rel[ok] @ self.D.T
        best = np.argmin(vals, axis=0)
        for k in np.nonzero(vals[best, np.arange(len(self.D))] < self.value)[0]:
            self.value[k] = vals[best[k], k]
            self.s[k], self.e[k] = s[ok[best[k]]].copy(), e[ok[best[k]]].copy()

    def polish(self, pieces: PieceSearch) -> None:
        """From each direction's best member, :meth:`PieceSearch.polish` over the linear pieces
        of the two policies (a few LPs per direction); the points it finds are offered like any
        other state, so only those the real policies take into the target count."""
        model, n = pieces.model, self.system.n_agents
        for k in range(len(self.D)):
            if self.s[k] is None:
                continue
            y = self.system.clip_state(self.s[k] + self.e[k]).reshape(-1)
            _, x = pieces.polish(pieces.pattern([y, y]), self.D[k])
            if x is None:
                continue
            # the LP meets its bounds to its tolerance: put the point exactly into X and the
            # noise box before it is checked (a member must be a true state of X)
            s = np.clip(x[model.s].reshape(1, n, -1), self.system.x_low, self.system.x_high)
            e = np.clip(x[model.y[0]].reshape(1, n, -1) - s, -self.system.eps, self.system.eps)
            self.offer(s, e)

    def search(self, rng: np.random.Generator, population: int = 32, iters: int = 25) -> None:
        """Local search from each direction's best member (directions without one are skipped)."""
        sys_, i, j = self.system, self.i, self.j
        ks = [k for k in range(len(self.D)) if self.s[k] is not None]
        if not ks:
            return
        s = np.concatenate([np.repeat(self.s[k][None], population, 0) for k in ks])
        e = np.concatenate([np.repeat(self.e[k][None], population, 0) for k in ks])
        c = np.repeat(self.D[ks], population, axis=0)
        rel, viol = _violation(sys_, self.networks, i, j, s, e, self.target)
        score = np.sum(rel * c, axis=1) + 10.0 * viol
        for it in range(iters):
            step = 0.3 * (0.02 / 0.3) ** (it / max(1, iters - 1))
            s2, e2 = s.copy(), e.copy()
            for a in (i, j):
                s2[:, a, :2] += rng.normal(scale=step, size=(len(s), 2))
                e2[:, a] += rng.normal(scale=step, size=e2[:, a].shape) * sys_.eps[a]
            s2 = np.clip(s2, sys_.x_low, sys_.x_high)
            e2 = np.clip(e2, -sys_.eps, sys_.eps)
            rel2, viol2 = _violation(sys_, self.networks, i, j, s2, e2, self.target)
            score2 = np.sum(rel2 * c, axis=1) + 10.0 * viol2
            better = score2 < score
            s[better], e[better], score[better] = s2[better], e2[better], score2[better]
            self.offer(s2[better], e2[better])


def _member_pieces(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    target: tuple[NDArray[np.float64], NDArray[np.float64]],
) -> PieceSearch | None:
    """The linear pieces of the pair's exact model (interval bounds, no next-state rows), with
    one measurement for both policies as :class:`_Members` steps them (a member of that is a
    member for independent measurements too), and the target shrunk by ``1e-5`` so that its
    points survive the check with the real policies (``None``: no state of X reaches it)."""
    shared = replace(system, measurement="shared")
    region = full_region(shared, i, j, target)
    if region is None:
        return None
    bounds = interval_pair_bounds(shared, networks, i, j, region)
    model = PairModel(shared, networks, i, j, target, bounds, region=region)
    return PieceSearch(model, target_margin=1e-5)


def _sample_nodes(
    system: MultiAgentSystem,
    i: int,
    j: int,
    cells: list[_AgentCells],
    pi: NDArray[np.int64],
    pj: NDArray[np.int64],
    n: int,
    rng: np.random.Generator,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``n`` states and errors per cell pair ``(pi, pj)`` (other agents anywhere in X)."""
    k = np.repeat(np.arange(len(pi)), n)
    s = rng.uniform(system.x_low, system.x_high, size=(len(k), system.n_agents, system.state_dim))
    e = rng.uniform(-1.0, 1.0, size=s.shape) * system.eps
    for slot, (a, c) in enumerate(((i, cells[0]), (j, cells[1]))):
        s[:, a], e[:, a] = c.sample((pi if slot == 0 else pj)[k], rng)
    return s, e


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
    gap: float = 1e-3,
    polish: bool = True,
    progress: Callable[[int], Any] | None = None,
) -> CellSearchResult:
    """Sound RBPOA offsets of the pair ``(i, j)`` by the cell search (see the module docstring).

    :param system: the system.
    :param networks: one policy per agent (agent order).
    :param i: first agent.
    :param j: second agent; ``Δ = p_j - p_i``.
    :param directions: ``(K, 2)`` directions ``c_k``.
    :param target: ``(H, d)``: the target ``H Δ' <= d`` (a bounded polygon).
    :param time_limit: seconds for the refinement (the result is sound whenever it stops).
    :param max_rounds: stop after this many refinement rounds (``None``: no limit).
    :param initial_width: side of the first grid over the positions (default: half the width of
        the target's bounding box).
    :param samples: states sampled and stepped by the real policies (:func:`shield.rbpua.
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
        over the linear pieces of the two policies (:class:`shield.pieces.PieceSearch`, LPs of
        the pair's exact model). It finds members only, so it tightens ``members_min`` (and the
        pruning against it), never the offsets' soundness.
    :param progress: called with the number of directions' worth of the time budget spent since
        the last call (``len(directions)`` in all by the end), so a progress bar counting one
        MILP per direction moves with the search.
    """
    t0 = time.perf_counter()
    D = np.asarray(directions, dtype=np.float64)
    H, d = np.asarray(target[0], dtype=np.float64), np.asarray(target[1], dtype=np.float64)
    v = Polygon(H, d).vertices
    span = v.max(axis=0) - v.min(axis=0)
    t_lo = v.min(axis=0) - 1e-9 * (1 + np.abs(v.min(axis=0)))
    t_hi = v.max(axis=0) + 1e-9 * (1 + np.abs(v.max(axis=0)))
    width = float(initial_width) if initial_width else max(1e-3, 0.5 * float(span.min()))
    cells = [_AgentCells(system, networks[a], a, D) for a in (i, j)]
    idx = [c.initial(width) for c in cells]
    pairs = _PairNodes(cells[0], cells[1], H, d, t_lo, t_hi, D)
    rng = np.random.default_rng(seed)
    target_poly = Polygon(H, d)
    members = _Members(system, networks, i, j, D, target_poly)
    pieces = _member_pieces(system, networks, i, j, (H, d)) if polish else None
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

    def report(done: int) -> None:
        nonlocal reported
        if progress is not None and done > reported:
            progress(done - reported)
            reported = done

    while pairs.n_alive:
        report(min(len(D) - 1, int(len(D) * (time.perf_counter() - t0) / time_limit)))
        if time.perf_counter() - t0 > time_limit:
            stopped_by = "time_limit"
            break
        if max_rounds is not None and rounds >= max_rounds:
            break
        # split every node close to some direction's current minimum (those decide the offsets)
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
            members.offer(*_sample_nodes(system, i, j, cells, pairs.pi[best], pairs.pj[best],
                                         attack, rng))  # fmt: skip
            members.search(rng)
            if pieces is not None:
                members.polish(pieces)
            if np.any(members.value < pairs.upper):
                pairs.upper = np.minimum(pairs.upper, members.value)
                pairs.prune()
            if np.all(pairs.upper - pairs.lb.min(axis=0) <= gap):
                stopped_by = "gap"
                break
    report(len(D))
    empty = pairs.n_alive == 0
    offsets = np.full(len(D), np.inf) if empty else pairs.lb.min(axis=0)
    return CellSearchResult(
        offsets, pairs.upper.copy(), empty, (len(cells[0]), len(cells[1])), pairs.n_alive,
        rounds, time.perf_counter() - t0, stopped_by,
    )  # fmt: skip
