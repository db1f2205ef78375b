"""``fieldeval inspect LOG [--pipeline FILE] [--json]``."""

from __future__ import annotations

import argparse


def _cmd_inspect(args: argparse.Namespace) -> int:
    from ..inspection import format_inspection, inspect_log
    from ..io import dumps_json

    d = inspect_log(args.log, pipeline=args.pipeline)
    print(dumps_json(d) if args.json else format_inspection(d), end="")
    return 0


def add_subcommands(subparsers) -> None:
    p = subparsers.add_parser(
        "inspect", help="show what a log holds: topics, rates, gaps, roles, damage",
        description="Print a log's format, size, time span, metadata, one line per topic "
                    "(type, count, median rate, gaps longer than 3x the median period) and which "
                    "pipeline roles it has. Reads MCAP files, ROS 2 bag folders and ROS 1 bags.",
        epilog="example:\n"
               "  fieldeval inspect sample_logs/zhou2021_E3.mcap\n"
               "  fieldeval inspect my_bag/ --pipeline pipelines/zhou2021.toml --json")
    p.add_argument("log", help="MCAP file, ROS 2 bag folder (or its .db3) or ROS 1 .bag")
    p.add_argument("--pipeline", metavar="FILE",
                   help="pipeline file whose [topics] bind the roles (default: the pipeline named "
                        "in the log's fieldeval metadata if found under pipelines/, else the defaults)")
    p.add_argument("--json", action="store_true", help="print the same as JSON")
    p.set_defaults(func=_cmd_inspect)
