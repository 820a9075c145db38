"""Sound output bounds of a ReLU network over many input boxes at once (linear relaxations).

:func:`linear_bounds` is the backward linear bound propagation of CROWN (Zhang et al., 2018):
each unstable neuron ``relu(z)``, ``l < 0 < u``, is enclosed between the lines ``a z`` (``a = 1``
if ``u > -l``, else ``0``) and ``u (z - l) / (u - l)``; every layer's pre-activation bounds are
obtained by propagating its own rows backwards through the relaxations of the layers below down to
the input box. It is much tighter than interval arithmetic
(:func:`shield.verify.bounds.interval_bounds`) where many inputs are wide but carry small weights,
and it runs over a batch of boxes in a few numpy products.

Rounding: every bound is widened by ``1e-9 (1 + m)``, ``m`` being the magnitude of the terms it
sums (the floating-point error of these products, including the rounding of the relaxation lines,
is below ``1e-13 m`` for the networks here), so the bounds hold exactly for the real-valued
network.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from shield.network import ReLUNetwork

__all__ = ["linear_bounds"]

_MARGIN = 1e-9


def _box_extremes(A: NDArray, c: NDArray, lo: NDArray, hi: NDArray, upper: bool):
    """``max`` (``upper``) or ``min`` of ``A x + c`` over the box, per batch row, and magnitude."""
    pos, neg = np.maximum(A, 0.0), np.minimum(A, 0.0)
    if upper:
        val = c + np.einsum("bmn,bn->bm", pos, hi) + np.einsum("bmn,bn->bm", neg, lo)
    else:
        val = c + np.einsum("bmn,bn->bm", pos, lo) + np.einsum("bmn,bn->bm", neg, hi)
    mag = np.abs(c) + np.einsum("bmn,bn->bm", np.abs(A), np.maximum(np.abs(lo), np.abs(hi)))
    return val, mag


def linear_bounds(
    net: ReLUNetwork, lo: NDArray[np.float64], hi: NDArray[np.float64]
) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Pre-activation bounds of every layer of ``net`` for each input box ``[lo[b], hi[b]]``.

    :param net: the network.
    :param lo: ``(B, n)`` lower corners.
    :param hi: ``(B, n)`` upper corners (``>= lo``).
    :return: ``[(l_0, u_0), ..., (l_L, u_L)]``, each ``(B, m_k)``; the last pair bounds the raw
        (unclipped) output.
    """
    lo = np.atleast_2d(np.asarray(lo, dtype=np.float64))
    hi = np.atleast_2d(np.asarray(hi, dtype=np.float64))
    if lo.shape != hi.shape or lo.shape[1] != net.input_dim:
        raise ValueError(
            f"{net.source}: boxes need shape (B, {net.input_dim}), got {lo.shape} and {hi.shape}"
        )
    if np.any(lo > hi):
        raise ValueError(f"{net.source}: a box has lo > hi")
    n_batch = lo.shape[0]
    last = len(net.weights) - 1
    out: list[tuple[NDArray, NDArray]] = []
    relax: list[tuple[NDArray, NDArray, NDArray]] = []  # per hidden layer: up slope, up icpt, lo
    for k in range(last + 1):
        W, b = net.weights[k], net.biases[k]
        A_up = np.broadcast_to(W, (n_batch,) + W.shape).copy()
        A_lo = A_up.copy()
        c_up = np.broadcast_to(b, (n_batch, len(b))).copy()
        c_lo = c_up.copy()
        for q in range(k - 1, -1, -1):
            s_up, i_up, s_lo = relax[q]
            pos, neg = np.maximum(A_up, 0.0), np.minimum(A_up, 0.0)
            c_up = c_up + np.einsum("bmn,bn->bm", pos, i_up)
            A_up = pos * s_up[:, None, :] + neg * s_lo[:, None, :]
            pos, neg = np.maximum(A_lo, 0.0), np.minimum(A_lo, 0.0)
            c_lo = c_lo + np.einsum("bmn,bn->bm", neg, i_up)
            A_lo = pos * s_lo[:, None, :] + neg * s_up[:, None, :]
            c_up = c_up + A_up @ net.biases[q]
            c_lo = c_lo + A_lo @ net.biases[q]
            A_up = A_up @ net.weights[q]
            A_lo = A_lo @ net.weights[q]
        u, mag_u = _box_extremes(A_up, c_up, lo, hi, upper=True)
        low, mag_l = _box_extremes(A_lo, c_lo, lo, hi, upper=False)
        u = u + _MARGIN * (1.0 + mag_u)
        low = low - _MARGIN * (1.0 + mag_l)
        out.append((low, u))
        if k < last:
            unstable = (low < 0.0) & (u > 0.0)
            width = np.where(unstable, u - low, 1.0)
            s_up = np.where(u <= 0.0, 0.0, np.where(low >= 0.0, 1.0, u / width))
            i_up = np.where(unstable, -s_up * low, 0.0)
            s_lo = np.where(u <= 0.0, 0.0, np.where(low >= 0.0, 1.0, (u > -low).astype(float)))
            relax.append((s_up, i_up, s_lo))
    return out
