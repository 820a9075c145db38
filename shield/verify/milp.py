"""The MILP of one agent pair: true state, noisy measurement, two ReLU policies, clipping, dynamics.

:class:`PairModel` encodes, for agents ``i < j`` of a :class:`~rebar_env.system.MultiAgentSystem`,

* the true joint state ``s`` of all N agents in the domain X (agents other than ``i, j`` are free
  in X: every policy sees the whole joint state);
* the measurement ``y`` with ``y - s`` in the noise box of :func:`shield.verify.uncertainty.
  noise_bounds` (symmetric, widened for the float32 rounding of observations) and ``y`` in the
  measurement domain; one ``y`` feeds both policies (``measurement="shared"``) or each policy
  gets its own (``"independent"``). So the encoding over-approximates what a policy sees;
* optionally a :class:`~shield.verify.uncertainty.Region`: a box of true states and rows bounding
  ``p_j - p_i`` (:func:`~shield.verify.uncertainty.full_region`: a valid constraint that removes
  no feasible state);
* each policy ``z_l = W_l h_{l-1} + b_l``, ``h_l = relu(z_l)`` with the big-M encoding from
  per-neuron pre-activation bounds (stable neurons get no binary);
* the control clipped exactly to U: ``clip(v, lo, hi) = lo + relu(v - lo) - relu(v - hi)``;
* the exact next states ``x' = A s + B u + c`` of ``i`` and ``j`` (optionally constrained to X,
  option ``next_state_in_domain``, as the paper's released code did);
* the target ``H (p'_j - p'_i) <= d`` (the collision set, or the previous step's RBPOA).

The model is assembled from numpy blocks into one row-wise sparse matrix and passed to HiGHS once
(``Highs.passModel``); the directions only change the cost vector (``changeColsCost``). The
neuron bounds come from :mod:`shield.verify.pair_bounds`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import highspy
import numpy as np
from numpy.typing import NDArray

from rebar_env.system import MultiAgentSystem
from shield.network import ReLUNetwork
from shield.verify.bounds import affine_bounds, safe_lp_lower_bound
from shield.verify.uncertainty import Region, measurement_box, noise_bounds

__all__ = ["LayerBounds", "PairModel"]

INF = highspy.kHighsInf
_TINY = 1e-9
LayerBounds = list[tuple[NDArray[np.float64], NDArray[np.float64]]]
"""Pre-activation bounds ``[(l_0, u_0), ..., (l_L, u_L)]`` of one network (last = raw output)."""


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
    :param cutoff: ``(c, v)``: keep only the states with ``c . (p_j - p_i) <= v`` (one row), the
        sublevel set of a direction's objective below a known member's value (see
        :mod:`shield.verify.search`); ``bounds`` must be valid over it.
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
        cutoff: tuple[NDArray[np.float64], float] | None = None,
    ) -> None:
        n = system.n_agents
        nx = system.state_dim
        self.system, self.i, self.j = system, i, j
        self.networks, self.target = list(networks), target
        self.next_state_in_domain = next_state_in_domain
        b = _Builder()
        self.region = region
        self.bounds = bounds
        if region is None:
            s_lo, s_hi = system.x_low.reshape(-1), system.x_high.reshape(-1)
        else:
            s_lo, s_hi = region.s_low, region.s_high
        noise_lo, noise_hi = noise_bounds(system)
        y_lo, y_hi = measurement_box(system, region)
        self.s = b.cols(s_lo, s_hi)
        n_meas = 1 if system.measurement == "shared" else 2
        self.y: list[NDArray[np.int64]] = []
        self.noise_rows: list[NDArray[np.int64]] = []  # the rows of y - s, per measurement
        eye = np.eye(n * nx)
        for _ in range(n_meas):
            y = b.cols(y_lo, y_hi)
            self.noise_rows.append(b.rows(noise_lo, noise_hi, (y, eye), (self.s, -eye)))
            self.y.append(y)
        if region is not None:  # rel_low <= p_j - p_i <= rel_high (infinite sides are no-ops)
            pij = np.concatenate([self.s[j * nx : j * nx + 2], self.s[i * nx : i * nx + 2]])
            b.rows(region.rel_low, region.rel_high, (pij, np.hstack([np.eye(2), -np.eye(2)])))
        self.cutoff = cutoff
        if cutoff is not None:  # c . (p_j - p_i) <= v
            c_dir, value = np.asarray(cutoff[0], dtype=np.float64), float(cutoff[1])
            pij = np.concatenate([self.s[j * nx : j * nx + 2], self.s[i * nx : i * nx + 2]])
            b.rows([-INF], [value], (pij, np.concatenate([c_dir, -c_dir])[None, :]))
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
