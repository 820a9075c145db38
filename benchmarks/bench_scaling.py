"""ReBAR-MA scaling: seconds per pair and in total for 2, 5, 10, 20 agents; pool and Ray speed-ups.

    .venv/bin/python benchmarks/bench_scaling.py [--json PATH] [--agents 2,5,10,20] [--subset 8]
        [--repeats 3] [--speedup-agents 5] [--workers 2] [--no-ray]

For each N it trains small policies by our own behavior cloning on ``vector-field-N`` (the paper's
scaling scenario: ``make_scenario("vector-field-10", n_agents=N)``; one hidden layer of
``--hidden`` ReLUs per agent reading the whole joint state, ``--samples`` uniform samples,
``--epochs`` epochs, seed 0; policies saved under ``--policy-dir``), then verifies its pairs with
``--directions`` directions, one step, no time limit, no cache:

* **per pair** -- every pair when there are at most ``--subset`` pairs, else a fixed random subset
  of ``--subset`` pairs (seed 0, listed in the JSON); seconds per pair are the pairs' own
  ``seconds`` (one process, :func:`shield.verify.rebar.verify_pair`'s wall time), median and range;
  the total for all ``N (N - 1) / 2`` pairs is *measured* when every pair ran and otherwise
  *extrapolated* as ``median x pairs`` (labelled ``"total_kind": "extrapolated"``);
* **speed-up** -- on the pairs of ``--speedup-agents`` agents, the wall time of one process
  (``backend="serial"``), of the ``spawn`` process pool with ``--workers`` workers, and of a
  local Ray cluster with ``--workers`` CPUs (started once before the timed runs; its start-up is
  reported separately), ``--repeats`` times each, interleaved; medians and ratios. Beside the
  wall times, ``pairs_in_flight`` is the sum of the pairs' own seconds over the wall time: how
  many pairs ran at once on average (about ``--workers`` when cores are free; the wall-time
  speed-up only follows it when nobody else is using the cores).

Run it from a frozen copy of the code when others edit the verifier (``git archive HEAD | tar -x
-C /tmp/snap``, then ``PYTHONPATH=/tmp/snap .venv/bin/python /tmp/snap/benchmarks/...``): workers
refuse to mix verifier versions. The machine is shared: the load average (``os.getloadavg``) is
recorded before and after every measurement. The certificates of all backends are checked equal
(timings aside).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rebar_env.geometry import unit_directions  # noqa: E402
from rebar_env.scenarios import make_scenario  # noqa: E402
from shield.certificate import strip_timings  # noqa: E402
from shield.network import load_network  # noqa: E402
from shield.verify import VerifyOptions, run_verification, verifier_source_hash  # noqa: E402


def _ints(text: str) -> list[int]:
    return [int(t) for t in text.split(",") if t.strip()]


def _load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def _uptime() -> str:
    try:
        done = subprocess.run(["uptime"], capture_output=True, text=True, check=False)
        return done.stdout.strip()
    except OSError:
        return ""


def _policies(n: int, args: argparse.Namespace) -> tuple[list[str], dict]:
    """Train (or reuse) the BC policies of ``vector-field-n``; their paths and the BC summary."""
    out = Path(args.policy_dir) / f"bc-vector-field-{n}"
    paths = [str(out / f"agent_{a}.npz") for a in range(n)]
    summary_file = out / "summary.json"
    if summary_file.is_file() and all(Path(p).is_file() for p in paths) and not args.retrain:
        s = json.loads(summary_file.read_text())
        return paths, {k: s.get(k) for k in ("val_loss", "baseline_val_loss")}
    # imported here, not at the top: the pool's spawn-ed workers re-import this script, and need
    # no torch
    from training.bc import BCConfig, train_bc
    from training.datasets import collect_uniform

    scenario = make_scenario("vector-field-10", n_agents=n)
    t0 = time.perf_counter()
    data = collect_uniform(scenario, "default", args.samples, seed=0, progress=False)
    config = BCConfig(hidden_sizes=_ints(args.hidden), epochs=args.epochs, seed=0, progress=False)
    res = train_bc(scenario, data, config, out)
    s = res.summary
    summary = {"val_loss": s["val_loss"], "baseline_val_loss": s["baseline_val_loss"],
               "seconds": round(time.perf_counter() - t0, 1)}  # fmt: skip
    return paths, summary


def _verify(system, nets, paths, D, pairs, backend: str, workers: int, tmp: Path) -> tuple:
    out = tmp / f"cert-{backend}-{time.monotonic_ns()}.json"
    t0 = time.perf_counter()
    rep = run_verification(system, nets, paths, D, out, pairs=pairs, options=VerifyOptions(),
                           backend=backend, workers=workers, cache=None)  # fmt: skip
    wall = time.perf_counter() - t0
    return wall, rep.certificate.to_dict()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--agents", type=_ints, default=[2, 5, 10, 20], help="agent counts")
    p.add_argument("--subset", type=int, default=10, help="pairs measured when there are more")
    p.add_argument("--speedup-agents", type=int, default=5, help="N of the speed-up runs")
    p.add_argument("--repeats", type=int, default=5, help="repeats of each speed-up run")
    p.add_argument("--workers", type=int, default=2, help="pool processes / Ray CPUs")
    p.add_argument("--no-ray", action="store_true", help="skip the Ray runs")
    p.add_argument("--directions", type=int, default=8, help="facet directions")
    p.add_argument("--hidden", default="8", help="BC hidden sizes (default 8: one layer)")
    p.add_argument("--samples", type=int, default=40_000, help="BC uniform samples")
    p.add_argument("--epochs", type=int, default=25, help="BC epochs")
    p.add_argument(
        "--policy-dir",
        default=str(ROOT / "runs" / "bench-scaling"),
        help="where the BC policies are written (reused if present)",
    )
    p.add_argument("--retrain", action="store_true", help="train even if policies exist")
    args = p.parse_args(argv)

    D = unit_directions(args.directions)
    result: dict = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "uptime_start": _uptime(),
        },  # fmt: skip
        "setup": {
            "scenario": "vector-field-N",
            "hidden": _ints(args.hidden),
            "bc_samples": args.samples,
            "bc_epochs": args.epochs,
            "directions": args.directions,
            "steps": 1,
            "time_limit": None,
            "subset": args.subset,
            "workers": args.workers,
            "verifier_source_hash": verifier_source_hash(),
        },  # fmt: skip
        "scaling": [],
    }
    with tempfile.TemporaryDirectory(prefix="bench-scaling-") as tmpdir:
        tmp = Path(tmpdir)
        speed_pairs = None
        systems = {}
        for n in sorted(set(args.agents) | {args.speedup_agents}):
            paths, bc = _policies(n, args)
            system = make_scenario("vector-field-10", n_agents=n).system
            nets = [load_network(q, input_dim=system.joint_state_dim) for q in paths]
            systems[n] = (system, nets, paths)
            if n not in args.agents:
                continue
            all_pairs = system.pairs
            if len(all_pairs) <= args.subset:
                pairs, kind = all_pairs, "measured"
            else:
                pick = np.sort(np.random.default_rng(0).choice(len(all_pairs), args.subset,
                                                               replace=False))  # fmt: skip
                pairs, kind = [all_pairs[k] for k in pick], "extrapolated"
            load0 = _load()
            wall, cert = _verify(system, nets, paths, D, pairs, "serial", 1, tmp)
            secs = [e["seconds"] for e in cert["pairs"]]
            med = statistics.median(secs)
            total = sum(secs) if kind == "measured" else med * len(all_pairs)
            row = {
                "agents": n, "pairs_total": len(all_pairs), "pairs_measured": len(pairs),
                "pairs": [list(q) for q in pairs], "bc": bc,
                "seconds_per_pair_median": round(med, 3),
                "seconds_per_pair_min": round(min(secs), 3),
                "seconds_per_pair_max": round(max(secs), 3),
                "seconds_total_one_process": round(total, 1), "total_kind": kind,
                "binaries_median": statistics.median(
                    e["steps"][0]["profile"]["binaries"] for e in cert["pairs"]),
                "verified_safe_pairs": sum(e["verified_safe"] for e in cert["pairs"]),
                "wall_seconds": round(wall, 2), "load_before": load0, "load_after": _load(),
            }  # fmt: skip
            result["scaling"].append(row)
            print(json.dumps({k: v for k, v in row.items() if k != "pairs"}), flush=True)

        # -- speed-up on the same pairs: one process, the pool, Ray ------------------------------
        n = args.speedup_agents
        system, nets, paths = systems[n]
        speed_pairs = system.pairs
        runs: dict[str, list[float]] = {"serial": [], "process": [], "ray": []}
        busy: dict[str, list[float]] = {"serial": [], "process": [], "ray": []}
        loads: list[list[float]] = []
        certs = {}
        ray_start = None
        if not args.no_ray:
            import ray

            t0 = time.perf_counter()
            ray.init(num_cpus=args.workers, include_dashboard=False, log_to_driver=False,
                     logging_level="ERROR")  # fmt: skip
            ray_start = time.perf_counter() - t0
        try:
            for _ in range(args.repeats):
                for backend in ("serial", "process", "ray"):
                    if backend == "ray" and args.no_ray:
                        continue
                    loads.append(_load())
                    workers = 1 if backend == "serial" else args.workers
                    wall, cert = _verify(system, nets, paths, D, speed_pairs, backend, workers, tmp)
                    runs[backend].append(round(wall, 2))
                    busy[backend].append(round(sum(e["seconds"] for e in cert["pairs"]) / wall, 2))
                    certs.setdefault(backend, strip_timings(cert))
                    print(f"speed-up run {backend}: {wall:.1f} s (load {loads[-1]})", flush=True)
        finally:
            if not args.no_ray:
                ray.shutdown()
        loads.append(_load())
        same = all(c == certs["serial"] for c in certs.values())
        med = {b: statistics.median(v) for b, v in runs.items() if v}
        result["speedup"] = {
            "agents": n, "pairs": len(speed_pairs), "workers": args.workers,
            "wall_seconds": runs, "median_seconds": {b: round(v, 2) for b, v in med.items()},
            "pairs_in_flight": busy,
            "speedup_process_pool": round(med["serial"] / med["process"], 2),
            "speedup_ray": round(med["serial"] / med["ray"], 2) if "ray" in med else None,
            "ray_init_seconds": None if ray_start is None else round(ray_start, 1),
            "certificates_equal_apart_from_timings": same, "load_samples": loads,
        }  # fmt: skip
    result["machine"]["uptime_end"] = _uptime()
    print(json.dumps(result["speedup"]), flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
        print(f"-> {args.json}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
