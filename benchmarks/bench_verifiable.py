"""Training for verification (issue 18): plain BC against ``--verifiable`` BC, side by side.

    .venv/bin/python benchmarks/bench_verifiable.py [--scenarios rvo-pair-si,rvo-pair-di]
        [--samples 2000000] [--rollout-episodes 0] [--epochs 60] [--episodes 100]
        [--repeats 1] [--out runs/bench-verifiable] [--json PATH]

For each scenario: one dataset (uniform samples, plus expert rollouts if asked, one seed),
both variants trained on it with the same seed and sizes (:func:`training.bc.train_bc`, the
library call of ``rebar train-bc``), then for each ``rebar verify`` as a user runs it
(``python -m training.cli verify``, 40 directions, one step, default method, workers and
backend, no cache), timed from outside, the two variants alternating ``--repeats`` times (the
median kept), so the ratio verifiable / plain is measured in one run under the same load. The
table: the binaries the verifier needs (:func:`training.stability.verifier_binaries`), verify
seconds and their ratio, the RBPOA's area, validation MSE, and the goal and collision rates of
``--episodes`` seeded episodes of each pair (:func:`training.episodes.run_episodes`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from rebar_env.scenarios import make_scenario
from shield.certificate.rbpoa import polygon_from_offsets
from training.bc import BCConfig, train_bc
from training.datasets import collect_rollouts, collect_uniform, get_expert
from training.episodes import run_episodes

VARIANTS = ("plain", "verifiable")


def verify_cli(scenario: str, policies: Path, out: Path) -> dict:
    """One ``rebar verify`` (40 directions, one step) of the pair in ``policies``, timed."""
    cmd = [sys.executable, "-m", "training.cli", "verify", "--scenario", scenario,
           "--policies", str(policies / "agent_0.npz"), str(policies / "agent_1.npz"),
           "--directions", "40", "--out", str(out), "--no-cache", "--no-progress"]  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr}")
    step = json.loads(out.read_text())["pairs"][0]["steps"][0]
    poly = polygon_from_offsets(step["directions"], step["offsets"])
    return {
        "seconds": seconds,
        "area": None if poly is None else float(poly.area),
        "exact": sum(st in ("optimal", "implied", "infeasible") for st in step["status"]),
        "statuses": sorted(set(step["status"])),
    }


def run_scenario(name: str, a: argparse.Namespace, root: Path) -> dict:
    """Data, both trainings, both verifications and both episode sets of one scenario."""
    scen = make_scenario(name)
    expert = get_expert("default", scen)
    data = collect_uniform(scen, expert, a.samples, seed=a.seed, progress=False)
    if a.rollout_episodes > 0:
        data = data.concat(collect_rollouts(scen, expert, a.rollout_episodes, a.seed + 1,
                                            progress=False))  # fmt: skip
    row: dict = {"scenario": name, "data_size": len(data)}
    for variant in VARIANTS:
        extra = json.loads(a.verifiable_config) if variant == "verifiable" else {}
        cfg = BCConfig(epochs=a.epochs, seed=a.seed, progress=False, threads=1,
                       verifiable=variant == "verifiable", **extra)  # fmt: skip
        t0 = time.perf_counter()
        res = train_bc(scen, data, cfg, root / f"{name}-{variant}")
        own = run_episodes(scen, res.policies, a.episodes, a.seed, expert=expert, progress=False)
        b = res.summary["verifier_binaries"][0]
        row[variant] = {
            "train_seconds": time.perf_counter() - t0,
            "val_loss": res.summary["val_loss"],
            "binaries": b["binaries"],
            "unstable": b["unstable"],
            "hidden": b["hidden"],
            "goal_rate": own["goal_reach_rate"],
            "collision_rate": own["collision_rate"],
            "imitation_mse": own["imitation_mse"],
            "verify": [],
        }
        print(f"{name} {variant}: trained, {b['binaries']} binaries, goals "
              f"{own['goal_reach_rate']:.0%}, collisions {own['collision_rate']:.0%}",
              flush=True)  # fmt: skip
    for r in range(a.repeats):
        for variant in VARIANTS if r % 2 == 0 else VARIANTS[::-1]:
            v = verify_cli(name, root / f"{name}-{variant}", root / f"{name}-{variant}.cert.json")
            row[variant]["verify"].append(v)
            print(f"{name} {variant}: verify {v['seconds']:.1f} s, area {v['area']}", flush=True)
    for variant in VARIANTS:
        runs = row[variant]["verify"]
        row[variant]["verify_seconds"] = statistics.median(v["seconds"] for v in runs)
        row[variant]["area"] = runs[-1]["area"]
        row[variant]["exact"] = runs[-1]["exact"]
    row["time_ratio"] = row["verifiable"]["verify_seconds"] / row["plain"]["verify_seconds"]
    pa, va = row["plain"]["area"], row["verifiable"]["area"]
    row["area_ratio"] = None if not pa or va is None else va / pa
    return row


def table(rows: list[dict], a: argparse.Namespace) -> str:
    """The markdown table of docs/benchmarks.md."""
    lines = [
        f"sizes: {a.samples} uniform samples + {a.rollout_episodes} expert episodes, "
        f"{a.epochs} max epochs, default hidden sizes, seed {a.seed}; {a.episodes} episodes; "
        f"verify: 40 directions, one step, median of {a.repeats} alternating runs; "
        f"verifiable settings {a.verifiable_config}",
        "",
        "| scenario | variant | binaries | verify s | ratio | exact directions | RBPOA area | "
        "val MSE | goals | collisions |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        for variant in VARIANTS:
            v = row[variant]
            ratio = f"{row['time_ratio']:.2f}x" if variant == "verifiable" else "1"
            area = "-" if v["area"] is None else f"{v['area']:.3f}"
            if variant == "verifiable" and row["area_ratio"] is not None:
                area += f" ({row['area_ratio']:.2f}x)"
            lines.append(
                f"| {row['scenario']} | {variant} | {v['binaries']} | {v['verify_seconds']:.1f} | "
                f"{ratio} | {v['exact']}/40 | {area} | {v['val_loss']:.4f} | "
                f"{v['goal_rate']:.0%} | {v['collision_rate']:.0%} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", default="rvo-pair-si,rvo-pair-di", help="comma list")
    p.add_argument("--samples", type=int, default=2_000_000, help="uniform samples (CLI default)")
    p.add_argument("--rollout-episodes", type=int, default=0, help="expert episodes added")
    p.add_argument("--epochs", type=int, default=BCConfig().epochs, help="max epochs")
    p.add_argument("--episodes", type=int, default=100, help="seeded episodes per pair")
    p.add_argument("--repeats", type=int, default=1, help="alternating verify runs per variant")
    p.add_argument("--seed", type=int, default=0, help="data, training and episode seed")
    p.add_argument("--out", default="runs/bench-verifiable", help="policies and certificates")
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--verifiable-config", default="{}",
                   help='BCConfig fields of the verifiable variant, JSON (default: {}, the '
                   'defaults of rebar train-bc --verifiable)')  # fmt: skip
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    root = Path(a.out)
    root.mkdir(parents=True, exist_ok=True)
    print(f"load before {os.getloadavg()[0]:.2f}", flush=True)
    rows = [run_scenario(s, a, root) for s in a.scenarios.split(",")]
    print(f"load after {os.getloadavg()[0]:.2f}")
    text = table(rows, a)
    print(text)
    if a.json:
        Path(a.json).write_text(json.dumps({"args": vars(a), "rows": rows}, indent=1,
                                           default=float))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
