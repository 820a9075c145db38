"""``rebar demo``: the whole method on the embedded default, in a few minutes, nothing to download.

Collects RVO expert data for ``rvo-pair-di``, behavior-clones a small ReLU pair, verifies it
(one-step and multi-step RBPOAs, ``certificate.json``), samples the RBPUA (``rbpoa.png``), rolls
out the verified pair and a random learner with and without the runtime shield, films an episode
(``episode.gif``) and writes ``summary.json``. See :mod:`training.demo`.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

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
    from training.demo import FULL, QUICK, DemoStageError, run_demo, with_overrides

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


def format_table(summary: dict[str, Any]) -> str:
    """The short human-readable table printed at the end of ``rebar demo``."""
    rows: list[tuple[str, str]] = []

    def add(k: str, v: Any) -> None:
        rows.append((k, v if isinstance(v, str) else _fmt(v)))

    tr, ve, rb = summary.get("train", {}), summary.get("verify", {}), summary.get("rbpua", {})
    if tr:
        add("policy", f"ReLU {tr['hidden_sizes']} per agent, val MSE {tr['val_loss']:.4f} "
                      f"(mean-prediction {tr['baseline_val_loss']:.4f})")  # fmt: skip
        e, b = tr["expert"], tr["bc"]
        add("expert vs clone",
            f"collisions {e['collision_rate']:.1%} vs {b['collision_rate']:.1%}, goal "
            f"{e['goal_reach_rate']:.1%} vs {b['goal_reach_rate']:.1%} "
            f"({tr['eval_episodes']} episodes)")  # fmt: skip
    if ve:
        add("verified safe", ve["verified_safe"])
        for st in ve["per_step"]:
            areas = ", ".join("empty" if e else ("unbounded" if a is None else f"{a:.3f}")
                              for a, e in zip(st["area"], st["empty"], strict=True))  # fmt: skip
            add(f"RBPOA step {st['step']} area", f"{areas} (collision set "
                f"{ve['collision_area']:.3f}), {st['directions_time_limited']}/"
                f"{ve['directions']} MILPs hit {ve['time_limit_s']:g} s")  # fmt: skip
    if rb:
        r = rb["area_ratio_step1"]
        add("area(RBPOA)/area(RBPUA)", "n/a" if r is None else f"{r:.3f} (step 1)")
        add("RBPUA members outside RBPOA", rb["members_outside_rbpoa"])
    for key, label in (("rollout_verified", "verified pair (flag)"),
                       ("rollout_random", "random learner"),
                       ("rollout_random_shield", "random + shield"),
                       ("rollout_greedy", "greedy learner"),
                       ("rollout_greedy_shield", "greedy + shield")):  # fmt: skip
        r = summary.get(key)
        if not r:
            continue
        text = (f"{r['collision_episodes']}/{r['episodes']} episodes collide, "
                f"certified {r['certified_fraction']:.1%} of {r['steps']} steps")  # fmt: skip
        if key == "rollout_verified":
            text += (f" ({r['multi_step_horizon']}-step: {r['certified_fraction_multi']:.1%}), "
                     f"collisions after certified: {r['collisions_after_certified']}")  # fmt: skip
        if key.endswith("_shield"):
            ev = r["events"]
            text += (f", interventions {r['intervention_rate']:.1%}, next_step_safe "
                     f"{ev['next_step_safe']}, no_safe_action {ev['no_safe_action']}, "
                     f"outside_domain {ev['outside_domain']}, collisions after guarded: "
                     f"{r['collisions_after_guarded']}")  # fmt: skip
        add(label, text)
    t = summary.get("timings_s", {})
    if t:
        add("seconds", ", ".join(f"{k} {v:.1f}" for k, v in t.items()))
    width = max((len(k) for k, _ in rows), default=0)
    head = f"rebar demo ({summary.get('demo', '?')}) -> {summary.get('out_dir', '')}"
    return "\n".join([head] + [f"  {k:<{width}}  {v}" for k, v in rows])


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
