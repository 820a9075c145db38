"""ReBAR: relative backprojection set over-approximations (RBPOAs) of agent pairs, by MILP.

For agents ``i < j`` and unit directions ``c_k``, the one-step RBPOA is

    { Δ : c_k . Δ >= offset_k for all k },   offset_k = min c_k . (p_j - p_i)

over every true joint state in X whose closed-loop next relative position lies in the collision
set (see :mod:`shield.verify.milp` for the model). The ``tau``-step RBPOAs use the previous step's
RBPOA as the target in place of the collision set (the paper's recursion; step 0's target is the
collision set). A pair is *verified safe* (the paper's Lemma 1) when its one-step RBPOA lies inside
the collision set.

Soundness. Each offset is HiGHS's MIP *dual bound* (never the incumbent), or the bound that two
neighbouring directions' offsets imply (status ``"implied"``, :mod:`shield.verify.search`), lowered
by :func:`shield.certificate.offset_margin`. A solve stopped by the time limit keeps its dual bound
at that moment (sound, looser; status ``"time_limit"``); a dual bound of ``-inf`` is stored as
``None`` (no constraint in that direction: the set is unbounded and the pair is not verified). An
infeasible MILP means the backprojection set is empty (``empty=True``; the offsets then carry no
information: ``None``). Any other HiGHS status raises :class:`VerificationError`.

The other methods' steps (the cell bound, the exact leaves, what ``method="auto"`` runs after its
MILPs give up) are in :mod:`shield.verify.cell_steps`; what a pair returns is in
:mod:`shield.verify.results`.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable, Generator, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rebar_env.system import MultiAgentSystem
from shield.certificate import (
    STATUS_INFEASIBLE,
    STATUS_OPTIMAL,
    STATUS_TIME_LIMIT,
    StepProfile,
    offset_margin,
    step_verified_safe,
)
from shield.errors import InputError, VerificationError
from shield.network import ReLUNetwork
from shield.verify.cell_steps import after_milps, cells_step, leaves_step
from shield.verify.inputs import (
    check_directions,
    check_networks,
    check_time_limit,
    check_whole,
)
from shield.verify.milp import LayerBounds, PairModel
from shield.verify.options import (
    AUTO_GIVE_UP,
    AUTO_MILP_SECONDS,
    CELLS_DEFAULT_SECONDS,
    HIGHS_MIP_OPTIONS,
    LEAVES_DEFAULT_SECONDS,
    METHODS,
    MIP_ABS_GAP,
    MIP_REL_GAP,
)
from shield.verify.pair_bounds import interval_pair_bounds, tighten_bounds
from shield.verify.results import PairResult, StepResult, empty_step
from shield.verify.scheduler import Call, PairJob, drive_here, run_pair_jobs
from shield.verify.search import StepSearch, StepSpec
from shield.verify.uncertainty import Region, full_region
from shield.verify.witnesses import step_witnesses

__all__ = ["VerificationError", "pair_job", "step_bounds", "verify_pair", "verify_system"]


def step_bounds(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    target: tuple[NDArray[np.float64], NDArray[np.float64]],
    region: Region | None,
    next_state_in_domain: bool,
    obbt: bool,
    obbt_rounds: int,
) -> tuple[dict[int, LayerBounds], int, int]:
    """The neuron bounds of one step's model (interval bounds, then ``obbt_rounds`` sweeps of
    bound tightening when ``obbt``): a job of its own (:class:`shield.verify.scheduler.Call`).

    :return: the bounds, the binaries with interval bounds only, and the LPs solved.
    """
    bounds = interval_pair_bounds(system, networks, i, j, region)
    kw = dict(next_state_in_domain=next_state_in_domain)
    n_interval = PairModel(system, networks, i, j, target, bounds, region=region, **kw).n_binaries
    obbt_lps = 0
    if obbt:
        bounds, report = tighten_bounds(
            system, networks, i, j, target, bounds, region=region, rounds=obbt_rounds, **kw
        )
        obbt_lps = report.lps
    return bounds, n_interval, obbt_lps


def _milp_step(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    D: NDArray[np.float64],
    target: tuple[NDArray[np.float64], NDArray[np.float64]],
    *,
    next_state_in_domain: bool,
    time_limit: float | None,
    mip_rel_gap: float,
    mip_abs_gap: float,
    obbt: bool,
    obbt_rounds: int,
    relative_box: bool,
    seeds: int,
    progress: Callable[[int], Any] | None,
    give_up: int | None = None,
) -> Generator[Call | StepSearch, Any, tuple[StepResult, list[int] | None]]:
    """One step by exact MILPs, as jobs (:mod:`shield.verify.scheduler`): the bounds, then the
    directions. Returns the step and, when the search gave up (``give_up`` stopped MILPs in a
    row), the directions it left without a MILP (no bound, status ``time_limit``; ``progress``
    is not called for them: what bounds them next reports them); ``None`` when it did not."""
    options: dict[str, Any] = {
        **HIGHS_MIP_OPTIONS, "mip_rel_gap": mip_rel_gap, "mip_abs_gap": mip_abs_gap,
    }  # fmt: skip
    if time_limit is not None:
        options["time_limit"] = float(time_limit)
    t0 = time.perf_counter()
    region = full_region(system, i, j, target) if relative_box else None
    if relative_box and region is None:
        # no state of X can reach the target (the relative box misses X): empty
        if progress is not None:
            progress(len(D))
        return empty_step(D), False
    bounds, n_interval, obbt_lps = yield Call(step_bounds, (
        system, tuple(networks), i, j, target, region, next_state_in_domain, obbt, obbt_rounds,
    ))  # fmt: skip
    t1 = time.perf_counter()
    spec = StepSpec(system, list(networks), i, j, target, bounds, region, next_state_in_domain,
                    options)  # fmt: skip
    search = StepSearch(spec, D, seeds=seeds, progress=progress, give_up=give_up)
    yield search
    outcomes, n_bin = search.outcomes, search.solver.model.n_binaries
    t2 = time.perf_counter()
    errors = [(k, o) for k, o in outcomes.items() if o.status.startswith("error:")]
    if errors:
        k, o = errors[0]
        raise VerificationError(
            f"pair ({i}, {j}), direction {k} {D[k].tolist()}: HiGHS ended with "
            f"{o.status[6:]!r}; no sound offset"
        )
    infeasible = [k for k, o in outcomes.items() if o.status == STATUS_INFEASIBLE]
    if infeasible and len(infeasible) < len(outcomes):
        raise VerificationError(
            f"pair ({i}, {j}): direction {infeasible[0]} infeasible while others were feasible "
            "(the feasible set does not depend on the direction)"
        )
    empty = bool(infeasible)
    offsets: list[float | None] = []
    status: list[str] = []
    seconds: list[float] = []
    nodes: list[int] = []
    left: list[int] = []
    for k in range(len(D)):
        o = outcomes.get(k)
        if not empty and o is None:  # not attempted (the search gave up): no bound
            offsets.append(None)
            status.append(STATUS_TIME_LIMIT)
            seconds.append(0.0)
            nodes.append(0)
            left.append(k)
            continue
        if empty or o is None:
            offsets.append(None)
            status.append(STATUS_INFEASIBLE)
            seconds.append(0.0 if o is None else o.seconds)
            nodes.append(0 if o is None else o.nodes)
            if o is None and progress is not None:
                progress(1)
            continue
        bound = o.dual_bound
        if o.status == STATUS_OPTIMAL and not np.isfinite(bound):
            raise VerificationError(
                f"pair ({i}, {j}), direction {k}: optimal but the dual bound is {bound}"
            )
        offsets.append(bound - offset_margin(bound) if np.isfinite(bound) else None)
        status.append(o.status)
        seconds.append(o.seconds)
        nodes.append(o.nodes)
    witnesses: list = [None] * len(D)
    if not empty:
        points = [o.solution for o in outcomes.values() if o.solution is not None]
        witnesses = step_witnesses(system, networks, i, j, D, target, bounds, region, points,
                                   next_state_in_domain=next_state_in_domain)  # fmt: skip
    t3 = time.perf_counter()
    profile = StepProfile(
        binaries=n_bin, binaries_interval=n_interval, obbt_lps=obbt_lps, seconds_build=0.0,
        seconds_obbt=t1 - t0, seconds_milp=tuple(seconds), nodes=tuple(nodes),
        seconds_wall_milp=t2 - t1, seconds_witnesses=t3 - t2,
        processes=len({o.pid for o in outcomes.values() if o.pid}),
        sublevel=sum(bool(o.sublevel) for o in outcomes.values()),
    )  # fmt: skip
    step = StepResult(
        directions=D.copy(),
        offsets=offsets,
        empty=empty,
        status=status,
        verified_safe=step_verified_safe(system.collision, D, offsets, empty),
        profile=profile,
        witnesses=witnesses,
    )
    return step, left if search.abandoned else None

def verify_pair(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    directions: ArrayLike,
    steps: int = 1,
    next_state_in_domain: bool = False,
    time_limit: float | None = None,
    progress: Callable[[int], Any] | None = None,
    *,
    mip_rel_gap: float = MIP_REL_GAP,
    mip_abs_gap: float = MIP_ABS_GAP,
    obbt: bool = True,
    obbt_rounds: int = 1,
    relative_box: bool = True,
    workers: int = 1,
    method: str = "milp",
    auto_cells_seconds: float | None = None,
    auto_leaves_seconds: float | None = None,
) -> PairResult:
    """The RBPOAs of the pair ``(i, j)`` for ``steps`` steps (a pure function of its inputs).

    :param system: the system description.
    :param networks: one policy per agent, in agent order (every policy sees the joint state).
    :param i: first agent.
    :param j: second agent (``i < j``); the relative position is ``p_j - p_i``.
    :param directions: ``(K, 2)`` directions (need not be unit length; offsets are in their units).
    :param steps: number of backward steps ``tau >= 1``.
    :param next_state_in_domain: also require the next states of ``i, j`` to lie in X (the paper's
        released code did; off by default, which is the more conservative choice).
    :param time_limit: seconds per MILP (``None``: no limit). A stopped solve keeps a sound bound.
    :param progress: called with ``1`` after every MILP (e.g. ``tqdm.update``).
    :param mip_rel_gap: HiGHS relative gap (the offset is the dual bound whatever the gap).
    :param mip_abs_gap: HiGHS absolute gap.
    :param obbt: tighten the neuron bounds by LPs before the MILPs.
    :param obbt_rounds: sweeps of the bound tightening over the layers.
    :param relative_box: add the valid bound on ``p_j - p_i`` of the states that can reach the
        target at all (:func:`shield.verify.uncertainty.full_region`) to the model and its bounds.
    :param workers: processes for the jobs of the pair (:mod:`shield.verify.scheduler`: bounds
        and the MILPs of every direction); ``1`` (or inside a daemonic process) solves them
        here. Offsets are dual bounds either way.
    :param method: ``"milp"`` (exact MILPs, offsets are MIP dual bounds), ``"auto"`` (exact MILPs
        of at most ``time_limit`` seconds each, default :data:`~shield.verify.options.
        AUTO_MILP_SECONDS`; when :data:`~shield.verify.options.AUTO_GIVE_UP` of them in a row stop
        at their limit, the step's directions without an exact MILP go to the exact leaves, as
        ``"leaves"`` but each part stopping at its first direction that does not close in time,
        and when a direction is still more than 1e-3 from its witness, to the step's cell bound
        too; each direction gets the largest of its sound offsets, its status saying which) or
        ``"cells"``
        (:func:`shield.verify.cells.cell_offsets`: cells of each agent's own state and noise,
        sound but looser, for policies that mostly look at their own agent, such as the
        vector-field ones; ``time_limit`` is then the CPU seconds of the worker per step, default
        ``CELLS_DEFAULT_SECONDS``, and the MILP options are unused) or ``"leaves"`` (the cells'
        grid, then per direction a best-first search over its nodes whose leaves are the pair's
        MILP over one node, :mod:`shield.verify.cell_exact`: the cell bound raised until it is
        within 1e-3 of a witness; ``time_limit`` is the CPU seconds per direction, default
        ``LEAVES_DEFAULT_SECONDS``; offsets are ``"cell_bound"``).
    :param auto_cells_seconds: ``method="auto"``: seconds of a step's cell bound (default: the
        directions times the MILP time limit, at most ``CELLS_DEFAULT_SECONDS``).
    :param auto_leaves_seconds: ``method="auto"``: CPU seconds per direction of the exact leaves
        (default ``LEAVES_DEFAULT_SECONDS``, 120, or with ``time_limit`` given, that many times
        ``time_limit / AUTO_MILP_SECONDS``: four times the MILPs' limit).
    :raises InputError: a bad input (naming the field).
    :raises VerificationError: HiGHS ended a MILP without a sound answer.
    """
    check_networks(system, networks)
    if not (0 <= i < j < system.n_agents):
        raise InputError("agents", f"need 0 <= i < j < {system.n_agents}, got ({i}, {j})")
    D = check_directions(directions)
    if method not in METHODS:
        raise InputError("method", f"expected one of {METHODS}, got {method!r}")
    steps = check_whole("steps", steps)
    time_limit = check_time_limit(time_limit)
    kwargs = dict(
        next_state_in_domain=bool(next_state_in_domain), time_limit=time_limit,
        mip_rel_gap=mip_rel_gap, mip_abs_gap=mip_abs_gap, obbt=obbt, obbt_rounds=obbt_rounds,
        relative_box=relative_box, method=method, seeds=workers,
        auto_cells_seconds=check_time_limit(auto_cells_seconds, "auto_cells_seconds"),
        auto_leaves_seconds=check_time_limit(auto_leaves_seconds, "auto_leaves_seconds"),
    )  # fmt: skip
    job = pair_job(system, networks, i, j, D, steps, progress=progress, **kwargs)
    if workers > 1 and not mp.current_process().daemon:
        out: dict[Any, PairResult] = {}
        run_pair_jobs([((i, j), lambda: job)], workers, out.__setitem__)
        return out[(i, j)]
    return drive_here(job)


def pair_job(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    D: NDArray[np.float64],
    steps: int = 1,
    *,
    next_state_in_domain: bool = False,
    time_limit: float | None = None,
    mip_rel_gap: float = MIP_REL_GAP,
    mip_abs_gap: float = MIP_ABS_GAP,
    obbt: bool = True,
    obbt_rounds: int = 1,
    relative_box: bool = True,
    method: str = "milp",
    seeds: int = 1,
    progress: Callable[[int], Any] | None = None,
    auto_cells_seconds: float | None = None,
    auto_leaves_seconds: float | None = None,
) -> PairJob:
    """:func:`verify_pair` (inputs already checked, same defaults) as a pair job of
    :mod:`shield.verify.scheduler`: its heavy parts are yielded as jobs, to run here
    (:func:`~shield.verify.scheduler.drive_here`) or on worker processes
    (:func:`~shield.verify.scheduler.run_pair_jobs`); returns the :class:`PairResult`.

    :param seeds: directions of each step that start from a sampled member (the MILPs that
        start before any other has finished: the number of workers).
    """
    t0 = time.perf_counter()
    target = (system.collision.H, system.collision.d)
    results: list[StepResult] = []
    for _ in range(steps):
        if results and results[-1].empty:
            # nothing reaches an empty set: the next backprojection set is empty too
            results.append(empty_step(D))
            if progress is not None:
                progress(len(D))
            continue
        if method == "cells":
            seconds = CELLS_DEFAULT_SECONDS if time_limit is None else time_limit
            res = yield Call(cells_step, (system, tuple(networks), i, j, D, target, seconds),
                             progress=progress, ticks=len(D))  # fmt: skip
        elif method == "leaves":
            seconds = LEAVES_DEFAULT_SECONDS if time_limit is None else time_limit
            res = yield from leaves_step(system, networks, i, j, D, target, np.arange(len(D)),
                                         seconds, seeds, progress)  # fmt: skip
        else:
            auto = method == "auto"
            res, left = yield from _milp_step(
                system, networks, i, j, D, target,
                next_state_in_domain=next_state_in_domain,
                time_limit=AUTO_MILP_SECONDS if auto and time_limit is None else time_limit,
                mip_rel_gap=mip_rel_gap, mip_abs_gap=mip_abs_gap, obbt=obbt,
                obbt_rounds=obbt_rounds, relative_box=relative_box, seeds=seeds,
                progress=progress, give_up=AUTO_GIVE_UP if auto else None,
            )  # fmt: skip
            if auto and left is not None:
                res = yield from after_milps(
                    system, networks, i, j, D, target, res, left, time_limit=time_limit,
                    auto_leaves_seconds=auto_leaves_seconds,
                    auto_cells_seconds=auto_cells_seconds, seeds=seeds, progress=progress,
                )  # fmt: skip
        results.append(res)
        keep = [k for k, o in enumerate(res.offsets) if o is not None]
        # next target: {Δ : c_k . Δ >= o_k}  <=>  -c_k . Δ <= -o_k  (unbounded directions dropped)
        target = (-D[keep], -np.array([res.offsets[k] for k in keep], dtype=np.float64))
    return PairResult(
        agents=(int(i), int(j)),
        steps=results,
        seconds=time.perf_counter() - t0,
        verified_safe=results[0].verified_safe,
    )


def verify_system(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    directions: ArrayLike,
    steps: int = 1,
    next_state_in_domain: bool = False,
    time_limit: float | None = None,
    progress: Callable[[int], Any] | None = None,
    *,
    pairs: Sequence[tuple[int, int]] | None = None,
    on_pair: Callable[[PairResult], Any] | None = None,
    **kwargs: Any,
) -> list[PairResult]:
    """:func:`verify_pair` for every pair (``i < j``), one after another, in this process.

    :param pairs: the pairs to verify (default: all, :attr:`MultiAgentSystem.pairs`).
    :param on_pair: called with each finished :class:`PairResult` (e.g. to append it to a
        certificate file as it completes).
    :param kwargs: passed on to :func:`verify_pair`.
    :return: the pair results in order.
    """
    out = []
    for i, j in pairs if pairs is not None else system.pairs:
        res = verify_pair(
            system, networks, i, j, directions, steps, next_state_in_domain, time_limit,
            progress, **kwargs,
        )  # fmt: skip
        out.append(res)
        if on_pair is not None:
            on_pair(res)
    return out
