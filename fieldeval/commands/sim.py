"""``fieldeval simulate``: write a simulated log, or list the scenarios."""

from __future__ import annotations

import argparse
import time

from fieldeval.errors import FieldevalError


def add_subcommands(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="write a simulated sprayer log (MCAP) with ground truth",
        description="Simulate a field run and write its MCAP log (frames, encoders, pressure, pump, "
                    "valve commands, ground truth), or one of the bench experiments (zhou2021_valve_bench for "
                    "`fieldeval valve fit`, nasir2023_table4 for `fieldeval boom identify`). The defaults "
                    "regenerate sample_logs/<scenario>.mcap bit for bit.",
        epilog="example:\n"
               "  fieldeval simulate --list\n"
               "  fieldeval simulate --scenario zhou2021_E1 --out e1.mcap --seed 7 --length-factor 0.5\n"
               "  fieldeval simulate --scenario zhou2021_E2 --out e2.mcap --width 640 --height 480 --fps 30\n"
               "  fieldeval simulate --scenario zhou2021_valve_bench --out bench.mcap")
    p.add_argument("--scenario", help="scenario name (see --list)")
    p.add_argument("--out", help="output .mcap file")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    p.add_argument("--length-factor", type=float, default=1.0,
                   help="make the field this many times longer (0.5: half the plants, half the log)")
    p.add_argument("--width", type=int, default=None, help="image width in pixels (intrinsics scale with it)")
    p.add_argument("--height", type=int, default=None, help="image height in pixels")
    p.add_argument("--fps", type=float, default=None, help="camera frame rate")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    p.set_defaults(func=run_simulate)


def run_simulate(args: argparse.Namespace) -> int:
    from ..sim import SCENARIOS, simulate, table4_bench, valve_bench

    benches = {valve_bench.BENCH_SCENARIO: (valve_bench.BENCH_DESCRIPTION, valve_bench.simulate_valve_bench,
                                            "fieldeval valve fit"),
               table4_bench.BENCH_SCENARIO: (table4_bench.BENCH_DESCRIPTION, table4_bench.simulate_table4_bench,
                                             "fieldeval boom identify")}
    if args.list:
        described = {**{n: s.description for n, s in SCENARIOS.items()}, **{n: b[0] for n, b in benches.items()}}
        width = max(len(n) for n in described)
        for name in sorted(described):
            print(f"{name:<{width}}  {described[name]}")
        return 0
    if not args.scenario or not args.out:
        raise FieldevalError("simulate needs --scenario NAME and --out FILE (or --list)")
    known = sorted([*SCENARIOS, *benches])
    if args.scenario not in known:
        raise FieldevalError(f"unknown scenario {args.scenario!r}; known scenarios: {', '.join(known)} "
                             "(`fieldeval simulate --list` describes them)")
    if args.scenario in benches:
        field_only = [f"--{k.replace('_', '-')}" for k, v in (("length_factor", args.length_factor != 1.0),
                      ("width", args.width), ("height", args.height), ("fps", args.fps)) if v]
        if field_only:
            raise FieldevalError(f"{' '.join(field_only)}: field scenarios only; {args.scenario} is a bench "
                                 "experiment with its own fixed design (it takes --seed)")
        _, write, next_step = benches[args.scenario]
        write(args.out, 0 if args.seed is None else args.seed)
        print(f"{args.out}: {args.scenario} (analyse it with `{next_step} {args.out}`)")
        return 0
    start = time.perf_counter()
    s = simulate(args.scenario, args.out, args.seed, length_factor=args.length_factor,
                 width_px=args.width, height_px=args.height, fps=args.fps)
    took = time.perf_counter() - start
    print(f"{s['path']}: {s['scenario']} seed {s['seed']}, {s['duration_s']:.1f} s, {s['n_frames']} frames "
          f"{s['width_px']}x{s['height_px']} @ {s['fps']:g} fps, {s['n_plants']} plants, "
          f"{s['n_valve_commands']} valve commands, {s['size_bytes'] / 1e6:.2f} MB")
    print(f"  on-board sprayed {s['n_plants_sprayed']}/{s['n_plants']} plants; generated in {took:.1f} s "
          f"(timing only, not part of the log)")
    return 0

