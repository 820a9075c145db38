"""Compiled (numba) kernels of the runtime shield's per-step hot path.

One env step of the shield asks two small questions about one joint state: is the measurement
certified (:meth:`shield.runtime.online.OnlineChecker.check_one`), and does a learner's proposal
keep every pair clear (:meth:`shield.runtime.wrapper.ShieldWrapper._shield`)? In numpy each is a
dozen calls on arrays of a few hundred numbers, so the per-call overhead (about 1 µs each) is most
of the cost. These kernels do the same arithmetic in one compiled loop that stops at the first
answer.

They are the same separating-axis test as the batched numpy path (which the tests compare them
against): facet ``k`` of pair ``p`` separates the box around ``center`` when
``dx * dirs[p, 0, k] + dy * dirs[p, 1, k] < threshold[p, k]``; a pair is clear of a step's set
when one facet of that step separates, and of the sets of ``steps`` steps when it is clear of
each. Facets padded with a threshold of ``-inf`` never separate. The kernels are compiled once
per machine (``cache=True`` keeps them in ``__pycache__``); inputs must be C-contiguous float64
(``int64`` for indices) so that one compiled version serves.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "box_update",
    "centre_radius",
    "check_state",
    "pairs_separated",
    "plan_margin",
    "proposal_clear",
    "stacked_forward",
]


@njit(cache=True, nogil=True)
def _pair_clear(dx, dy, p, dirs, threshold, n_steps, n_facets):
    """Whether pair ``p``'s box at ``(dx, dy)`` is separated from each of its first ``n_steps``
    sets (``n_facets`` facets per step)."""
    for s in range(n_steps):
        separated = False
        for k in range(s * n_facets, (s + 1) * n_facets):
            if dx * dirs[p, 0, k] + dy * dirs[p, 1, k] < threshold[p, k]:
                separated = True
                break
        if not separated:
            return False
    return True


@njit(cache=True, nogil=True)
def check_state(x, open_lo, open_hi, pi, pj, dirs, threshold, n_steps, n_facets, trust, out):
    """Certify one measured joint state ``x (N, nx)`` (positions in columns 0 and 1).

    Fills ``out[p]``: pair ``p``'s box around ``x[pj[p], :2] - x[pi[p], :2]`` misses its sets of
    steps ``1..n_steps``. Returns whether ``x`` is outside the open domain
    ``open_lo < x < open_hi`` (then ``out`` is all ``False``; not tested when ``trust``).

    :param dirs: ``(P, 2, S * n_facets)`` facet normals of ``S >= n_steps`` steps.
    :param threshold: ``(P, S * n_facets)``.
    """
    if not trust:
        for n in range(x.shape[0]):
            for d in range(x.shape[1]):
                if not (x[n, d] > open_lo[n, d] and x[n, d] < open_hi[n, d]):
                    out[:] = False
                    return True
    for p in range(pi.shape[0]):
        i, j = pi[p], pj[p]
        out[p] = _pair_clear(
            x[j, 0] - x[i, 0], x[j, 1] - x[i, 1], p, dirs, threshold, n_steps, n_facets
        )
    return False


@njit(cache=True, nogil=True)
def pairs_separated(center, dirs, threshold, n_steps, n_facets, out):
    """Fills ``out[p]``: pair ``p``'s box around ``center[p] (P, 2)`` misses its sets (as
    :func:`check_state`, without the domain); returns whether every pair's does."""
    every = True
    for p in range(center.shape[0]):
        out[p] = _pair_clear(center[p, 0], center[p, 1], p, dirs, threshold, n_steps, n_facets)
        every &= out[p]
    return every


@njit(cache=True, nogil=True)
def proposal_clear(
    proposed, y, A, B, c, u_low, u_high, state_radius, neg_x_low, x_high,
    pi, pj, dirs, threshold, n_steps, n_facets, u, nxt,
):  # fmt: skip
    """Clip the proposals and predict the next state; whether the proposal keeps every pair clear.

    Writes ``u = clip(proposed, u_low, u_high)`` and the next state of the measurement
    ``nxt[n] = A[n] y[n] + B[n] u[n] + c[n]``; returns ``True`` when every agent's next-state box
    ``nxt +- state_radius`` lies in X (tested as ``-nxt + r <= -x_low`` and ``nxt + r <= x_high``)
    and every pair's predicted box around ``nxt[j, :2] - nxt[i, :2]`` misses its sets (the
    thresholds carry the pair's next-position radius).
    """
    n_agents, nx = y.shape
    for n in range(n_agents):
        for d in range(proposed.shape[1]):
            v = proposed[n, d]
            if v > u_high[n, d]:
                v = u_high[n, d]
            if v < u_low[n, d]:
                v = u_low[n, d]
            u[n, d] = v
        for s in range(nx):
            ay = 0.0
            for r in range(nx):
                ay += A[n, s, r] * y[n, r]
            bu = 0.0
            for r in range(u.shape[1]):
                bu += B[n, s, r] * u[n, r]
            nxt[n, s] = (ay + bu) + c[n, s]
    for n in range(n_agents):
        for s in range(nx):
            v, r = nxt[n, s], state_radius[n, s]
            if not (-v + r <= neg_x_low[n, s] and v + r <= x_high[n, s]):
                return False
    for p in range(pi.shape[0]):
        i, j = pi[p], pj[p]
        dx, dy = nxt[j, 0] - nxt[i, 0], nxt[j, 1] - nxt[i, 1]
        if not _pair_clear(dx, dy, p, dirs, threshold, n_steps, n_facets):
            return False
    return True


@njit(cache=True, nogil=True)
def _stacked_layer(h, w_t, b, relu):
    """One dense layer of the stack (see :func:`stacked_forward`)."""
    n_nets, n_in, n_out = w_t.shape
    out = b.copy()
    shared = h.shape[0] == 1
    for n in range(n_nets):
        row = 0 if shared else n
        for i in range(n_in):
            x = h[row, i]
            if x != 0.0:
                for o in range(n_out):
                    out[n, o] += x * w_t[n, i, o]
        if relu:
            for o in range(n_out):
                if out[n, o] < 0.0:
                    out[n, o] = 0.0
    return out


@njit(cache=True, nogil=True)
def stacked_forward(x, w_ts, bs):
    """``N`` stacked ReLU networks of one architecture: layer ``k`` is ``h @ w_ts[k][n] +
    bs[k][n]`` for network ``n``, ReLU'd except the last. ``w_ts`` holds the transposed weights
    ``(N, in, out)`` per layer, ``bs`` the biases ``(N, out)``; ``x`` is ``(N, in)``, or
    ``(1, in)`` for one input shared by every network. Sums run over the inputs in order, the
    inner loop over the outputs (independent, so it vectorises without reassociation)."""
    h = x
    depth = len(w_ts)
    for k in range(depth):
        h = _stacked_layer(h, w_ts[k], bs[k], k < depth - 1)
    return h


@njit(cache=True, nogil=True)
def centre_radius(lo, hi, pad):
    """A centre and radius whose box contains ``[lo, hi]`` (``(N, 4)``): the radius padded by
    ``pad`` against the rounding of the centre, exact (0) where ``lo == hi``."""
    centre = 0.5 * (lo + hi)
    radius = np.empty_like(centre)
    for a in range(lo.shape[0]):
        for r in range(lo.shape[1]):
            w = max(hi[a, r] - centre[a, r], centre[a, r] - lo[a, r])
            radius[a, r] = w + pad if w > 0 else 0.0
    return centre, radius


@njit(cache=True, nogil=True)
def _interval_step(centre, radius, u, A, B, c, abs_a, pad, nxt, rnext):
    """One step of interval arithmetic: ``nxt = A centre + B u + c`` and ``rnext = |A| radius +
    pad`` (every agent; ``(N, 4)`` each)."""
    for a in range(centre.shape[0]):
        for r in range(4):
            x = c[a, r]
            w = pad
            for s in range(4):
                x += A[a, r, s] * centre[a, s]
                w += abs_a[a, r, s] * radius[a, s]
            x += B[a, r, 0] * u[a, 0] + B[a, r, 1] * u[a, 1]
            nxt[a, r] = x
            rnext[a, r] = w


@njit(cache=True, nogil=True)
def plan_margin(
    centre0, radius0, plan, brake_from, A, B, c, abs_a, pad, gain, u_lo, u_hi,
    zero, pi, pj, normals, support, abs_normals, n_rest, stop_tol, out_plan,
):  # fmt: skip
    """The worst margin of a stopping plan (:meth:`shield.runtime.plan.StoppingPlanner.margin`).

    From the box of centre ``centre0`` and radius ``radius0`` (``(N, 4)``), apply ``plan``
    (``(H, N, 2)``, in U), then ``n_rest`` zero controls (``zero``, ``(N, 2)``), pushing the
    centre through the dynamics and the radius through ``|A|`` plus ``pad`` per step; at every
    step, the smallest over pairs of ``max_f (g_f . rel - support_f - |g_f| . rad)``. From step
    ``brake_from`` on (if ``>= 0``) the plan's actions are replaced by the braking law
    (``-gain (A_v x + c_v)`` clipped to U). ``out_plan`` receives the actions applied. Returns
    ``-inf`` when a position moves more than ``stop_tol`` in a step after the plan.
    """
    n = centre0.shape[0]
    n_h = plan.shape[0]
    centre = centre0.copy()
    radius = radius0.copy()
    nxt = np.empty_like(centre)
    rnext = np.empty_like(radius)
    rest = np.empty((n, 2))
    u = np.empty((n, 2))
    worst = np.inf
    for k in range(n_h + n_rest):
        for a in range(n):
            for q in range(2):
                if k >= n_h:
                    u[a, q] = zero[a, q]
                elif 0 <= brake_from <= k:
                    v = 0.0
                    for r in range(2):
                        drift = c[a, 2 + r]
                        for s in range(4):
                            drift += A[a, 2 + r, s] * centre[a, s]
                        v -= gain[a, q, r] * drift
                    u[a, q] = min(max(v, u_lo[a, q]), u_hi[a, q])
                else:
                    u[a, q] = plan[k, a, q]
                if k < n_h:
                    out_plan[k, a, q] = u[a, q]
        _interval_step(centre, radius, u, A, B, c, abs_a, pad, nxt, rnext)
        centre[:, :] = nxt
        radius[:, :] = rnext
        for p in range(pi.shape[0]):
            i, j = pi[p], pj[p]
            dx = centre[j, 0] - centre[i, 0]
            dy = centre[j, 1] - centre[i, 1]
            rx = radius[i, 0] + radius[j, 0]
            ry = radius[i, 1] + radius[j, 1]
            best = -np.inf
            for f in range(normals.shape[0]):
                m = (normals[f, 0] * dx + normals[f, 1] * dy - support[f]
                     - abs_normals[f, 0] * rx - abs_normals[f, 1] * ry)  # fmt: skip
                if m > best:
                    best = m
            if best < worst:
                worst = best
        if k >= n_h - 1:
            if k >= n_h:
                for a in range(n):
                    if (abs(centre[a, 0] - rest[a, 0]) > stop_tol
                            or abs(centre[a, 1] - rest[a, 1]) > stop_tol):  # fmt: skip
                        return -np.inf
            for a in range(n):
                rest[a, 0] = centre[a, 0]
                rest[a, 1] = centre[a, 1]
    return worst


@njit(cache=True, nogil=True)
def box_update(lo, hi, u, meas, A, B, c, abs_a, pad, eps, x_low, x_high):
    """Advance the set-membership box ``[lo, hi]`` (``(N, 4)``, in place) by the controls ``u``
    and intersect it with the measurements ``meas`` (``(M, N, 4)``)
    (:meth:`shield.runtime.plan.StateBox.update`). Returns False (and leaves the measurements'
    box) when the two do not meet."""
    n = lo.shape[0]
    finite = True
    for a in range(n):
        for r in range(4):
            if not (np.isfinite(lo[a, r]) and np.isfinite(hi[a, r])):
                finite = False
    p_lo = np.full((n, 4), -np.inf)
    p_hi = np.full((n, 4), np.inf)
    if finite:
        centre, radius = centre_radius(lo, hi, pad)
        nxt = np.empty((n, 4))
        width = np.empty((n, 4))
        _interval_step(centre, radius, u, A, B, c, abs_a, pad, nxt, width)
        for a in range(n):
            for r in range(4):
                p_lo[a, r] = nxt[a, r] - width[a, r]
                p_hi[a, r] = nxt[a, r] + width[a, r]
    m_lo = np.full((n, 4), -np.inf)
    m_hi = np.full((n, 4), np.inf)
    for m in range(meas.shape[0]):
        for a in range(n):
            for r in range(4):
                y = meas[m, a, r]
                slack = eps[a, r] + (1e-12 * (1.0 + abs(y)) if eps[a, r] > 0 else 0.0)
                if y > x_low[a, r]:
                    m_lo[a, r] = max(m_lo[a, r], y - slack)
                if y < x_high[a, r]:
                    m_hi[a, r] = min(m_hi[a, r], y + slack)
    consistent = True
    for a in range(n):
        for r in range(4):
            if max(p_lo[a, r], m_lo[a, r]) > min(p_hi[a, r], m_hi[a, r]):
                consistent = False
    for a in range(n):
        for r in range(4):
            if consistent:
                lo[a, r] = max(p_lo[a, r], m_lo[a, r])
                hi[a, r] = min(p_hi[a, r], m_hi[a, r])
            else:
                lo[a, r] = m_lo[a, r]
                hi[a, r] = m_hi[a, r]
    return consistent
