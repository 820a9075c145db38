"""Seconds per pair of the verifier on the reference cases, beside the paper's Gurobi seconds.

    .venv/bin/python benchmarks/bench_verify.py [--json PATH] [--repeats R] [--workers W]
        [--cases si,di,vf] [--directions N] [--method milp|cells] [--time-limit S]

Cases: ``si``/``di`` are the reference pairs of ``shared/reference/rbpoa-reference.json`` (their
own 40 directions, one step, ``next_state_in_domain`` on as in the reference setup); ``vf`` is the
pair (0, 1) of ``vector-field-10`` with the shared potential-field policies (``--directions``
directions, default setup). Each case runs :func:`shield.verify.rebar.verify_pair` ``--repeats``
times and prints the median seconds, the reference's ``gurobi_seconds_on_2_core_machine`` and the
ratio, the largest ``|offset - reference|`` and ``offset - reference`` (reference cases), the
binaries (interval -> after OBBT), and the profile of the median run (OBBT, MILP wall time, sum
of per-direction MILP seconds, nodes). The machine load (``os.getloadavg``) is printed and saved
before and after: figures taken on a loaded machine are not comparable.

``--method cells`` runs the cell verifier instead (:mod:`shield.cells`, ``--time-limit`` seconds
per step, default 60) and also prints the RBPOA's area, the trivial relative-displacement box's
area and the gap between each offset and the best true member of the set the search found
(the exact minimum lies in between).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rebar_env.geometry import unit_directions  # noqa: E402
from rebar_env.scenarios import make_scenario  # noqa: E402
from shield.network import load_network  # noqa: E402
from shield.verify.rbpua import one_step_reach  # noqa: E402
from shield.verify.rebar import verify_pair  # noqa: E402

SHARED = ROOT.parent / "shared" / "reference"
CASES = {
    "si": ("single_integrator_epoch19", "rvo-pair-si"),
    "di": ("double_integrator_epoch15", "rvo-pair-di"),
}
VF_GUROBI_SECONDS = 33 * 60.0
"""The released code's time for one vector-field-10 pair (about 33 minutes, issue 5)."""


def _profile(res) -> dict:
    st = res.steps[0].profile
    t = np.asarray(st.seconds_milp)
    return {
        "seconds": round(res.seconds, 3),
        "seconds_obbt": round(st.seconds_obbt, 3),
        "seconds_milp_wall": round(st.seconds_wall_milp, 3),
        "seconds_milp_sum": round(float(t.sum()), 3),
        "seconds_milp_median": round(float(np.median(t)), 3),
        "seconds_milp_max": round(float(t.max()), 3),
        "nodes_total": int(np.sum(st.nodes)),
        "binaries_interval": st.binaries_interval,
        "binaries": st.binaries,
        "obbt_lps": st.obbt_lps,
        "directions": len(res.steps[0].offsets),
        "verified_safe": res.verified_safe,
    }


def _run_case(name: str, args, ref: dict) -> dict:
    if name == "vf":
        system = make_scenario("vector-field-10").system
        folder = SHARED / "rebar-policies" / "potential_field_10_agent_20"
        nets = [load_network(folder / f"avoid_agent_{k}.npz") for k in range(1, 11)]
        D, ref_min, gurobi, nsid = unit_directions(args.directions), None, VF_GUROBI_SECONDS, False
    else:
        case, scen = CASES[name]
        c = ref["cases"][case]
        system = make_scenario(scen).system
        nets = [load_network(SHARED / q) for q in c["policies"]]
        D, ref_min = np.asarray(c["directions"]), np.asarray(c["min"])
        gurobi, nsid = c["gurobi_seconds_on_2_core_machine"], True
    runs = []
    for _ in range(args.repeats):
        res = verify_pair(system, nets, 0, 1, D, next_state_in_domain=nsid, workers=args.workers,
                          method=args.method, time_limit=args.time_limit)  # fmt: skip
        runs.append(res)
        print(f"  {name}: {res.seconds:.2f} s", flush=True)
    secs = [r.seconds for r in runs]
    med = runs[int(np.argsort(secs)[len(secs) // 2])]
    row = _profile(med)
    row["seconds"] = round(float(np.median(secs)), 3)
    row["seconds_all"] = [round(s, 3) for s in secs]
    row["gurobi_seconds_on_2_core_machine"] = gurobi
    row["ratio_to_gurobi"] = round(row["seconds"] / gurobi, 4)
    row["method"] = args.method
    st = med.steps[0]
    if st.profile.members_min is not None and not st.empty:
        off = np.array(st.offsets, float)
        members = np.array([np.inf if m is None else m for m in st.profile.members_min])
        gap = members - off
        row["area"] = round(st.polygon.area, 3)
        reach = one_step_reach(system, 0) + one_step_reach(system, 1)
        v = system.collision.vertices
        row["trivial_area"] = round(float(np.prod(v.max(0) - v.min(0) + 2 * reach)), 3)
        row["gap_to_members_median"] = round(float(np.median(gap)), 4)
        row["gap_to_members_max"] = round(float(np.max(gap)), 4)
    if ref_min is not None:
        off = np.array([np.nan if o is None else o for o in med.steps[0].offsets], float)
        err = off - ref_min
        row["max_abs_error_vs_reference"] = float(np.max(np.abs(err)))
        row["max_offset_minus_reference"] = float(np.max(err))
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--repeats", type=int, default=1, help="runs per case (the median is shown)")
    p.add_argument("--workers", type=int, default=2, help="processes for one pair's MILPs")
    p.add_argument("--cases", default="si,di", help="comma list of si, di, vf")
    p.add_argument("--directions", type=int, default=40, help="directions for vf")
    p.add_argument("--method", choices=("milp", "cells"), default="milp", help="the verifier")
    p.add_argument(
        "--time-limit",
        type=float,
        default=None,
        help="seconds per MILP (milp) or per step (cells, default 60)",
    )
    args = p.parse_args(argv)
    ref_file = SHARED / "rbpoa-reference.json"
    if not ref_file.is_file():
        print(f"reference not found: {ref_file}", file=sys.stderr)
        return 2
    ref = json.loads(ref_file.read_text())
    names = [c.strip() for c in args.cases.split(",") if c.strip()]
    bad = [c for c in names if c not in (*CASES, "vf")]
    if bad:
        print(f"--cases: unknown {bad}; choose from si, di, vf", file=sys.stderr)
        return 2
    load_before = os.getloadavg()
    print(f"load average before: {load_before}", flush=True)
    rows = {}
    for name in names:
        rows[name] = _run_case(name, args, ref)
        print(f"{name}: {rows[name]}", flush=True)
    load_after = os.getloadavg()
    print(f"\nload average after: {load_after}; workers {args.workers}, repeats {args.repeats}")
    print(f"{'case':<6} {'ours s':>8} {'gurobi s':>9} {'ratio':>7} {'binaries':>9} {'max|err|':>9}")
    for name, r in rows.items():
        err = r.get("max_abs_error_vs_reference")
        binaries = ("-" if r.get("method") == "cells"  # the cell search has no MILP binaries
                    else f"{r['binaries_interval']}->{r['binaries']}")  # fmt: skip
        print(f"{name:<6} {r['seconds']:8.2f} {r['gurobi_seconds_on_2_core_machine']:9.1f} "
              f"{r['ratio_to_gurobi']:7.3f} {binaries:>9} "
              f"{'-' if err is None else f'{err:.1e}':>9}")  # fmt: skip
        if "area" in r:
            print(f"       cells: area {r['area']} (trivial box {r['trivial_area']}), gap to the "
                  f"best member found: median {r['gap_to_members_median']}, "
                  f"max {r['gap_to_members_max']}")  # fmt: skip
    if args.json:
        out = {
            "machine": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "load_before": load_before,
            "load_after": load_after,
            "workers": args.workers,
            "repeats": args.repeats,
            "results": rows,
        }
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
