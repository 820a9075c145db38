"""Pre-activation bounds of a pair's two policies: interval arithmetic, then LP tightening.

:func:`interval_pair_bounds` propagates the box of policy inputs (:func:`shield.verify.
uncertainty.measurement_box`) through both networks; :func:`tighten_bounds` is the
optimisation-based bound tightening (OBBT) over the LP relaxation of the pair model itself
(:class:`shield.verify.milp.PairModel`, target included). Each tightened bound is a rigorous
weak-duality bound (:func:`shield.verify.bounds.safe_lp_lower_bound`) widened by
``1e-6 (1 + |b|)``, so it holds even when an LP is solved inexactly.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import highspy
import numpy as np
from numpy.typing import NDArray

from rebar_env.system import MultiAgentSystem
from shield.highs import new_highs
from shield.network import ReLUNetwork
from shield.verify.bounds import (
    BOUND_ABS_TOL,
    BOUND_REL_TOL,
    affine_bounds,
    interval_bounds,
    widen,
)
from shield.verify.inputs import check_pair_networks
from shield.verify.milp import LayerBounds, PairModel
from shield.verify.uncertainty import Region, measurement_box

__all__ = ["TighteningReport", "interval_pair_bounds", "tighten_bounds"]


def interval_pair_bounds(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    region: Region | None = None,
) -> dict[int, LayerBounds]:
    """Interval-arithmetic pre-activation bounds of the policies of ``i`` and ``j`` over the
    policy inputs of ``region`` (:func:`measurement_box`; default: all of X)."""
    check_pair_networks(system, networks, (i, j))
    lo, hi = measurement_box(system, region)
    return {
        a: interval_bounds(networks[a].weights, networks[a].biases, lo, hi) for a in (i, j)
    }


@dataclass
class TighteningReport:
    """What OBBT did: LPs solved, seconds, binaries before and after, whether it proved empty."""

    lps: int = 0
    seconds: float = 0.0
    binaries_before: int = 0
    binaries_after: int = 0
    infeasible: bool = False


def _propagate(net: ReLUNetwork, bounds: LayerBounds, start: int) -> LayerBounds:
    """Re-run interval arithmetic from layer ``start`` on, intersecting with the known bounds."""
    out = list(bounds)
    for k in range(start, len(net.weights)):
        plo, phi = out[k - 1]
        lo, hi = affine_bounds(
            net.weights[k], net.biases[k], np.maximum(plo, 0.0), np.maximum(phi, 0.0)
        )
        out[k] = (np.maximum(lo, out[k][0]), np.minimum(hi, out[k][1]))
    return out


def tighten_bounds(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    target: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
    bounds: dict[int, LayerBounds] | None = None,
    *,
    next_state_in_domain: bool = False,
    region: Region | None = None,
    rounds: int = 1,
    cutoff: tuple[NDArray[np.float64], float] | None = None,
    layers: Sequence[int] | None = None,
    adjust: Callable[[PairModel], None] | None = None,
) -> tuple[dict[int, LayerBounds], TighteningReport]:
    """Optimisation-based bound tightening over the LP relaxation of the whole pair model.

    Layer by layer (both policies at the same depth together, the raw outputs last), every
    pre-activation is minimised and maximised over the LP relaxation of :class:`PairModel` built
    with the current bounds (earlier layers already tightened, the target included). Each new
    bound is the rigorous weak-duality bound of :func:`shield.verify.bounds.safe_lp_lower_bound`
    evaluated at HiGHS's duals (both sign conventions tried; any multiplier gives a valid bound),
    widened by ``BOUND_ABS_TOL + BOUND_REL_TOL * |b|``, and only ever replaces a looser bound.
    Neurons that are always inactive are skipped (they feed nothing forward). ``rounds > 1`` repeats
    the sweep: the later layers' tighter bounds tighten the relaxation the earlier layers are
    bounded over.

    :param region: restrict the model to a cell (:class:`Region`); ``bounds`` must hold there.
    :param rounds: number of sweeps over the layers.
    :param cutoff: ``(c, v)``: tighten over the sublevel set ``c . (p_j - p_i) <= v`` only
        (:class:`PairModel`'s ``cutoff``); the bounds then hold there, not over the whole set.
    :param layers: the layers to tighten (``None``: all; the raw outputs are the last layer).
    :param adjust: called on each LP model before it is solved, to restrict it further (the
        measured boxes of a cell search's node, :meth:`shield.verify.cell_leaves.LeafLPs.
        node_model`); ``bounds`` must hold there, and the tightened bounds then hold there only.
    :return: the tightened bounds and a :class:`TighteningReport`. ``report.infeasible`` means the
        LP relaxation is infeasible (the MILP will be too); the bounds are then left as they were.
    """
    t0 = time.perf_counter()
    if bounds is None:
        bounds = interval_pair_bounds(system, networks, i, j, region)
    bounds = {a: list(v) for a, v in bounds.items()}
    report = TighteningReport()
    kwargs = dict(next_state_in_domain=next_state_in_domain, region=region, cutoff=cutoff)
    depth = max(len(networks[a].weights) for a in (i, j))
    h = new_highs()
    sweep = range(depth) if layers is None else sorted({int(k) for k in layers} & set(range(depth)))
    report.binaries_before = -1
    for k in [k for _ in range(max(1, int(rounds))) for k in sweep]:
        model = PairModel(system, networks, i, j, target, bounds, relax=True, **kwargs)
        if adjust is not None:
            adjust(model)
        if report.binaries_before < 0:  # the model of the bounds given (relax keeps the count)
            report.binaries_before = model.n_binaries
        model.attach(h)
        cost = np.zeros(model.n_col)
        for agent in (i, j):
            net_cols = model.nets[agent]
            if k >= len(networks[agent].weights):
                continue
            cols = net_cols.z[k] if k < len(net_cols.z) else net_cols.v
            lo, hi = bounds[agent][k]
            lo, hi = lo.copy(), hi.copy()
            hidden = k < len(networks[agent].weights) - 1
            for n_idx, col in enumerate(cols):
                if hidden and hi[n_idx] <= 0.0:
                    continue  # always inactive: its bounds matter to nothing
                for sense in (1.0, -1.0):
                    h.changeColsCost(1, np.array([col], dtype=np.int32), np.array([sense]))
                    h.run()
                    report.lps += 1
                    status = h.getModelStatus()
                    if status == highspy.HighsModelStatus.kInfeasible:
                        report.infeasible = True
                        report.seconds = time.perf_counter() - t0
                        report.binaries_after = report.binaries_before
                        h.changeColsCost(1, np.array([col], dtype=np.int32), np.array([0.0]))
                        return bounds, report
                    if status != highspy.HighsModelStatus.kOptimal:
                        h.changeColsCost(1, np.array([col], dtype=np.int32), np.array([0.0]))
                        continue  # keep the old (valid) bound
                    cost[:] = 0.0
                    cost[col] = sense
                    bound = model.lp_bound(cost, h.getSolution().row_dual)
                    h.changeColsCost(1, np.array([col], dtype=np.int32), np.array([0.0]))
                    if not np.isfinite(bound):
                        continue
                    if sense > 0:
                        new = widen(bound, bound, BOUND_ABS_TOL, BOUND_REL_TOL)[0]
                        lo[n_idx] = max(lo[n_idx], float(new))
                    else:
                        new = widen(-bound, -bound, BOUND_ABS_TOL, BOUND_REL_TOL)[1]
                        hi[n_idx] = min(hi[n_idx], float(new))
            hi = np.maximum(hi, lo)  # guard against crossing by tolerance
            bounds[agent][k] = (lo, hi)
            if k + 1 < len(networks[agent].weights):
                bounds[agent] = _propagate(networks[agent], bounds[agent], k + 1)
    report.binaries_after = PairModel(system, networks, i, j, target, bounds, **kwargs).n_binaries
    if report.binaries_before < 0:  # nothing to tighten
        report.binaries_before = report.binaries_after
    report.seconds = time.perf_counter() - t0
    return bounds, report
