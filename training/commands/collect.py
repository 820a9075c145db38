"""``rebar collect``: (observation, expert action) pairs from the domain and/or expert rollouts."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from training.commands._util import add_common, scenario_of, table, write_summary

NAME = "collect"
HELP = "collect a behavior-cloning dataset (uniform states in X and/or expert rollouts)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rebar collect``."""
    add_common(parser)
    parser.add_argument("--expert", default="default", help="expert name (default: scenario's)")
    parser.add_argument(
        "--samples", type=int, default=2_000_000, help="uniform samples (default: 2,000,000)"
    )
    parser.add_argument(
        "--rollout-episodes",
        type=int,
        default=0,
        help="also add the states of this many expert episodes (default: 0)",
    )
    parser.add_argument(
        "--out", required=True, help="dataset file (.npz); a .json summary is written beside it"
    )


def run(args: argparse.Namespace) -> int:
    """Collect, save atomically, print a table, write the JSON summary."""
    from training.datasets import collect_rollouts, collect_uniform, get_expert

    scenario = scenario_of(args)
    expert = get_expert(args.expert, scenario)
    name = scenario.expert if args.expert == "default" else args.expert
    out = Path(args.out)
    if out.suffix != ".npz":
        raise ValueError(f"--out: the dataset file must end in .npz, got {out}")
    start = time.perf_counter()
    ds = None
    if args.samples > 0:
        ds = collect_uniform(scenario, expert, args.samples, args.seed, progress=args.progress)
        ds.meta["expert"] = name
    if args.rollout_episodes > 0:
        roll = collect_rollouts(
            scenario, expert, args.rollout_episodes, args.seed + 1, progress=args.progress
        )
        roll.meta["expert"] = name
        ds = roll if ds is None else ds.concat(roll)
    if ds is None:
        raise ValueError("--samples and --rollout-episodes are both 0: nothing to collect")
    ds.save(out)
    summary = {
        "dataset": str(out),
        "scenario": scenario.name,
        "expert": name,
        "seed": args.seed,
        "n_samples": len(ds),
        "obs_shape": list(ds.obs.shape),
        "actions_shape": list(ds.actions.shape),
        "sources": ds.meta.get("sources", []),
        "wall_time_s": time.perf_counter() - start,
    }
    write_summary(str(out.with_suffix(".json")), summary)
    keys = ("dataset", "scenario", "expert", "seed", "n_samples", "wall_time_s")
    print(table([(k, summary[k]) for k in keys], "rebar collect"))
    return 0
