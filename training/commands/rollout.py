"""``rebar rollout``: run seeded episodes of a policy set (expert or a directory), report metrics.

With ``--shield cert.json`` the episodes run through :class:`shield.runtime.wrapper.ShieldWrapper`
(``--mode flag`` reports, ``--mode shield`` overrides) and the shield's figures are added. The
episodes are those of :func:`training.episodes.run_episodes`: the same seed gives the same
episodes with and without the shield, and the same as ``rebar evaluate``.
"""

from __future__ import annotations

import argparse

from training.commands._util import (
    add_common,
    add_shield_options,
    scenario_of,
    table,
    write_summary,
)

NAME = "rollout"
HELP = "evaluate a policy set: collision, goal-reach, episode length, return, imitation error"
FLAGS = {"certificate": "--shield", "policies": "--shield"}
"""Library fields -> this command's flags (error messages)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rebar rollout``."""
    add_common(parser)
    parser.add_argument(
        "--policies",
        default="expert",
        help="a policy directory, 'expert' (the scenario's), 'expert:<name>', 'random' "
        "(uniform in U) or 'greedy' (straight to the goal) (default: expert)",
    )
    parser.add_argument("--episodes", type=int, default=100, help="episodes (default: 100)")
    parser.add_argument(
        "--expert", default="default", help="expert for the imitation error (default: scenario's)"
    )
    parser.add_argument("--out", default=None, help="write the metrics as JSON here")
    parser.add_argument("--gif", default=None, help="render the first episode to this GIF")
    parser.add_argument(
        "--shield",
        default=None,
        metavar="CERT",
        help="run through the runtime shield with this certificate (its backup policies are "
        "the files it records); adds certified fraction, interventions, events and "
        "collisions after certified/guarded steps",
    )
    parser.add_argument(
        "--mode",
        choices=("flag", "shield"),
        default="flag",
        help="with --shield: 'flag' reports only, 'shield' overrides unsafe actions "
        "(default: flag)",
    )
    parser.add_argument(
        "--horizon", type=int, default=None, help="with --shield: steps ahead, tau (default 1)"
    )
    add_shield_options(parser)


def run(args: argparse.Namespace) -> int:
    """Run the episodes, print a table, optionally write JSON and a GIF."""
    from training.datasets import get_expert
    from training.episodes import run_episodes
    from training.learners import resolve_policy

    if args.episodes < 1:
        raise ValueError(f"--episodes: need at least 1, got {args.episodes}")
    scenario = scenario_of(args)
    policy, description = resolve_policy(args.policies, scenario, seed=args.seed)
    expert = get_expert(args.expert, scenario)
    shield = {} if not args.shield else dict(certificate=args.shield, mode=args.mode,
                                             horizon=args.horizon,
                                             exact_reach=args.exact_reach,
                                             stopping_plan=args.stopping_plan)  # fmt: skip
    metrics = run_episodes(scenario, policy, args.episodes, args.seed, expert=expert,
                           progress=args.progress, gif=args.gif, **shield)  # fmt: skip
    metrics["policies"] = description
    keys = ["policies", "episodes", "goal_reach_rate", "collision_rate", "success_rate",
            "all_at_goal_rate", "out_of_domain_rate", "mean_episode_length", "mean_return",
            "imitation_mse"]  # fmt: skip
    title = f"rebar rollout {scenario.name}"
    if args.shield:
        metrics["certificate"] = str(args.shield)
        keys += ["mode", "certified_fraction", "intervention_rate", "agent_interventions",
                 "collisions_after_certified", "collisions_after_guarded", "mean_latency_us"]
        title += f" (shield: {args.shield})"
    write_summary(args.out, metrics)
    rows = [(k, metrics[k]) for k in keys]
    if args.shield:
        rows += [(f"event {e}", n) for e, n in metrics["events"].items()]
    print(table(rows, title))
    return 0
