"""The cell search with and without its LP phase on the deciding nodes, alternately in one run.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_cell_leaves.py [--seconds 60] [--directions 40]
        [--ref-seconds 10] [--repeats 1] [--json PATH]

Runs :func:`shield.verify.cells.cell_offsets` on pair (0, 1) of ``vector-field-10`` (the paper's
[20, 20] potential-field policies, ``--directions`` directions, ``--seconds`` each) with
``lp_leaves`` off and on, alternating, and prints per run the RBPOA's area and the gap of each
offset to the best member found (median, max), the rounds, the open nodes and what the LP phase
did. Then the single/double integrator reference pairs (their own 40 directions,
``--ref-seconds`` each), whose exact minima are known: the largest ``offset - reference`` (must
be <= 0: the cells are a relaxation) and the median gap ``reference - offset``. The machine load
is printed: absolute figures from a loaded machine are labelled as such; compare the two arms.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rebar_env.geometry import Polygon, unit_directions  # noqa: E402
from rebar_env.scenarios import make_scenario  # noqa: E402
from shield.network import load_network  # noqa: E402
from shield.verify.cells import cell_offsets  # noqa: E402

SHARED = ROOT.parent / "shared" / "reference"
REF = {"si": ("single_integrator_epoch19", "rvo-pair-si"),
       "di": ("double_integrator_epoch15", "rvo-pair-di")}  # fmt: skip


def _area(D: np.ndarray, off: np.ndarray) -> float:
    if not np.all(np.isfinite(off)):
        return float("nan")
    return float(Polygon(-D, -off).area)


def _row(res, D, ref_min=None) -> dict:
    gap = res.members_min - res.offsets
    row = {
        "seconds": round(res.seconds, 2), "rounds": res.rounds, "open_nodes": res.pairs,
        "stopped_by": res.stopped_by, "area": round(_area(D, res.offsets), 4),
        "gap_median": round(float(np.median(gap)), 4), "gap_max": round(float(np.max(gap)), 4),
        "leaves": None if res.leaves is None else dataclasses.asdict(res.leaves),
    }  # fmt: skip
    if ref_min is not None:
        row["max_offset_minus_reference"] = float(np.max(res.offsets - ref_min))
        row["reference_gap_median"] = round(float(np.median(ref_min - res.offsets)), 5)
        row["reference_gap_max"] = round(float(np.max(ref_min - res.offsets)), 5)
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--directions", type=int, default=40)
    p.add_argument("--ref-seconds", type=float, default=10.0)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--cases", default="vf,si,di")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    print(f"load average before: {os.getloadavg()}", flush=True)
    out: dict[str, list] = {}
    ref = json.loads((SHARED / "rbpoa-reference.json").read_text())
    for name in cases:
        if name == "vf":
            system = make_scenario("vector-field-10").system
            folder = SHARED / "rebar-policies" / "potential_field_10_agent_20"
            nets = [load_network(folder / f"avoid_agent_{k}.npz") for k in range(1, 11)]
            D, ref_min, secs = unit_directions(args.directions), None, args.seconds
        else:
            c = ref["cases"][REF[name][0]]
            system = make_scenario(REF[name][1]).system
            nets = [load_network(SHARED / q) for q in c["policies"]]
            D, ref_min, secs = np.asarray(c["directions"]), np.asarray(c["min"]), args.ref_seconds
        target = (system.collision.H, system.collision.d)
        for rep in range(args.repeats):
            for on in (False, True):
                res = cell_offsets(system, nets, 0, 1, D, target, time_limit=secs, lp_leaves=on)
                row = _row(res, D, ref_min)
                row["lp_leaves"], row["repeat"] = on, rep
                out.setdefault(name, []).append(row)
                print(f"{name} lp_leaves={on}: {row}", flush=True)
    print(f"load average after: {os.getloadavg()}")
    for name, rows in out.items():
        for on in (False, True):
            rs = [r for r in rows if r["lp_leaves"] == on]
            print(f"{name:<3} lp_leaves={on!s:<5} area {np.median([r['area'] for r in rs]):.4f} "
                  f"gap median {np.median([r['gap_median'] for r in rs]):.4f} "
                  f"max {np.median([r['gap_max'] for r in rs]):.4f} "
                  f"rounds {np.median([r['rounds'] for r in rs]):.0f}"
                  + (f" max offset-ref {max(r['max_offset_minus_reference'] for r in rs):.2e}"
                     f" ref gap median {np.median([r['reference_gap_median'] for r in rs]):.4f}"
                     if name != "vf" else ""))  # fmt: skip
    if args.json:
        Path(args.json).write_text(json.dumps({"load": os.getloadavg(), "runs": out}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
