"""The ``fieldeval`` command: parses arguments, calls library functions, prints.

The sub-commands live in :mod:`fieldeval.commands`, one module per area, each defining
``add_subcommands(subparsers)``; every sub-command sets ``func(args) -> int`` and
may give an ``epilog`` starting ``example:`` (printed verbatim under its ``--help``).
Errors that users can cause are ``FieldevalError`` (and ``OSError``) and print as one line,
``fieldeval <command>: error: ...`` (exit 2); anything else is a bug and prints as one line
too (exit 1). ``--debug`` (before or after the sub-command) shows the traceback instead, and
warnings with their source line.
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import gc
import importlib
import os
import sys
import traceback

from . import __version__
from .errors import FieldevalError, one_line_warnings

#: Modules that contribute sub-commands, in the order their commands are listed.
SUBCOMMAND_MODULES = [
    "fieldeval.commands.run",
    "fieldeval.commands.logs",
    "fieldeval.commands.sim",
    "fieldeval.commands.hydraulics",
    "fieldeval.commands.spray",
    "fieldeval.commands.detection",
    "fieldeval.commands.runs",
]

DEBUG_HELP = "show the full traceback of an error, and warnings with their source line"


class HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, except that an epilog paragraph starting ``example:`` keeps
    its lines (commands must not be re-wrapped)."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        paragraphs = text.split("\n\n")
        return "\n\n".join(p if p.startswith("example") else super(HelpFormatter, self)._fill_text(p, width, indent)
                           for p in paragraphs)


def _subparsers(parser: argparse.ArgumentParser) -> argparse._SubParsersAction | None:
    return next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)


def _walk(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """``(command path, parser)`` for every sub-command parser below ``parser``, depth first."""
    sub = _subparsers(parser)
    if sub is None:
        return
    for name, child in sub.choices.items():
        yield (*path, name), child
        yield from _walk(child, (*path, name))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fieldeval", formatter_class=HelpFormatter,
        description="Replay and evaluate spot-sprayer field logs (MCAP, ROS 2 bags, ROS 1 bags).",
        epilog="example:\n  fieldeval run sample_logs/zhou2021_E3.mcap --out out/E3\n"
               "  fieldeval COMMAND --help      (every command's options, with an example)")
    parser.add_argument("--version", action="version", version=f"fieldeval {__version__}")
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if not (name == exc.name or name.startswith(f"{exc.name}.")):
                raise                          # a missing dependency, not a missing module
            continue
        module.add_subcommands(sub)
    for _, child in _walk(parser):
        child.formatter_class = HelpFormatter
        # accepted after the sub-command too; SUPPRESS keeps a sub-command from resetting it
        child.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=DEBUG_HELP)
    return parser


def command_parser(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.ArgumentParser:
    """The deepest sub-command parser that ``args`` went through (``fieldeval boom identify``)."""
    current = parser
    while (sub := _subparsers(current)) is not None:
        chosen = getattr(args, sub.dest, None) if sub.dest != argparse.SUPPRESS else None
        if chosen not in sub.choices:
            break
        current = sub.choices[chosen]
    return current


def _unknown_option_error(p: argparse.ArgumentParser, extras: list[str]) -> None:
    """The sub-command's own usage and error for arguments it does not take, with the option
    meant when one is close (``--ouput``: did you mean --out?)."""
    options = [s for a in p._actions for s in a.option_strings if s.startswith("--")]
    hints = []
    for word in extras:
        close = difflib.get_close_matches(word.split("=", 1)[0], options, n=1) if word.startswith("--") else []
        if close:
            hints.append(f"{word}: did you mean {close[0]}?")
    p.error("unrecognized arguments: " + " ".join(extras) + ("; " + "; ".join(hints) if hints else ""))


#: Arrow's allocator for this process (unless the environment names one): Arrow's default,
#: mimalloc, keeps what the stages' Parquet encoding freed, so a 16x longer log ended 60 MiB
#: higher; with the system allocator that memory goes back (docs/performance.md).
ARROW_MEMORY_POOL = "system"

#: Allocations between two collections of the youngest generation while a command runs
#: (CPython's default: 700). A replay makes millions of short-lived objects (the ground-truth
#: JSON, table columns, boxes); with the default, a 16x log's replay ran the collector 379
#: times, three of them over the whole heap: 0.17-0.26 s on one core. With 10,000: 26 passes,
#: 0.05 s, the same peak RSS (issue 22; docs/performance.md).
GC_YOUNG_ALLOCATIONS = 10_000


@contextlib.contextmanager
def fewer_gc_passes():
    """The cyclic collector's first threshold at :data:`GC_YOUNG_ALLOCATIONS` in this block
    (restored on leaving: main() is called by tests too)."""
    old = gc.get_threshold()
    gc.set_threshold(GC_YOUNG_ALLOCATIONS, *old[1:])
    try:
        yield
    finally:
        gc.set_threshold(*old)


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", ARROW_MEMORY_POOL)   # read when pyarrow is first imported
    parser = build_parser()
    args, extras = parser.parse_known_args(argv)
    if extras:                                 # argparse would print the top-level usage
        _unknown_option_error(command_parser(parser, args), extras)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    prog = command_parser(parser, args).prog
    with fewer_gc_passes():
        if args.debug:
            return int(args.func(args) or 0)   # Python's own tracebacks and warnings
        with one_line_warnings():              # restored on leaving: main() is called by tests too
            return _run(args, prog)


def _run(args: argparse.Namespace, prog: str) -> int:
    try:
        return int(args.func(args) or 0)
    except FieldevalError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:                     # a file the user named: permissions, disk full, ...
        print(f"{prog}: error: {_os_error(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fieldeval: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:                   # a bug: one line here, the traceback with --debug
        where = traceback.extract_tb(exc.__traceback__)[-1]
        text = " ".join(str(exc).split())
        print(f"{prog}: internal error: {type(exc).__name__}: {text} (at {where.filename.rsplit('/', 1)[-1]}:"
              f"{where.lineno}); rerun with --debug for the traceback, and please report it", file=sys.stderr)
        return 1


def _os_error(exc: OSError) -> str:
    """``PATH: reason`` (``strerror`` without Python's ``[Errno n]``)."""
    reason = (exc.strerror or str(exc)).lower()
    names = [str(n) for n in (exc.filename, exc.filename2) if n is not None]
    return f"{' -> '.join(names)}: {reason}" if names else reason


if __name__ == "__main__":
    sys.exit(main())
