"""``rebar rollout``: run episodes of a policy set (expert or a directory), report metrics."""

from __future__ import annotations

import argparse

from training.commands._util import add_common, scenario_of, table, write_summary
from training.rollout import evaluate, record_gif, resolve_policy

NAME = "rollout"
HELP = "evaluate a policy set: collision, goal-reach, episode length, return, imitation error"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rebar rollout``."""
    add_common(parser)
    parser.add_argument(
        "--policies",
        default="expert",
        help="a policy directory, 'expert' (the scenario's) or 'expert:<name>' (default: expert)",
    )
    parser.add_argument("--episodes", type=int, default=100, help="episodes (default: 100)")
    parser.add_argument(
        "--expert", default="default", help="expert for the imitation error (default: scenario's)"
    )
    parser.add_argument("--out", default=None, help="write the metrics as JSON here")
    parser.add_argument("--gif", default=None, help="render the first episode to this GIF")


def run(args: argparse.Namespace) -> int:
    """Evaluate, print a table, optionally write JSON and a GIF."""
    scenario = scenario_of(args)
    policy, description = resolve_policy(args.policies, scenario)
    from training.datasets import get_expert

    expert = get_expert(args.expert, scenario)
    metrics = evaluate(
        scenario, policy, args.episodes, args.seed, expert=expert, progress=args.progress
    )
    metrics["policies"] = description
    if args.gif:
        metrics["gif"] = str(record_gif(scenario, policy, args.gif, seed=args.seed))
    write_summary(args.out, metrics)
    keys = (
        "policies",
        "episodes",
        "goal_reach_rate",
        "collision_rate",
        "success_rate",
        "all_at_goal_rate",
        "out_of_domain_rate",
        "mean_episode_length",
        "mean_return",
        "imitation_mse",
    )
    print(table([(k, metrics[k]) for k in keys], f"rebar rollout {scenario.name}"))
    return 0
