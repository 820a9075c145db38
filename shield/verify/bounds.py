"""Sound bounds on the neurons of a ReLU policy: interval arithmetic and LP-based tightening.

Two tools feed the MILP encoding (:mod:`shield.verify.milp`) with per-neuron pre-activation bounds
``l <= z <= u``:

* :func:`interval_bounds` propagates a box of inputs through ``z = W x + b`` and ``relu`` layer by
  layer (exact interval arithmetic of an affine map, widened by :func:`widen` to cover rounding);
* :func:`safe_lp_lower_bound` turns *any* vector of row multipliers of an LP into a rigorous lower
  bound on the LP's optimum (weak duality evaluated with interval reasoning, Neumaier & Shcherbina
  2004). The optimisation-based bound tightening (OBBT) in :mod:`shield.verify.pair_bounds` feeds it
  the duals HiGHS returns, so a tightened bound never relies on the LP having been solved exactly: a
  wrong or inaccurate dual only makes the bound looser, never unsound.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "affine_bounds",
    "interval_bounds",
    "safe_lp_lower_bound",
    "widen",
    "BOUND_ABS_TOL",
    "BOUND_REL_TOL",
]

BOUND_ABS_TOL = 1e-6
"""Absolute widening of every bound produced by an LP (covers the LP's feasibility tolerances)."""
BOUND_REL_TOL = 1e-6
"""Relative widening of every bound produced by an LP."""


def widen(
    lo: ArrayLike, hi: ArrayLike, abs_tol: float = 1e-9, rel_tol: float = 1e-9
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return ``[lo - t, hi + t]`` with ``t = abs_tol + rel_tol * |bound|`` (per bound).

    :param lo: lower bounds.
    :param hi: upper bounds.
    :param abs_tol: absolute widening.
    :param rel_tol: relative widening.
    """
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    return lo - (abs_tol + rel_tol * np.abs(lo)), hi + (abs_tol + rel_tol * np.abs(hi))


def affine_bounds(
    W: NDArray[np.float64],
    b: NDArray[np.float64],
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Exact interval image of the box ``[lo, hi]`` under ``x -> W x + b`` (then widened by 1e-9).

    :param W: ``(m, n)`` matrix.
    :param b: ``(m,)`` offset.
    :param lo: ``(n,)`` lower corner.
    :param hi: ``(n,)`` upper corner.
    """
    Wp = np.maximum(W, 0.0)
    Wn = np.minimum(W, 0.0)
    return widen(Wp @ lo + Wn @ hi + b, Wp @ hi + Wn @ lo + b)


def interval_bounds(
    weights: tuple[NDArray[np.float64], ...] | list[NDArray[np.float64]],
    biases: tuple[NDArray[np.float64], ...] | list[NDArray[np.float64]],
    lo: ArrayLike,
    hi: ArrayLike,
) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Pre-activation bounds of every layer of a ReLU network for inputs in ``[lo, hi]``.

    :param weights: ``W_0 ... W_L``.
    :param biases: ``b_0 ... b_L``.
    :param lo: lower corner of the input box.
    :param hi: upper corner of the input box.
    :return: ``[(l_0, u_0), ..., (l_L, u_L)]``; the last pair bounds the (unclipped) output.
    """
    x_lo = np.asarray(lo, dtype=np.float64)
    x_hi = np.asarray(hi, dtype=np.float64)
    out = []
    last = len(weights) - 1
    for k, (W, b) in enumerate(zip(weights, biases, strict=True)):
        z_lo, z_hi = affine_bounds(W, b, x_lo, x_hi)
        out.append((z_lo, z_hi))
        if k < last:
            x_lo, x_hi = np.maximum(z_lo, 0.0), np.maximum(z_hi, 0.0)
    return out


def safe_lp_lower_bound(
    cost: NDArray[np.float64],
    rows_ptr: NDArray[np.int64],
    rows_idx: NDArray[np.int64],
    rows_val: NDArray[np.float64],
    row_lo: NDArray[np.float64],
    row_hi: NDArray[np.float64],
    col_lo: NDArray[np.float64],
    col_hi: NDArray[np.float64],
    multipliers: NDArray[np.float64],
) -> float:
    """A rigorous lower bound on ``min cost . x`` s.t. ``row_lo <= A x <= row_hi``, ``x`` in a box.

    For any multipliers ``lam``, ``cost . x = lam . (A x) + (cost - A^T lam) . x``, and each term is
    bounded below over the box of row activities and the box of columns. A multiplier whose needed
    side of the row is infinite is set to zero first (still a valid choice). All columns must be
    bounded; an unbounded column with a non-zero reduced cost gives ``-inf`` (valid, useless).
    The result is lowered by ``1e-12`` times the sum of the magnitudes of its terms to cover the
    floating-point rounding of this very computation.

    :param cost: ``(n,)`` objective.
    :param rows_ptr: CSR row pointers of ``A`` (``(m + 1,)``).
    :param rows_idx: CSR column indices.
    :param rows_val: CSR values.
    :param row_lo: ``(m,)`` row lower bounds (``-inf`` allowed).
    :param row_hi: ``(m,)`` row upper bounds (``+inf`` allowed).
    :param col_lo: ``(n,)`` column lower bounds.
    :param col_hi: ``(n,)`` column upper bounds.
    :param multipliers: ``(m,)`` any row multipliers (e.g. the LP's duals).
    """
    lam = np.asarray(multipliers, dtype=np.float64).copy()
    lam[~np.isfinite(lam)] = 0.0
    lam[(lam > 0) & ~np.isfinite(row_lo)] = 0.0
    lam[(lam < 0) & ~np.isfinite(row_hi)] = 0.0
    row_term = np.where(lam > 0, lam * np.where(np.isfinite(row_lo), row_lo, 0.0), 0.0)
    row_term += np.where(lam < 0, lam * np.where(np.isfinite(row_hi), row_hi, 0.0), 0.0)
    # reduced costs r = cost - A^T lam, computed from the CSR arrays without a Python loop
    counts = np.diff(rows_ptr)
    row_of = np.repeat(np.arange(len(counts)), counts)
    reduced = np.asarray(cost, dtype=np.float64).copy()
    np.subtract.at(reduced, rows_idx, rows_val * lam[row_of])
    col_term = np.where(reduced > 0, reduced * col_lo, 0.0) + np.where(
        reduced < 0, reduced * col_hi, 0.0
    )
    unbounded = ((reduced > 0) & ~np.isfinite(col_lo)) | ((reduced < 0) & ~np.isfinite(col_hi))
    if np.any(unbounded):
        return -np.inf
    total = float(np.sum(row_term) + np.sum(col_term))
    scale = float(np.sum(np.abs(row_term)) + np.sum(np.abs(col_term)))
    return total - 1e-12 * (1.0 + scale)
