"""The cell verifier's steps as jobs of :mod:`shield.verify.scheduler`: the cell bound
(:func:`cells_step`, ``method="cells"``), the exact leaves in one contiguous part of the
directions per worker (:func:`leaves_step`, ``method="leaves"``), and what ``method="auto"`` runs
after its MILPs gave up (:func:`after_milps`). :mod:`shield.verify.rebar` drives them."""

from __future__ import annotations

import os
from collections.abc import Callable, Generator, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rebar_env.system import MultiAgentSystem
from shield.certificate import (
    STATUS_CELL_BOUND,
    STATUS_TIME_LIMIT,
    StepProfile,
    offset_margin,
    step_verified_safe,
)
from shield.errors import VerificationError
from shield.network import ReLUNetwork
from shield.verify.cell_leaves import target_box
from shield.verify.cells import cell_offsets
from shield.verify.options import (
    AUTO_MILP_SECONDS,
    CELLS_DEFAULT_SECONDS,
    LEAVES_DEFAULT_SECONDS,
    LEAVES_GAP,
    LEAVES_GRID_SPANS,
)
from shield.verify.results import StepResult, empty_step
from shield.verify.scheduler import Call, Calls
from shield.verify.witnesses import member_witness

__all__ = [
    "after_milps", "cells_step", "closed_to_gap", "larger_bounds", "leaves_grid_width",
    "leaves_part", "leaves_step",
]


def cells_step(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    D: NDArray[np.float64],
    target: tuple[NDArray[np.float64], NDArray[np.float64]],
    seconds: float,
    exact: bool = False,
    give_up: bool = False,
    progress: Callable[[int], Any] | None = None,
) -> StepResult:
    """One step by the cell verifier (:func:`shield.verify.cells.cell_offsets`), with its
    witnesses: a job of its own (:class:`shield.verify.scheduler.Call`); ``progress`` as in
    :func:`~shield.verify.cells.cell_offsets`. ``exact`` (``method="leaves"``): the grid only,
    then ``seconds`` per direction of the search with exact leaves
    (:mod:`shield.verify.cell_exact`; ``give_up``: it stops at the first direction that does not
    close in time); else ``seconds`` of refinement."""
    if exact:
        res = cell_offsets(system, networks, i, j, D, target, max_rounds=0, exact_seconds=seconds,
                           exact_give_up=give_up, progress=progress,
                           initial_width=leaves_grid_width(target))  # fmt: skip
    else:
        res = cell_offsets(system, networks, i, j, D, target, time_limit=seconds,
                           progress=progress)  # fmt: skip
    K = len(D)
    timing = dict(seconds_milp=(res.seconds / K,) * K, seconds_wall_milp=res.seconds)
    if res.empty:
        return empty_step(D, nodes=(0,) * K, **timing)
    offsets: list[float | None] = [float(b - offset_margin(b)) for b in res.offsets]
    members = tuple(float(v) if np.isfinite(v) else None for v in res.members_min)
    witnesses = [
        None if m is None else member_witness(system, networks, i, j, D[k], m[0], m[1], target)
        for k, m in enumerate(res.members or (None,) * K)
    ]
    return StepResult(
        directions=D.copy(), offsets=offsets, empty=False, status=[STATUS_CELL_BOUND] * K,
        verified_safe=step_verified_safe(system.collision, D, offsets, False),
        profile=StepProfile(nodes=(res.pairs,) * K, members_min=members, **timing),
        witnesses=witnesses,
    )  # fmt: skip


def leaves_grid_width(target: tuple[NDArray[np.float64], NDArray[np.float64]]) -> float:
    """The side of ``method="leaves"``'s first grid for ``target`` ``(H, d)``:
    :data:`~shield.verify.options.LEAVES_GRID_SPANS` times the target box's shorter side."""
    lo, hi = target_box(np.asarray(target[0], float), np.asarray(target[1], float))
    return max(1e-3, LEAVES_GRID_SPANS * float(np.min(hi - lo)))


def leaves_part(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    D: NDArray[np.float64],
    target: tuple[NDArray[np.float64], NDArray[np.float64]],
    seconds: float,
    give_up: bool = False,
    progress: Callable[[int], Any] | None = None,
) -> tuple[int, StepResult]:
    """``method="leaves"`` (and ``"auto"`` after its MILPs gave up, with ``give_up``):
    :func:`cells_step` with ``exact=True`` over one part ``D`` of a step's directions, with the id
    of the process that ran it."""
    step = cells_step(system, networks, i, j, D, target, seconds, True, give_up, progress)
    return os.getpid(), step


def _joined_parts(
    system: MultiAgentSystem, i: int, j: int, D: NDArray[np.float64],
    done: list[tuple[int, StepResult]],
) -> StepResult:  # fmt: skip
    """``method="leaves"``: the step of the directions ``D`` from its parts' steps (contiguous
    runs of ``D``, in order, each with the process that solved its node MILPs)."""
    parts = [p for _, p in done]
    if all(p.empty for p in parts):
        return empty_step(D, nodes=(0,) * len(D))
    if any(p.empty for p in parts):
        raise VerificationError(
            f"pair ({i}, {j}): one part of the directions found the set empty while another "
            "found a member; no sound result"
        )
    offsets = [o for p in parts for o in p.offsets]
    prof = [p.profile for p in parts]
    profile = StepProfile(
        seconds_milp=tuple(t for p in prof for t in p.seconds_milp),
        nodes=tuple(n for p in prof for n in p.nodes),
        seconds_wall_milp=max(p.seconds_wall_milp for p in prof),
        members_min=tuple(m for p in prof for m in (p.members_min or ())),
        processes=len({pid for pid, _ in done}),
    )  # fmt: skip
    return StepResult(
        directions=D.copy(), offsets=offsets, empty=False,
        status=[st for p in parts for st in p.status],
        verified_safe=step_verified_safe(system.collision, D, offsets, False), profile=profile,
        witnesses=[w for p in parts for w in p.witnesses],
    )  # fmt: skip


def leaves_step(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    D: NDArray[np.float64],
    target: tuple[NDArray[np.float64], NDArray[np.float64]],
    todo: NDArray[np.int64],
    seconds: float,
    seeds: int,
    progress: Callable[[int], Any] | None,
    ticked_here: set[int] | None = None,
) -> Generator[Calls, Any, StepResult]:
    """The exact leaves over the directions ``todo`` of ``D`` (``seconds`` per direction), in
    contiguous parts, one per worker (each part's search is its own), as a step of all of ``D``
    (no offset outside ``todo``).

    :param ticked_here: ``method="auto"``: it gives up at a part's first direction that does not
        close in time, and reports to ``progress`` only the directions of this set (those the
        MILPs left); ``None`` (``method="leaves"``): it runs every direction and reports all.
    """
    parts = np.array_split(todo, max(1, min(int(seeds), len(todo))))
    auto = ticked_here is not None
    calls = tuple(
        Call(leaves_part, (system, tuple(networks), i, j, D[ks], target, seconds, auto),
             progress=progress,
             ticks=sum(int(k) in ticked_here for k in ks) if auto else len(ks))
        for ks in parts
    )  # fmt: skip
    sub = _joined_parts(system, i, j, D[todo], (yield Calls(calls)))
    K = len(D)
    if len(todo) == K:
        return sub
    if sub.empty:  # no state reaches the target: empty in every direction
        return empty_step(D, nodes=(0,) * K)
    offsets: list[float | None] = [None] * K
    status, witnesses = [STATUS_TIME_LIMIT] * K, [None] * K
    for n, k in enumerate(todo):
        offsets[k], status[k], witnesses[k] = sub.offsets[n], sub.status[n], sub.witnesses[n]
    return StepResult(
        directions=D.copy(), offsets=offsets, empty=sub.empty, status=status,
        verified_safe=False, profile=sub.profile, witnesses=witnesses,
    )  # fmt: skip


def closed_to_gap(step: StepResult, todo: NDArray[np.int64]) -> bool:
    """Every direction of ``todo`` has an offset within the leaves' gap (1e-3) of its witness
    (what the leaves close a direction to)."""
    if step.empty:
        return True
    offsets, witnesses = step.offsets, step.witnesses
    return all(offsets[k] is not None and witnesses[k] is not None
               and witnesses[k].value - offsets[k] <= LEAVES_GAP for k in todo)  # fmt: skip


def larger_bounds(
    system: MultiAgentSystem, i: int, j: int, milp: StepResult, cells: StepResult
) -> StepResult:
    """``method="auto"``: per direction, the larger of two sound offsets (a MILP's, optimal or
    stopped by its time limit, and the cell bound) with its status, and the better witness (the
    smaller ``c . Δ``: both are checked true members)."""
    if cells.empty:
        if any(w is not None for w in milp.witnesses):
            raise VerificationError(
                f"pair ({i}, {j}): the cell verifier found the set empty while the MILPs found a "
                "member; no sound result"
            )
        return cells
    offsets, status, witnesses, members = [], [], [], []
    for k in range(len(milp.offsets)):
        m, c = milp.offsets[k], cells.offsets[k]
        use_cell = c is not None and (m is None or c > m)
        offsets.append(c if use_cell else m)
        status.append(STATUS_CELL_BOUND if use_cell else milp.status[k])
        pair = [w for w in (milp.witnesses[k], cells.witnesses[k]) if w is not None]
        best = min(pair, key=lambda w: w.value) if pair else None
        witnesses.append(best)
        members.append(None if best is None else best.value)
    prof = milp.profile
    profile = StepProfile(**{**prof.__dict__, "members_min": tuple(members),
                             "seconds_wall_milp": prof.seconds_wall_milp
                             + cells.profile.seconds_wall_milp})  # fmt: skip
    return StepResult(
        directions=milp.directions, offsets=offsets, empty=False, status=status,
        verified_safe=step_verified_safe(system.collision, milp.directions, offsets, False),
        profile=profile, witnesses=witnesses,
    )  # fmt: skip


def after_milps(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    D: NDArray[np.float64],
    target: tuple[NDArray[np.float64], NDArray[np.float64]],
    milp: StepResult,
    left: list[int],
    *,
    time_limit: float | None,
    auto_leaves_seconds: float | None,
    auto_cells_seconds: float | None,
    seeds: int,
    progress: Callable[[int], Any] | None,
) -> Generator[Call | Calls, Any, StepResult]:
    """``method="auto"`` after its MILPs gave up (``left``: the directions they left without a
    MILP): the exact leaves on every direction without an exact MILP, each part stopping at its
    first direction that does not close in time, then, where a direction is still more than the
    gap from its witness, the step's cell bound too; each direction keeps the largest of its
    sound offsets (:func:`larger_bounds`). Seconds as in
    :func:`shield.verify.rebar.verify_pair`."""
    res = milp
    todo = np.array([k for k, st in enumerate(res.status) if st == STATUS_TIME_LIMIT])
    if len(todo):
        seconds = auto_leaves_seconds
        if seconds is None:  # as many times the MILPs' limit as the defaults are
            seconds = LEAVES_DEFAULT_SECONDS if time_limit is None else \
                time_limit * LEAVES_DEFAULT_SECONDS / AUTO_MILP_SECONDS  # fmt: skip
        leaves = yield from leaves_step(system, networks, i, j, D, target, todo, seconds, seeds,
                                        progress, set(left))  # fmt: skip
        res = larger_bounds(system, i, j, res, leaves)
    if not closed_to_gap(res, todo):  # the cell bound too, where it is larger
        seconds = auto_cells_seconds
        if seconds is None:  # at most what the step's MILPs could have taken
            milp_seconds = AUTO_MILP_SECONDS if time_limit is None else time_limit
            seconds = min(CELLS_DEFAULT_SECONDS, len(D) * milp_seconds)
        cells = yield Call(cells_step, (system, tuple(networks), i, j, D, target, seconds))
        res = larger_bounds(system, i, j, res, cells)
    return res
