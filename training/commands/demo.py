"""``rebar demo``: the whole method on the embedded default, in a few minutes, nothing to download.

Collects RVO expert data for ``rvo-pair-di``, behavior-clones a small ReLU pair, verifies it
(one-step and multi-step RBPOAs, ``certificate.json``), samples the RBPUA (``rbpoa.png``), rolls
out the verified pair and a random learner with and without the runtime shield, films an episode
(``episode.gif``) and writes ``summary.json``. See :mod:`training.demo`.
"""

from __future__ import annotations

import argparse
import sys

from training.commands._util import int_list

NAME = "demo"
HELP = "train, verify, shield and film a ReLU pair end to end (a few minutes; --quick: <1 min)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rebar demo``."""
    parser.add_argument("--out", default="rebar-demo",
                        help="report folder (default: ./rebar-demo/)")  # fmt: skip
    parser.add_argument("--quick", action="store_true",
                        help="smallest sizes: every stage in well under a minute")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    parser.add_argument("--no-progress", dest="progress", action="store_false",
                        help="hide progress bars")  # fmt: skip
    g = parser.add_argument_group("sizes (override the preset)")
    g.add_argument("--samples", type=int, default=None, help="uniform expert samples")
    g.add_argument("--rollout-episodes", type=int, default=None, help="expert rollout episodes")
    g.add_argument("--hidden", type=int_list, default=None, help="hidden sizes, e.g. 10,10")
    g.add_argument("--epochs", type=int, default=None, help="max behavior-cloning epochs")
    g.add_argument("--directions", type=int, default=None, help="RBPOA directions")
    g.add_argument("--steps", type=int, default=None, help="backward steps of the RBPOA")
    g.add_argument("--time-limit", type=float, default=None, help="seconds per MILP")
    g.add_argument("--rbpua-samples", type=int, default=None, help="RBPUA samples per step")
    g.add_argument("--episodes", type=int, default=None, help="episodes per rollout")


def run(args: argparse.Namespace) -> int:
    """Run the demo, print the table; a failed stage is reported by name (exit code 1)."""
    from training.demo import FULL, QUICK, DemoStageError, format_table, run_demo, with_overrides

    config = with_overrides(
        QUICK if args.quick else FULL,
        samples=args.samples,
        rollout_episodes=args.rollout_episodes,
        hidden=args.hidden,
        epochs=args.epochs,
        directions=args.directions,
        steps=args.steps,
        time_limit=args.time_limit,
        rbpua_samples=args.rbpua_samples,
        episodes=args.episodes,
    )
    try:
        summary = run_demo(args.out, quick=args.quick, seed=args.seed, progress=args.progress,
                           config=config)  # fmt: skip
    except DemoStageError as err:
        print(f"rebar demo: {err} (finished stages are in {args.out})", file=sys.stderr)
        return 1
    print(format_table(summary))
    return 0
