"""The MILP of one agent pair: true state, noisy measurement, two ReLU policies, clipping, dynamics.

:class:`PairModel` encodes, for agents ``i < j`` of a :class:`~rebar_env.system.MultiAgentSystem`,

* the true joint state ``s`` of all N agents in the domain X (agents other than ``i, j`` are free
  in X: every policy sees the whole joint state);
* the measurement ``y`` with ``|y - s| <= r`` componentwise (symmetric) and ``y`` in X; one ``y``
  feeds both policies (``measurement="shared"``) or each policy gets its own (``"independent"``).
  The environment measures ``v = clip(s + e, X)``, which lies in ``[s - eps, s + eps] ∩ X``, and
  hands the policies ``float32(v)``, up to ``2^-24 |v|`` away. The radius is therefore widened by
  the rounding slack, ``r = eps + 2^-23 max(|x_low|, |x_high|) + 2^-126`` (:func:`noise_radius`,
  also for components with ``eps = 0``); ``y`` stays in X because rounding to nearest is monotone
  and the bounds of X are float32 numbers (where one is not, that side is widened by the slack
  too, :func:`measurement_domain`). So the encoding over-approximates what a policy sees;
* optionally a :class:`Region`: a box of true states and rows bounding ``p_j - p_i``.
  :func:`full_region` is X with the relative box of the states that can reach the target at all
  (target's bounding box grown by the largest one-step relative displacement), a valid
  constraint that removes no feasible state;
* each policy ``z_l = W_l h_{l-1} + b_l``, ``h_l = relu(z_l)`` with the big-M encoding from
  per-neuron pre-activation bounds (stable neurons get no binary);
* the control clipped exactly to U: ``clip(v, lo, hi) = lo + relu(v - lo) - relu(v - hi)``;
* the exact next states ``x' = A s + B u + c`` of ``i`` and ``j`` (optionally constrained to X,
  option ``next_state_in_domain``, as the paper's released code did);
* the target ``H (p'_j - p'_i) <= d`` (the collision set, or the previous step's RBPOA).

The model is assembled from numpy blocks into one row-wise sparse matrix and passed to HiGHS once
(``Highs.passModel``); the directions only change the cost vector (``changeColsCost``).
:func:`tighten_bounds` is the optimisation-based bound tightening (OBBT) over the LP relaxation
of this very model, target included; each tightened bound is a rigorous weak-duality bound
(:func:`shield.bounds.safe_lp_lower_bound`) widened by ``1e-6 (1 + |b|)``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import highspy
import numpy as np
from numpy.typing import NDArray

from rebar_env.geometry import Polygon
from rebar_env.system import MultiAgentSystem
from shield.bounds import (
    BOUND_ABS_TOL,
    BOUND_REL_TOL,
    affine_bounds,
    interval_bounds,
    safe_lp_lower_bound,
    widen,
)
from shield.highs import new_highs
from shield.network import ReLUNetwork

__all__ = [
    "FLOAT32_REL_SLACK",
    "LayerBounds",
    "PairModel",
    "Region",
    "check_pair_networks",
    "full_region",
    "interval_pair_bounds",
    "measurement_box",
    "measurement_domain",
    "new_highs",
    "noise_radius",
    "tighten_bounds",
]

INF = highspy.kHighsInf
_TINY = 1e-9
LayerBounds = list[tuple[NDArray[np.float64], NDArray[np.float64]]]
"""Pre-activation bounds ``[(l_0, u_0), ..., (l_L, u_L)]`` of one network (last = raw output)."""


FLOAT32_REL_SLACK = 2.0**-23
"""Relative widening of the noise box for the float32 rounding of observations (twice 2^-24)."""
_FLOAT32_ABS_SLACK = 2.0**-126
"""Absolute widening: covers the rounding of values in float32's subnormal range."""


def _float32_exact(x: NDArray[np.float64]) -> NDArray[np.bool_]:
    return np.asarray(x, np.float64).astype(np.float32).astype(np.float64) == x


def noise_radius(system: MultiAgentSystem) -> NDArray[np.float64]:
    """Per joint-state component, the modelled bound on ``|y - s|`` (the policy's input ``y``).

    The environment's policies see ``float32(clip(s + e, X))``: the float64 measurement rounded to
    float32, which lies up to ``2^-24 |v|`` from ``v = clip(s + e, X)``. Since ``|v| <=
    max(|x_low|, |x_high|)``, the radius is ``eps + 2^-23 max(|x_low|, |x_high|) + 2^-126``
    (twice the rounding error, plus float32's subnormal spacing), also where ``eps = 0``.
    """
    lo, hi = system.x_low.reshape(-1), system.x_high.reshape(-1)
    return (
        system.eps.reshape(-1)
        + FLOAT32_REL_SLACK * np.maximum(np.abs(lo), np.abs(hi))
        + _FLOAT32_ABS_SLACK
    )


def measurement_domain(system: MultiAgentSystem) -> tuple[NDArray, NDArray]:
    """The box the policy input ``y`` lies in: X, widened where a bound is not float32-exact.

    Rounding to nearest is monotone, so ``float32(v)`` of ``v`` in ``[a, b]`` lies in
    ``[float32(a), float32(b)]``; that is ``[a, b]`` itself when ``a`` and ``b`` are float32
    numbers (as in every scenario), and within the rounding slack of it otherwise.
    """
    lo, hi = system.x_low.reshape(-1), system.x_high.reshape(-1)
    slack = noise_radius(system) - system.eps.reshape(-1)
    return (
        np.where(_float32_exact(lo), lo, lo - slack),
        np.where(_float32_exact(hi), hi, hi + slack),
    )


def measurement_box(
    system: MultiAgentSystem, region: Region | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The box of policy inputs ``y`` for true states in ``region`` (default: all of X):
    ``[s_low - r, s_high + r]`` (``r`` = :func:`noise_radius`) within :func:`measurement_domain`."""
    lo, hi = measurement_domain(system)
    if region is None:
        return lo, hi
    r = noise_radius(system)
    return np.maximum(lo, region.s_low - r), np.minimum(hi, region.s_high + r)


@dataclass(frozen=True, eq=False)
class Region:
    """A cell of the search: a box of true joint states and a box of relative positions.

    The model restricted to a region keeps only the states with ``s`` in ``[s_low, s_high]`` and
    ``p_j - p_i`` in ``[rel_low, rel_high]``; regions that cover X (with the relative box of every
    state that can reach the target, :func:`full_region`) give minima whose smallest is the
    minimum over X.

    :param s_low: ``(N * 4,)`` lower corner of the true joint state.
    :param s_high: ``(N * 4,)`` upper corner.
    :param rel_low: ``(2,)`` lower corner of ``p_j - p_i`` at time t.
    :param rel_high: ``(2,)`` upper corner.
    """

    s_low: NDArray[np.float64]
    s_high: NDArray[np.float64]
    rel_low: NDArray[np.float64]
    rel_high: NDArray[np.float64]

    def tightened(self, i: int, j: int, nx: int) -> Region | None:
        """The same set with the position boxes of ``i``, ``j`` and the relative box made
        consistent (``p_j in p_i + rel``); ``None`` if the region is empty."""
        s_lo, s_hi = self.s_low.copy(), self.s_high.copy()
        r_lo, r_hi = self.rel_low.copy(), self.rel_high.copy()
        pi, pj = slice(i * nx, i * nx + 2), slice(j * nx, j * nx + 2)
        for _ in range(2):
            r_lo = np.maximum(r_lo, s_lo[pj] - s_hi[pi])
            r_hi = np.minimum(r_hi, s_hi[pj] - s_lo[pi])
            s_lo[pj] = np.maximum(s_lo[pj], s_lo[pi] + r_lo)
            s_hi[pj] = np.minimum(s_hi[pj], s_hi[pi] + r_hi)
            s_lo[pi] = np.maximum(s_lo[pi], s_lo[pj] - r_hi)
            s_hi[pi] = np.minimum(s_hi[pi], s_hi[pj] - r_lo)
        if np.any(s_lo > s_hi) or np.any(r_lo > r_hi):
            return None
        return Region(s_lo, s_hi, r_lo, r_hi)


def full_region(
    system: MultiAgentSystem,
    i: int,
    j: int,
    target: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
) -> Region | None:
    """X, with the relative position bounded by the states that can reach the target at all.

    One step moves ``p_a`` by ``(A_a - I) s_a + B_a u_a + c_a`` (position rows), whose interval
    over ``s_a`` in X, ``u_a`` in U is ``[m_a, M_a]``; a next relative position in the target's
    bounding box ``[t_lo, t_hi]`` then needs ``p_j - p_i`` in ``[t_lo - M_j + m_i, t_hi - m_j +
    M_i]`` (a valid constraint: it removes no feasible state). ``None`` when that box misses X.
    """
    nx = system.state_dim
    s_lo, s_hi = system.x_low.reshape(-1).copy(), system.x_high.reshape(-1).copy()
    rel_lo, rel_hi = np.full(2, -np.inf), np.full(2, np.inf)
    if target is not None and len(np.asarray(target[1])):
        H, d = np.asarray(target[0], float), np.asarray(target[1], float)
        box = _polygon_bbox(H, d)
        if box is not None:
            disp = {}
            for a in (i, j):
                M = np.hstack([system.A[a][:2] - np.eye(nx)[:2], system.B[a][:2]])
                lo = np.concatenate([system.x_low[a], system.u_low[a]])
                hi = np.concatenate([system.x_high[a], system.u_high[a]])
                disp[a] = affine_bounds(M, system.c[a][:2], lo, hi)
            rel_lo = box[0] - disp[j][1] + disp[i][0]
            rel_hi = box[1] - disp[j][0] + disp[i][1]
            rel_lo, rel_hi = widen(rel_lo, rel_hi, 1e-9, 1e-9)
    return Region(s_lo, s_hi, rel_lo, rel_hi).tightened(i, j, nx)


def _polygon_bbox(H: NDArray, d: NDArray) -> tuple[NDArray, NDArray] | None:
    """Bounding box of ``{p : H p <= d}`` from its vertices, widened by ``1e-9 (1 + |v|)`` for the
    rounding of the vertex computation (``None`` if it is not a bounded polygon with interior)."""
    try:
        v = Polygon(H, d).vertices
    except ValueError:
        return None
    return widen(v.min(axis=0), v.max(axis=0), 1e-9, 1e-9)


class _Builder:
    """Accumulates columns and blocks of rows as numpy arrays; emits one CSR matrix."""

    def __init__(self) -> None:
        self.col_lo: list[NDArray] = []
        self.col_hi: list[NDArray] = []
        self.col_int: list[NDArray] = []
        self.n_col = 0
        self.row_lo: list[NDArray] = []
        self.row_hi: list[NDArray] = []
        self.ent_r: list[NDArray] = []
        self.ent_c: list[NDArray] = []
        self.ent_v: list[NDArray] = []
        self.n_row = 0

    def cols(self, lo, hi, integer: bool = False) -> NDArray[np.int64]:
        lo = np.atleast_1d(np.asarray(lo, dtype=np.float64))
        hi = np.atleast_1d(np.asarray(hi, dtype=np.float64))
        n = lo.shape[0]
        idx = np.arange(self.n_col, self.n_col + n, dtype=np.int64)
        self.col_lo.append(lo)
        self.col_hi.append(hi)
        self.col_int.append(np.full(n, integer))
        self.n_col += n
        return idx

    def rows(self, lo, hi, *blocks: tuple[NDArray[np.int64], NDArray[np.float64]]) -> NDArray:
        """Rows ``lo <= sum_k M_k x[cols_k] <= hi``; ``blocks`` are ``(cols_k, M_k)`` pairs."""
        lo = np.atleast_1d(np.asarray(lo, dtype=np.float64))
        hi = np.broadcast_to(np.asarray(hi, dtype=np.float64), lo.shape).copy()
        m = lo.shape[0]
        for cols, M in blocks:
            M = np.asarray(M, dtype=np.float64).reshape(m, len(cols))
            r, k = np.nonzero(M)
            self.ent_r.append(r + self.n_row)
            self.ent_c.append(np.asarray(cols, dtype=np.int64)[k])
            self.ent_v.append(M[r, k])
        idx = np.arange(self.n_row, self.n_row + m)
        self.row_lo.append(lo)
        self.row_hi.append(hi)
        self.n_row += m
        return idx

    def finish(self) -> dict[str, NDArray]:
        r = np.concatenate(self.ent_r) if self.ent_r else np.zeros(0, np.int64)
        c = np.concatenate(self.ent_c) if self.ent_c else np.zeros(0, np.int64)
        v = np.concatenate(self.ent_v) if self.ent_v else np.zeros(0)
        col_lo, col_hi = np.concatenate(self.col_lo), np.concatenate(self.col_hi)
        row_lo = np.concatenate(self.row_lo) if self.row_lo else np.zeros(0)
        row_hi = np.concatenate(self.row_hi) if self.row_hi else np.zeros(0)
        # HiGHS ignores |a| <= 1e-9. Drop such entries ourselves and widen their rows by the most
        # the dropped term can contribute (|a| max|x|), so the model stays a sound relaxation.
        tiny = np.abs(v) <= _TINY
        if np.any(tiny):
            reach = np.maximum(np.abs(col_lo[c[tiny]]), np.abs(col_hi[c[tiny]]))
            slack = np.zeros(self.n_row)
            np.add.at(slack, r[tiny], np.abs(v[tiny]) * reach)
            row_lo, row_hi = row_lo - slack, row_hi + slack
            r, c, v = r[~tiny], c[~tiny], v[~tiny]
        order = np.lexsort((c, r))
        r, c, v = r[order], c[order], v[order]
        ptr = np.zeros(self.n_row + 1, dtype=np.int64)
        np.add.at(ptr, r + 1, 1)
        return {
            "col_lo": col_lo,
            "col_hi": col_hi,
            "integer": np.concatenate(self.col_int),
            "row_lo": row_lo,
            "row_hi": row_hi,
            "ptr": np.cumsum(ptr),
            "idx": c,
            "val": v,
        }


@dataclass
class _NetCols:
    z: list[NDArray[np.int64]] = field(default_factory=list)  # pre-activation cols per layer
    v: NDArray[np.int64] | None = None  # raw output cols
    u: NDArray[np.int64] | None = None  # clipped control cols
    u_lo: NDArray[np.float64] | None = None  # bounds of the clipped control
    u_hi: NDArray[np.float64] | None = None
    binaries: int = 0
    # per binary: the column of the value it switches on, the threshold, and the binary's column
    switch_pre: list[int] = field(default_factory=list)
    switch_offset: list[float] = field(default_factory=list)
    switch_binary: list[int] = field(default_factory=list)

    def add_switches(self, pre: NDArray, offset: NDArray, binaries: NDArray) -> None:
        """Record the binaries of one ReLU block (``-1``: no binary) and count them."""
        sel = np.nonzero(binaries >= 0)[0]
        self.switch_pre += [int(c) for c in pre[sel]]
        self.switch_offset += [float(o) for o in offset[sel]]
        self.switch_binary += [int(c) for c in binaries[sel]]
        self.binaries += len(sel)


def _relu_block(
    b: _Builder,
    pre: NDArray[np.int64],
    offset: NDArray[np.float64],
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Encode ``r = relu(x[pre] - offset)`` for ``x[pre]`` in ``[lo, hi]``, vectorised.

    :return: ``kind`` per neuron (0: always 0; 1: always ``x - offset``; 2: a new column),
        the column of each kind-2 neuron and the column of its binary (``-1`` elsewhere).
    """
    a, c = lo - offset, hi - offset
    kind = np.where(c <= 0, 0, np.where(a >= 0, 1, 2))
    cols = np.full(len(pre), -1, dtype=np.int64)
    binaries = np.full(len(pre), -1, dtype=np.int64)
    unstable = np.nonzero(kind == 2)[0]
    n = len(unstable)
    if n:
        r = b.cols(np.zeros(n), c[unstable])
        delta = b.cols(np.zeros(n), np.ones(n), integer=True)
        cols[unstable] = r
        binaries[unstable] = delta
        eye = np.eye(n)
        p = pre[unstable]
        # r >= x - offset
        b.rows(-offset[unstable], INF, (r, eye), (p, -eye))
        # r <= x - offset - a (1 - delta)   <=>   r - x - a delta <= -offset - a = -lo
        b.rows(np.full(n, -INF), -lo[unstable], (r, eye), (p, -eye), (delta, -np.diag(a[unstable])))
        # r <= c delta
        b.rows(np.full(n, -INF), np.zeros(n), (r, eye), (delta, -np.diag(c[unstable])))
    return kind, cols, binaries


class PairModel:
    """The MILP (or its LP relaxation) of the pair ``(i, j)`` for one target polygon.

    :param system: the system description.
    :param networks: one policy per agent (agent order); only ``i`` and ``j`` are encoded.
    :param i: first agent (``i < j``).
    :param j: second agent.
    :param target: ``(H, d)`` of the target ``H (p'_j - p'_i) <= d``, or ``None`` for no target
        (used by the encoding tests).
    :param bounds: pre-activation bounds of ``networks[i]`` and ``networks[j]`` (from
        :func:`interval_pair_bounds` or :func:`tighten_bounds`).
    :param next_state_in_domain: also constrain the next states of ``i`` and ``j`` to X.
    :param relax: drop integrality (the LP relaxation used by OBBT).
    :param region: restrict the true state to a cell (:class:`Region`, also bounding ``p_j - p_i``
        by rows); ``None``: all of X. ``bounds`` must be valid over the region.
    :param _released_noise_bug: tests only: bound the noise to ``[0, eps]`` like the paper's
        released code (unsound), to show that the falsification test can fail.
    """

    def __init__(
        self,
        system: MultiAgentSystem,
        networks: Sequence[ReLUNetwork],
        i: int,
        j: int,
        target: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
        bounds: dict[int, LayerBounds],
        *,
        next_state_in_domain: bool = False,
        relax: bool = False,
        region: Region | None = None,
        _released_noise_bug: bool = False,
    ) -> None:
        n = system.n_agents
        nx = system.state_dim
        self.system, self.i, self.j = system, i, j
        self.networks, self.target = list(networks), target
        self.next_state_in_domain = next_state_in_domain
        b = _Builder()
        self.region = region
        if region is None:
            s_lo, s_hi = system.x_low.reshape(-1), system.x_high.reshape(-1)
        else:
            s_lo, s_hi = region.s_low, region.s_high
        r = noise_radius(system)
        y_lo, y_hi = measurement_box(system, region)
        self.s = b.cols(s_lo, s_hi)
        n_meas = 1 if system.measurement == "shared" else 2
        self.y: list[NDArray[np.int64]] = []
        eye = np.eye(n * nx)
        noise_lo = np.zeros_like(r) if _released_noise_bug else -r
        for _ in range(n_meas):
            y = b.cols(y_lo, y_hi)
            b.rows(noise_lo, r, (y, eye), (self.s, -eye))
            self.y.append(y)
        if region is not None:  # rel_low <= p_j - p_i <= rel_high (infinite sides are no-ops)
            pij = np.concatenate([self.s[j * nx : j * nx + 2], self.s[i * nx : i * nx + 2]])
            b.rows(region.rel_low, region.rel_high, (pij, np.hstack([np.eye(2), -np.eye(2)])))
        self.nets: dict[int, _NetCols] = {}
        for slot, agent in enumerate((i, j)):
            y = self.y[min(slot, n_meas - 1)]
            self.nets[agent] = self._encode_network(
                b, networks[agent], bounds[agent], y, system.u_low[agent], system.u_high[agent]
            )
        # next states x' = A s + B u + c (rows), bounds: X or the interval image
        self.next: dict[int, NDArray[np.int64]] = {}
        for agent in (i, j):
            A, B, c = system.A[agent], system.B[agent], system.c[agent]
            s_a = self.s[agent * nx : (agent + 1) * nx]
            u_a = self.nets[agent].u
            box_lo = np.concatenate([s_lo[agent * nx : (agent + 1) * nx], self.nets[agent].u_lo])
            box_hi = np.concatenate([s_hi[agent * nx : (agent + 1) * nx], self.nets[agent].u_hi])
            nlo, nhi = affine_bounds(np.hstack([A, B]), c, box_lo, box_hi)
            if next_state_in_domain:
                nlo = np.maximum(nlo, system.x_low[agent])
                nhi = np.minimum(nhi, system.x_high[agent])
            xn = b.cols(nlo, nhi)
            b.rows(c, c, (xn, np.eye(nx)), (s_a, -A), (u_a, -B))
            self.next[agent] = xn
        self.target_rows = np.zeros(0, dtype=np.int64)
        if target is not None:
            H, d = np.asarray(target[0], float), np.asarray(target[1], float)
            if H.shape[0]:
                self.target_rows = b.rows(
                    np.full(len(d), -INF), d, (self.next[j][:2], H), (self.next[i][:2], -H)
                )
        self.arrays = b.finish()
        self.n_col = b.n_col
        self.n_row = b.n_row
        self.n_binaries = int(np.sum(self.arrays["integer"]))
        self.relax = relax
        self.h: highspy.Highs | None = None

    def _encode_network(
        self,
        b: _Builder,
        net: ReLUNetwork,
        bounds: LayerBounds,
        y: NDArray[np.int64],
        u_low: NDArray[np.float64],
        u_high: NDArray[np.float64],
    ) -> _NetCols:
        out = _NetCols()
        x_cols, x_keep = y, np.arange(len(y))  # input columns and which inputs are non-zero
        last = len(net.weights) - 1
        for k, (W, bias) in enumerate(zip(net.weights, net.biases, strict=True)):
            lo, hi = bounds[k]
            z = b.cols(lo, hi)
            m = W.shape[0]
            b.rows(bias, bias, (z, np.eye(m)), (x_cols, -W[:, x_keep]))
            if k < last:
                out.z.append(z)
                kind, rcols, delta = _relu_block(b, z, np.zeros(m), lo, hi)
                out.add_switches(z, np.zeros(m), delta)
                keep = np.nonzero(kind != 0)[0]
                x_cols = np.where(kind[keep] == 1, z[keep], rcols[keep])
                x_keep = keep
            else:
                out.v = z
        # clip: u = lo + relu(v - lo) - relu(v - hi)
        lo, hi = bounds[last]
        k1, c1, d1 = _relu_block(b, out.v, u_low, lo, hi)
        k2, c2, d2 = _relu_block(b, out.v, u_high, lo, hi)
        out.add_switches(out.v, u_low, d1)
        out.add_switches(out.v, u_high, d2)
        m = len(out.v)
        u_lo_b = np.clip(lo, u_low, u_high)
        u_hi_b = np.clip(hi, u_low, u_high)
        u = b.cols(u_lo_b, u_hi_b)
        # u - R1 + R2 = lo, with R = 0 (kind 0), x - offset (kind 1) or a column (kind 2)
        rhs = u_low.copy()
        coef_v = np.zeros(m)
        coef_v -= k1 == 1
        rhs -= np.where(k1 == 1, u_low, 0.0)
        coef_v += k2 == 1
        rhs += np.where(k2 == 1, u_high, 0.0)
        blocks = [(u, np.eye(m)), (out.v, np.diag(coef_v))]
        for kinds, cols, sign in ((k1, c1, -1.0), (k2, c2, 1.0)):
            sel = np.nonzero(kinds == 2)[0]
            if len(sel):
                M = np.zeros((m, len(sel)))
                M[sel, np.arange(len(sel))] = sign
                blocks.append((cols[sel], M))
        b.rows(rhs, rhs, *blocks)
        out.u, out.u_lo, out.u_hi = u, u_lo_b, u_hi_b
        return out

    # -- HiGHS -----------------------------------------------------------------------------------
    def to_highs_lp(self) -> highspy.HighsLp:
        """The model as a ``HighsLp`` (zero costs)."""
        a = self.arrays
        lp = highspy.HighsLp()
        lp.num_col_ = self.n_col
        lp.num_row_ = self.n_row
        lp.col_cost_ = np.zeros(self.n_col)
        lp.col_lower_ = a["col_lo"]
        lp.col_upper_ = a["col_hi"]
        lp.row_lower_ = a["row_lo"]
        lp.row_upper_ = a["row_hi"]
        lp.a_matrix_.format_ = highspy.MatrixFormat.kRowwise
        lp.a_matrix_.num_col_ = self.n_col
        lp.a_matrix_.num_row_ = self.n_row
        lp.a_matrix_.start_ = a["ptr"].astype(np.int32)
        lp.a_matrix_.index_ = a["idx"].astype(np.int32)
        lp.a_matrix_.value_ = a["val"]
        if not self.relax and self.n_binaries:
            lp.integrality_ = [
                highspy.HighsVarType.kInteger if flag else highspy.HighsVarType.kContinuous
                for flag in a["integer"]
            ]
        return lp

    def attach(self, h: highspy.Highs) -> highspy.Highs:
        """Pass the model to ``h`` (once); later solves only change costs or bounds."""
        status = h.passModel(self.to_highs_lp())
        if status != highspy.HighsStatus.kOk:
            raise RuntimeError(f"HiGHS refused the model of pair ({self.i}, {self.j}): {status}")
        self.h = h
        return h

    def lp_bound(self, cost: NDArray[np.float64], row_duals: Sequence[float]) -> float:
        """A rigorous lower bound on ``min cost . x`` over this model's LP relaxation, by weak
        duality from the row multipliers HiGHS returned (:func:`shield.bounds.
        safe_lp_lower_bound`; both sign conventions are tried, each gives a valid bound). A
        wrong or inaccurate dual only loosens it."""
        a, duals = self.arrays, np.asarray(row_duals, dtype=np.float64)
        return max(
            safe_lp_lower_bound(cost, a["ptr"], a["idx"], a["val"], a["row_lo"], a["row_hi"],
                                a["col_lo"], a["col_hi"], sign * duals)  # fmt: skip
            for sign in (1.0, -1.0)
        )

    def switches(self) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.int64]]:
        """Every binary as ``(value column, threshold, binary column)``: the binary is 1 exactly
        when the value is at least the threshold (a hidden neuron's pre-activation and 0, or a raw
        control and a bound of U). Fixing every binary leaves the LP of one linear piece."""
        nets = [self.nets[a] for a in (self.i, self.j)]
        return (
            np.array([c for n in nets for c in n.switch_pre], dtype=np.int64),
            np.array([o for n in nets for o in n.switch_offset], dtype=np.float64),
            np.array([c for n in nets for c in n.switch_binary], dtype=np.int64),
        )

    def objective_columns(self) -> NDArray[np.int64]:
        """Columns of ``p_i`` then ``p_j`` (true positions at time t): ``c . (p_j - p_i)``."""
        nx = self.system.state_dim
        return np.concatenate(
            [self.s[self.i * nx : self.i * nx + 2], self.s[self.j * nx : self.j * nx + 2]]
        )

    def direction_cost(self, direction: NDArray[np.float64]) -> NDArray[np.float64]:
        """The cost values on :meth:`objective_columns` for ``min direction . (p_j - p_i)``."""
        c = np.asarray(direction, dtype=np.float64)
        return np.concatenate([-c, c])


def interval_pair_bounds(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    region: Region | None = None,
) -> dict[int, LayerBounds]:
    """Interval-arithmetic pre-activation bounds of the policies of ``i`` and ``j`` over the
    policy inputs of ``region`` (:func:`measurement_box`; default: all of X)."""
    check_pair_networks(system, networks, i, j)
    lo, hi = measurement_box(system, region)
    return {
        a: interval_bounds(networks[a].weights, networks[a].biases, lo, hi) for a in (i, j)
    }


def check_pair_networks(
    system: MultiAgentSystem, networks: Sequence[ReLUNetwork], i: int, j: int
) -> None:
    """Raise ``ValueError`` (naming the agent and file) if a policy of ``i``/``j`` does not take
    the joint state or does not give a control."""
    lo = system.x_low.reshape(-1)
    for agent in (i, j):
        if networks[agent].input_dim != lo.shape[0]:
            raise ValueError(
                f"networks[{agent}] ({networks[agent].source}): takes {networks[agent].input_dim}"
                f" inputs, but the joint state of the system has {lo.shape[0]}"
            )
        if networks[agent].output_dim != system.control_dim:
            raise ValueError(
                f"networks[{agent}] ({networks[agent].source}): gives "
                f"{networks[agent].output_dim} outputs, the control has {system.control_dim}"
            )


@dataclass
class TighteningReport:
    """What OBBT did: LPs solved, seconds, binaries before and after, whether it proved empty."""

    lps: int = 0
    seconds: float = 0.0
    binaries_before: int = 0
    binaries_after: int = 0
    infeasible: bool = False


def _propagate(net: ReLUNetwork, bounds: LayerBounds, start: int) -> LayerBounds:
    """Re-run interval arithmetic from layer ``start`` on, intersecting with the known bounds."""
    out = list(bounds)
    for k in range(start, len(net.weights)):
        plo, phi = out[k - 1]
        lo, hi = affine_bounds(
            net.weights[k], net.biases[k], np.maximum(plo, 0.0), np.maximum(phi, 0.0)
        )
        out[k] = (np.maximum(lo, out[k][0]), np.minimum(hi, out[k][1]))
    return out


def tighten_bounds(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    target: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
    bounds: dict[int, LayerBounds] | None = None,
    *,
    next_state_in_domain: bool = False,
    region: Region | None = None,
    rounds: int = 1,
    _released_noise_bug: bool = False,
) -> tuple[dict[int, LayerBounds], TighteningReport]:
    """Optimisation-based bound tightening over the LP relaxation of the whole pair model.

    Layer by layer (both policies at the same depth together, the raw outputs last), every
    pre-activation is minimised and maximised over the LP relaxation of :class:`PairModel` built
    with the current bounds (earlier layers already tightened, the target included). Each new
    bound is the rigorous weak-duality bound of :func:`shield.bounds.safe_lp_lower_bound` evaluated
    at HiGHS's duals (both sign conventions tried; any multiplier gives a valid bound), widened by
    ``BOUND_ABS_TOL + BOUND_REL_TOL * |b|``, and only ever replaces a looser bound. Neurons that
    are always inactive are skipped (they feed nothing forward). ``rounds > 1`` repeats the sweep:
    the later layers' tighter bounds tighten the relaxation the earlier layers are bounded over.

    :param region: restrict the model to a cell (:class:`Region`); ``bounds`` must hold there.
    :param rounds: number of sweeps over the layers.
    :return: the tightened bounds and a :class:`TighteningReport`. ``report.infeasible`` means the
        LP relaxation is infeasible (the MILP will be too); the bounds are then left as they were.
    """
    t0 = time.perf_counter()
    if bounds is None:
        bounds = interval_pair_bounds(system, networks, i, j, region)
    bounds = {a: list(v) for a, v in bounds.items()}
    report = TighteningReport()
    kwargs = dict(
        next_state_in_domain=next_state_in_domain,
        region=region,
        _released_noise_bug=_released_noise_bug,
    )
    report.binaries_before = PairModel(system, networks, i, j, target, bounds, **kwargs).n_binaries
    depth = max(len(networks[a].weights) for a in (i, j))
    h = new_highs()
    for k in [k for _ in range(max(1, int(rounds))) for k in range(depth)]:
        model = PairModel(system, networks, i, j, target, bounds, relax=True, **kwargs)
        model.attach(h)
        cost = np.zeros(model.n_col)
        for agent in (i, j):
            net_cols = model.nets[agent]
            if k >= len(networks[agent].weights):
                continue
            cols = net_cols.z[k] if k < len(net_cols.z) else net_cols.v
            lo, hi = bounds[agent][k]
            lo, hi = lo.copy(), hi.copy()
            hidden = k < len(networks[agent].weights) - 1
            for n_idx, col in enumerate(cols):
                if hidden and hi[n_idx] <= 0.0:
                    continue  # always inactive: its bounds matter to nothing
                for sense in (1.0, -1.0):
                    h.changeColsCost(1, np.array([col], dtype=np.int32), np.array([sense]))
                    h.run()
                    report.lps += 1
                    status = h.getModelStatus()
                    if status == highspy.HighsModelStatus.kInfeasible:
                        report.infeasible = True
                        report.seconds = time.perf_counter() - t0
                        report.binaries_after = report.binaries_before
                        h.changeColsCost(1, np.array([col], dtype=np.int32), np.array([0.0]))
                        return bounds, report
                    if status != highspy.HighsModelStatus.kOptimal:
                        h.changeColsCost(1, np.array([col], dtype=np.int32), np.array([0.0]))
                        continue  # keep the old (valid) bound
                    cost[:] = 0.0
                    cost[col] = sense
                    bound = model.lp_bound(cost, h.getSolution().row_dual)
                    h.changeColsCost(1, np.array([col], dtype=np.int32), np.array([0.0]))
                    if not np.isfinite(bound):
                        continue
                    if sense > 0:
                        new = widen(bound, bound, BOUND_ABS_TOL, BOUND_REL_TOL)[0]
                        lo[n_idx] = max(lo[n_idx], float(new))
                    else:
                        new = widen(-bound, -bound, BOUND_ABS_TOL, BOUND_REL_TOL)[1]
                        hi[n_idx] = min(hi[n_idx], float(new))
            hi = np.maximum(hi, lo)  # guard against crossing by tolerance
            bounds[agent][k] = (lo, hi)
            if k + 1 < len(networks[agent].weights):
                bounds[agent] = _propagate(networks[agent], bounds[agent], k + 1)
    report.binaries_after = PairModel(system, networks, i, j, target, bounds, **kwargs).n_binaries
    report.seconds = time.perf_counter() - t0
    return bounds, report
