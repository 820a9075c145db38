"""``rebar rollout``: run episodes of a policy set (expert or a directory), report metrics.

With ``--shield cert.json`` the episodes run through :class:`shield.wrapper.ShieldWrapper`
(``--mode flag`` reports, ``--mode shield`` overrides) and the shield's figures are added
(:func:`training.shielded.shielded_rollouts`).
"""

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
        help="a policy directory, 'expert' (the scenario's), 'expert:<name>' or 'random' "
        "(uniform in U) (default: expert)",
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
        "--horizon", type=int, default=None, help="with --shield: steps ahead (default: all)"
    )


def run(args: argparse.Namespace) -> int:
    """Evaluate, print a table, optionally write JSON and a GIF."""
    scenario = scenario_of(args)
    policy, description = resolve_policy(args.policies, scenario, seed=args.seed)
    from training.datasets import get_expert

    expert = get_expert(args.expert, scenario)
    if args.shield:
        return _run_shielded(args, scenario, policy, description, expert)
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


def _run_shielded(args, scenario, policy, description, expert) -> int:
    from shield.wrapper import ShieldWrapper
    from training.shielded import load_backup, open_certificate, shielded_rollouts

    cert = open_certificate(args.shield, scenario)
    backup = load_backup(cert, args.shield)
    metrics = shielded_rollouts(
        scenario,
        policy,
        cert,
        args.mode,
        args.episodes,
        args.seed,
        backup=backup,
        horizon=args.horizon,
        expert=expert,
        progress=args.progress,
    )
    metrics["policies"] = description
    metrics["certificate"] = str(args.shield)
    if args.gif:
        if hasattr(policy, "reset"):
            policy.reset(args.seed)
        gif = record_gif(
            scenario,
            policy,
            args.gif,
            seed=args.seed,
            wrap=lambda env: ShieldWrapper(
                env, cert, args.mode, backup=backup, horizon=args.horizon
            ),
        )
        metrics["gif"] = str(gif)
    write_summary(args.out, metrics)
    keys = (
        "policies",
        "mode",
        "episodes",
        "goal_reach_rate",
        "collision_rate",
        "success_rate",
        "mean_return",
        "certified_fraction",
        "intervention_rate",
        "agent_interventions",
        "collisions_after_certified",
        "collisions_after_guarded",
        "mean_latency_us",
    )
    rows = [(k, metrics[k]) for k in keys]
    rows += [(f"event {e}", n) for e, n in metrics["events"].items()]
    print(table(rows, f"rebar rollout {scenario.name} (shield: {args.shield})"))
    return 0
