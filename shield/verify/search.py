"""The per-direction MILPs of one RBPOA step, with shared incumbents, serially or over processes.

Every direction of a step minimises ``c_k . (p_j - p_i)`` over the *same* feasible set, so a
feasible point found for one direction is a feasible point of all of them. :class:`DirectionSolver`
keeps a pool of every feasible point found so far and starts each MILP from the pool's best point
for the new direction (``Highs.setSolution``), after a local search over the linear pieces of
the policies (:meth:`DirectionSolver.polish`); the first MILPs of a step start from a sampled
member of the set (:meth:`DirectionSolver.seed`). This only makes the search faster: the
reported offset is still HiGHS's dual bound (a weak-duality LP bound for a model without
binaries), minus :func:`shield.certificate.offset_margin`, applied by the caller.

**Implied directions.** The support function ``h(c) = min c . Δ`` of a set is concave and
positively homogeneous: ``h(α a + β b) >= α h(a) + β h(b)`` for ``α, β >= 0``. So once the two
directions ``a, b`` on either side of ``c_k`` are solved, ``α o_a + β o_b`` (their sound offsets)
is a sound lower bound for ``c_k``. When a known feasible point is within :data:`IMPLIED_TOL` of
that bound, the bound is the offset, within ``IMPLIED_TOL`` of the optimum, and no MILP is needed
(status ``"implied"``). To give as many directions as possible both neighbours first, the
directions are solved in three passes over the angular order: every fourth, then the ones halfway
between those, then the rest (each pass's directions start as soon as their two neighbours are
done, so no process waits for a whole pass; of those ready, the one whose neighbours needed the
most nodes goes first, so that a step ends on short MILPs).

:class:`StepSearch` is this schedule as jobs: it hands out one direction at a time with the pool's
best start for it, to be solved in this process (:meth:`StepSearch.run_here`) or by a worker
process of :mod:`shield.verify.scheduler` (which keeps every worker busy with the directions of
all the pairs and steps in flight; each worker has its own ``Highs``, HiGHS's thread pool being
per process, and ``threads`` is never changed), and takes the outcomes back.
The results are the same as in one process up to the MILP tolerances and ``IMPLIED_TOL``: every
offset is a dual bound or a combination of two, whatever the starting points.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import highspy
import numpy as np
from numpy.typing import NDArray

from rebar_env.geometry import Polygon
from rebar_env.system import MultiAgentSystem
from shield.certificate import offset_margin
from shield.highs import new_highs
from shield.network import ReLUNetwork
from shield.verify.milp import LayerBounds, PairModel
from shield.verify.pair_bounds import tighten_bounds
from shield.verify.pieces import POLISH_MOVES, PieceSearch
from shield.verify.rbpua import closed_loop_step, reaches_target, sample_states
from shield.verify.uncertainty import Region

__all__ = ["IMPLIED_TOL", "DirectionOutcome", "DirectionSolver", "StepSearch", "StepSpec"]

_MS = highspy.HighsModelStatus


@dataclass
class DirectionOutcome:
    """The raw outcome of one direction's MILP.

    :param status: ``"optimal"``, ``"time_limit"``, ``"infeasible"``, ``"implied"`` (see the module
        docstring) or ``"error:<HiGHS status>"``.
    :param dual_bound: HiGHS's MIP dual bound (``-inf`` if none); for an implied direction, the
        bound implied by its two neighbours' offsets.
    :param seconds: wall time of the solve.
    :param nodes: branch-and-bound nodes.
    :param witness: the best state found ``(s, [y, ...])`` or ``None``.
    :param solution: the best point found (all columns of the model), shared with the other
        directions' MILPs; ``None`` if there is none (or for an implied direction).
    :param pid: the process that solved the MILP (``0``: no MILP, an implied direction).
    :param sublevel: the MILP was the one over the direction's sublevel set
        (:class:`DirectionSolver`).
    """

    status: str
    dual_bound: float
    seconds: float
    nodes: int
    witness: tuple[NDArray[np.float64], list[NDArray[np.float64]]] | None
    solution: NDArray[np.float64] | None = None
    pid: int = 0
    sublevel: bool = False


SEED_SAMPLES = 20_000
"""Sampled states for the first starts of a step (:meth:`DirectionSolver.seed`)."""
SUBLEVEL_LAYERS = (0,)
"""The layers whose neurons :meth:`DirectionSolver.solve` re-bounds over a direction's sublevel
set (the later layers follow by interval arithmetic)."""
SUBLEVEL_MIN_BINARIES = 40
"""Directions are solved over their sublevel sets only for models of more than this many
binaries. The tightening costs two LPs per first-layer neuron and a new model, about what 15
nodes cost, so it pays on hard MILPs only. Measured (``benchmarks/bench_sublevel.py`` and the
same on policies trained with the soundness test's recipe, one process): the reference pairs
(46 binaries) 0.89x and 0.91x the time of the whole set's MILPs; [16, 16] on ``rvo-pair-si``
(70) 0.92x; [8, 8] on ``rvo-pair-si`` (34) 0.99x and on ``rvo-pair-di`` (35, 3-215 nodes a MILP)
1.15x. Rules on the nodes of the process's last MILP (above 200 of a MILP over the whole set, or
above 50 of any) sliced too few of the double integrator's directions (0.52x and 0.54x of
e4bb68b's ``rebar verify`` against 0.46x slicing all)."""
SUBLEVEL_SLACK = 1e-6
"""The sublevel set of a direction is ``c . Δ <= v + SUBLEVEL_SLACK (1 + |v|)`` for a start of
value ``v``: the start meets the model's rows only to HiGHS's tolerances, and the slack keeps a
minimiser inside even if the start's value were that far below it."""


class DirectionSolver:
    """One MILP model of a step, solved direction after direction with a pool of incumbents.

    **Sublevel tightening.** A direction with a start of value ``v`` has its minimum in the
    sublevel set ``c . Δ <= v'`` (``v'`` = ``v`` plus :data:`SUBLEVEL_SLACK`). Over that slice of
    the feasible set, near its boundary in direction ``c``, the neurons have tighter bounds than
    over the whole set: :meth:`solve` tightens the first layer's bounds by LPs over the slice
    (:func:`~shield.verify.pair_bounds.tighten_bounds` with ``cutoff``, each bound a weak-duality
    bound as in OBBT) and solves the MILP of the slice (the model with the row ``c . Δ <= v'``):
    fewer binaries, a tighter relaxation, fewer nodes. Its MIP dual bound is a lower bound on
    the minimum over the slice, which is the minimum over the set. When the slice's LP or MILP
    is infeasible (the start was not feasible after all) or ends without an answer, the
    direction is solved over the whole set, as without tightening.

    :param model: the (not relaxed) :class:`~shield.verify.milp.PairModel`.
    :param options: HiGHS options (gaps, time limit).
    :param sublevel: tighten over each direction's sublevel set (above) when the model has more
        than ``sublevel_min_binaries`` binaries; ``False``: one model for every direction, only
        its costs changed.
    :param sublevel_min_binaries: :data:`SUBLEVEL_MIN_BINARIES`.
    """

    def __init__(
        self,
        model: PairModel,
        options: dict[str, Any],
        sublevel: bool = True,
        sublevel_min_binaries: int = SUBLEVEL_MIN_BINARIES,
    ) -> None:
        self.model, self.options = model, dict(options)
        self.sublevel = bool(sublevel) and model.n_binaries > sublevel_min_binaries
        self.h = model.attach(new_highs(**options))
        self.cols = model.objective_columns().astype(np.int32)
        self.pool_rel: list[NDArray[np.float64]] = []  # p_j - p_i of each pool point
        self.pool_x: list[NDArray[np.float64]] = []  # the pool points (all columns)
        self._pieces: PieceSearch | None = None  # the LP of one linear piece (:meth:`polish`)

    @property
    def pieces(self) -> PieceSearch:
        """The local search over linear pieces (built on first use)."""
        if self._pieces is None:
            self._pieces = PieceSearch(self.model)
        return self._pieces

    def best_start(self, c: NDArray[np.float64]) -> tuple[float, NDArray[np.float64] | None]:
        """The pool's smallest ``c . (p_j - p_i)`` and its point (``inf, None``: empty pool)."""
        if not self.pool_x:
            return np.inf, None
        values = np.asarray(self.pool_rel) @ c
        k = int(np.argmin(values))
        return float(values[k]), self.pool_x[k]

    def polish(
        self, x: NDArray[np.float64], c: NDArray[np.float64], max_moves: int = POLISH_MOVES
    ) -> tuple[float, NDArray[np.float64] | None]:
        """A local search for a better start than ``x`` for direction ``c`` (a search aid only):
        :meth:`PieceSearch.polish` from ``x``'s linear piece. About 3 LPs of a millisecond per
        direction. On the reference pairs (2 workers, with the implied directions) the branch
        and bound then needs 28,400-29,100 nodes instead of 40,300-41,700 (single integrator)
        and 9,300 instead of 12,200 (double integrator): the MILP prunes against a better
        incumbent from its first node.

        :return: the value and the point, or ``(inf, None)`` when the piece's LP fails.
        """
        if self.model.n_binaries == 0:
            return np.inf, None
        return self.pieces.polish(np.round(x[self.pieces.binary]), c, max_moves)

    def seed(self, c: NDArray[np.float64], n: int = SEED_SAMPLES, seed: int = 0) -> float:
        """Add to the pool the best sampled member of the set for direction ``c``, as a model
        point (its linear piece's best point for ``c``): a start for MILPs that would otherwise
        begin with an empty pool. Returns its value (``inf``: no member among the samples).

        States come from :func:`shield.verify.rbpua.sample_states` (seeded: the verifier stays a
        pure function), measured with uniform noise and stepped by the real policies.
        """
        model, system, i, j = self.model, self.model.system, self.model.i, self.model.j
        rng = np.random.default_rng(seed)
        if model.target is None:
            return np.inf
        try:
            target = Polygon(*model.target)
        except ValueError:
            return np.inf
        s = sample_states(system, i, j, n, rng, target=target)
        ys = [system.clip_state(s + rng.uniform(-1.0, 1.0, size=s.shape) * system.eps)
              .reshape(n, -1) for _ in model.y]  # fmt: skip
        seen = [ys[min(slot, len(ys) - 1)] for slot in range(2)]  # what the policies of i, j see
        nxt = closed_loop_step(system, model.networks, s, seen, (i, j))
        members = np.nonzero(reaches_target(system, nxt, target, (i, j),
                                            model.next_state_in_domain))[0]  # fmt: skip
        if not len(members):
            return np.inf
        best = members[np.argmin((s[members, j, :2] - s[members, i, :2]) @ c)]
        value, point = self.pieces.solve(self.pieces.pattern([v[best] for v in seen]), c)
        if point is not None:
            self.add_start(point)
        return value

    @staticmethod
    def _lp_bound(model: PairModel, h: highspy.Highs, c: NDArray[np.float64]) -> float:
        """The weak-duality bound of the LP ``h`` just solved (a model without binaries: HiGHS
        reports no MIP dual bound for an LP, and its objective value is a primal value)."""
        cost = np.zeros(model.n_col)
        cost[model.objective_columns()] = model.direction_cost(c)
        return model.lp_bound(cost, h.getSolution().row_dual)

    def witness(self, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], list[NDArray]]:
        """The true joint state ``(N, nx)`` and measurement(s) of the model point ``x``."""
        n = self.model.system.n_agents
        return x[self.model.s].reshape(n, -1), [x[y].reshape(n, -1) for y in self.model.y]

    def add_start(self, x: NDArray[np.float64]) -> None:
        """Add a feasible point (all columns of the model) to the pool."""
        cols = self.cols
        self.pool_rel.append(x[cols[2:]] - x[cols[:2]])
        self.pool_x.append(np.asarray(x, dtype=np.float64))

    def solve(self, c: NDArray[np.float64]) -> DirectionOutcome:
        """Minimise ``c . (p_j - p_i)`` (over its sublevel set when there is a start and the
        model is large: the class docstring); a feasible optimum joins the pool."""
        t0 = time.perf_counter()
        value, start = self.best_start(c)
        if start is not None:
            better, point = self.polish(start, c)
            if point is not None and better < value:
                self.add_start(point)
                start, value = point, better
        outcome = None
        if self.sublevel and start is not None:
            outcome = self._solve_sublevel(c, value, start, t0)
        return outcome or self._run(self.model, self.h, c, start, t0)

    def _run(
        self,
        model: PairModel,
        h: highspy.Highs,
        c: NDArray[np.float64],
        start: NDArray[np.float64] | None,
        t0: float,
    ) -> DirectionOutcome:
        """One MILP of ``model`` (attached to ``h``) for ``c`` from ``start`` (a point of
        ``model``); its solution, as a point of :attr:`model`, joins the pool."""
        cols = model.objective_columns().astype(np.int32)
        h.changeColsCost(len(cols), cols, model.direction_cost(c))
        if start is not None:
            h.setSolution(len(start), np.arange(len(start), dtype=np.int32), start)
        h.run()
        ms = h.getModelStatus()
        info = h.getInfo()
        bound = float(info.mip_dual_bound)
        if model.n_binaries == 0:  # HiGHS solved an LP: it has no MIP dual bound
            bound = self._lp_bound(model, h, c) if ms == _MS.kOptimal else -np.inf
        witness = x = None
        if ms == _MS.kInfeasible:
            status = "infeasible"
        elif ms in (_MS.kOptimal, _MS.kTimeLimit):
            status = "optimal" if ms == _MS.kOptimal else "time_limit"
            if info.primal_solution_status == highspy.kSolutionStatusFeasible:
                x = np.asarray(h.getSolution().col_value, dtype=np.float64)
                if model is not self.model:  # a point of the slice's model: its piece's best
                    x = self.pieces.solve(self.pieces.pattern(self._seen(model, x)), c)[1]
                if x is not None:
                    self.add_start(x)
                    witness = self.witness(x)
        else:
            status = "error:" + h.modelStatusToString(ms)
        return DirectionOutcome(
            status, bound, time.perf_counter() - t0,
            int(info.mip_node_count), witness, x, os.getpid(),
        )  # fmt: skip

    def _solve_sublevel(
        self, c: NDArray[np.float64], value: float, start: NDArray[np.float64], t0: float
    ) -> DirectionOutcome | None:
        """The MILP over the sublevel set below ``value`` (class docstring); ``None`` when the
        slice is found empty or its MILP ends otherwise than optimal or at the time limit."""
        m = self.model
        cutoff = (np.asarray(c, dtype=np.float64), value + SUBLEVEL_SLACK * (1.0 + abs(value)))
        kw: dict[str, Any] = dict(next_state_in_domain=m.next_state_in_domain, region=m.region,
                                  cutoff=cutoff)  # fmt: skip
        bounds, report = tighten_bounds(m.system, m.networks, m.i, m.j, m.target, m.bounds,
                                        layers=SUBLEVEL_LAYERS, **kw)  # fmt: skip
        if report.infeasible:
            return None
        sub = PairModel(m.system, m.networks, m.i, m.j, m.target, bounds, **kw)
        h = sub.attach(new_highs(**self.options))
        pieces = PieceSearch(sub)
        x0 = pieces.solve(pieces.pattern(self._seen(m, start)), c)[1] if sub.n_binaries else None
        outcome = self._run(sub, h, c, x0, t0)
        if outcome.status not in ("optimal", "time_limit"):
            return None
        outcome.sublevel = True
        return outcome

    @staticmethod
    def _seen(model: PairModel, x: NDArray[np.float64]) -> list[NDArray[np.float64]]:
        """What the policies of ``i`` and ``j`` see at the model point ``x``."""
        return [x[model.y[min(slot, len(model.y) - 1)]] for slot in range(2)]


@dataclass
class StepSpec:
    """What a worker process needs to rebuild the model (picklable)."""

    system: MultiAgentSystem
    networks: list[ReLUNetwork]
    i: int
    j: int
    target: tuple[NDArray[np.float64], NDArray[np.float64]]
    bounds: dict[int, LayerBounds]
    region: Region | None
    next_state_in_domain: bool
    options: dict[str, Any]
    sublevel: bool = True  # tighten over each direction's sublevel set (DirectionSolver)

    def solver(self) -> DirectionSolver:
        model = PairModel(
            self.system, self.networks, self.i, self.j, self.target, self.bounds,
            next_state_in_domain=self.next_state_in_domain, region=self.region,
        )  # fmt: skip
        return DirectionSolver(model, self.options, sublevel=self.sublevel)


IMPLIED_TOL = 1e-4
"""A direction is implied by its neighbours (no MILP) when a known feasible point is within this
of the bound they imply (see the module docstring): its offset is then at most this below the
optimum. On the reference pairs, 7 of the 40 directions of the single integrator and 6 of the
double integrator are implied; with this alone (before the starts of :meth:`DirectionSolver.polish`
and :meth:`DirectionSolver.seed`), side by side with the previous schedule on 2 workers, the pairs
took 0.84-0.98x and 0.85-0.93x the time (``benchmarks/bench_verify.py``)."""

def _angular_order(D: NDArray[np.float64]) -> list[int]:
    """Direction indices sorted by angle."""
    return [int(k) for k in np.argsort(np.arctan2(D[:, 1], D[:, 0]), kind="stable")]


class _Schedule:
    """The order of the directions and the test of an implied direction (module docstring).

    :param D: ``(K, 2)`` directions.
    :param tol: :data:`IMPLIED_TOL`, or ``None`` to solve every direction.
    """

    def __init__(self, D: NDArray[np.float64], tol: float | None) -> None:
        self.D, self.tol = D, tol
        order = _angular_order(D)
        K = len(order)
        phase = [0 if p % 4 == 0 else 1 if p % 2 == 0 else 2 for p in range(K)]
        self.pending = [order[p] for ph in (0, 1, 2) for p in range(K) if phase[p] == ph]
        self.phase = {order[p]: phase[p] for p in range(K)}
        self.brackets: dict[int, tuple[int, int, float, float]] = {}
        for p in range(K):
            step = 2 if phase[p] == 1 else 1
            a, b = (p - step) % K, (p + step) % K
            if phase[p] == 0 or K < 8 or max(phase[a], phase[b]) >= phase[p]:
                continue
            M = np.array([D[order[a]], D[order[b]]]).T
            if abs(np.linalg.det(M)) < 1e-9 * np.abs(M).max() ** 2:
                continue
            alpha, beta = np.linalg.solve(M, D[order[p]])
            if alpha >= 0.0 and beta >= 0.0:
                self.brackets[order[p]] = (order[a], order[b], float(alpha), float(beta))
        self.done: dict[int, DirectionOutcome] = {}

    def take_ready(self) -> int | None:
        """Remove and return a pending direction whose neighbours are done: of the first pass
        that has one, the one whose two neighbours' MILPs needed the most nodes (the hardest
        directions first, so that the last MILPs of a step, when workers run out of work, are
        short)."""
        best, cost, phase = None, -np.inf, None
        for n, k in enumerate(self.pending):
            if phase is not None and self.phase[k] != phase:
                break
            br = self.brackets.get(k)
            if br is None:
                if best is None:
                    best = n  # nothing to compare it by: in order
                    break
                continue
            if br[0] in self.done and br[1] in self.done:
                # nodes, not seconds: the same order every run (serial runs give the same
                # bits); an LP (no binaries) reports -1 nodes
                c = max(self.done[br[0]].nodes, 0) + max(self.done[br[1]].nodes, 0)
                if c > cost:
                    best, cost, phase = n, c, self.phase[k]
        return None if best is None else self.pending.pop(best)

    def implied(self, k: int, best_value: float, witness: Any) -> DirectionOutcome | None:
        """The implied outcome of direction ``k`` if the point of value ``best_value`` is within
        ``tol`` of the bound its neighbours imply; ``None`` otherwise."""
        br = self.brackets.get(k)
        if self.tol is None or br is None:
            return None
        a, b, alpha, beta = br
        oa, ob = self.done[a], self.done[b]
        if any(o.status not in ("optimal", "time_limit", "implied") for o in (oa, ob)):
            return None
        bound = alpha * (oa.dual_bound - offset_margin(oa.dual_bound))
        bound += beta * (ob.dual_bound - offset_margin(ob.dual_bound))
        bound -= 1e-12 * (1.0 + abs(bound))  # rounding of alpha, beta and the sum
        if not np.isfinite(bound) or best_value - bound > self.tol:
            return None
        return DirectionOutcome("implied", float(bound), 0.0, 0, witness)


class StepSearch:
    """The directions of one step as jobs, in the schedule of the module docstring.

    It holds the step's :class:`DirectionSolver` (the pool of starts, the local search) and hands
    out one direction at a time (:meth:`next_job`) with the pool's best start for it; whoever
    solves the MILP (this process, or a worker of :mod:`shield.verify.scheduler`) hands the
    outcome back (:meth:`deliver`), and its point joins the pool. Directions implied by their
    neighbours are recorded on the way, without a MILP.

    :param spec: the step's model.
    :param D: ``(K, 2)`` directions.
    :param implied_tol: :data:`IMPLIED_TOL`; ``None`` solves the MILP of every direction.
    :param seeds: how many of the first directions get a sampled start
        (:meth:`DirectionSolver.seed`): the MILPs that start before any other has finished.
    :param progress: called with ``1`` as each direction is settled.
    :param give_up: after this many MILPs in a row stopped by their time limit, hand out no more
        directions (:attr:`abandoned`; the caller bounds the rest another way), and while the
        MILPs in flight could complete such a row, hand out none until they report; ``None``:
        never.
    """

    def __init__(
        self,
        spec: StepSpec,
        D: NDArray[np.float64],
        *,
        implied_tol: float | None = IMPLIED_TOL,
        seeds: int = 1,
        progress: Callable[[int], Any] | None = None,
        give_up: int | None = None,
    ) -> None:
        self.spec, self.D, self.progress, self.give_up = spec, D, progress, give_up
        self.abandoned = False  # give_up time-limited MILPs in a row: no more directions
        self._timed_out = 0
        self.solver = spec.solver()
        self.schedule = _Schedule(D, implied_tol)
        self.outcomes: dict[int, DirectionOutcome] = self.schedule.done
        self.in_flight: set[int] = set()
        self.stopped = False  # an infeasible outcome: the feasible set is empty for every k
        if spec.target is not None and len(D):
            for k in self.schedule.pending[: max(1, int(seeds))]:
                self.solver.seed(D[k])

    @property
    def done(self) -> bool:
        """Every direction is settled (or the set was found empty) and none is in flight."""
        over = self.stopped or self.abandoned or not self.schedule.pending
        return over and not self.in_flight

    def next_job(self) -> tuple[int, NDArray[np.float64] | None] | None:
        """The next direction to solve and its start (``None``: nothing is ready now)."""
        solver = self.solver
        while not (self.stopped or self.abandoned):
            if self._deciding():
                return None  # the MILPs in flight decide whether the search gives up
            k = self.schedule.take_ready()
            if k is None:
                if not self.in_flight and self.schedule.pending:  # would wait forever
                    raise RuntimeError("the direction schedule has pending directions but none "
                                       "ready and none in flight")  # fmt: skip
                return None
            value, start = solver.best_start(self.D[k])
            witness = None if start is None else solver.witness(start)
            implied = self.schedule.implied(k, value, witness)
            if implied is None:
                self.in_flight.add(k)
                return k, start
            self.deliver(k, implied, shared=False)
        return None

    def _deciding(self) -> bool:
        """A MILP stopped at its limit and the ones in flight could make ``give_up`` in a row:
        hand out nothing until they report. Otherwise a worker freed by the first stopped MILP
        starts another direction that the give-up then makes useless, and the step waits for it
        (on ``vector-field-10``, a third MILP of 30 s: the step took 30 s longer)."""
        if self.give_up is None or not self._timed_out or not self.in_flight:
            return False
        return self._timed_out + len(self.in_flight) >= self.give_up

    def deliver(self, k: int, outcome: DirectionOutcome, *, shared: bool = True) -> None:
        """Record direction ``k``'s outcome; ``shared``: its point joins the pool (an outcome of
        :meth:`solve_here` is already in it)."""
        self.in_flight.discard(k)
        self.outcomes[k] = outcome
        if shared and outcome.solution is not None:
            self.solver.add_start(outcome.solution)
        self.stopped = self.stopped or outcome.status == "infeasible"
        if outcome.status != "implied":
            self._timed_out = self._timed_out + 1 if outcome.status == "time_limit" else 0
            if self.give_up is not None and self._timed_out >= self.give_up:
                self.abandoned = True
        if self.progress is not None:
            self.progress(1)

    def solve_here(self, k: int) -> None:
        """Solve direction ``k`` (from :meth:`next_job`) in this process."""
        self.deliver(k, self.solver.solve(self.D[k]), shared=False)

    def run_here(self) -> dict[int, DirectionOutcome]:
        """Solve every direction in this process; the outcomes (see :attr:`outcomes`)."""
        while (job := self.next_job()) is not None:
            self.solve_here(job[0])
        return self.outcomes
