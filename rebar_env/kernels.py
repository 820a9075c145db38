"""Compiled (numba) kernels of :class:`rebar_env.core.BatchedCore`: the whole step in one call.

One step of a few agents is a few hundred numbers, and in numpy about fifty calls on them
(clipping, dynamics, noise, goal distances, the collision test of every pair, the per-agent
flags, the rewards, the episode ends), so the per-call overhead (about 1 µs each) was most of the
dict API's cost. :func:`advance` does all of it in one call with a dozen arguments (the
constants packed into two arrays, the per-step arrays rows of four blocks);
:func:`restart` starts new episodes (a reset) the same way; :func:`all_finite` tests controls.

Every number is computed as the numpy code before it computed it, operation by operation, so
the results are the same bits (``tests/rebar_env/test_kernels.py`` steps a core and that numpy
code side by side, on random rollouts and on states placed on every boundary):

* controls ``max(min(u, u_high), u_low)`` and the measurement ``clip(x + e * eps, X)`` as
  ``((e * eps) + x)``, then ``min`` with the upper bound and ``max`` with the lower one, with
  numpy's ``minimum``/``maximum`` ties (the second operand when equal, so ``-0.0`` against a
  bound of ``0.0`` gives ``0.0``); without noise the state itself;
* the noise ``e = -1 + 2 r`` from ``r = rng.random()``: exactly what ``rng.uniform(-1, 1)``
  computes from the same draw, and the generator advances the same;
* the next state ``(A x + B u) + c``, each sum in input order, as
  :meth:`rebar_env.system.MultiAgentSystem.step` (the one dynamics step) computes it;
* the goal distance by ``hypot`` (the C library's, as numpy's);
* a pair in collision when ``rel_x * h0 + rel_y * h1 <= d`` for every facet, ``rel = p_j - p_i``
  (two products, then their sum: no fused multiply-add without fast-math), axis-aligned facets
  by one comparison (:func:`facet_kinds`), as :meth:`rebar_env.core.BatchedCore.in_collision`;
* rewards ``(dist_before - dist) [* w] [- penalty * collided] [- cost * (u_x^2 + u_y^2)]``,
  each term only when its weight is not the default, as before;
* float32 observations by the same rounding cast as ``astype``.

Constants are C-contiguous float64 (``int64`` indices); outputs are written into arrays the
caller allocates.
Compiled once per machine (``cache=True`` keeps them in ``__pycache__``); numba is imported when
a core is built, not by ``import rebar_env``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "advance",
    "all_finite",
    "bool_row_layout",
    "facet_kinds",
    "float_row_layout",
    "restart",
]


@njit(cache=True, nogil=True, inline="always")
def _min(a, b):
    return a if a < b else b  # numpy's minimum: the second operand on ties


@njit(cache=True, nogil=True, inline="always")
def _max(a, b):
    return a if a > b else b  # numpy's maximum: the second operand on ties


@njit(cache=True, nogil=True)
def all_finite(u):
    """Whether every number of ``u (b, N, 2)`` is finite (no NaN, no inf)."""
    for e in range(u.shape[0]):
        for a in range(u.shape[1]):
            for q in range(u.shape[2]):
                if not np.isfinite(u[e, a, q]):
                    return False
    return True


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


# -- the whole step in one call -----------------------------------------------------------------
# The per-step arrays of a core live in blocks (one row per step): one float64 row, one bool row,
# one float32 row (the observations) and one int64 row (the step counts). The constants are
# packed into one float64 and one int64 array. So a step is one call with a dozen arguments
# (each argument costs about 50 ns to pass): the dict API's cost stays near PettingZoo's floor.

CI_B, CI_N, CI_M, CI_P, CI_F, CI_NOISE, CI_MAX_STEPS, CI_TOC, CI_HEAD = 0, 1, 2, 3, 4, 5, 6, 7, 8
"""Positions in the int64 constants: ``B``, ``N``, ``M`` measurements, ``P`` pairs, ``F``
facets, noise (0/1), ``max_steps``, terminate on collision (0/1); then ``pair_i (P)``,
``pair_j (P)``, facet kinds ``(F)``."""

CF_RADIUS, CF_PROGRESS, CF_PENALTY, CF_COST, CF_HEAD = 0, 1, 2, 3, 4
"""Positions in the float64 constants: goal radius and the three reward weights; then
``u_low (N, 2)``, ``u_high (N, 2)``, ``A^T (N, 4, 4)``, ``B^T (N, 2, 4)``, ``c (N, 4)``,
``eps (N, 4)``, ``x_low (N, 4)``, ``x_high (N, 4)``, ``goals (N, 2)``, facets ``(F, 2)`` and
offsets ``(F,)``."""


def float_row_layout(b: int, n: int, m: int) -> dict[str, tuple[int, tuple[int, ...]]]:
    """Where each float64 array of a step lies in its row: name -> (offset, shape). The state
    and the goal distances come first: they are what the next step reads (the carry)."""
    shapes = {"state": (b, n, 4), "dist": (b, n), "control": (b, n, 2),
              "measured": (b, m, n, 4), "rewards": (b, n)}  # fmt: skip
    return _layout(shapes)


def bool_row_layout(b: int, n: int, p: int) -> dict[str, tuple[int, tuple[int, ...]]]:
    """Where each bool array of a step lies in its row: name -> (offset, shape)."""
    shapes = {"goal_reached": (b, n), "collided": (b, n), "out_of_domain": (b, n),
              "pair_collided": (b, p), "terminated": (b,), "truncated": (b,)}  # fmt: skip
    return _layout(shapes)


def _layout(shapes: dict[str, tuple[int, ...]]) -> dict[str, tuple[int, tuple[int, ...]]]:
    out, offset = {}, 0
    for name, shape in shapes.items():
        out[name] = (offset, shape)
        offset += int(np.prod(shape))
    return out


@njit(cache=True, nogil=True, inline="always")
def _offsets(ci):
    """Where each constant lies in ``cf`` and ``ci``, and each array in the rows."""
    b, n, m, p, f = ci[CI_B], ci[CI_N], ci[CI_M], ci[CI_P], ci[CI_F]
    c_ul = CF_HEAD
    c_uh = c_ul + 2 * n
    c_at = c_uh + 2 * n
    c_bt = c_at + 16 * n
    c_c = c_bt + 8 * n
    c_eps = c_c + 4 * n
    c_xl = c_eps + 4 * n
    c_xh = c_xl + 4 * n
    c_goal = c_xh + 4 * n
    c_fac = c_goal + 2 * n
    c_off = c_fac + 2 * f
    bn = b * n
    r_meas = 7 * bn
    r_term = 3 * bn + b * p
    return (b, n, m, p, f, c_ul, c_uh, c_at, c_bt, c_c, c_eps, c_xl, c_xh, c_goal, c_fac, c_off,
            r_meas, r_meas + 4 * bn * m, r_term, r_term + b)  # fmt: skip


@njit(cache=True, nogil=True, inline="always")
def _observe(fr, br, orow, e, noise, ne, cf, ci):
    """From the true state of environment ``e`` in the rows ``fr``, ``br``, ``orow`` (one row
    of each block): its measurement(s) (noise row ``ne`` of ``noise``), observations, goal
    distances and flags; returns whether every agent is at its goal and whether a pair
    collides."""
    (b, n, m, p, f, c_ul, c_uh, c_at, c_bt, c_c, c_eps, c_xl, c_xh, c_goal, c_fac, c_off,
     r_meas, r_rew, r_term, r_trunc) = _offsets(ci)  # fmt: skip
    has_noise = ci[CI_NOISE] != 0
    bn = b * n
    en = e * n
    r_x, r_dist = 0, 4 * bn
    r_goal, r_col, r_ood, r_pc = 0, bn, 2 * bn, 3 * bn
    for mm in range(m):  # the measurement(s): clip(x + (2 r - 1) eps, X)
        base = r_meas + 4 * n * (e * m + mm)
        for a in range(n):
            for q in range(4):
                v = fr[r_x + 4 * (en + a) + q]
                if has_noise:  # rng.uniform(-1, 1) is -1 + 2 rng.random(), the same draw
                    v = (-1.0 + 2.0 * noise[ne, mm, a, q]) * cf[c_eps + 4 * a + q] + v
                v = _min(v, cf[c_xh + 4 * a + q])
                fr[base + 4 * a + q] = _max(v, cf[c_xl + 4 * a + q])
    d = 4 * n
    for a in range(n):  # observations: measurement 0 (shared) or the agent's own
        base = r_meas + d * (e * m + (0 if m == 1 else a))
        src, dst = fr[base : base + d], orow[e, a]  # 1-D views: the copy loop vectorises
        for q in range(d):
            dst[q] = src[q]
    done = True
    for a in range(n):  # goal distance, flags
        ea = en + a
        xa = r_x + 4 * ea
        gx, gy = cf[c_goal + 2 * a], cf[c_goal + 2 * a + 1]
        d = np.hypot(fr[xa] - gx, fr[xa + 1] - gy)
        fr[r_dist + ea] = d
        br[r_goal + ea] = reached = d <= cf[CF_RADIUS]
        done = done and reached
        inside = True
        for q in range(4):
            v = fr[xa + q]
            if not (v >= cf[c_xl + 4 * a + q] and v <= cf[c_xh + 4 * a + q]):
                inside = False
        br[r_ood + ea] = not inside
        br[r_col + ea] = False
    any_pair = False
    i_pi, i_pj, i_kind = CI_HEAD, CI_HEAD + p, CI_HEAD + 2 * p
    xs = fr[r_x + 4 * en : r_x + 4 * en + 4 * n]  # this environment's states
    pis, pjs = ci[i_pi : i_pi + p], ci[i_pj : i_pj + p]
    for pp in range(p):  # pair collisions: rel = p_j - p_i in the polygon
        i, j = pis[pp], pjs[pp]
        rx = xs[4 * j] - xs[4 * i]
        ry = xs[4 * j + 1] - xs[4 * i + 1]
        hit = True
        for ff in range(f):
            kind, dk = ci[i_kind + ff], cf[c_off + ff]
            if kind == FACET_X_LE:
                ok = rx <= dk
            elif kind == FACET_X_GE:
                ok = rx >= -dk
            elif kind == FACET_Y_LE:
                ok = ry <= dk
            elif kind == FACET_Y_GE:
                ok = ry >= -dk
            else:
                sm = rx * cf[c_fac + 2 * ff]
                sm = sm + ry * cf[c_fac + 2 * ff + 1]
                ok = sm <= dk
            if not ok:
                hit = False
                break
        br[r_pc + e * p + pp] = hit
        if hit:
            any_pair = True
            br[r_col + en + i] = True
            br[r_col + en + j] = True
    return done, any_pair


@njit(cache=True, nogil=True, inline="always")
def _report(fr, br, ci, rew_out, flags_out):
    """Environment 0's rewards and flags of the rows ``fr``, ``br`` into ``rew_out`` and
    ``flags_out``."""
    (b, n, m, p, f, c_ul, c_uh, c_at, c_bt, c_c, c_eps, c_xl, c_xh, c_goal, c_fac, c_off,
     r_meas, r_rew, r_term, r_trunc) = _offsets(ci)  # fmt: skip
    bn = b * n
    for a in range(n):
        rew_out[a] = fr[r_rew + a]
        flags_out[2 + a] = br[a]
        flags_out[2 + n + a] = br[bn + a]
        flags_out[2 + 2 * n + a] = br[2 * bn + a]
    flags_out[0] = br[r_term]
    flags_out[1] = br[r_trunc]


@njit(cache=True, nogil=True)
def advance(k, u_in, noise, cf, ci, frows, brows, orows, srows, rew_out, flags_out, pf, ps, j):
    """One step of every environment, from row ``j`` of ``pf`` / ``ps`` (the float and step
    rows of the current block, or of the block before when ``k`` starts a new one) into row
    ``k`` of the blocks.

    ``u_in (B, N, 2)`` are the controls; returns ``False`` (writing nothing) when one is NaN or
    infinite. Otherwise, per environment: the clipped controls, the next state ``(A x + B u) +
    c`` with each sum in input order and no fused multiply-add, exactly as
    :meth:`rebar_env.system.MultiAgentSystem.step` computes it, the measurement and
    observations (noise ``(B, M, N, 4)``: the row's uniform draws), the flags, the rewards, the
    step counts and the episode ends. ``rew_out (N,)`` and ``flags_out (2 + 3 N,)`` get
    environment 0's rewards and ``[terminated, truncated, goal_reached (N), collided (N),
    out_of_domain (N)]`` (what the dict API turns into Python values).

    Everything is read and written by flat index into the packed constants and the rows (see
    :func:`float_row_layout`, :func:`bool_row_layout`): views made inside a compiled function
    cost a helper call each, which at two agents was most of the step.
    """
    (b, n, m, p, f, c_ul, c_uh, c_at, c_bt, c_c, c_eps, c_xl, c_xh, c_goal, c_fac, c_off,
     r_meas, r_rew, r_term, r_trunc) = _offsets(ci)  # fmt: skip
    for e in range(b):
        for a in range(n):
            for q in range(2):
                if not np.isfinite(u_in[e, a, q]):
                    return False
    fr, br, orow, sr, fp, sp = frows[k], brows[k], orows[k], srows[k], pf[j], ps[j]
    weight, penalty, cost = cf[CF_PROGRESS], cf[CF_PENALTY], cf[CF_COST]
    max_steps, toc = ci[CI_MAX_STEPS], ci[CI_TOC] != 0
    bn = b * n
    r_x, r_dist, r_u, r_col = 0, 4 * bn, 5 * bn, bn
    for e in range(b):
        en = e * n
        for a in range(n):  # controls and dynamics
            ea = en + a
            for q in range(2):  # max(min(u, u_high), u_low): numpy's ties
                fr[r_u + 2 * ea + q] = _max(
                    _min(u_in[e, a, q], cf[c_uh + 2 * a + q]), cf[c_ul + 2 * a + q]
                )
            u0, u1 = fr[r_u + 2 * ea], fr[r_u + 2 * ea + 1]
            for s in range(4):
                ax = fp[r_x + 4 * ea] * cf[c_at + 16 * a + s]
                for r in range(1, 4):
                    ax += fp[r_x + 4 * ea + r] * cf[c_at + 16 * a + 4 * r + s]
                bu = u0 * cf[c_bt + 8 * a + s]
                bu += u1 * cf[c_bt + 8 * a + 4 + s]
                fr[r_x + 4 * ea + s] = (ax + bu) + cf[c_c + 4 * a + s]
        done, any_pair = _observe(fr, br, orow, e, noise, e, cf, ci)
        for a in range(n):  # rewards, as the numpy code: each term only when its weight is set
            ea = en + a
            rw = fp[r_dist + ea] - fr[r_dist + ea]
            if weight != 1.0:
                rw = rw * weight
            if penalty != 0.0:
                rw = rw - penalty * (1.0 if br[r_col + ea] else 0.0)
            if cost != 0.0:
                u0, u1 = fr[r_u + 2 * ea], fr[r_u + 2 * ea + 1]
                rw = rw - cost * (u0 * u0 + u1 * u1)
            fr[r_rew + ea] = rw
        if toc and any_pair:
            done = True
        sr[e] = st = sp[e] + 1
        br[r_term + e] = done
        br[r_trunc + e] = st >= max_steps and not done
    _report(fr, br, ci, rew_out, flags_out)
    return True


@njit(cache=True, nogil=True)
def restart(k, envs, x0, noise, cf, ci, frows, brows, orows, srows, rew_out, flags_out):
    """New episodes in row ``k`` for the environments ``envs (E,)`` (int64) from true states
    ``x0 (E, N, 4)``, noise ``(E, M, N, 4)`` (the other environments' values must be in row
    ``k`` already): state, measurement, observations, flags; zero controls, rewards, steps and
    episode ends. Fills ``rew_out`` and ``flags_out`` as :func:`advance` does."""
    (b, n, m, p, f, c_ul, c_uh, c_at, c_bt, c_c, c_eps, c_xl, c_xh, c_goal, c_fac, c_off,
     r_meas, r_rew, r_term, r_trunc) = _offsets(ci)  # fmt: skip
    bn = b * n
    r_u = 5 * bn
    fr, br, orow, sr = frows[k], brows[k], orows[k], srows[k]
    for i in range(envs.shape[0]):
        e = envs[i]
        for a in range(n):
            ea = e * n + a
            for q in range(4):
                fr[4 * ea + q] = x0[i, a, q]
            fr[r_u + 2 * ea] = 0.0
            fr[r_u + 2 * ea + 1] = 0.0
            fr[r_rew + ea] = 0.0
        _observe(fr, br, orow, e, noise, i, cf, ci)
        sr[e] = 0
        br[r_term + e] = False
        br[r_trunc + e] = False
    _report(fr, br, ci, rew_out, flags_out)
