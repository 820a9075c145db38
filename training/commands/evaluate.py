"""``rebar evaluate``: a policy with and without the runtime shield, on the same seeded episodes.

Without the shield means the :class:`shield.runtime.wrapper.ShieldWrapper` in ``flag`` mode (the
actions pass through untouched; the certificate only reports which steps were certified); with
the shield means ``shield`` mode (unsafe actions are replaced by the certified backup's). Both
runs use the episodes of :func:`training.episodes.run_episodes` for the seed, so they start from
the same states and see the same noise (and ``rebar rollout`` with the same seed sees them too).
A third column runs the certified backup itself on those episodes: how often it collides and
reaches its goals says how much of the state space the shield can vouch for.
"""

from __future__ import annotations

import argparse

from training.commands._util import add_common, add_shield_options, scenario_of, write_summary

NAME = "evaluate"
HELP = "evaluate a policy with and without the runtime shield (same episodes), table/JSON/plot"
FLAGS = {"certificate": "--shield", "policies": "--shield"}
"""Library fields -> this command's flags (error messages)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rebar evaluate``."""
    add_common(parser)
    parser.add_argument(
        "--policy",
        required=True,
        help="a policy directory, 'expert' (the scenario's), 'expert:<name>', 'random' "
        "(a uniform-random learner) or 'greedy' (straight to the goal)",
    )
    parser.add_argument(
        "--shield",
        required=True,
        metavar="CERT",
        help="certificate of the backup policies (rebar verify --out); the backup files are "
        "the ones it records",
    )
    parser.add_argument("--episodes", type=int, default=100, help="episodes per run (default 100)")
    parser.add_argument("--horizon", type=int, default=None, help="steps ahead, tau (default 1)")
    add_shield_options(parser)
    parser.add_argument("--out", required=True, help="write both runs' metrics as JSON here")
    parser.add_argument("--plot", default=None, help="write a side-by-side bar plot (PNG) here")


def run(args: argparse.Namespace) -> int:
    """Run both evaluations, print a table, write the JSON and optionally the plot."""
    from training.compare import compare_shielded, comparison_rows, plot_comparison
    from training.learners import resolve_policy

    if args.episodes < 1:
        raise ValueError(f"--episodes: need at least 1, got {args.episodes}")
    scenario = scenario_of(args)
    policy, description = resolve_policy(args.policy, scenario, seed=args.seed)
    result = compare_shielded(scenario, policy, args.shield, args.episodes, args.seed,
                              horizon=args.horizon, exact_reach=args.exact_reach,
                              stopping_plan=args.stopping_plan,
                              progress=args.progress)  # fmt: skip
    result["policy"] = description
    if args.plot:
        result["plot"] = str(plot_comparison(result, args.plot))
    write_summary(args.out, result)
    rows = comparison_rows(result)
    width = max(len(r[0]) for r in rows)
    lines = [
        f"rebar evaluate {scenario.name}: {description}, {args.episodes} episodes, "
        f"seed {args.seed}, certificate {args.shield}",
        f"  {'':<{width}}  {'without shield':>14}  {'with shield':>14}  {'backup alone':>14}",
    ]
    lines += [f"  {k:<{width}}  {_cell(a):>14}  {_cell(b):>14}  {_cell(c):>14}"
              for k, a, b, c in rows]  # fmt: skip
    print("\n".join(lines))
    return 0


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
