"""Compiled (numba) kernels of :class:`rebar_env.core.BatchedCore`'s step around the dynamics.

One step of a few agents is a few hundred numbers, and in numpy about fifty calls on them
(clipping, noise, goal distances, the collision test of every pair, the per-agent flags, the
rewards, the episode ends), so the per-call overhead (about 1 µs each) was most of the dict
API's cost. :func:`clip` clips the controls before the dynamics; :func:`step` does everything
after them in one compiled loop (:func:`measure` and :func:`flags` are its two halves, which
``reset`` uses); :func:`all_finite` is the env's action check.

Every number is computed as the numpy code before it computed it, operation by operation, so
the results are the same bits (``tests/rebar_env/test_kernels.py`` steps a core and that numpy
code side by side, on random rollouts and on states placed on every boundary):

* controls ``max(min(u, u_high), u_low)`` and the measurement ``clip(x + e * eps, X)`` as
  ``((e * eps) + x)``, then ``min`` with the upper bound and ``max`` with the lower one, with
  numpy's ``minimum``/``maximum`` ties (the second operand when equal, so ``-0.0`` against a
  bound of ``0.0`` gives ``0.0``); without noise the state itself;
* the noise ``e = -1 + 2 r`` from ``r = rng.random()``: exactly what ``rng.uniform(-1, 1)``
  computes from the same draw, and the generator advances the same;
* the goal distance by ``hypot`` (the C library's, as numpy's);
* a pair in collision when ``rel_x * h0 + rel_y * h1 <= d`` for every facet, ``rel = p_j - p_i``
  (two products, then their sum: no fused multiply-add without fast-math), axis-aligned facets
  by one comparison (:func:`facet_kinds`), as :meth:`rebar_env.core.BatchedCore.in_collision`;
* rewards ``(dist_before - dist) [* w] [- penalty * collided] [- cost * (u_x^2 + u_y^2)]``,
  each term only when its weight is not the default, as before;
* float32 observations by the same rounding cast as ``astype``.

The dynamics step itself stays :meth:`rebar_env.system.MultiAgentSystem.step` (numpy, whose
matrix product goes through BLAS), the one dynamics step of the package. Constants are
C-contiguous float64 (``int64`` indices); outputs are written into arrays the caller allocates.
Compiled once per machine (``cache=True`` keeps them in ``__pycache__``); numba is imported when
a core is built, not by ``import rebar_env``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["all_finite", "clip", "facet_kinds", "flags", "measure", "step"]


@njit(cache=True, nogil=True, inline="always")
def _min(a, b):
    return a if a < b else b  # numpy's minimum: the second operand on ties


@njit(cache=True, nogil=True, inline="always")
def _max(a, b):
    return a if a > b else b  # numpy's maximum: the second operand on ties


@njit(cache=True, nogil=True)
def clip(u, low, high, out):
    """``out = max(min(u, high), low)`` for ``u (b, N, 2)`` and bounds ``(N, 2)``: the clip of
    :meth:`rebar_env.system.MultiAgentSystem.clip_control`, tie for tie."""
    for e in range(u.shape[0]):
        for a in range(u.shape[1]):
            for q in range(u.shape[2]):
                out[e, a, q] = _max(_min(u[e, a, q], high[a, q]), low[a, q])


@njit(cache=True, nogil=True)
def all_finite(u):
    """Whether every number of ``u (b, N, 2)`` is finite (no NaN, no inf)."""
    for e in range(u.shape[0]):
        for a in range(u.shape[1]):
            for q in range(u.shape[2]):
                if not np.isfinite(u[e, a, q]):
                    return False
    return True


@njit(cache=True, nogil=True)
def measure(x, noise, has_noise, eps, x_low, x_high, measured, obs, fill_obs):
    """``measured[e, k] = clip(x[e] + (2 noise[e, k] - 1) * eps, X)`` for ``x (b, N, 4)`` and
    ``noise (b, M, N, 4)`` uniform in ``[0, 1)`` (``rng.random``; unused without noise); with
    ``fill_obs``, ``obs (b, N, 4 N)`` float32 too: agent ``a`` sees measurement ``0`` (``M = 1``,
    shared) or its own ``a`` (``M = N``)."""
    b, n = x.shape[0], x.shape[1]
    m = measured.shape[1]
    for e in range(b):
        for k in range(m):
            for a in range(n):
                for q in range(4):
                    v = x[e, a, q]
                    if has_noise:  # rng.uniform(-1, 1) is -1 + 2 rng.random(), the same draw
                        v = (-1.0 + 2.0 * noise[e, k, a, q]) * eps[a, q] + v
                    v = _min(v, x_high[a, q])
                    measured[e, k, a, q] = _max(v, x_low[a, q])
        if fill_obs:
            for a in range(n):
                k = 0 if m == 1 else a
                for s in range(n):
                    for q in range(4):
                        obs[e, a, 4 * s + q] = measured[e, k, s, q]


FACET_GENERAL, FACET_X_LE, FACET_X_GE, FACET_Y_LE, FACET_Y_GE = 0, 1, 2, 3, 4
"""How a facet ``h . rel <= d`` is tested: in general by ``rel_x h0 + rel_y h1 <= d``; facets
``(+-1, 0)`` and ``(0, +-1)`` by comparing one coordinate (``rel_x <= d``, ``rel_x >= -d``, ...),
exactly as the numpy test :meth:`rebar_env.core.BatchedCore.in_collision` does."""


def facet_kinds(facets: np.ndarray) -> np.ndarray:
    """The :data:`FACET_GENERAL` ... codes of facets ``(F, 2)``, as ``int64``."""
    kinds = np.full(facets.shape[0], FACET_GENERAL, dtype=np.int64)
    for f, (h0, h1) in enumerate(facets):
        if h1 == 0.0 and abs(h0) == 1.0:
            kinds[f] = FACET_X_LE if h0 > 0 else FACET_X_GE
        elif h0 == 0.0 and abs(h1) == 1.0:
            kinds[f] = FACET_Y_LE if h1 > 0 else FACET_Y_GE
    return kinds


@njit(cache=True, nogil=True)
def flags(x, goals, goal_radius, x_low, x_high, pair_i, pair_j, facets, offsets, kinds,
          dist, goal, pc, col, ood):  # fmt: skip
    """Goal distances and flags, pair collisions and the per-agent flags of states ``x (b, N,
    4)``: ``dist``, ``goal``, ``col``, ``ood`` ``(b, N)``, ``pc`` ``(b, P)``; ``facets (F, 2)``
    and ``offsets (F,)`` are the collision polygon's ``H`` and ``d``, ``kinds`` their
    :func:`facet_kinds`."""
    b, n = x.shape[0], x.shape[1]
    for e in range(b):
        for a in range(n):
            dist[e, a] = d = np.hypot(x[e, a, 0] - goals[a, 0], x[e, a, 1] - goals[a, 1])
            goal[e, a] = d <= goal_radius
            inside = True
            for q in range(4):
                if not (x[e, a, q] >= x_low[a, q] and x[e, a, q] <= x_high[a, q]):
                    inside = False
            ood[e, a] = not inside
            col[e, a] = False
        for p in range(pair_i.shape[0]):
            i, j = pair_i[p], pair_j[p]
            rx = x[e, j, 0] - x[e, i, 0]
            ry = x[e, j, 1] - x[e, i, 1]
            hit = True
            for f in range(facets.shape[0]):
                kind, dk = kinds[f], offsets[f]
                if kind == FACET_X_LE:
                    ok = rx <= dk
                elif kind == FACET_X_GE:
                    ok = rx >= -dk
                elif kind == FACET_Y_LE:
                    ok = ry <= dk
                elif kind == FACET_Y_GE:
                    ok = ry >= -dk
                else:
                    s = rx * facets[f, 0]
                    s = s + ry * facets[f, 1]
                    ok = s <= dk
                if not ok:
                    hit = False
                    break
            pc[e, p] = hit
            if hit:
                col[e, i] = True
                col[e, j] = True


@njit(cache=True, nogil=True)
def step(x, u, noise, has_noise, eps, x_low, x_high, goals, goal_radius, pair_i, pair_j, facets,
         offsets, kinds, dist_prev, steps_prev, progress_weight, collision_penalty, control_cost,
         max_steps, terminate_on_collision,
         measured, obs, dist, goal, pc, col, ood, rew, term, trunc, steps):  # fmt: skip
    """Everything of one step after the dynamics, for next states ``x (b, N, 4)`` reached with
    the clipped controls ``u (b, N, 2)``: the measurement and observations (:func:`measure`), the
    flags (:func:`flags`), the rewards ``rew (b, N)``, the step counts and the episode ends
    ``term``, ``trunc`` ``(b,)``."""
    measure(x, noise, has_noise, eps, x_low, x_high, measured, obs, True)
    flags(x, goals, goal_radius, x_low, x_high, pair_i, pair_j, facets, offsets, kinds,
          dist, goal, pc, col, ood)  # fmt: skip
    b, n = x.shape[0], x.shape[1]
    for e in range(b):
        done = True
        for a in range(n):
            r = dist_prev[e, a] - dist[e, a]
            if progress_weight != 1.0:
                r = r * progress_weight
            if collision_penalty != 0.0:
                r = r - collision_penalty * (1.0 if col[e, a] else 0.0)
            if control_cost != 0.0:
                r = r - control_cost * (u[e, a, 0] * u[e, a, 0] + u[e, a, 1] * u[e, a, 1])
            rew[e, a] = r
            done = done and goal[e, a]
        if terminate_on_collision and not done:
            for p in range(pc.shape[1]):
                if pc[e, p]:
                    done = True
                    break
        steps[e] = s = steps_prev[e] + 1
        term[e] = done
        trunc[e] = s >= max_steps and not done
