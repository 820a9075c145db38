"""The per-direction MILPs of one RBPOA step, with shared incumbents, serially or over processes.

Every direction of a step minimises ``c_k . (p_j - p_i)`` over the *same* feasible set, so a
feasible point found for one direction is a feasible point of all of them. :class:`DirectionSolver`
keeps a pool of every feasible point found so far and starts each MILP from the pool's best point
for the new direction (``Highs.setSolution``); it only makes the search faster, the reported offset
is still HiGHS's dual bound (minus :func:`shield.rebar.offset_margin`, applied by the caller).

:func:`solve_directions` runs the directions one after another in this process (``workers=1``) or
splits them into angularly contiguous chunks handed to ``workers`` processes (``spawn``), each with
its own ``Highs`` (HiGHS's thread pool is per process; ``threads`` is never changed). Inside a
daemonic process (e.g. a ``multiprocessing.Pool`` worker, which may not have children) it falls
back to one process. ``spawn`` re-imports the caller's main module in each worker, so a script
that uses ``workers > 1`` needs the usual ``if __name__ == "__main__":`` guard. The results are
the same as in one process up to the MILP tolerances: every offset is a dual bound, whatever the
starting point.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import highspy
import numpy as np
from numpy.typing import NDArray

from rebar_env.system import MultiAgentSystem
from shield.bounds import safe_lp_lower_bound
from shield.milp import LayerBounds, PairModel, Region, new_highs
from shield.network import ReLUNetwork

__all__ = ["DirectionOutcome", "DirectionSolver", "solve_directions"]

_MS = highspy.HighsModelStatus


@dataclass
class DirectionOutcome:
    """The raw outcome of one direction's MILP.

    :param status: ``"optimal"``, ``"time_limit"``, ``"infeasible"`` or ``"error:<HiGHS status>"``.
    :param dual_bound: HiGHS's MIP dual bound (``-inf`` if none).
    :param seconds: wall time of the solve.
    :param nodes: branch-and-bound nodes.
    :param witness: the best state found ``(s, [y, ...])`` or ``None``.
    """

    status: str
    dual_bound: float
    seconds: float
    nodes: int
    witness: tuple[NDArray[np.float64], list[NDArray[np.float64]]] | None


class DirectionSolver:
    """One MILP model of a step, solved direction after direction with a pool of incumbents.

    :param model: the (not relaxed) :class:`~shield.milp.PairModel`.
    :param options: HiGHS options (gaps, time limit).
    """

    def __init__(self, model: PairModel, options: dict[str, Any]) -> None:
        self.model = model
        self.h = model.attach(new_highs(**options))
        self.cols = model.objective_columns().astype(np.int32)
        self.pool_rel: list[NDArray[np.float64]] = []  # p_j - p_i of each pool point
        self.pool_x: list[NDArray[np.float64]] = []  # the pool points (all columns)

    def _best_start(self, c: NDArray[np.float64]) -> NDArray[np.float64] | None:
        if not self.pool_x:
            return None
        k = int(np.argmin(np.asarray(self.pool_rel) @ c))
        return self.pool_x[k]

    def add_start(self, x: NDArray[np.float64]) -> None:
        """Add a feasible point (all columns of the model) to the pool."""
        cols = self.cols
        self.pool_rel.append(x[cols[2:]] - x[cols[:2]])
        self.pool_x.append(np.asarray(x, dtype=np.float64))

    def _lp_bound(self, c: NDArray[np.float64]) -> float:
        """A rigorous bound on the LP just solved (a model without binaries), by weak duality from
        HiGHS's row duals (:func:`shield.bounds.safe_lp_lower_bound`; HiGHS reports no MIP dual
        bound for an LP, and its objective value is a primal value, not a bound)."""
        a = self.model.arrays
        cost = np.zeros(self.model.n_col)
        cost[self.cols] = self.model.direction_cost(c)
        duals = np.asarray(self.h.getSolution().row_dual, dtype=np.float64)
        return max(
            safe_lp_lower_bound(cost, a["ptr"], a["idx"], a["val"], a["row_lo"], a["row_hi"],
                                a["col_lo"], a["col_hi"], sign * duals)  # fmt: skip
            for sign in (1.0, -1.0)
        )

    def solve(self, c: NDArray[np.float64]) -> DirectionOutcome:
        """Minimise ``c . (p_j - p_i)``; a feasible optimum joins the pool."""
        h, model = self.h, self.model
        t0 = time.perf_counter()
        h.changeColsCost(len(self.cols), self.cols, model.direction_cost(c))
        start = self._best_start(c)
        if start is not None:
            h.setSolution(len(start), np.arange(len(start), dtype=np.int32), start)
        h.run()
        ms = h.getModelStatus()
        info = h.getInfo()
        bound = float(info.mip_dual_bound)
        if model.n_binaries == 0:  # HiGHS solved an LP: it has no MIP dual bound
            bound = self._lp_bound(c) if ms == _MS.kOptimal else -np.inf
        witness = None
        if ms == _MS.kInfeasible:
            status = "infeasible"
        elif ms in (_MS.kOptimal, _MS.kTimeLimit):
            status = "optimal" if ms == _MS.kOptimal else "time_limit"
            if info.primal_solution_status == highspy.kSolutionStatusFeasible:
                x = np.asarray(h.getSolution().col_value, dtype=np.float64)
                self.add_start(x)
                n = model.system.n_agents
                witness = (x[model.s].reshape(n, -1), [x[y].reshape(n, -1) for y in model.y])
        else:
            status = "error:" + h.modelStatusToString(ms)
        return DirectionOutcome(
            status, bound, time.perf_counter() - t0,
            int(info.mip_node_count), witness,
        )  # fmt: skip


@dataclass
class _Spec:
    """What a worker process needs to rebuild the model (picklable)."""

    system: MultiAgentSystem
    networks: list[ReLUNetwork]
    i: int
    j: int
    target: tuple[NDArray[np.float64], NDArray[np.float64]]
    bounds: dict[int, LayerBounds]
    region: Region | None
    next_state_in_domain: bool
    released_noise_bug: bool
    options: dict[str, Any]

    def solver(self) -> DirectionSolver:
        model = PairModel(
            self.system, self.networks, self.i, self.j, self.target, self.bounds,
            next_state_in_domain=self.next_state_in_domain, region=self.region,
            _released_noise_bug=self.released_noise_bug,
        )  # fmt: skip
        return DirectionSolver(model, self.options)


CHUNKS_PER_WORKER = 4
"""Angular runs of directions handed out per worker process: more runs balance the load, fewer
share more incumbents. Measured on the reference pairs with 2 workers (two repeats each): 2 runs
per worker 19.3 s / 15.4 s (single / double integrator), 4 runs 17.1 s / 12.1 s, 8 runs
15.4 s / 14.4 s. Re-measured with the cut-pool limit and no restarts (two repeats): 2 runs
16.4-16.5 s / 8.7-8.9 s, 4 runs 16.4-17.3 s / 8.3-9.0 s, 8 runs 15.5-15.6 s / 8.9-9.6 s, all
within the machine's noise, so 4 stays."""

_WORKER: dict[str, Any] = {}


def _worker_init(spec: _Spec) -> None:
    _WORKER["solver"] = spec.solver()


def _worker_solve(
    job: tuple[list[int], NDArray[np.float64], list[NDArray[np.float64]]],
) -> list[tuple[int, DirectionOutcome]]:
    ks, D, starts = job
    solver: DirectionSolver = _WORKER["solver"]
    for x in starts:
        solver.add_start(x)
    out = []
    for k in ks:
        res = solver.solve(D[k])
        out.append((k, res))
        if res.status == "infeasible":
            break  # the same feasible set for every direction: the caller decides
    return out


def _chunks(D: NDArray[np.float64], n_chunks: int) -> list[list[int]]:
    """Direction indices in angular order, cut into ``n_chunks`` contiguous runs."""
    order = np.argsort(np.arctan2(D[:, 1], D[:, 0]), kind="stable")
    return [list(map(int, part)) for part in np.array_split(order, n_chunks) if len(part)]


def solve_directions(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    target: tuple[NDArray[np.float64], NDArray[np.float64]],
    bounds: dict[int, LayerBounds],
    D: NDArray[np.float64],
    options: dict[str, Any],
    *,
    next_state_in_domain: bool,
    region: Region | None = None,
    workers: int = 1,
    progress: Callable[[int], Any] | None = None,
    _released_noise_bug: bool = False,
) -> tuple[dict[int, DirectionOutcome], int]:
    """Solve the MILP of every direction (rows of ``D``) of one step.

    :param workers: processes to use (``1``: this process, in angular order).
    :return: the outcome per direction index (a direction may be missing only when an
        infeasible outcome stopped its chunk) and the number of binaries of the model.
    """
    spec = _Spec(
        system, list(networks), i, j, target, bounds, region, next_state_in_domain,
        _released_noise_bug, dict(options),
    )  # fmt: skip
    if mp.current_process().daemon:
        workers = 1
    workers = max(1, min(int(workers), len(D)))
    solver = spec.solver()
    out: dict[int, DirectionOutcome] = {}
    if workers == 1:
        for k in _chunks(D, 1)[0]:
            res = solver.solve(D[k])
            out[k] = res
            if progress is not None:
                progress(1)
            if res.status == "infeasible":
                break
        return out, solver.model.n_binaries
    # a few chunks per worker so the load balances; a worker's pool persists across its chunks
    chunks = _chunks(D, min(len(D), CHUNKS_PER_WORKER * workers))
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init,
                             initargs=(spec,)) as pool:  # fmt: skip
        futures = [pool.submit(_worker_solve, (ks, D, [])) for ks in chunks]
        for fut in futures:
            for k, res in fut.result():
                out[k] = res
                if progress is not None:
                    progress(1)
    return out, solver.model.n_binaries
