"""Two ways to make ``vector-field-10``'s node proofs cheaper, measured and not kept (issue 17).

    .venv/bin/python benchmarks/probe_node_proofs.py incumbent [--part 20:40] [--below 50]
    .venv/bin/python benchmarks/probe_node_proofs.py triples [--part 0:20] [--angles 81,90,99]
        [--nodes 40]

Pair (0, 1) with the paper's [20, 20] policies, one part of the 40 directions of ``--method
leaves`` run as a worker runs it (:func:`shield.verify.cells.cell_offsets` with exact leaves,
the verifier's grid and options). Nearly every node MILP is cut off at the best member and
infeasible (:mod:`shield.verify.cell_exact`).

* ``incumbent``: HiGHS runs its randomized rounding after every root separation round while it
  has no incumbent, and a MILP cut off at the member never has one. Here a node MILP of fewer
  than ``--below`` binaries gets one: a binary ``e`` relaxes the target rows (``H Δ' <= d +
  M e``, ``M`` the rows' largest violation over the column bounds, plus 1) at a cost ``M_o e``
  (``M_o = 2 (v - b) + 1``, ``v`` the cutoff, ``b`` the least ``c . Δ`` of the node's boxes), and
  the incumbent is the box corner of value ``b``, measured without noise, on its linear piece
  (an LP with the binaries fixed, ``e = 1``). No point with ``e = 1`` beats it, so an
  infeasible node ends *optimal* with ``e = 1`` and a dual bound above ``v``; a node with a state
  below ``v`` ends with ``e = 0`` and the same optimum. The part runs twice side by side, two
  processes (escape and plain), and each prints its seconds, node MILPs and HiGHS seconds by
  status.
* ``triples``: the part runs once, recording each node MILP; then for up to ``--nodes`` nodes
  whose MILPs in the three directions ``--angles`` (degrees) were all infeasible, one MILP of
  the disjunction of the three cutoffs (binaries ``d_k``, ``c_k . Δ <= g_k + M_k (1 - d_k)``,
  ``sum d = 1``; the positions cut by the target only, the objective the middle direction) is
  solved against the three single MILPs again, in turn: one proof for the three directions.

A probe, not a verifier: it measures, and nothing it computes goes into a certificate.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import highspy
import numpy as np

from rebar_env import unit_directions
from shield.highs import new_highs
from shield.verify import cell_exact, cells
from shield.verify.cell_leaves import LeafLPs
from shield.verify.cell_steps import leaves_grid_width
from shield.verify.options import LEAF_MIP_OPTIONS, LEAF_OBBT_BINARIES
from shield.verify.rebar import MIP_ABS_GAP, MIP_REL_GAP
from shield.verify.search import DirectionOutcome, DirectionSolver

sys.path.insert(0, str(Path(__file__).resolve().parent))
from probe_exact_leaves import _setup  # noqa: E402

_MS = highspy.HighsModelStatus
_INT = highspy.HighsVarType.kInteger


def _run_part(part: tuple[int, int]) -> tuple[list[dict], dict, float]:
    """One part of ``--method leaves`` as a worker runs it, each node MILP recorded (its node,
    cutoff, direction, status, seconds); also the search's node LPs and cells."""
    system, nets, target = _setup()
    D = unit_directions(40)[part[0]:part[1]]
    rows: list[dict] = []
    ctx: dict = {}
    base, node_model = cell_exact.DirectionSolver, LeafLPs.node_model

    def recorded_model(self, ci, cj, a, b, **kw):
        ctx.update(leaves=self, ci=ci, cj=cj)
        t = time.perf_counter()
        model = node_model(self, ci, cj, a, b, **kw)
        rows.append({"build": time.perf_counter() - t, "node": (a, b), "cut": kw.get("cutoff")})
        return model

    class Recorded(base):  # type: ignore[misc, valid-type]
        def solve(self, c):
            t = time.perf_counter()
            out = super().solve(c)
            rows[-1].update(run=time.perf_counter() - t, status=out.status, c=np.array(c),
                            angle=round(float(np.degrees(np.arctan2(c[1], c[0]))) % 360))
            return out

    cell_exact.DirectionSolver, LeafLPs.node_model = Recorded, recorded_model
    t0 = time.thread_time()
    try:
        cells.cell_offsets(system, nets, 0, 1, D, target, max_rounds=0, exact_seconds=120.0,
                           initial_width=leaves_grid_width(target),
                           obbt_binaries=LEAF_OBBT_BINARIES)  # fmt: skip
    finally:
        cell_exact.DirectionSolver, LeafLPs.node_model = base, node_model
    return [r for r in rows if "run" in r], ctx, time.thread_time() - t0


def _options() -> dict:
    return {**LEAF_MIP_OPTIONS, "mip_rel_gap": MIP_REL_GAP, "mip_abs_gap": MIP_ABS_GAP,
            "time_limit": 10.0}  # fmt: skip


class EscapeSolver(DirectionSolver):
    """The node MILPs of ``incumbent``: below ``below`` binaries, with the escape binary and its
    incumbent (module docstring); otherwise the verifier's own."""

    below = 50
    counts = {"escape": 0, "no incumbent": 0}

    def __init__(self, model, options, sublevel=True, **kw):
        self._escape = model.cutoff is not None and 0 < model.n_binaries < self.below
        self.model, self.options = model, dict(options)
        if self._escape:
            self.sublevel, self.cols = False, model.objective_columns().astype(np.int32)
            self.pool_rel, self.pool_x, self._pieces = [], [], None
        else:
            super().__init__(model, options, sublevel, **kw)

    def _corner(self, c):
        """The state of the node's boxes of least ``c . (p_j - p_i)`` (others mid-X)."""
        m, nx = self.model, self.model.system.state_dim
        r = m.region
        s = 0.5 * (r.s_low + r.s_high)
        for agent, sign in ((m.j, 1.0), (m.i, -1.0)):
            own = slice(agent * nx, agent * nx + 2)
            s[own] = np.where(sign * c > 0, r.s_low[own], r.s_high[own])
        return s

    def solve(self, c):
        if not self._escape:
            return super().solve(c)
        t0, m = time.perf_counter(), self.model
        a, cols, cost = m.arrays, self.cols, m.direction_cost(c)
        rows = m.target_rows.astype(np.int32)
        big = np.empty(len(rows))
        for q, r in enumerate(rows):
            idx, val = a["idx"][a["ptr"][r]:a["ptr"][r + 1]], a["val"][a["ptr"][r]:a["ptr"][r + 1]]
            top = np.sum(np.where(val > 0, val * a["col_hi"][idx], val * a["col_lo"][idx]))
            big[q] = max(0.0, top - a["row_hi"][r]) + 1.0
        s = self._corner(c)
        pre, threshold, binary = m.switches()
        value_of: dict[int, float] = {}
        for agent in (m.i, m.j):
            net = m.nets[agent]
            for z_cols, z in zip([*net.z, net.v], m.networks[agent].pre_activations(s),
                                 strict=True):  # fmt: skip
                value_of.update(zip(z_cols.tolist(), z.tolist(), strict=True))
        pattern = np.array([value_of[int(col)] >= t for col, t in zip(pre, threshold,
                                                                      strict=True)], float)
        lp, e = m.to_highs_lp(), m.n_col
        integrality = lp.integrality_
        lp.integrality_ = []
        g = new_highs()
        g.passModel(lp)
        g.addCol(0.0, 1.0, 1.0, len(rows), rows, -big)
        g.changeColsBounds(len(binary), binary.astype(np.int32), pattern, pattern)
        g.changeColsCost(len(cols), cols, cost)
        g.run()
        if g.getModelStatus() != _MS.kOptimal:  # no incumbent: the verifier's MILP
            self.counts["no incumbent"] += 1
            self._escape = False
            DirectionSolver.__init__(self, m, self.options, False)
            return super().solve(c)
        self.counts["escape"] += 1
        x = np.asarray(g.getSolution().col_value)
        x[binary], x[e] = pattern, 1.0
        v = float(m.cutoff[1])
        lp.integrality_ = integrality
        h = new_highs(**self.options)
        h.passModel(lp)
        h.changeColsCost(len(cols), cols, cost)
        h.addCol(2.0 * max(0.0, v - float(cost @ x[cols])) + 1.0, 0.0, 1.0, len(rows), rows, -big)
        h.changeColsIntegrality(1, np.array([e], dtype=np.int32), np.array([_INT]))
        h.setSolution(len(x), np.arange(len(x), dtype=np.int32), x)
        h.run()
        ms, info = h.getModelStatus(), h.getInfo()
        bound, point = float(info.mip_dual_bound), None
        if info.primal_solution_status == highspy.kSolutionStatusFeasible:
            sol = np.asarray(h.getSolution().col_value)
            point = sol[:e].copy() if sol[e] < 0.5 else None
        if ms in (_MS.kOptimal, _MS.kTimeLimit) and bound > v:
            status = "infeasible"  # no state of the node with e = 0 below the cutoff
        elif ms == _MS.kOptimal and point is not None:
            status = "optimal"
        elif ms == _MS.kTimeLimit:
            status, bound = "time_limit", min(bound, v)
        else:
            status = "error:" + h.modelStatusToString(ms)
        if point is not None:
            self.add_start(point)
        return DirectionOutcome(status, bound, time.perf_counter() - t0,
                                int(info.mip_node_count),
                                None if point is None else self.witness(point), point,
                                os.getpid())  # fmt: skip


def _summary(name: str, rows: list[dict], seconds: float) -> None:
    print(f"{name}: {seconds:.1f} s of CPU, {len(rows)} node MILPs")
    for st in sorted({r["status"] for r in rows}):
        sel = [r for r in rows if r["status"] == st]
        print(f"  {st}: {len(sel)}, HiGHS {sum(r['run'] for r in sel):.1f} s (median "
              f"{np.median([r['run'] for r in sel]):.3f} s), build "
              f"{sum(r['build'] for r in sel):.1f} s")  # fmt: skip


def incumbent(part: tuple[int, int], below: int, variant: str | None) -> None:
    """The ``incumbent`` mode: both variants side by side (``variant=None``) or one of them."""
    if variant is None:
        args = [sys.executable, __file__, "incumbent", "--part", f"{part[0]}:{part[1]}",
                "--below", str(below), "--variant"]  # fmt: skip
        procs = [subprocess.Popen([*args, v]) for v in ("escape", "plain")]
        for p in procs:
            p.wait()
        return
    if variant == "escape":
        EscapeSolver.below = below
        cell_exact.DirectionSolver = EscapeSolver
    rows, _, seconds = _run_part(part)
    _summary(f"{variant} (part {part[0]}:{part[1]}, load {os.getloadavg()[0]:.1f})", rows, seconds)
    if variant == "escape":
        print(f"  node MILPs with the escape: {EscapeSolver.counts}")


def triples(part: tuple[int, int], angles: list[int], n_nodes: int) -> None:
    """The ``triples`` mode (module docstring)."""
    rows, ctx, seconds = _run_part(part)
    _summary(f"part {part[0]}:{part[1]}", rows, seconds)
    by: dict[tuple[int, int], dict[int, dict]] = {}
    for r in rows:
        if r["angle"] in angles:
            by.setdefault(r["node"], {})[r["angle"]] = r
    nodes = [n for n, d in by.items()
             if len(d) == len(angles) and all(r["status"] == "infeasible" for r in d.values())]
    print(f"{len(by)} nodes with MILPs at {angles} degrees, {len(nodes)} infeasible in all")
    leaves, ci, cj = ctx["leaves"], ctx["ci"], ctx["cj"]

    def solved(h) -> tuple[str, float]:
        t = time.perf_counter()
        h.run()
        return h.modelStatusToString(h.getModelStatus()), time.perf_counter() - t

    total = {"single": 0.0, "disjunction": 0.0}
    for n in nodes[:n_nodes]:
        rs = [by[n][a] for a in angles]
        singles = []
        for r in rs:
            m = leaves.node_model(ci, cj, *n, relax=False, cutoff=r["cut"],
                                  obbt_binaries=LEAF_OBBT_BINARIES)  # fmt: skip
            if m is None:
                singles.append(("infeasible (bound LPs)", 0.0))
                continue
            h = m.attach(new_highs(**_options()))
            cols = m.objective_columns().astype(np.int32)
            h.changeColsCost(len(cols), cols, m.direction_cost(r["c"]))
            singles.append(solved(h))
        m = leaves.node_model(ci, cj, *n, relax=False, cutoff=None)
        h = m.attach(new_highs(**_options()))
        cols = m.objective_columns().astype(np.int32)
        h.changeColsCost(len(cols), cols, m.direction_cost(rs[len(rs) // 2]["c"]))
        K, d0 = len(rs), m.n_col
        for _ in range(K):
            h.addCol(0.0, 0.0, 1.0, 0, np.array([], dtype=np.int32), np.array([]))
        h.changeColsIntegrality(K, np.arange(d0, d0 + K, dtype=np.int32), np.array([_INT] * K))
        lo, hi = m.arrays["col_lo"][cols], m.arrays["col_hi"][cols]
        for q, r in enumerate(rs):
            coef, goal = m.direction_cost(r["c"]), float(r["cut"][1])
            big = max(0.0, float(np.sum(np.where(coef > 0, coef * hi, coef * lo))) - goal) + 1.0
            idx = np.concatenate([cols, [d0 + q]]).astype(np.int32)
            h.addRow(-highspy.kHighsInf, goal + big, len(idx), idx, np.append(coef, big))
        h.addRow(1.0, 1.0, K, np.arange(d0, d0 + K, dtype=np.int32), np.ones(K))
        joint = solved(h)
        total["single"] += sum(s[1] for s in singles)
        total["disjunction"] += joint[1]
        print(f"  node {n}: singles {[s[0] for s in singles]} {sum(s[1] for s in singles):.3f} s"
              f" | disjunction {joint[0]} {joint[1]:.3f} s, {m.n_binaries} binaries")
    ratio = total["disjunction"] / max(total["single"], 1e-12)
    print(f"singles {total['single']:.2f} s, disjunctions {total['disjunction']:.2f} s "
          f"({ratio:.3f}x)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="mode", required=True)
    a = sub.add_parser("incumbent")
    a.add_argument("--part", default="20:40")
    a.add_argument("--below", type=int, default=50)
    a.add_argument("--variant", choices=("escape", "plain"), default=None,
                   help="run one variant here (default: both, side by side)")
    b = sub.add_parser("triples")
    b.add_argument("--part", default="0:20")
    b.add_argument("--angles", default="81,90,99")
    b.add_argument("--nodes", type=int, default=40)
    args = ap.parse_args()
    lo, hi = (int(x) for x in args.part.split(":"))
    if args.mode == "incumbent":
        incumbent((lo, hi), args.below, args.variant)
    else:
        triples((lo, hi), [int(x) for x in args.angles.split(",")], args.nodes)


if __name__ == "__main__":
    main()
