"""The reference pairs' MILPs in other solvers: how much of the verifier's time is HiGHS.

Usage: python benchmarks/bench_solvers.py [--cases si,di,vf] [--time-limit S] [--json PATH]

Runs ``verify_pair`` on a reference pair in one process, twice: with each direction's MILP over
the whole feasible set (``sublevel=False``: the MILPs of the previous verifier and of the
paper's code) and as the verifier runs it (over each direction's sublevel set, after tightening
its first layer there: :class:`shield.verify.search.DirectionSolver`). Every MILP, as HiGHS is
about to solve it (the model, its cost and its starting point), is written to an MPS file, and
the seconds the verifier spent tightening before it are recorded. Then each file is solved, one
thread, with HiGHS and our options, and with SCIP (``pyscipopt``) and Gurobi (``gurobipy``)
when they are installed (neither is a dependency: ``pip install pyscipopt gurobipy``;
gurobipy's size-limited license covers these models), the solvers taking turns on each file.
Prints the seconds (the sliced rows include the tightening seconds), the nodes and the largest
difference of the dual bounds from HiGHS's on the same MILPs. The verifier itself only uses
HiGHS; this measures what another solver would change.

The case ``vf`` is pair (0, 1) of ``vector-field-10`` with the paper's [20, 20] policies, 8
directions, whose MILPs HiGHS does not close (docs/benchmarks.md): the verifier records them
with a 1 s limit, and each solver then gets ``--time-limit`` seconds a MILP (default 120 for
``vf``, none for the reference pairs). Its rows also give how many MILPs each solver closed and
the largest gap ``objective - bound`` it left.

The case ``vf-nodes`` is the node MILPs of ``--method leaves`` on that pair (its 40 directions in
the two parts the workers run, :mod:`shield.verify.cell_exact`): every 4th node MILP, recorded
as the search is about to solve it, each solver then getting at most 20 s a MILP, HiGHS with the
node MILPs' own options (``LEAF_MIP_OPTIONS``). Nearly all are proofs that a node cannot come
within the margin of the member (infeasible), which count as closed.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import highspy
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import shield.verify.search as search  # noqa: E402
from rebar_env.geometry import unit_directions  # noqa: E402
from rebar_env.scenarios import make_scenario  # noqa: E402
from shield.highs import new_highs  # noqa: E402
from shield.network import load_network  # noqa: E402
from shield.verify.options import (  # noqa: E402
    HIGHS_MIP_OPTIONS,
    LEAF_MIP_OPTIONS,
    LEAF_OBBT_BINARIES,
    MIP_ABS_GAP,
    MIP_REL_GAP,
)
from shield.verify.rebar import verify_pair  # noqa: E402

SHARED = ROOT.parent / "shared" / "reference"
CASES = {"si": ("single_integrator_epoch19", "rvo-pair-si"),
         "di": ("double_integrator_epoch15", "rvo-pair-di")}  # fmt: skip
VF_POLICIES = [SHARED / "rebar-policies" / "potential_field_10_agent_20" / f"avoid_agent_{k}.npz"
               for k in range(1, 11)]  # fmt: skip
VF_DIRECTIONS = 8
VF_DEFAULT_SECONDS = 120.0
VF_NODE_EVERY = 4
VF_NODE_SECONDS = 20.0


def _case(case: str) -> tuple:
    """``(system, networks, directions, verify_pair keywords)`` of a case."""
    if case == "vf":
        system = make_scenario("vector-field-10").system
        nets = [load_network(p) for p in VF_POLICIES]
        return system, nets, unit_directions(VF_DIRECTIONS), dict(time_limit=1.0)
    ref = json.loads((SHARED / "rbpoa-reference.json").read_text())
    name, scenario = CASES[case]
    c = ref["cases"][name]
    nets = [load_network(SHARED / p) for p in c["policies"]]
    kw = dict(next_state_in_domain=True)
    return make_scenario(scenario).system, nets, np.asarray(c["directions"]), kw


def export_node_milps(folder: Path) -> list[tuple[Path, np.ndarray, float]]:
    """Every :data:`VF_NODE_EVERY`-th node MILP of ``--method leaves`` on ``vector-field-10``
    pair (0, 1) (both parts of its 40 directions, as the workers run them) as ``(mps file, no
    starting point, 0)``."""
    from shield.verify import cell_exact, cells
    from shield.verify.cell_steps import leaves_grid_width

    system = make_scenario("vector-field-10").system
    nets = [load_network(p) for p in VF_POLICIES]
    target = (system.collision.H, system.collision.d)
    files: list[tuple[Path, np.ndarray, float]] = []
    seen = [0]
    base = cell_exact.DirectionSolver

    class Recording(base):  # type: ignore[misc, valid-type]
        def _run(self, model, h, direction, start, t0):
            seen[0] += 1
            if seen[0] % VF_NODE_EVERY == 0:
                path = folder / f"vf-nodes_{len(files):03d}.mps"
                cols = model.objective_columns().astype(np.int32)
                h.changeColsCost(len(cols), cols, model.direction_cost(direction))
                h.writeModel(str(path))
                files.append((path, np.zeros(0), 0.0))
            return super()._run(model, h, direction, start, t0)

    D = unit_directions(40)
    cell_exact.DirectionSolver = Recording
    try:
        for part in np.array_split(np.arange(len(D)), 2):
            cells.cell_offsets(system, nets, 0, 1, D[part], target, max_rounds=0,
                               exact_seconds=120.0, initial_width=leaves_grid_width(target),
                               obbt_binaries=LEAF_OBBT_BINARIES)  # fmt: skip
    finally:
        cell_exact.DirectionSolver = base
    return files


def export_milps(case: str, folder: Path, sublevel: bool) -> list[tuple[Path, np.ndarray, float]]:
    """Every MILP of the reference pair's step as ``(mps file, starting point, seconds spent
    tightening before it)``; ``sublevel``: as the verifier solves them (over each direction's
    sublevel set), else over the whole set."""
    system, nets, D, kw = _case(case)
    files: list[tuple[Path, np.ndarray, float]] = []
    run_milp, tighten = search.DirectionSolver._run, search.tighten_bounds
    spent = {"tightening": 0.0}

    def timed_tighten(*args, **kwargs):
        t = time.perf_counter()
        try:
            return tighten(*args, **kwargs)
        finally:
            spent["tightening"] += time.perf_counter() - t

    def recording_run(self, model, h, direction, start, t0):
        path = folder / f"{case}_{len(files):02d}.mps"
        cols = model.objective_columns().astype(np.int32)
        h.changeColsCost(len(cols), cols, model.direction_cost(direction))
        h.writeModel(str(path))
        files.append((path, np.zeros(0) if start is None else np.asarray(start, np.float64),
                      spent["tightening"]))  # fmt: skip
        spent["tightening"] = 0.0
        return run_milp(self, model, h, direction, start, t0)

    init = search.DirectionSolver.__init__

    def init_as_asked(self, model, options, **_):
        init(self, model, options, sublevel=sublevel)

    search.DirectionSolver._run, search.tighten_bounds = recording_run, timed_tighten
    search.DirectionSolver.__init__ = init_as_asked
    try:
        verify_pair(system, nets, 0, 1, D, **kw)
    finally:
        search.DirectionSolver._run, search.tighten_bounds = run_milp, tighten
        search.DirectionSolver.__init__ = init
    return files


Solved = tuple[float, int, float, float]  # seconds, nodes, dual bound, objective (inf: none)
# an infeasible MILP: dual bound and objective both inf (closed; bounds compared where finite)


def solve_highs(
    path: Path, x: np.ndarray, seconds: float | None, options: dict | None = None
) -> Solved:
    """``options``: HiGHS options (default :data:`HIGHS_MIP_OPTIONS`)."""
    limit = {} if seconds is None else {"time_limit": seconds}
    opts = HIGHS_MIP_OPTIONS if options is None else options
    h = new_highs(**opts, mip_rel_gap=MIP_REL_GAP, mip_abs_gap=MIP_ABS_GAP, **limit)
    h.readModel(str(path))
    if len(x):
        h.setSolution(len(x), np.arange(len(x), dtype=np.int32), x)
    t = time.perf_counter()
    h.run()
    seconds, info = time.perf_counter() - t, h.getInfo()
    if h.getModelStatus() == highspy.HighsModelStatus.kInfeasible:  # its dual bound may be finite
        return seconds, int(info.mip_node_count), np.inf, np.inf
    found = info.primal_solution_status == highspy.kSolutionStatusFeasible
    return (seconds, int(info.mip_node_count), float(info.mip_dual_bound),
            float(info.objective_function_value) if found else np.inf)  # fmt: skip


def solve_scip(path: Path, x: np.ndarray, seconds: float | None) -> Solved:
    import pyscipopt

    m = pyscipopt.Model()
    m.hideOutput()
    m.readProblem(str(path))
    m.setParam("limits/gap", MIP_REL_GAP)
    m.setParam("limits/absgap", MIP_ABS_GAP)
    m.setParam("parallel/maxnthreads", 1)
    if seconds is not None:
        m.setParam("limits/time", seconds)
    if len(x):
        sol = m.createSol()
        for v in m.getVars():
            if v.name[1:].isdigit():
                m.setSolVal(sol, v, x[int(v.name[1:])])
        m.addSol(sol, free=True)
    t = time.perf_counter()
    m.optimize()
    found = m.getNSols() > 0
    return (time.perf_counter() - t, int(m.getNNodes()), float(m.getDualbound()),
            float(m.getObjVal()) if found else np.inf)  # fmt: skip


_GUROBI_ENV = None


def solve_gurobi(path: Path, x: np.ndarray, seconds: float | None) -> Solved:
    import gurobipy as gp

    global _GUROBI_ENV
    if _GUROBI_ENV is None:
        _GUROBI_ENV = gp.Env(empty=True)
        _GUROBI_ENV.setParam("OutputFlag", 0)
        _GUROBI_ENV.setParam("Threads", 1)
        _GUROBI_ENV.start()
    m = gp.read(str(path), _GUROBI_ENV)
    m.setParam("MIPGap", MIP_REL_GAP)
    m.setParam("MIPGapAbs", MIP_ABS_GAP)
    if seconds is not None:
        m.setParam("TimeLimit", seconds)
    if len(x):
        for v in m.getVars():
            if v.VarName[1:].isdigit():  # HiGHS names columns c0, c1, ...
                v.Start = x[int(v.VarName[1:])]
    t = time.perf_counter()
    m.optimize()
    seconds = time.perf_counter() - t
    if m.Status in (gp.GRB.INFEASIBLE, gp.GRB.INF_OR_UNBD):  # every column is bounded
        return seconds, int(m.NodeCount), np.inf, np.inf
    return (seconds, int(m.NodeCount), float(m.ObjBound),
            float(m.ObjVal) if m.SolCount else np.inf)  # fmt: skip


def _available() -> dict:
    solvers = {"highs": solve_highs}
    for name, module, fn in (("scip", "pyscipopt", solve_scip),
                             ("gurobi", "gurobipy", solve_gurobi)):  # fmt: skip
        try:
            __import__(module)
        except ImportError:
            print(f"{name}: {module} is not installed, skipped")
            continue
        solvers[name] = fn
    return solvers


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default="si,di", help="comma list of si, di, vf, vf-nodes")
    p.add_argument("--time-limit", type=float, default=None,
                   help=f"seconds a MILP per solver (default: none; {VF_DEFAULT_SECONDS:g} for "
                   f"vf, {VF_NODE_SECONDS:g} for vf-nodes)")  # fmt: skip
    p.add_argument("--json", default=None, help="write the figures here")
    args = p.parse_args(argv)
    solvers = _available()
    print(f"load average before: {os.getloadavg()}")
    results: dict = {}
    for case in args.cases.split(","):
        limit = args.time_limit
        if limit is None and case in ("vf", "vf-nodes"):
            limit = VF_NODE_SECONDS if case == "vf-nodes" else VF_DEFAULT_SECONDS
        run = dict(solvers)
        if case == "vf-nodes":  # the node MILPs' own options
            run["highs"] = functools.partial(solve_highs, options=LEAF_MIP_OPTIONS)
        results[case] = {}
        kinds = ((("nodes of the exact leaves", False),) if case == "vf-nodes"
                 else (("whole set", False), ("sublevel sets", True)))  # fmt: skip
        for sets, sublevel in kinds:
            with tempfile.TemporaryDirectory() as tmp:
                files = (export_node_milps(Path(tmp)) if case == "vf-nodes"
                         else export_milps(case, Path(tmp), sublevel))  # fmt: skip
                rows = {name: {"seconds": 0.0, "nodes": 0, "max_bound_diff": 0.0, "closed": 0,
                               "max_gap": 0.0} for name in solvers}  # fmt: skip
                for k, (path, x, tightening) in enumerate(files):
                    names = list(solvers) if k % 2 == 0 else list(solvers)[::-1]  # take turns
                    bounds = {}
                    for name in names:
                        seconds, nodes, bound, objective = run[name](path, x, limit)
                        r = rows[name]
                        r["seconds"] += seconds + tightening
                        r["nodes"] += nodes
                        if bound == np.inf:  # infeasible: closed
                            r["closed"] += 1
                        elif objective == np.inf:  # stopped with no solution: not closed
                            r["max_gap"] = np.inf
                        else:
                            gap = objective - bound
                            r["max_gap"] = max(r["max_gap"], gap)
                            r["closed"] += int(gap <= MIP_ABS_GAP + MIP_REL_GAP * abs(objective))
                        bounds[name] = bound
                    for name in solvers:
                        if np.isfinite(bounds[name]) and np.isfinite(bounds["highs"]):
                            diff = abs(bounds[name] - bounds["highs"])
                        else:  # both infeasible, or one proved what the other did not
                            diff = 0.0 if bounds[name] == bounds["highs"] else np.inf
                        rows[name]["max_bound_diff"] = max(rows[name]["max_bound_diff"], diff)
            results[case][sets] = {"milps": len(files), "time_limit": limit, **rows}
            print(f"{case}, MILPs of the {sets}: {len(files)} (one thread each"
                  f"{', seconds with the tightening before each' if sublevel else ''}"
                  f"{f', at most {limit:g} s each' if limit is not None else ''})")
            for name, r in rows.items():
                first = kinds[0][0]
                ratio = r["seconds"] / results[case][first]["highs"]["seconds"]
                print(f"  {name:<7} {r['seconds']:7.2f} s ({ratio:4.2f}x HiGHS on the {first})"
                      f"  nodes {r['nodes']:>7}  closed {r['closed']}/{len(files)}  largest gap "
                      f"{r['max_gap']:.2e}  max |bound - HiGHS| "
                      f"{r['max_bound_diff']:.1e}")  # fmt: skip
    print(f"load average after: {os.getloadavg()}")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": os.uname().nodename,
                                               "results": results}, indent=2))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
