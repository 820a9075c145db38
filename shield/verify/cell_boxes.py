"""The cells of one agent for the cell search (:mod:`shield.verify.cells`): boxes of the agent's
own true state and measurement error, with sound bounds on what its clipped policy can do there.

A cell's policy input lies in ``clip(s_a + e_a)`` on the agent's own components and in the whole
measurement domain on every other component; linear bound propagation (:func:`shield.verify.
crown.linear_bounds`) through the policy with its clip as one more ReLU layer
(:func:`clipped_support_network`) bounds the control and, per direction, the one-step
displacement. Every bound is widened for its own rounding.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from rebar_env.system import MultiAgentSystem
from shield.network import ReLUNetwork
from shield.verify.crown import linear_bounds
from shield.verify.uncertainty import measurement_domain, noise_radius

__all__ = ["AgentCells", "GrowingRows", "clipped_support_network", "position_grid"]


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


class GrowingRows:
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


class AgentCells:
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
        self._lo, self._hi = GrowingRows(2 * nx), GrowingRows(2 * nx)
        self._w_lo, self._w_hi = GrowingRows(2), GrowingRows(2)
        self._s_lo, self._s_hi = GrowingRows(len(D)), GrowingRows(len(D))
        self._children = GrowingRows(2, np.int64)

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
        x_low, x_high = self.system.x_low[self.agent], self.system.x_high[self.agent]
        s_lo, s_hi = position_grid(x_low, x_high, width)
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


def position_grid(lo: NDArray, hi: NDArray, width: float) -> tuple[NDArray, NDArray]:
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
