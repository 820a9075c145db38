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

from numba import njit

__all__ = ["check_state", "pairs_separated", "proposal_clear", "stacked_forward"]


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
