"""The ``fieldeval`` command: parses arguments, calls library functions, prints.

Each domain package may add sub-commands through a module ``fieldeval.<pkg>.cli`` that
defines ``add_subcommands(subparsers)``; every sub-command sets ``func(args) -> int``.
Errors that users can cause are ``FieldevalError`` and print as one line (exit 2).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from . import __version__
from .errors import FieldevalError, one_line_warnings

#: Modules that contribute sub-commands, in the order their commands are listed.
SUBCOMMAND_MODULES = [
    "fieldeval.commands",
    "fieldeval.logs.cli",
    "fieldeval.sim.cli",
    "fieldeval.hydraulics.cli",
    "fieldeval.spray.cli",
    "fieldeval.detection.cli",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fieldeval",
        description="Replay and evaluate spot-sprayer field logs (MCAP, ROS 2 bags, ROS 1 bags).",
    )
    parser.add_argument("--version", action="version", version=f"fieldeval {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.add_subcommands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    with one_line_warnings():      # restored on leaving: main() is called by tests too
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    try:
        return int(args.func(args) or 0)
    except FieldevalError as exc:
        print(f"fieldeval {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fieldeval: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
