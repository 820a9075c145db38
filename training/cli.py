"""The ``rebar`` command line: one sub-command per module in :mod:`training.commands`.

Each module there defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``,
and may define ``FLAGS``: the library's field names (:class:`shield.errors.InputError`) mapped to
the command's flags, for the error message (default: ``time_limit`` -> ``--time-limit``). Add new
commands to ``COMMANDS`` below.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

COMMANDS = (
    "demo",
    "collect",
    "train_bc",
    "train_rl",
    "rollout",
    "evaluate",
    "verify",
    "plot",
    "export",
)


def _available() -> list:
    modules = []
    for name in COMMANDS:
        try:
            modules.append(importlib.import_module(f"training.commands.{name}"))
        except ModuleNotFoundError as err:
            if err.name != f"training.commands.{name}":
                raise
    return modules


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``rebar`` with every available sub-command."""
    parser = argparse.ArgumentParser(
        prog="rebar",
        description="Train multi-agent ReLU policies and verify they do not collide (ReBAR).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module in _available():
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def flag_of(module, field: str) -> str:
    """The flag of ``module``'s command that sets the library field ``field``."""
    return getattr(module, "FLAGS", {}).get(field, "--" + field.replace("_", "-"))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``rebar`` console script: a bad input or a Ctrl-C (also while the
    commands and numpy are still being imported) is one line on stderr, no traceback."""
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def _main(argv: Sequence[str] | None) -> int:
    from shield.errors import InputError, MissingExtraError, WorkerError

    args = build_parser().parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except InputError as err:
        module = importlib.import_module(args._run.__module__)
        print(f"rebar {args.command}: error: {flag_of(module, err.field)}: {err.message}",
              file=sys.stderr)  # fmt: skip
        return 2
    except (ValueError, FileNotFoundError, MissingExtraError, WorkerError) as err:
        print(f"rebar {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
