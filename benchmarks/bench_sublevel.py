"""Sublevel sets on and off: one reference step's search in one process, alternating.

    .venv/bin/python benchmarks/bench_sublevel.py [--cases si,di] [--rounds 2] [--layers 0]
        [--json PATH]

For each case, the step's bounds are computed once (interval arithmetic and the pair's OBBT, as
``rebar verify`` does), then the step's whole search (:class:`shield.verify.search.StepSearch`,
40 directions, the reference setup) runs in this process with each direction's MILP over its
sublevel set (``on``) and over the whole set (``off``), in alternating order (on, off, off, on,
...). Prints the seconds, the branch-and-bound nodes, the implied directions and the largest
``|dual bound - reference|`` of each run, and the median ratio on / off of the rounds.
``--layers`` sets the layers tightened over the slices
(:data:`shield.verify.search.SUBLEVEL_LAYERS`, comma list).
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

import shield.verify.search as search  # noqa: E402
from rebar_env.scenarios import make_scenario  # noqa: E402
from shield.network import load_network  # noqa: E402
from shield.verify.options import HIGHS_MIP_OPTIONS, MIP_ABS_GAP, MIP_REL_GAP  # noqa: E402
from shield.verify.rebar import step_bounds  # noqa: E402
from shield.verify.uncertainty import full_region  # noqa: E402

SHARED = ROOT.parent / "shared" / "reference"
CASES = {"si": ("single_integrator_epoch19", "rvo-pair-si"),
         "di": ("double_integrator_epoch15", "rvo-pair-di")}  # fmt: skip


def run_case(name: str, rounds: int) -> dict:
    """``rounds`` alternating pairs of on/off runs of case ``name``'s step search."""
    ref = json.loads((SHARED / "rbpoa-reference.json").read_text())
    case, scenario = CASES[name]
    c = ref["cases"][case]
    system = make_scenario(scenario).system
    nets = [load_network(SHARED / q) for q in c["policies"]]
    D, ref_min = np.asarray(c["directions"]), np.asarray(c["min"])
    target = (system.collision.H, system.collision.d)
    region = full_region(system, 0, 1, target)
    bounds, _, _ = step_bounds(system, nets, 0, 1, target, region, True, True, 1)
    options = {**HIGHS_MIP_OPTIONS, "mip_rel_gap": MIP_REL_GAP, "mip_abs_gap": MIP_ABS_GAP}
    runs: dict[str, list[dict]] = {"on": [], "off": []}
    for r in range(rounds):
        for label in ("on", "off") if r % 2 == 0 else ("off", "on"):
            spec = search.StepSpec(system, nets, 0, 1, target, bounds, region, True, options,
                                   sublevel=label == "on")  # fmt: skip
            t0 = time.perf_counter()
            step = search.StepSearch(spec, D, seeds=1)
            out = step.run_here()
            seconds = time.perf_counter() - t0
            dual = np.array([out[k].dual_bound for k in range(len(D))])
            row = {"seconds": round(seconds, 3), "nodes": sum(o.nodes for o in out.values()),
                   "implied": sum(o.status == "implied" for o in out.values()),
                   "sublevel_milps": sum(o.sublevel for o in out.values()),
                   "max_abs_error_vs_reference": float(np.max(np.abs(dual - ref_min)))}  # fmt: skip
            runs[label].append(row)
            print(f"  {name} {label:>3}: {seconds:6.2f} s, nodes {row['nodes']:>6}, implied "
                  f"{row['implied']}, MILPs over a slice {row['sublevel_milps']}, max |bound - "
                  f"reference| {row['max_abs_error_vs_reference']:.1e}", flush=True)  # fmt: skip
    ratio = [a["seconds"] / b["seconds"] for a, b in zip(runs["on"], runs["off"], strict=True)]
    nodes = runs["on"][0]["nodes"] / max(1, runs["off"][0]["nodes"])
    print(f"{name}: on / off {statistics.median(ratio):.3f} (range {min(ratio):.3f}-"
          f"{max(ratio):.3f}), nodes {nodes:.3f}")  # fmt: skip
    return {"runs": runs, "ratio_seconds": statistics.median(ratio), "ratio_nodes": nodes}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default="si,di", help="comma list of si, di")
    p.add_argument("--rounds", type=int, default=2, help="on/off pairs per case")
    p.add_argument("--layers", default=None, help="layers tightened over a slice, e.g. 0,1")
    p.add_argument("--json", default=None, help="write the figures here")
    args = p.parse_args(argv)
    if args.layers:
        search.SUBLEVEL_LAYERS = tuple(int(k) for k in args.layers.split(","))
    print(f"load average before: {os.getloadavg()}; layers {search.SUBLEVEL_LAYERS}")
    results = {name: run_case(name, args.rounds) for name in args.cases.split(",")}
    print(f"load average after: {os.getloadavg()}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
