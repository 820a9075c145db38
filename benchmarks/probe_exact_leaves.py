"""What an exact search over cell pairs would cost on ``vector-field-10`` (issue 17, item 3).

    .venv/bin/python benchmarks/probe_exact_leaves.py size [--widths 4,2,1,0.5] [--nodes 8]
    .venv/bin/python benchmarks/probe_exact_leaves.py search [--width 2] [--directions 8]
        [--which 0,3] [--leaf-seconds 1] [--lp] [--budget 600]
    .venv/bin/python benchmarks/probe_exact_leaves.py pieces [--width 1] [--nodes 6] [--cap 3000]
    .venv/bin/python benchmarks/probe_exact_leaves.py milps [--part 20:40] [--every 15]
        [--rounds 2] [--obbt-binaries 60|none]

Pair (0, 1) with the paper's [20, 20] policies. A *node* is a pair of cells of the two agents'
own states (positions in a box of side ``width``, velocities and measurement errors whole); the
pair MILP restricted to a node (:meth:`shield.verify.cell_leaves.LeafLPs.node_model`: every
other agent anywhere in X) has far fewer binaries than the whole pair's 88.

* ``size``: random nodes per width: the node MILP's binaries and the seconds of one direction's
  MILP (limit 5 s).
* ``search``: a best-first search per direction over the cell search's first grid (no
  refinement rounds): take the node of lowest bound; with ``--lp`` first raise it by the node's
  LP bound; solve its MILP over ``c . Δ <= best member`` with a limit of ``--leaf-seconds``:
  infeasible, the node cannot beat the member (its bound becomes the member's value); optimal,
  its bound is exact (the MILP's point and the best point of its linear piece, kept 1e-5 inside
  the target, offered as members: the real policies check them);
  stopped, keep the dual bound and split the node. Ends when the lowest bound is within 1e-3 of
  the best member, or at ``--budget`` seconds. Prints MILPs, seconds and the gap left.
* ``pieces``: random non-empty nodes: how many linear pieces (activation patterns) of the node
  model are feasible, by a depth-first search over the binaries with LP feasibility (at most
  ``--cap`` LPs a node; ``+``: the cap was hit), the LPs and seconds it took.

* ``milps``: one part of ``--method leaves`` as a worker runs it (directions ``--part`` of 40,
  :func:`shield.verify.cells.cell_offsets` with exact leaves and the verifier's options, or
  another ``--obbt-binaries``): the node MILPs per direction, where their seconds go (building
  the model with its bound tightening, HiGHS), their statuses
  and branch-and-bound nodes; then every ``--every``-th node MILP, kept as it was solved, is
  solved again under each HiGHS option set of ``OPTION_SETS`` in turn (``--rounds`` rounds, the
  order alternating), with the ratio of the seconds per round and whether statuses and dual
  bounds agree.

A probe, not a verifier: it measures, and nothing it computes goes into a certificate.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from rebar_env import make_scenario, unit_directions
from rebar_env.geometry import Polygon
from shield.network import load_network
from shield.verify import cells
from shield.verify.cell_boxes import AgentCells
from shield.verify.cell_leaves import LeafLPs
from shield.verify.cell_members import Members, member_pieces
from shield.verify.cell_steps import leaves_grid_width
from shield.verify.options import LEAF_OBBT_BINARIES
from shield.verify.rebar import MIP_ABS_GAP, MIP_REL_GAP
from shield.verify.search import DirectionSolver
from shield.verify.uncertainty import noise_radius

POLICIES = (Path(__file__).resolve().parents[1] / ".." / "shared" / "reference" / "rebar-policies"
            / "potential_field_10_agent_20")  # fmt: skip
GAP = 1e-3


def _setup():
    system = make_scenario("vector-field-10").system
    nets = [load_network(POLICIES / f"avoid_agent_{k}.npz") for k in range(1, 11)]
    return system, nets, (system.collision.H, system.collision.d)


def _options(seconds: float) -> dict:
    return dict(mip_rel_gap=MIP_REL_GAP, mip_abs_gap=MIP_ABS_GAP, time_limit=seconds)


def size(widths: list[float], n_nodes: int, seed: int = 0) -> None:
    """Binaries and MILP seconds of random nodes per cell width."""
    system, nets, target = _setup()
    D = unit_directions(8)
    leaves = LeafLPs(system, nets, 0, 1, target)
    r = noise_radius(system)[:4]
    rng = np.random.default_rng(seed)
    for w in widths:
        ci, cj = AgentCells(system, nets[0], 0, D), AgentCells(system, nets[1], 1, D)
        rows = []
        for _ in range(n_nodes):
            p = rng.uniform(-10 + w, 10 - w, 2)
            q = p + rng.uniform(-1.5, 1.5, 2)  # a partner close enough to collide
            a, b = (cell.add(np.array([[*(x - w / 2), -1, -1, *-r]]),
                             np.array([[*(x + w / 2), 1, 1, *r]]))[0]
                    for cell, x in ((ci, p), (cj, q)))  # fmt: skip
            model = leaves.node_model(ci, cj, a, b, relax=False)
            t0 = time.perf_counter()
            out = DirectionSolver(model, _options(5.0), sublevel=False).solve(D[rng.integers(8)])
            rows.append((model.n_binaries, time.perf_counter() - t0, out.status))
        b, s = [x[0] for x in rows], [x[1] for x in rows]
        print(f"width {w}: binaries {min(b)}-{max(b)} (median {np.median(b):.1f}), MILP seconds "
              f"median {np.median(s):.2f} (max {max(s):.2f}), "
              f"{sum(x[2] == 'time_limit' for x in rows)} of {len(rows)} stopped at 5 s",
              flush=True)  # fmt: skip


def search(width: float, K: int, which: list[int], leaf_seconds: float, lp: bool,
           budget: float) -> None:  # fmt: skip
    """The best-first search of the module docstring, direction by direction."""
    system, nets, target = _setup()
    D = unit_directions(K)
    store = {}
    init = cells._PairNodes.__init__

    def keep(self, *a, **k):  # read the search's node store
        init(self, *a, **k)
        store["nodes"] = self

    cells._PairNodes.__init__ = keep
    t0 = time.perf_counter()
    try:
        res = cells.cell_offsets(system, nets, 0, 1, D, target, max_rounds=0,
                                 initial_width=width)  # fmt: skip
    finally:
        cells._PairNodes.__init__ = init
    nodes = store["nodes"]
    print(f"load {os.getloadavg()[0]:.1f}; grid of {width}: {nodes.n_alive} nodes in "
          f"{time.perf_counter() - t0:.1f} s; gaps to the members "
          f"{np.round(res.members_min - res.offsets, 3).tolist()}", flush=True)  # fmt: skip
    leaves = LeafLPs(system, nets, 0, 1, target)
    members = Members(system, nets, 0, 1, D, Polygon(*target))
    members.value = res.members_min.copy()
    pieces = member_pieces(system, nets, 0, 1, target)
    for k in which:
        c, t1 = D[k], time.perf_counter()
        milps = lps = infeasible = stopped = 0
        milp_seconds = 0.0
        exact: set[int] = set()
        while time.perf_counter() - t1 < budget:
            lb, best = nodes.lb[:, k], members.value[k]
            n = next((int(m) for m in np.argsort(lb) if int(m) not in exact), None)
            if n is None or not np.isfinite(lb[n]) or lb[n] >= best - GAP:
                break
            a, b = int(nodes.pi[n]), int(nodes.pj[n])
            if lp:
                got = leaves.bound(nodes.ci, nodes.cj, a, b, D, np.array([k]))
                lps += 1
                if got is None:
                    nodes.close(np.array([n]))
                    infeasible += 1
                    continue
                if got[0] > lb[n]:
                    nodes.lb[n, k] = got[0]
                    if got[0] >= best - GAP:
                        continue
            cut = (c, best + 1e-6 * (1 + abs(best)))
            model = leaves.node_model(nodes.ci, nodes.cj, a, b, relax=False, cutoff=cut)
            tm = time.perf_counter()
            out = DirectionSolver(model, _options(leaf_seconds), sublevel=False).solve(c)
            milp_seconds += time.perf_counter() - tm
            milps += 1
            if out.status == "infeasible":  # nothing of the node lies below the member
                nodes.lb[n, k] = max(nodes.lb[n, k], best)
                infeasible += 1
            elif out.status == "optimal":
                nodes.lb[n, k] = max(nodes.lb[n, k], out.dual_bound)
                exact.add(n)
                if out.witness is not None:  # the point, and its piece's best true member
                    s, ys = out.witness
                    members.offer(s[None], np.clip(ys[0] - s, -system.eps, system.eps)[None])
                    if pieces is not None:
                        y = ys[0].reshape(-1)
                        x = pieces.polish(pieces.pattern([y, y]), c)[1]
                        if x is not None:
                            s = np.clip(x[pieces.model.s].reshape(1, *s.shape), system.x_low,
                                        system.x_high)  # fmt: skip
                            e = np.clip(x[pieces.model.y[0]].reshape(s.shape) - s, -system.eps,
                                        system.eps)  # fmt: skip
                            members.offer(s, e)
            else:
                nodes.lb[n, k] = max(nodes.lb[n, k], out.dual_bound)
                stopped += 1
                nodes.split(np.array([n]))
        low = float(nodes.lb[:, k].min())
        print(f"direction {k}: bound {low:.4f}, best member {members.value[k]:.4f}, gap "
              f"{members.value[k] - low:.2e}; {milps} MILPs ({milp_seconds:.1f} s), {lps} LPs, "
              f"{infeasible} nodes below the member none, {stopped} stopped and split; "
              f"{time.perf_counter() - t1:.1f} s", flush=True)  # fmt: skip


def pieces(width: float, n_nodes: int, cap: int, seed: int = 1) -> None:
    """Feasible linear pieces of random nodes (the module docstring's ``pieces``)."""
    import highspy

    from shield.highs import new_highs

    system, nets, target = _setup()
    D = unit_directions(8)
    leaves = LeafLPs(system, nets, 0, 1, target)
    r = noise_radius(system)[:4]
    rng = np.random.default_rng(seed)
    ok = highspy.HighsModelStatus.kOptimal
    found = 0
    while found < n_nodes:
        ci, cj = AgentCells(system, nets[0], 0, D), AgentCells(system, nets[1], 1, D)
        p = rng.uniform(-8, 8, 2)
        q = p + rng.uniform(-2, 2, 2)
        a, b = (cell.add(np.array([[*(x - width / 2), -1, -1, *-r]]),
                         np.array([[*(x + width / 2), 1, 1, *r]]))[0]
                for cell, x in ((ci, p), (cj, q)))  # fmt: skip
        model = leaves.node_model(ci, cj, a, b, relax=False)
        lp = model.to_highs_lp()
        lp.integrality_ = []
        h = new_highs()
        h.passModel(lp)
        binary = model.switches()[2].astype(np.int32)
        h.run()
        if h.getModelStatus() != ok:
            continue  # an empty node
        found += 1
        t0, lps, feasible = time.perf_counter(), 0, 0
        stack = [(np.zeros(len(binary)), np.ones(len(binary)))]
        while stack and lps < cap:
            lo, hi = stack.pop()
            h.changeColsBounds(len(binary), binary, lo, hi)
            h.run()
            lps += 1
            if h.getModelStatus() != ok:
                continue
            x = np.asarray(h.getSolution().col_value)[binary]
            free = np.nonzero(lo != hi)[0]
            if not len(free):
                feasible += 1
                continue
            n = free[np.argmax(np.minimum(x[free], 1 - x[free]))]  # the most fractional
            for v in (0.0, 1.0):
                lo2, hi2 = lo.copy(), hi.copy()
                lo2[n] = hi2[n] = v
                stack.append((lo2, hi2))
        t = time.perf_counter() - t0
        print(f"node {found}: {len(binary)} binaries, {feasible}{'+' if stack else ''} feasible "
              f"pieces, {lps} LPs, {t:.2f} s ({1000 * t / lps:.2f} ms an LP)", flush=True)


OPTION_SETS = {
    "leaves": {},
    "+feasibility-jump+analytic-centre": {"mip_heuristic_run_feasibility_jump": True,
                                          "mip_find_analytic_centre": True},
    "+heuristic-effort-0": {"mip_heuristic_effort": 0.0},
}
"""``milps``: option sets over :data:`shield.verify.options.LEAF_MIP_OPTIONS` (the first is it)."""


def milps(part: tuple[int, int], every: int, rounds: int, obbt_binaries: int | None) -> None:
    """The node MILPs of one part of ``--method leaves`` (the module docstring's ``milps``)."""
    import highspy

    from shield.highs import new_highs
    from shield.verify import cell_exact
    from shield.verify.options import LEAF_MIP_OPTIONS

    system, nets, target = _setup()
    D = unit_directions(40)[part[0]:part[1]]
    rows, kept, solved = [], [], [0]
    base = cell_exact.DirectionSolver
    node_model = LeafLPs.node_model

    def timed_model(self, *a, **k):
        t = time.perf_counter()
        model = node_model(self, *a, **k)
        rows.append({"build": time.perf_counter() - t})
        return model

    class Timed(base):  # the verifier's own solver, timed and sampled
        def solve(self, c):
            t = time.perf_counter()
            out = super().solve(c)
            row = rows[-1]
            row.update(run=time.perf_counter() - t, status=out.status, nodes=out.nodes,
                       angle=round(float(np.degrees(np.arctan2(c[1], c[0]))) % 360))
            solved[0] += 1
            if solved[0] % every == 0:
                kept.append((self.h.getLp(), out.status))
            return out

    cell_exact.DirectionSolver, LeafLPs.node_model = Timed, timed_model
    t0 = time.perf_counter()
    try:
        res = cells.cell_offsets(system, nets, 0, 1, D, target, max_rounds=0, exact_seconds=120.0,
                                 initial_width=leaves_grid_width(target),  # as the verifier
                                 obbt_binaries=obbt_binaries)  # fmt: skip
    finally:
        cell_exact.DirectionSolver, LeafLPs.node_model = base, node_model
    rows = [r for r in rows if "run" in r]
    print(f"load {os.getloadavg()[0]:.1f}; part {part}: {time.perf_counter() - t0:.1f} s, "
          f"{len(rows)} node MILPs, largest gap {np.max(res.members_min - res.offsets):.2e}")
    per = {}
    for r in rows:
        per[r["angle"]] = per.get(r["angle"], 0) + 1
    print("MILPs per direction (degrees: count):", per)
    for st in sorted({r["status"] for r in rows}):
        sel = [r for r in rows if r["status"] == st]
        build = np.median([r["build"] for r in sel])
        print(f"  {st}: {len(sel)}, build (with bound tightening) median {build:.4f} s, "
              f"HiGHS median {np.median([r['run'] for r in sel]):.3f} s, "
              f"sum {sum(r['run'] for r in sel):.1f} s, B&B nodes median "
              f"{np.median([r['nodes'] for r in sel]):.0f}")  # fmt: skip
    options = {**LEAF_MIP_OPTIONS, "mip_rel_gap": MIP_REL_GAP, "mip_abs_gap": MIP_ABS_GAP,
               "time_limit": 10.0}  # fmt: skip
    names = list(OPTION_SETS)
    sec = {n: np.zeros((rounds, len(kept))) for n in names}
    out = {n: [] for n in names}
    for rnd in range(rounds):
        for m, (lp, _) in enumerate(kept):
            for n in names if (m + rnd) % 2 == 0 else names[::-1]:
                h = new_highs(**{**options, **OPTION_SETS[n]})
                h.passModel(lp)
                t = time.perf_counter()
                h.run()
                sec[n][rnd, m] = time.perf_counter() - t
                if rnd == 0:
                    out[n].append((h.getModelStatus(), h.getInfo().mip_dual_bound))
    ok = highspy.HighsModelStatus.kInfeasible
    print(f"{len(kept)} node MILPs ({sum(o[0] == ok for o in out[names[0]])} infeasible) under "
          f"each option set, {rounds} rounds; ratio of the seconds per round:")
    for n in names:
        same = sum(a[0] == b[0] and (a[0] == ok or abs(a[1] - b[1]) <= 1e-6)
                   for a, b in zip(out[n], out[names[0]], strict=True))  # fmt: skip
        print(f"  {n:36s} {np.round(sec[n].sum(axis=1), 2)} s, ratio "
              f"{np.round(sec[n].sum(axis=1) / sec[names[0]].sum(axis=1), 3)}, same status and "
              f"bound {same}/{len(kept)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="mode", required=True)
    a = sub.add_parser("size")
    a.add_argument("--widths", default="4,2,1,0.5")
    a.add_argument("--nodes", type=int, default=8)
    b = sub.add_parser("search")
    b.add_argument("--width", type=float, default=2.0)
    b.add_argument("--directions", type=int, default=8)
    b.add_argument("--which", default="0,3")
    b.add_argument("--leaf-seconds", type=float, default=1.0)
    b.add_argument("--lp", action="store_true")
    b.add_argument("--budget", type=float, default=600.0)
    c = sub.add_parser("pieces")
    c.add_argument("--width", type=float, default=1.0)
    c.add_argument("--nodes", type=int, default=6)
    c.add_argument("--cap", type=int, default=3000)
    m = sub.add_parser("milps")
    m.add_argument("--part", default="20:40")
    m.add_argument("--every", type=int, default=15)
    m.add_argument("--rounds", type=int, default=2)
    m.add_argument("--obbt-binaries", default=str(LEAF_OBBT_BINARIES),
                   help="node MILPs of this many binaries or more tighten their bounds first "
                   "(LEAF_OBBT_BINARIES; 'none': never)")
    args = ap.parse_args()
    if args.mode == "milps":
        lo, hi = (int(x) for x in args.part.split(":"))
        obbt = None if args.obbt_binaries == "none" else int(args.obbt_binaries)
        milps((lo, hi), args.every, args.rounds, obbt)
    elif args.mode == "pieces":
        pieces(args.width, args.nodes, args.cap)
    elif args.mode == "size":
        size([float(w) for w in args.widths.split(",")], args.nodes)
    else:
        search(args.width, args.directions, [int(k) for k in args.which.split(",")],
               args.leaf_seconds, args.lp, args.budget)  # fmt: skip


if __name__ == "__main__":
    main()
