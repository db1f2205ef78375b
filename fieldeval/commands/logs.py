"""``fieldeval inspect LOG [--pipeline FILE] [--json]``."""

from __future__ import annotations

import argparse


def _cmd_inspect(args: argparse.Namespace) -> int:
    from ..errors import FieldevalError
    from ..inspection import format_inspection, inspect_log, write_draft_pipeline
    from ..io import dumps_json

    if args.draft_pipeline:
        if not args.like:
            raise FieldevalError("--draft-pipeline needs --like BASE.toml: the pipeline whose rig, timing and "
                                 "detector the draft starts from (e.g. --like zhou2021)")
        if args.pipeline or args.json:
            raise FieldevalError(f"--draft-pipeline takes no {'--pipeline' if args.pipeline else '--json'}")
        drafts = write_draft_pipeline(args.log, args.draft_pipeline, args.like, force=args.force)
        for d in drafts:
            print(f"  {d.role}: {'bound' if d.bound else 'NOT BOUND'}: {d.why}")
        unbound = [d.role for d in drafts if not d.bound]
        print(f"fieldeval inspect: wrote {args.draft_pipeline} (like {args.like}): bound "
              f"{', '.join(d.role for d in drafts if d.bound) or 'no role'}"
              + (f"; not bound: {', '.join(unbound)} (see the comments in the file)" if unbound else ""))
        return 0
    if args.like or args.force:
        raise FieldevalError(f"{'--like' if args.like else '--force'} goes with --draft-pipeline OUT.toml")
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
               "  fieldeval inspect my_bag/ --pipeline pipelines/zhou2021.toml --json\n"
               "  fieldeval inspect my_bag/ --draft-pipeline my_robot.toml --like zhou2021")
    p.add_argument("log", help="MCAP file, ROS 2 bag folder (or its .db3) or ROS 1 .bag")
    p.add_argument("--pipeline", metavar="FILE",
                   help="pipeline file whose [topics] bind the roles (default: the pipeline named "
                        "in the log's fieldeval metadata if found under pipelines/, else the defaults)")
    p.add_argument("--json", action="store_true", help="print the same as JSON")
    p.add_argument("--draft-pipeline", metavar="OUT.toml",
                   help="write a pipeline for this log: BASE's sections (--like) with [topics] bound from the "
                        "log's message types and shapes, a comment on each role (why bound, or what to choose); "
                        "a unit the type does not state is never guessed")
    p.add_argument("--like", metavar="BASE.toml",
                   help="with --draft-pipeline: the pipeline whose rig, timing and detector the draft copies "
                        "(a file, or a shipped name such as zhou2021)")
    p.add_argument("--force", action="store_true", help="with --draft-pipeline: replace an existing OUT.toml")
    p.set_defaults(func=_cmd_inspect)
