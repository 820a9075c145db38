"""The uncertainty model of the verifier: what a policy can see, and which states can matter.

* **Measurement noise.** The environment measures ``v = clip(s + e, X)`` with ``|e| <= eps``
  componentwise (symmetric: the paper's released code bounded the noise to ``[0, eps]``, which is
  unsound) and hands the policies ``float32(v)``, up to ``2^-24 |v|`` away. The verifier's policy
  input ``y`` therefore satisfies ``|y - s| <= r`` with the widened radius
  ``r = eps + 2^-23 max(|x_low|, |x_high|) + 2^-126`` (:func:`noise_radius`, also for
  components with ``eps = 0``), and ``y`` lies in X (rounding to nearest is monotone and the
  bounds of X are float32 numbers; where one is not, that side is widened by the slack too,
  :func:`measurement_domain`). :func:`noise_bounds` gives the box ``[-r, r]`` of ``y - s`` that
  the pair MILP encodes.
* **Regions.** A :class:`Region` is a box of true joint states and of relative positions;
  :func:`full_region` is X with the relative box of the states that can reach the target at all
  (a valid constraint that removes no feasible state).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rebar_env.geometry import Polygon
from rebar_env.system import MultiAgentSystem
from shield.verify.bounds import affine_bounds, widen

__all__ = [
    "FLOAT32_REL_SLACK",
    "Region",
    "full_region",
    "measurement_box",
    "measurement_domain",
    "noise_bounds",
    "noise_radius",
]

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


def noise_bounds(system: MultiAgentSystem) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The box ``[lo, hi]`` of ``y - s`` (policy input minus true state) the pair model encodes:
    ``[-r, r]`` with ``r`` = :func:`noise_radius` (symmetric)."""
    r = noise_radius(system)
    return -r, r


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
