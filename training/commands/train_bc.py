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
    v = parser.add_argument_group(
        "training for verification",
        "ReLU-stability and L1 terms, then pruning and a masked fine-tune (docs/train.md)",
    )
    v.add_argument(
        "--verifiable",
        action="store_true",
        help="train for verification: fewer unstable neurons (binaries), faster rebar verify",
    )
    v.add_argument(
        "--stability-weight",
        type=float,
        default=d.stability_weight,
        help=f"weight of the ReLU-stability term (default {d.stability_weight})",
    )
    v.add_argument(
        "--stability-boxes",
        type=int,
        default=d.stability_boxes,
        help=f"boxes around training states per minibatch (default {d.stability_boxes})",
    )
    v.add_argument(
        "--stability-box-fraction",
        type=float,
        default=d.stability_box_fraction,
        help="half-width of those boxes, share of the domain's half-width "
        f"(default {d.stability_box_fraction})",
    )
    v.add_argument(
        "--l1-weight",
        type=float,
        default=d.l1_weight,
        help=f"weight of the L1 term (default {d.l1_weight})",
    )
    v.add_argument(
        "--prune-fraction",
        type=float,
        default=d.prune_fraction,
        help=f"share of the weights pruned to zero (default {d.prune_fraction})",
    )
    v.add_argument(
        "--finetune-epochs",
        type=int,
        default=d.finetune_epochs,
        help=f"fine-tune epochs after pruning (default {d.finetune_epochs})",
    )
    v.add_argument(
        "--stabilise-tolerance",
        type=float,
        default=d.stabilise_tolerance,
        help="last tightening pass: move the verifier's unstable neurons to one side of zero "
        "while each agent's validation MSE rises by at most this share "
        f"(default {d.stabilise_tolerance}; 0: off)",
    )
    parser.add_argument(
        "--eval-episodes",
        type=int,
        default=100,
        help="seeded episodes of the trained policies at the end: their own collision and goal "
        "rates, and a warning when they make a poor backup for the shield (0: skip)",
    )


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
        verifiable=args.verifiable,
        stability_weight=args.stability_weight,
        stability_boxes=args.stability_boxes,
        stability_box_fraction=args.stability_box_fraction,
        l1_weight=args.l1_weight,
        prune_fraction=args.prune_fraction,
        finetune_epochs=args.finetune_epochs,
        stabilise_tolerance=args.stabilise_tolerance,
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
        if args.verifiable:
            rows.append((f"agent_{a['agent']} pruned weights",
                         f"{a['pruned_weights']} of {a['weights']}"))  # fmt: skip
            if s.get("stabilised") is not None:
                rows.append((f"agent_{a['agent']} neurons stabilised (last pass)",
                             len(a["stabilised_neurons"])))  # fmt: skip
    kind = "verifiable" if args.verifiable else "plain"
    for b in s["verifier_binaries"]:
        i, j = b["agents"]
        rows.append((
            f"verifier binaries, pair {i}-{j} ({kind})",
            f"{b['binaries']} (unstable neurons {b['unstable'][0]} + {b['unstable'][1]} of "
            f"{b['hidden'][0]} + {b['hidden'][1]}; interval bounds only: {b['interval']})",
        ))  # fmt: skip
    warning = None
    if args.eval_episodes > 0:
        from training.episodes import run_episodes

        own = run_episodes(scenario, result.policies, args.eval_episodes, args.seed,
                           expert=expert, progress=args.progress, desc="own episodes")  # fmt: skip
        rows += [
            (f"own episodes ({args.eval_episodes}): collisions", f"{own['collision_rate']:.1%}"),
            ("own episodes: all goals reached", f"{own['goal_reach_rate']:.1%}"),
            ("own episodes: imitation MSE", own["imitation_mse"]),
        ]
        warning = backup_warning(own)
    print(table(rows, "rebar train-bc"))
    if warning:
        print(warning)
    return 0


POOR_COLLISIONS = 0.02
"""A pair that collides in more of its own episodes than this is a poor backup."""
POOR_GOALS = 0.9
"""A pair that reaches its goals in fewer of its own episodes than this is a poor backup."""


def backup_warning(own: dict) -> str | None:
    """The warning for a trained pair that makes a poor backup of the runtime shield (``None``:
    a good one): it collides in more than 2% of its own episodes or reaches its goals in fewer
    than 90%.

    :param own: the pair's own :func:`training.episodes.run_episodes` metrics.
    """
    if own["collision_rate"] <= POOR_COLLISIONS and own["goal_reach_rate"] >= POOR_GOALS:
        return None
    return (
        f"warning: these policies collide in {own['collision_rate']:.0%} of their own episodes "
        f"and reach their goals in {own['goal_reach_rate']:.0%}: a poor backup for the runtime "
        "shield (it can only vouch for states the backup handles). Train with more data, e.g. "
        "--samples 500000 --rollout-episodes 2000 --hidden 8,8 --epochs 40 (docs/train.md)"
    )
