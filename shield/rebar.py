"""ReBAR: relative backprojection set over-approximations (RBPOAs) of agent pairs, by MILP.

For agents ``i < j`` and unit directions ``c_k``, the one-step RBPOA is

    { Δ : c_k . Δ >= offset_k for all k },   offset_k = min c_k . (p_j - p_i)

over every true joint state in X whose closed-loop next relative position lies in the collision
set (see :mod:`shield.milp` for the model). The ``tau``-step RBPOAs use the previous step's RBPOA
as the target in place of the collision set (the paper's recursion; step 0's target is the
collision set). A pair is *verified safe* (the paper's Lemma 1) when its one-step RBPOA lies inside
the collision set.

Soundness. Each offset is HiGHS's MIP *dual bound* (never the incumbent), or the bound that two
neighbouring directions' offsets imply (status ``"implied"``, :mod:`shield.search`), lowered by
:func:`offset_margin`. A solve stopped by the time limit keeps its dual bound at that moment (sound,
looser; status ``"time_limit"``); a dual bound of ``-inf`` is stored as ``None`` (no constraint in
that direction: the set is unbounded and the pair is not verified). An infeasible MILP means the
backprojection set is empty (``empty=True``; the offsets then carry no information: ``None``).
Any other HiGHS status raises :class:`VerificationError`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rebar_env.geometry import Polygon
from rebar_env.system import MultiAgentSystem
from shield.bounds import offset_margin
from shield.cells import cell_offsets
from shield.milp import (
    PairModel,
    check_pair_networks,
    full_region,
    interval_pair_bounds,
    tighten_bounds,
)
from shield.network import ReLUNetwork
from shield.search import solve_directions

__all__ = [
    "PairResult",
    "StepResult",
    "VerificationError",
    "offset_margin",
    "polygon_from_offsets",
    "step_verified_safe",
    "verify_pair",
    "verify_system",
]

MIP_REL_GAP = 1e-6
MIP_ABS_GAP = 1e-7
HIGHS_MIP_OPTIONS: dict[str, Any] = {
    "mip_heuristic_run_rins": False,
    "mip_heuristic_run_rens": False,
    "mip_allow_cut_separation_at_nodes": False,
    "mip_pool_soft_limit": 3,
    "mip_allow_restart": False,
}
"""HiGHS options of every direction's MILP, chosen by measurement (``benchmarks/bench_verify.py``
and, side by side in one run, ``benchmarks/bench_highs_options.py``).

The RINS and RENS heuristics solve sub-MIPs at the root; on the reference pairs they take about
half of the time and find nothing the shared pool of incumbents (``Highs.setSolution``) does not
already give: without them the single-integrator pair takes 36 s instead of 68 s in one process,
the double-integrator pair 27-31 s instead of 62 s, with the same offsets. Cut separation below
the root costs more than the nodes it saves on the single-integrator pair (27 s instead of 37 s
without it; the double-integrator pair is unchanged). At the root, HiGHS's separators (mostly
the path-aggregation c-MIR cuts) took about 40% of the double-integrator time without moving the
root bound; a cut pool of at most 3 cuts and no restarts (a restart repeats the root) cut the
reference pairs on 2 workers from 19.1 s to 16.5 s and from 13.4 s to 8.4 s (medians of two
interleaved repeats). None of this changes what is proved: heuristics only look for feasible
points and cuts only tighten relaxations, so the offset is still HiGHS's dual bound. Measured and
kept at their defaults: the feasibility-jump and root reduced-cost heuristics, the heuristic
effort, strong branching reliability (``mip_pscost_minreliable`` 0, 1 and 16 are slower; 2, 4
and 12 within noise), symmetry detection, presolve, the LP age limit and the dual simplex edge
weights.
"""
STATUS_OPTIMAL = "optimal"
STATUS_TIME_LIMIT = "time_limit"
STATUS_INFEASIBLE = "infeasible"
STATUS_CELL_BOUND = "cell_bound"
STATUS_IMPLIED = "implied"
STATUSES = (STATUS_OPTIMAL, STATUS_TIME_LIMIT, STATUS_INFEASIBLE, STATUS_CELL_BOUND, STATUS_IMPLIED)
METHODS = ("milp", "cells")
CELLS_DEFAULT_SECONDS = 60.0
"""Seconds per step of ``method="cells"`` when no ``time_limit`` is given."""


class VerificationError(RuntimeError):
    """HiGHS ended a MILP in a state that gives no sound answer (error, unknown, unbounded...)."""


def polygon_from_offsets(directions: ArrayLike, offsets: Sequence[float | None]) -> Polygon | None:
    """The polygon ``{Δ : c_k . Δ >= offset_k}``, or ``None`` if it is unbounded or degenerate.

    :param directions: ``(K, 2)`` directions.
    :param offsets: ``K`` offsets; ``None`` is no constraint in that direction.
    """
    C = np.asarray(directions, dtype=np.float64)
    keep = np.array([o is not None for o in offsets], dtype=bool)
    if keep.sum() < 3:
        return None
    o = np.array([o for o in offsets if o is not None], dtype=np.float64)
    try:
        return Polygon(-C[keep], -o)
    except ValueError:
        return None


def step_verified_safe(
    collision: Polygon, directions: ArrayLike, offsets: Sequence[float | None], empty: bool
) -> bool:
    """Whether an RBPOA lies inside the collision set (exact polygon containment).

    An empty backprojection set is trivially safe; an unbounded (or degenerate) one is not.
    """
    if empty:
        return True
    poly = polygon_from_offsets(directions, offsets)
    return poly is not None and collision.contains_polygon(poly)


@dataclass
class StepResult:
    """The RBPOA of one step (step 0 = one-step backprojection of the collision set).

    :param directions: ``(K, 2)`` directions ``c_k``.
    :param offsets: ``K`` sound offsets, ``None`` where there is no bound (or when ``empty``).
    :param empty: the backprojection set is empty (every MILP infeasible).
    :param status: per direction: ``"optimal"``, ``"time_limit"``, ``"infeasible"``,
        ``"implied"`` (no MILP: the bound implied by the offsets of the two neighbouring
        directions, within :data:`shield.search.IMPLIED_TOL` of a feasible point) or
        ``"cell_bound"``
        (``method="cells"``: a sound relaxation bound, not a MILP optimum).
    :param verified_safe: the RBPOA lies inside the collision set.
    :param binaries: binaries of the MILP (after OBBT); ``binaries_interval`` before OBBT.
    :param seconds: wall time per phase (``build``, ``obbt``, ``milp`` per direction;
        ``seconds_wall_milp`` is the wall time of all MILPs, less than their sum with workers).
    :param witnesses: per direction, the best state found ``(s, [y, ...])``: a true joint state
        ``s`` (shape ``(N, 4)``) and its measurement(s) that reach the target, i.e. a worst case
        for that facet (``y = clip(s + e, X)`` with ``e = y - s``); ``None`` if none was found.
        Not written to certificates.
    :param members_min: ``method="cells"``: per direction, the smallest ``c_k . Δ`` of a true
        member of the set found by sampling (the exact minimum lies between the offset and it;
        ``None``: none found); ``None`` for the MILP, whose offsets are optima.
    """

    directions: NDArray[np.float64]
    offsets: list[float | None]
    empty: bool
    status: list[str]
    verified_safe: bool
    binaries: int = 0
    binaries_interval: int = 0
    obbt_lps: int = 0
    seconds_build: float = 0.0
    seconds_obbt: float = 0.0
    seconds_milp: list[float] = field(default_factory=list)
    nodes: list[int] = field(default_factory=list)
    witnesses: list[tuple[NDArray[np.float64], list[NDArray[np.float64]]] | None] = field(
        default_factory=list
    )
    seconds_wall_milp: float = 0.0
    members_min: list[float | None] | None = None

    @property
    def polygon(self) -> Polygon | None:
        """The RBPOA as a :class:`Polygon` (``None`` if empty, unbounded or degenerate)."""
        if self.empty:
            return None
        return polygon_from_offsets(self.directions, self.offsets)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form used in certificates."""
        return {
            "directions": np.asarray(self.directions).tolist(),
            "offsets": [None if o is None else float(o) for o in self.offsets],
            "empty": bool(self.empty),
            "status": list(self.status),
            "verified_safe": bool(self.verified_safe),
            "profile": {
                "binaries": int(self.binaries),
                "binaries_interval": int(self.binaries_interval),
                "obbt_lps": int(self.obbt_lps),
                "seconds_build": float(self.seconds_build),
                "seconds_obbt": float(self.seconds_obbt),
                "seconds_milp": [float(t) for t in self.seconds_milp],
                "nodes": [int(n) for n in self.nodes],
                "seconds_wall_milp": float(self.seconds_wall_milp),
                **({} if self.members_min is None else {"members_min": list(self.members_min)}),
            },
        }


@dataclass
class PairResult:
    """All steps of one pair; serialises to one entry of a certificate's ``pairs`` list.

    :param agents: ``(i, j)`` with ``i < j``.
    :param steps: one :class:`StepResult` per step.
    :param seconds: total wall time of the pair.
    :param verified_safe: the one-step RBPOA lies inside the collision set (Lemma 1 of the paper:
        the pair then never collides from a non-colliding start).
    """

    agents: tuple[int, int]
    steps: list[StepResult]
    seconds: float
    verified_safe: bool

    def to_dict(self) -> dict[str, Any]:
        """The certificate's pair entry."""
        return {
            "agents": [int(self.agents[0]), int(self.agents[1])],
            "steps": [s.to_dict() for s in self.steps],
            "seconds": float(self.seconds),
            "verified_safe": bool(self.verified_safe),
        }


def _check_inputs(
    system: MultiAgentSystem, networks: Sequence[ReLUNetwork], i: int, j: int, directions
) -> NDArray[np.float64]:
    if len(networks) != system.n_agents:
        raise ValueError(
            f"networks: need one policy per agent ({system.n_agents}), got {len(networks)}"
        )
    if not (0 <= i < j < system.n_agents):
        raise ValueError(f"agents: need 0 <= i < j < {system.n_agents}, got ({i}, {j})")
    D = np.asarray(directions, dtype=np.float64)
    if D.ndim != 2 or D.shape[1] != 2 or D.shape[0] < 3 or not np.all(np.isfinite(D)):
        raise ValueError(f"directions: expected a finite (K >= 3, 2) array, got shape {D.shape}")
    if np.any(np.linalg.norm(D, axis=1) == 0):
        raise ValueError("directions: a direction is zero")
    return D


def _solve_step(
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
    workers: int,
    progress: Callable[[int], Any] | None,
    _released_noise_bug: bool,
) -> StepResult:
    kw = dict(next_state_in_domain=next_state_in_domain, _released_noise_bug=_released_noise_bug)
    options: dict[str, Any] = {
        **HIGHS_MIP_OPTIONS, "mip_rel_gap": mip_rel_gap, "mip_abs_gap": mip_abs_gap,
    }  # fmt: skip
    if time_limit is not None:
        if not np.isfinite(time_limit) or time_limit <= 0:
            raise ValueError(f"time_limit: must be positive seconds, got {time_limit!r}")
        options["time_limit"] = float(time_limit)
    t0 = time.perf_counter()
    check_pair_networks(system, networks, i, j)
    region = full_region(system, i, j, target) if relative_box else None
    if relative_box and region is None:
        # no state of X can reach the target (the relative box misses X): empty
        if progress is not None:
            progress(len(D))
        return StepResult(D.copy(), [None] * len(D), True, [STATUS_INFEASIBLE] * len(D), True)
    bounds = interval_pair_bounds(system, networks, i, j, region)
    n_interval = PairModel(system, networks, i, j, target, bounds, region=region, **kw).n_binaries
    obbt_lps = 0
    if obbt:
        bounds, report = tighten_bounds(
            system, networks, i, j, target, bounds, region=region, rounds=obbt_rounds, **kw
        )
        obbt_lps = report.lps
    t1 = time.perf_counter()
    outcomes, n_bin = solve_directions(
        system, networks, i, j, target, bounds, D, options,
        next_state_in_domain=next_state_in_domain, region=region, workers=workers,
        progress=progress, _released_noise_bug=_released_noise_bug,
    )  # fmt: skip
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
    witnesses: list = []
    for k in range(len(D)):
        o = outcomes.get(k)
        if empty or o is None:
            offsets.append(None)
            status.append(STATUS_INFEASIBLE)
            seconds.append(0.0 if o is None else o.seconds)
            nodes.append(0 if o is None else o.nodes)
            witnesses.append(None)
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
        witnesses.append(o.witness)
    return StepResult(
        directions=D.copy(),
        offsets=offsets,
        empty=empty,
        status=status,
        verified_safe=step_verified_safe(system.collision, D, offsets, empty),
        binaries=n_bin,
        binaries_interval=n_interval,
        obbt_lps=obbt_lps,
        seconds_build=0.0,
        seconds_obbt=(t1 - t0),
        seconds_milp=seconds,
        nodes=nodes,
        witnesses=witnesses,
        seconds_wall_milp=(t2 - t1),
    )


def _solve_step_cells(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    D: NDArray[np.float64],
    target: tuple[NDArray[np.float64], NDArray[np.float64]],
    *,
    seconds: float,
    progress: Callable[[int], Any] | None,
) -> StepResult:
    check_pair_networks(system, networks, i, j)
    res = cell_offsets(system, networks, i, j, D, target, time_limit=seconds, progress=progress)
    if res.empty:
        return StepResult(D.copy(), [None] * len(D), True, [STATUS_INFEASIBLE] * len(D), True,
                          seconds_milp=[res.seconds / len(D)] * len(D), nodes=[0] * len(D),
                          seconds_wall_milp=res.seconds)  # fmt: skip
    offsets: list[float | None] = [float(b - offset_margin(b)) for b in res.offsets]
    members = [float(v) if np.isfinite(v) else None for v in res.members_min]
    return StepResult(
        directions=D.copy(), offsets=offsets, empty=False, status=[STATUS_CELL_BOUND] * len(D),
        verified_safe=step_verified_safe(system.collision, D, offsets, False),
        seconds_milp=[res.seconds / len(D)] * len(D), nodes=[res.pairs] * len(D),
        witnesses=[None] * len(D), seconds_wall_milp=res.seconds, members_min=members,
    )  # fmt: skip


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
    _released_noise_bug: bool = False,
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
        target at all (:func:`shield.milp.full_region`) to the model and its bounds.
    :param workers: processes for the MILPs of one step (:func:`shield.search.solve_directions`);
        ``1`` solves them here. Offsets are dual bounds either way.
    :param method: ``"milp"`` (exact MILPs, offsets are MIP dual bounds) or ``"cells"``
        (:func:`shield.cells.cell_offsets`: cells of each agent's own state and noise, sound but
        looser, for policies that mostly look at their own agent, such as the vector-field ones;
        ``time_limit`` is then the seconds per step, default ``CELLS_DEFAULT_SECONDS``, and the
        MILP options are unused).
    :param _released_noise_bug: tests only: noise in ``[0, eps]`` (the released code's bug).
    """
    D = _check_inputs(system, networks, i, j, directions)
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    if method == "cells" and _released_noise_bug:
        raise ValueError("method: the released noise bug is only modelled by the MILP")
    if int(steps) != steps or steps < 1:
        raise ValueError(f"steps: need a whole number >= 1, got {steps!r}")
    t0 = time.perf_counter()
    target = (system.collision.H, system.collision.d)
    results: list[StepResult] = []
    for _ in range(int(steps)):
        if results and results[-1].empty:
            # nothing reaches an empty set: the next backprojection set is empty too
            results.append(
                StepResult(D.copy(), [None] * len(D), True, [STATUS_INFEASIBLE] * len(D), True)
            )
            if progress is not None:
                progress(len(D))
            continue
        if method == "cells":
            if time_limit is not None and (not np.isfinite(time_limit) or time_limit <= 0):
                raise ValueError(f"time_limit: must be positive seconds, got {time_limit!r}")
            seconds = CELLS_DEFAULT_SECONDS if time_limit is None else float(time_limit)
            res = _solve_step_cells(system, networks, i, j, D, target, seconds=seconds,
                                    progress=progress)  # fmt: skip
        else:
            res = _solve_step(
                system, networks, i, j, D, target,
                next_state_in_domain=next_state_in_domain, time_limit=time_limit,
                mip_rel_gap=mip_rel_gap, mip_abs_gap=mip_abs_gap, obbt=obbt,
                obbt_rounds=obbt_rounds, relative_box=relative_box, workers=workers,
                progress=progress, _released_noise_bug=_released_noise_bug,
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
    """:func:`verify_pair` for every pair (``i < j``), one after another.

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
