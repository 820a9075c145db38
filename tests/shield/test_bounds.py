"""Interval bounds and the rigorous LP bound used by OBBT."""

from __future__ import annotations

import numpy as np
import pytest

from shield.highs import new_highs
from shield.network import ReLUNetwork
from shield.verify.bounds import interval_bounds, safe_lp_lower_bound


def _random_net(rng, sizes=(6, 8, 8, 2)) -> ReLUNetwork:
    ws = [rng.normal(size=(o, i)) for i, o in zip(sizes[:-1], sizes[1:], strict=True)]
    bs = [rng.normal(size=o) for o in sizes[1:]]
    return ReLUNetwork(tuple(ws), tuple(bs))


def test_interval_bounds_contain_sampled_activations():
    rng = np.random.default_rng(0)
    net = _random_net(rng)
    lo, hi = -np.ones(6), 2 * np.ones(6)
    bounds = interval_bounds(net.weights, net.biases, lo, hi)
    x = rng.uniform(lo, hi, size=(20000, 6))
    h = x
    for k, (W, b) in enumerate(zip(net.weights, net.biases, strict=True)):
        z = h @ W.T + b
        assert np.all(z >= bounds[k][0]) and np.all(z <= bounds[k][1])
        h = np.maximum(z, 0)


def _csr(A):
    r, c = np.nonzero(A)
    ptr = np.concatenate([[0], np.cumsum(np.bincount(r, minlength=A.shape[0]))])
    return ptr, c, A[r, c]


@pytest.mark.parametrize("seed", range(5))
def test_safe_lp_bound_is_valid_and_tight(seed):
    """On random LPs, the bound from HiGHS's duals is <= the optimum and within 1e-6 of it."""
    import highspy

    rng = np.random.default_rng(seed)
    m, n = 12, 8
    A = rng.normal(size=(m, n)) * (rng.uniform(size=(m, n)) < 0.7)
    x0 = rng.uniform(-1, 1, size=n)
    act = A @ x0
    row_lo = np.where(rng.uniform(size=m) < 0.5, act - 1, -np.inf)
    row_hi = np.where(np.isfinite(row_lo), np.inf, act + 1)
    eq = rng.uniform(size=m) < 0.2
    row_lo[eq], row_hi[eq] = act[eq], act[eq]
    col_lo, col_hi = -2 * np.ones(n), 2 * np.ones(n)
    cost = rng.normal(size=n)
    ptr, idx, val = _csr(A)
    h = new_highs()
    lp = highspy.HighsLp()
    lp.num_col_, lp.num_row_ = n, m
    lp.col_cost_, lp.col_lower_, lp.col_upper_ = cost, col_lo, col_hi
    lp.row_lower_ = np.where(np.isfinite(row_lo), row_lo, -highspy.kHighsInf)
    lp.row_upper_ = np.where(np.isfinite(row_hi), row_hi, highspy.kHighsInf)
    lp.a_matrix_.format_ = highspy.MatrixFormat.kRowwise
    lp.a_matrix_.start_, lp.a_matrix_.index_, lp.a_matrix_.value_ = ptr, idx, val
    h.passModel(lp)
    h.run()
    assert h.getModelStatus() == highspy.HighsModelStatus.kOptimal
    opt = h.getInfo().objective_function_value
    duals = np.asarray(h.getSolution().row_dual)
    bound = max(
        safe_lp_lower_bound(cost, ptr, idx, val, row_lo, row_hi, col_lo, col_hi, s * duals)
        for s in (1.0, -1.0)
    )
    assert bound <= opt + 1e-12
    assert bound >= opt - 1e-6
    # any multiplier gives a valid (possibly weak) bound
    junk = rng.normal(size=m)
    assert safe_lp_lower_bound(cost, ptr, idx, val, row_lo, row_hi, col_lo, col_hi, junk) <= opt
