"""The verifier's HiGHS options side by side: the reference pairs under each option set, one run.

    .venv/bin/python benchmarks/bench_highs_options.py [--cases si,di] [--repeats 1]
        [--workers 2] [--sets current,-pool,-restart,...] [--json PATH]

Each set is :data:`shield.verify.options.HIGHS_MIP_OPTIONS` with some options removed (back to
HiGHS's default): ``current`` all of them, ``-pool`` without the cut-pool limit, ``-restart`` with
restarts allowed, ``-pool-restart`` both (the options before the cut-pool limit), ``-nodecuts``
with cut separation below the root, ``-rinsrens`` with the RINS and RENS heuristics,
``defaults`` none of them; ``+heur0`` adds ``mip_heuristic_effort=0`` (no primal heuristics:
the pool's starts are the incumbents), ``+nopresolve`` turns presolve off, ``+nofj-noac``
turns off the feasibility jump heuristic and the analytic centre (an interior-point solve at the
root). Every set solves the
same 40 MILPs per pair (:func:`shield.verify.rebar.verify_pair`, the reference setup,
``--workers`` processes); the repeats are interleaved over the sets so a change of load hits all
of them. Printed per case and set: the median seconds, the ratio to the first set, the
branch-and-bound nodes and the largest
``|offset - reference|`` (every set must reproduce the reference: options only change the
search, the offsets are MIP dual bounds). The load average is printed before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_verify import CASES, SHARED  # noqa: E402  (the same reference cases)

import shield.verify.options as options  # noqa: E402
from rebar_env.scenarios import make_scenario  # noqa: E402
from shield.network import load_network  # noqa: E402
from shield.verify.rebar import verify_pair  # noqa: E402

DROPPED = {
    "current": (),
    "-pool": ("mip_pool_soft_limit",),
    "-restart": ("mip_allow_restart",),
    "-pool-restart": ("mip_pool_soft_limit", "mip_allow_restart"),
    "-nodecuts": ("mip_allow_cut_separation_at_nodes",),
    "-rinsrens": ("mip_heuristic_run_rins", "mip_heuristic_run_rens"),
    "defaults": tuple(options.HIGHS_MIP_OPTIONS),
}
"""Option set name -> the options of ``HIGHS_MIP_OPTIONS`` it leaves at HiGHS's defaults."""
ADDED: dict[str, dict] = {
    "+heur0": {"mip_heuristic_effort": 0.0},
    "+nopresolve": {"presolve": "off"},
    "+nofj-noac": {"mip_heuristic_run_feasibility_jump": False, "mip_find_analytic_centre": False},
}
"""Option set name -> options it adds to ``HIGHS_MIP_OPTIONS`` (every MILP, the slices' too)."""
SETS = [*DROPPED, *ADDED]


def _run(case: str, set_name: str, workers: int, ref: dict) -> dict:
    name, scenario = CASES[case]
    c = ref["cases"][name]
    system = make_scenario(scenario).system
    nets = [load_network(SHARED / q) for q in c["policies"]]
    D, ref_min = np.asarray(c["directions"]), np.asarray(c["min"])
    kept = dict(options.HIGHS_MIP_OPTIONS)
    try:
        for key in DROPPED.get(set_name, ()):
            options.HIGHS_MIP_OPTIONS.pop(key)
        options.HIGHS_MIP_OPTIONS.update(ADDED.get(set_name, {}))
        start = time.perf_counter()
        res = verify_pair(system, nets, 0, 1, D, next_state_in_domain=True, workers=workers)
        seconds = time.perf_counter() - start
    finally:
        options.HIGHS_MIP_OPTIONS.clear()
        options.HIGHS_MIP_OPTIONS.update(kept)
    step = res.steps[0]
    offsets = np.asarray(step.offsets, dtype=float)
    return {
        "seconds": seconds,
        "nodes": int(np.sum(step.profile.nodes)),
        "max_abs_error_vs_reference": float(np.max(np.abs(offsets - ref_min))),
        "max_offset_minus_reference": float(np.max(offsets - ref_min)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default="si,di", help="comma list of si, di")
    p.add_argument("--sets", default=",".join(DROPPED), help="comma list of " + ", ".join(SETS))
    p.add_argument("--repeats", type=int, default=1, help="interleaved runs per set")
    p.add_argument("--workers", type=int, default=2, help="processes for one pair's MILPs")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    sets = [s for s in args.sets.split(",") if s]
    for name in cases:
        if name not in CASES:
            p.error(f"--cases: unknown case {name!r} (choose from {', '.join(CASES)})")
    for name in sets:
        if name not in SETS:
            p.error(f"--sets: unknown set {name!r} (choose from {', '.join(SETS)})")
    ref = json.loads((SHARED / "rbpoa-reference.json").read_text())
    load_before = os.getloadavg()
    print(f"load average before: {tuple(round(x, 2) for x in load_before)}", flush=True)
    runs: dict[tuple[str, str], list[dict]] = {(c, s): [] for c in cases for s in sets}
    for rep in range(args.repeats):
        for case in cases:
            for name in sets:
                out = _run(case, name, args.workers, ref)
                runs[case, name].append(out)
                print(f"  repeat {rep} {case} {name}: {out['seconds']:.2f} s", flush=True)
    load_after = os.getloadavg()
    rows = []
    for case in cases:
        base = statistics.median(r["seconds"] for r in runs[case, sets[0]])
        for name in sets:
            rs = runs[case, name]
            med = statistics.median(r["seconds"] for r in rs)
            rows.append({
                "case": case, "set": name, "dropped": list(DROPPED.get(name, ())),
                "added": ADDED.get(name, {}),
                "seconds_median": round(med, 2), "ratio": round(med / base, 3),
                "seconds_all": [round(r["seconds"], 2) for r in rs], "nodes": rs[0]["nodes"],
                "max_abs_error_vs_reference": max(r["max_abs_error_vs_reference"] for r in rs),
                "max_offset_minus_reference": max(r["max_offset_minus_reference"] for r in rs),
            })  # fmt: skip
    print(f"load average after: {tuple(round(x, 2) for x in load_after)}; workers "
          f"{args.workers}, repeats {args.repeats}; ratio to {sets[0]!r}")  # fmt: skip
    print(f"{'case':5} {'set':13} {'seconds':>8} {'ratio':>6} {'nodes':>7} {'max|err|':>9}")
    for r in rows:
        print(f"{r['case']:5} {r['set']:13} {r['seconds_median']:8.2f} {r['ratio']:6.2f} "
              f"{r['nodes']:7d} {r['max_abs_error_vs_reference']:9.1e}")  # fmt: skip
    bad = [r for r in rows if r["max_abs_error_vs_reference"] > 1e-3
           or r["max_offset_minus_reference"] > 0]  # fmt: skip
    if args.json:
        Path(args.json).write_text(json.dumps({
            "options": options.HIGHS_MIP_OPTIONS, "load_before": load_before,
            "load_after": load_after, "workers": args.workers, "rows": rows,
        }, indent=1))  # fmt: skip
    if bad:
        print(f"FAILED: {[(r['case'], r['set']) for r in bad]} do not reproduce the reference")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
