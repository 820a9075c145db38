"""Seconds per pair of the verifier on the reference cases, beside the paper's Gurobi seconds.

    .venv/bin/python benchmarks/bench_verify.py [--json PATH] [--vector-field] [--directions N]

For each reference case (``shared/reference/rbpoa-reference.json``, its own 40 directions,
``next_state_in_domain`` on as in its setup) it runs :func:`shield.rebar.verify_pair` once and
prints the profile (OBBT, model build, branch and bound per direction), binaries before/after
OBBT, the largest deviation from the reference offsets, and the ratio to the reference's
``gurobi_seconds_on_2_core_machine``. ``--vector-field`` adds one pair (0, 1) of the
``vector-field-10`` scenario with the shared potential-field policies (no reference offsets).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rebar_env.geometry import unit_directions  # noqa: E402
from rebar_env.scenarios import make_scenario  # noqa: E402
from shield.network import load_network  # noqa: E402
from shield.rebar import verify_pair  # noqa: E402

SHARED = ROOT.parent / "shared" / "reference"
CASES = {"single_integrator_epoch19": "rvo-pair-si", "double_integrator_epoch15": "rvo-pair-di"}


def _profile(res) -> dict:
    st = res.steps[0]
    t = np.asarray(st.seconds_milp)
    return {
        "seconds": round(res.seconds, 3),
        "seconds_obbt": round(st.seconds_obbt, 3),
        "seconds_build": round(st.seconds_build, 4),
        "seconds_milp_total": round(float(t.sum()), 3),
        "seconds_milp_median": round(float(np.median(t)), 3),
        "seconds_milp_max": round(float(t.max()), 3),
        "nodes_total": int(np.sum(st.nodes)),
        "binaries_interval": st.binaries_interval,
        "binaries_obbt": st.binaries,
        "obbt_lps": st.obbt_lps,
        "directions": len(st.offsets),
        "verified_safe": res.verified_safe,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--vector-field", action="store_true", help="also one vector-field-10 pair")
    p.add_argument("--directions", type=int, default=40, help="directions for vector-field")
    args = p.parse_args(argv)
    ref_file = SHARED / "rbpoa-reference.json"
    if not ref_file.is_file():
        print(f"reference not found: {ref_file}", file=sys.stderr)
        return 2
    ref = json.loads(ref_file.read_text())
    rows = {}
    for case, scen in CASES.items():
        c = ref["cases"][case]
        system = make_scenario(scen).system
        nets = [load_network(SHARED / q) for q in c["policies"]]
        res = verify_pair(system, nets, 0, 1, np.asarray(c["directions"]),
                          next_state_in_domain=True)  # fmt: skip
        row = _profile(res)
        err = np.asarray(res.steps[0].offsets, float) - np.asarray(c["min"])
        row["max_abs_error_vs_reference"] = float(np.max(np.abs(err)))
        row["max_offset_minus_reference"] = float(np.max(err))
        row["gurobi_seconds_on_2_core_machine"] = c["gurobi_seconds_on_2_core_machine"]
        row["ratio_to_gurobi"] = round(res.seconds / c["gurobi_seconds_on_2_core_machine"], 3)
        rows[case] = row
        print(f"{case}: {row}", flush=True)
    if args.vector_field:
        system = make_scenario("vector-field-10").system
        folder = SHARED / "rebar-policies" / "potential_field_10_agent_20"
        nets = [load_network(folder / f"avoid_agent_{k}.npz") for k in range(1, 11)]
        res = verify_pair(system, nets, 0, 1, unit_directions(args.directions))
        rows["vector_field_10_pair_0_1"] = _profile(res)
        print(f"vector-field-10 (0, 1): {rows['vector_field_10_pair_0_1']}", flush=True)
    print(f"\n{'case':<28} {'ours s':>8} {'gurobi s':>9} {'ratio':>6} {'bin':>8} {'max err':>9}")
    for name, r in rows.items():
        g = r.get("gurobi_seconds_on_2_core_machine")
        print(f"{name:<28} {r['seconds']:8.1f} {g if g else '-':>9} "
              f"{r.get('ratio_to_gurobi', '-'):>6} "
              f"{r['binaries_interval']:>3}->{r['binaries_obbt']:<3} "
              f"{r.get('max_abs_error_vs_reference', float('nan')):9.1e}")  # fmt: skip
    if args.json:
        out = {"machine": platform.processor() or platform.machine(), "results": rows}
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
