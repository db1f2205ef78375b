"""``fieldeval valve fit`` and ``fieldeval valve simulate-bench`` (Zhou et al. 2021 Eq 4-5)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..io import write_json


def cmd_fit(args: argparse.Namespace) -> int:
    from .valve_rsm import FACTORS, TERMS, fit_rsm, load_trials

    trials = load_trials(args.input)
    fit = fit_rsm(trials, source=str(args.input))
    print(f"{args.input}: {fit['n_trials']} trials, second-order response surface of Y = Y1 + Y2 (Zhou Eq 4)")
    print("coefficients (X1 voltage V, X2 initial pulse ms, X3 hold duty %):")
    for k in TERMS:
        print(f"  {k:>4} = {fit['coefficients'][k]: .6g}")
    print(f"R^2 = {fit['r2']:.4f}  (adjusted {fit['r2_adj']:.4f}, RMSE {fit['rmse_ms']:.3f} ms)")
    o = fit["optimum"]
    box = ", ".join(f"{f} {lo:g}..{hi:g}" for f, (lo, hi) in fit["bounds"].items())
    print(f"optimum inside the tested box ({box}):")
    print("  " + ", ".join(f"{f} = {o[f]:.3f}" for f in FACTORS))
    print(f"  Y = {o['y_ms']:.2f} ms (Y1 = {o['y1_ms']:.2f} ms, Y2 = {o['y2_ms']:.2f} ms)")
    if args.json:
        write_json(args.json, fit)
        print(f"wrote {args.json}")
    return 0


def cmd_simulate_bench(args: argparse.Namespace) -> int:
    from ..sim.valve_bench import simulate_valve_bench

    truth = simulate_valve_bench(Path(args.out), seed=args.seed, pulses_per_trial=args.pulses_per_trial,
                                 rate_hz=args.rate_hz)
    print(f"wrote {args.out}: {truth['trial'].nunique()} trials, {len(truth)} pulses (seed {args.seed})")
    return 0


def add_subcommands(subparsers) -> None:
    valve = subparsers.add_parser("valve", help="solenoid valve response time: pulse experiment and its fit")
    vsub = valve.add_subparsers(dest="valve_command", metavar="VALVE_COMMAND")

    def _help(_args: argparse.Namespace) -> int:
        valve.print_help()
        return 1

    valve.set_defaults(func=_help)

    fit = vsub.add_parser("fit", help="fit Zhou's response surface (Eq 4) to a pulse log or a trials CSV")
    fit.add_argument("input", metavar="INPUT",
                     help=".mcap pulse-experiment log, or .csv with columns "
                          "voltage_v, initial_pulse_ms, hold_duty_pct, y1_ms, y2_ms (one row per trial)")
    fit.add_argument("--json", metavar="OUT", help="also write the fit (coefficients, r2, optimum) as JSON")
    fit.set_defaults(func=cmd_fit)

    sim = vsub.add_parser("simulate-bench", help="write a simulated valve pulse experiment (Box-Behnken design)")
    sim.add_argument("--out", required=True, metavar="FILE", help="output .mcap")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--pulses-per-trial", type=int, default=3)
    sim.add_argument("--rate-hz", type=float, default=2000.0, help="pressure sample rate (>= 1000)")
    sim.set_defaults(func=cmd_simulate_bench)
