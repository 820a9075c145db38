"""`rebar verify` on the reference pairs, as a user runs it: the whole command, timed from outside.

    .venv/bin/python benchmarks/bench_verify_cli.py [--cases si,di,vf] [--repeats R] [--json PATH]
    .venv/bin/python benchmarks/bench_vs.py --baseline e4bb68b --this-script --rounds 3 \\
        -- bench_verify_cli.py

Each case runs ``python -m training.cli verify`` on the reference pair (its policies, the 40
directions ``--directions 40`` gives, which are the reference's up to its 1e-7 for exact zeros,
``--next-state-in-domain`` as in the reference setup, default workers and backend, no cache) in
the current folder's tree, and records the wall seconds of the whole command, the largest
``|offset - reference|`` and ``offset - reference`` (directions matched by angle), the nodes and
the processes each step's profile records. The case ``vf`` runs pair (0, 1) of
``vector-field-10`` with the paper's [20, 20] policies (``--pairs 0-1``, every other option at its
default: ``--method auto``), whose MILPs stop at their time limit; it records the seconds, the
RBPOA's area and the largest gap to a witness. ``vf-leaves`` runs the same with ``--method
leaves`` (exact leaves, 120 s a direction at most) and also records the seconds of each part
of the directions (one per worker), shortest first. The machine load is printed before and after.

Under :mod:`bench_vs` with ``--this-script`` the same file runs in the baseline tree's folder, so
the command timed there is the baseline's own ``rebar verify``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "reference"
CASES = {
    "si": ("single_integrator_epoch19", "rvo-pair-si"),
    "di": ("double_integrator_epoch15", "rvo-pair-di"),
}
VF_POLICIES = [SHARED / "rebar-policies" / "potential_field_10_agent_20" / f"avoid_agent_{k}.npz"
               for k in range(1, 11)]  # fmt: skip


def _angles(D: np.ndarray) -> np.ndarray:
    return np.round(np.degrees(np.arctan2(D[:, 1], D[:, 0])) % 360.0, 4)


def _verify(cmd: list[str]) -> float:
    """Run a ``rebar verify`` command; its wall seconds."""
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr}")
    return seconds


def run_vf(folder: Path, method: str | None = None) -> dict:
    """One ``rebar verify`` of pair (0, 1) of ``vector-field-10`` (paper's policies, defaults;
    ``method``: ``--method`` given)."""
    from rebar_env.geometry import Polygon

    out = folder / f"vf-{method or 'auto'}.json"  # one per case: a run refuses another's --out
    cmd = [sys.executable, "-m", "training.cli", "verify", "--scenario", "vector-field-10",
           "--policies", *map(str, VF_POLICIES), "--pairs", "0-1", "--out", str(out),
           "--no-cache", "--no-progress"]  # fmt: skip
    if method is not None:
        cmd += ["--method", method]
    seconds = _verify(cmd)
    step = json.loads(out.read_text())["pairs"][0]["steps"][0]
    D = np.asarray(step["directions"], float)
    off = np.array([np.nan if o is None else o for o in step["offsets"]], float)
    values = [np.nan if w is None else float(w["value"])
              for w in step.get("witnesses") or [None] * len(D)]  # fmt: skip
    profile = step.get("profile", {})
    ok = np.isfinite(off)
    out = {
        "seconds": round(seconds, 3),
        "area": float(Polygon(-D[ok], -off[ok]).area) if ok.all() else float("nan"),
        "max_gap_to_witness": float(np.nanmax(np.asarray(values) - off)),
        "processes": int(profile.get("processes", 0)),
    }
    if method == "leaves":  # each part records its seconds / its directions on each of them
        per = np.asarray(profile.get("seconds_milp", []), float)
        cuts = np.flatnonzero(np.diff(per) != 0.0) + 1
        parts = [float(p.sum()) for p in np.split(per, cuts)] if len(per) else []
        out["part_seconds"] = sorted(round(p, 1) for p in parts)
    return out


def run_case(name: str, ref: dict, folder: Path) -> dict:
    """One ``rebar verify`` of case ``name`` in the current folder's tree."""
    if name == "vf":
        return run_vf(folder)
    if name == "vf-leaves":
        return run_vf(folder, "leaves")
    case, scenario = CASES[name]
    c = ref["cases"][case]
    out = folder / f"{name}.json"
    cmd = [sys.executable, "-m", "training.cli", "verify", "--scenario", scenario,
           "--policies", *[str(SHARED / q) for q in c["policies"]], "--directions", "40",
           "--next-state-in-domain", "--out", str(out), "--no-cache", "--no-progress"]  # fmt: skip
    seconds = _verify(cmd)
    cert = json.loads(out.read_text())
    step = cert["pairs"][0]["steps"][0]
    D = np.asarray(step["directions"], float)
    off = np.array([np.nan if o is None else o for o in step["offsets"]], float)
    ref_by_angle = dict(zip(_angles(np.asarray(c["directions"], float)), c["min"], strict=True))
    err = off - np.array([ref_by_angle[a] for a in _angles(D)])
    profile = step.get("profile", {})
    return {
        "seconds": round(seconds, 3),
        "max_abs_error_vs_reference": float(np.max(np.abs(err))),
        "max_offset_minus_reference": float(np.max(err)),
        "nodes_total": int(sum(profile.get("nodes", []))),
        "processes": int(profile.get("processes", 0)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default="si,di", help="comma list of si, di, vf, vf-leaves")
    p.add_argument("--repeats", type=int, default=1, help="runs per case (the median is kept)")
    p.add_argument("--json", default=None, help="write the results here")
    a = p.parse_args(argv)
    ref = json.loads((SHARED / "rbpoa-reference.json").read_text())
    load = {"before": os.getloadavg()}
    print(f"tree {Path.cwd()}; load before {load['before'][0]:.2f}", flush=True)
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="bench-verify-cli-") as tmp:
        for name in [x.strip() for x in a.cases.split(",") if x.strip()]:
            runs = [run_case(name, ref, Path(tmp)) for _ in range(a.repeats)]
            runs.sort(key=lambda r: r["seconds"])
            row = runs[len(runs) // 2]
            row["seconds_all"] = [r["seconds"] for r in runs]
            results[name] = row
            if name.startswith("vf"):
                print(f"{name}: rebar verify {row['seconds']:.2f} s (median of {a.repeats}), area "
                      f"{row['area']:.3f}, max gap to a witness {row['max_gap_to_witness']:.3f}",
                      flush=True)  # fmt: skip
                continue
            print(f"{name}: rebar verify {row['seconds']:.2f} s (median of {a.repeats}), "
                  f"{row['processes']} process(es) solved MILPs, nodes {row['nodes_total']}, "
                  f"max |offset - reference| {row['max_abs_error_vs_reference']:.2e}, "
                  f"max offset - reference {row['max_offset_minus_reference']:.2e}",
                  flush=True)  # fmt: skip
    load["after"] = os.getloadavg()
    print(f"load after {load['after'][0]:.2f}")
    if a.json:
        Path(a.json).write_text(json.dumps({"cases": results, "load": load}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
