"""``rebar train-bc``: behavior cloning of verifiable ReLU policies, one file per agent."""

from __future__ import annotations

import argparse
from pathlib import Path

from training.commands._util import add_common, int_list, scenario_of, table
from training.configs import BCConfig

NAME = "train-bc"
HELP = "clone an expert into ReLU policies the verifier reads (agent_<i>.npz + .json)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rebar train-bc``."""
    add_common(parser)
    d = BCConfig()
    parser.add_argument("--expert", default="default", help="expert name (default: scenario's)")
    parser.add_argument(
        "--out", default=None, help="output directory (default: runs/bc-<scenario>)"
    )
    parser.add_argument(
        "--data", default=None, help="use this dataset (.npz) instead of collecting"
    )
    parser.add_argument(
        "--samples", type=int, default=2_000_000, help="uniform samples to collect (default: 2e6)"
    )
    parser.add_argument(
        "--rollout-episodes", type=int, default=0, help="add states of N expert episodes"
    )
    parser.add_argument("--dagger", type=int, default=0, help="DAgger rounds after the first fit")
    parser.add_argument(
        "--dagger-episodes", type=int, default=200, help="learner episodes per DAgger round"
    )
    parser.add_argument(
        "--hidden",
        type=int_list,
        default=None,
        help="hidden sizes, e.g. 10,10 (default: 10,10 for two agents, 20,20 otherwise)",
    )
    parser.add_argument("--shared", action="store_true", help="one network for all agents")
    parser.add_argument("--epochs", type=int, default=d.epochs, help="max epochs")
    parser.add_argument("--batch-size", type=int, default=d.batch_size, help="minibatch size")
    parser.add_argument("--lr", type=float, default=d.lr, help="Adam learning rate")
    parser.add_argument("--weight-decay", type=float, default=d.weight_decay, help="weight decay")
    parser.add_argument("--patience", type=int, default=d.patience, help="early-stop patience")
    parser.add_argument("--val-fraction", type=float, default=d.val_fraction, help="held out")


def run(args: argparse.Namespace) -> int:
    """Collect (or load) data, train, save the policies and ``summary.json``, print a table."""
    from training.bc import dagger, train_bc  # torch: loaded by the command that needs it
    from training.datasets import collect_rollouts, collect_uniform, get_expert, load_dataset

    scenario = scenario_of(args)
    expert = get_expert(args.expert, scenario)
    name = scenario.expert if args.expert == "default" else args.expert
    out = Path(args.out or f"runs/bc-{scenario.name}")
    if args.data:
        ds = load_dataset(args.data, scenario)
    else:
        if args.samples < 1 and args.rollout_episodes < 1:
            raise ValueError("--samples and --rollout-episodes are both 0: no data")
        ds = None
        if args.samples > 0:
            ds = collect_uniform(scenario, expert, args.samples, args.seed, progress=args.progress)
        if args.rollout_episodes > 0:
            roll = collect_rollouts(
                scenario, expert, args.rollout_episodes, args.seed + 1, progress=args.progress
            )
            ds = roll if ds is None else ds.concat(roll)
        ds.meta["expert"] = name
    config = BCConfig(
        hidden_sizes=args.hidden,
        shared=args.shared,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        weight_decay=args.weight_decay,
        patience=args.patience,
        val_fraction=args.val_fraction,
        seed=args.seed,
        progress=args.progress,
    )
    if args.dagger > 0:
        result, ds = dagger(
            scenario,
            expert,
            ds,
            config,
            iterations=args.dagger,
            episodes=args.dagger_episodes,
            seed=args.seed + 100,
            out_dir=out,
        )
    else:
        result = train_bc(scenario, ds, config, out)
    s = result.summary
    rows = [
        ("scenario", s["scenario"]),
        ("expert", s["expert"]),
        ("data size", s["data_size"]),
        ("hidden sizes", s["hidden_sizes"]),
        ("val loss (MSE)", s["val_loss"]),
        ("train loss (MSE)", s["train_loss"]),
        ("mean-prediction val loss", s["baseline_val_loss"]),
        ("wall time (s)", s["wall_time_s"]),
        ("policies", str(out)),
    ]
    for a in s["agents"]:
        rows.append((f"agent_{a['agent']} val / epochs", f"{a['val_loss']:.6g} / {a['epochs']}"))
    print(table(rows, "rebar train-bc"))
    return 0
