"""Helpers shared by the training sub-commands (arguments, tables, JSON summaries)."""

from __future__ import annotations

import argparse
from collections.abc import Iterable
from typing import Any

from rebar_env.scenarios import SCENARIOS, Scenario, make_scenario
from training.io import write_json


def add_common(parser: argparse.ArgumentParser, default_scenario: str = "rvo-pair-si") -> None:
    """``--scenario``, ``--seed``, ``--no-progress``."""
    parser.add_argument(
        "--scenario",
        default=default_scenario,
        help=f"scenario name (default: {default_scenario}; known: {', '.join(SCENARIOS)})",
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    parser.add_argument(
        "--no-progress", dest="progress", action="store_false", help="hide progress bars"
    )


def add_shield_options(parser: argparse.ArgumentParser) -> None:
    """The shield's optional tests: ``--exact-reach`` and ``--stopping-plan`` (the
    ``ShieldWrapper`` options of the same names)."""
    parser.add_argument(
        "--exact-reach",
        action="store_true",
        help="with the shield, horizon 1: also accept a proposal the backup's exact reach (a "
        "MILP per pair over the predicted box) proves safe: fewer interventions on a safe "
        "learner, at 0.1-1 s per step where it runs (default: the RBPOA test alone)",
    )
    parser.add_argument(
        "--stopping-plan",
        action="store_true",
        help="with the shield: apply only actions after which every agent can still come to "
        "rest with no pair able to collide (a set-membership state estimate and a small MILP "
        "where braking does not do): no collision once a step has such a plan",
    )


def scenario_of(args: argparse.Namespace) -> Scenario:
    """The scenario named by ``--scenario`` (ValueError for an unknown name)."""
    return make_scenario(args.scenario)


def int_list(text: str) -> list[int]:
    """``"10,10"`` -> ``[10, 10]`` (an argparse type)."""
    try:
        values = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from None
    if not values or any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def table(rows: Iterable[tuple[str, Any]], title: str | None = None) -> str:
    """A two-column plain-text table."""
    rows = [(str(k), _fmt(v)) for k, v in rows]
    width = max((len(k) for k, _ in rows), default=0)
    lines = [title] if title else []
    lines += [f"  {k:<{width}}  {v}" for k, v in rows]
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list) and v and isinstance(v[0], float):
        return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
    return str(v)


def write_summary(path: str | None, summary: dict[str, Any]) -> None:
    """Write the JSON summary if ``--out`` asked for one."""
    if path:
        write_json(path, summary)
