"""``fieldeval valve fit`` / ``valve simulate-bench`` (Zhou et al. 2021 Eq 4-5) and
``fieldeval boom identify`` (the boom hydraulics from a Table 4 experiment log, Nasir et al. 2023)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import FieldevalError


def cmd_fit(args: argparse.Namespace) -> int:
    from ..hydraulics.valve_rsm import FACTORS, TERMS, fit_rsm, load_trials
    from ..io import write_json

    trials = load_trials(args.input)
    fit = fit_rsm(trials, source=str(args.input))
    print(f"{args.input}: {fit['n_trials']} trials, second-order response surface of Y = Y1 + Y2 (Zhou Eq 4)")
    print("coefficients (X1 voltage V, X2 initial pulse ms, X3 hold duty %):")
    for k in TERMS:
        print(f"  {k:>4} = {fit['coefficients'][k]: .6g}")
    print(f"R^2 = {fit['r2']:.4f}  (adjusted {fit['r2_adj']:.4f}, RMSE {fit['rmse_ms']:.3f} ms)")
    o = fit["optimum"]
    box = ", ".join(f"{f} {lo:g}..{hi:g}" for f, (lo, hi) in fit["bounds"].items())
    at = optimum_at_bounds(o, fit["bounds"])
    print(f"smallest Y over the tested box ({box}):")
    print("  " + ", ".join(f"{f} = {o[f]:.3f}" + (f" ({at[f]} bound)" if f in at else "") for f in FACTORS))
    print(f"  Y = {o['y_ms']:.2f} ms (Y1 = {o['y1_ms']:.2f} ms, Y2 = {o['y2_ms']:.2f} ms)")
    if at:
        print(f"  {len(at)} of {len(FACTORS)} factors sit on a bound of the tested range ("
              + ", ".join(f"{f} {side}" for f, side in at.items())
              + "): Y may fall further outside it, where the fit says nothing")
    else:
        print("  an interior minimum: every factor lies inside its tested range")
    if args.json:
        write_json(args.json, fit)
        print(f"wrote {args.json}")
    return 0


def optimum_at_bounds(optimum: dict, bounds: dict, rel_tol: float = 1e-6) -> dict[str, str]:
    """``{factor: "lower" | "upper"}`` for the factors of the fitted optimum that sit on a bound
    of the tested box (within ``rel_tol`` of the range)."""
    out = {}
    for f, (lo, hi) in bounds.items():
        tol = rel_tol * max(abs(hi - lo), 1e-12)
        if abs(optimum[f] - lo) <= tol:
            out[f] = "lower"
        elif abs(optimum[f] - hi) <= tol:
            out[f] = "upper"
    return out


def cmd_simulate_bench(args: argparse.Namespace) -> int:
    from ..sim.valve_bench import simulate_valve_bench

    truth = simulate_valve_bench(Path(args.out), seed=args.seed, pulses_per_trial=args.pulses_per_trial,
                                 rate_hz=args.rate_hz)
    print(f"wrote {args.out}: {truth['trial'].nunique()} trials, {len(truth)} pulses (seed {args.seed})")
    return 0


def read_table4_log(path: str | Path) -> dict:
    """pressure, pump, valves and (optional) flow tables of a Table 4 experiment log."""
    import pandas as pd

    from ..errors import FieldevalError
    from ..logs import roles, signals
    from ..logs.reader import open_log
    from ..sim.table4_bench import TOPIC_FLOW

    with open_log(path) as log:
        topics = log.topics()
        for role in ("pressure", "pump", "valves"):
            roles.require(log, None, role)
        out = {"pressure": signals.read_pressure(log), "pump": signals.read_pump(log), "valves": signals.read_valves(log)}
        if TOPIC_FLOW in topics:
            t, q = [], []
            for _, lt, msg in log.messages([TOPIC_FLOW]):
                t.append(lt)
                q.append(float(msg.data))
            out["flow"] = pd.DataFrame({"t_ns": t, "flow_lpm": q})
    if len(out["valves"]) == 0:
        raise FieldevalError(f"{path}: no valve commands, so no steady states to identify")
    if "flow" not in out:
        raise FieldevalError(f"{path}: no flow meter topic {TOPIC_FLOW}: the nozzle coefficients need the measured "
                             "flow at each steady state (a Table 4 experiment log, e.g. "
                             "`fieldeval simulate --scenario nasir2023_table4 --out table4.mcap`)")
    return out


def cmd_identify(args: argparse.Namespace) -> int:
    from ..hydraulics.identify import NASIR_TABLE4, identify_steady_state, steady_states
    from ..io import write_json

    t = read_table4_log(args.log)
    ss = steady_states(t["pressure"], t["pump"], t["valves"], t.get("flow"), min_hold_s=args.min_hold,
                       tail_s=args.min_hold / 2)
    if len(ss) == 0:
        raise FieldevalError(f"{args.log}: no steady states: no valve state with an open valve is held for "
                             f">= {args.min_hold:g} s (--min-hold) with pump and pressure samples in its last "
                             f"{args.min_hold / 2:g} s; a field log of spot spraying has only short pulses. "
                             "boom identify needs a Table 4 experiment: each valve combination held for seconds "
                             "at a steady pressure, with a flow meter (e.g. `fieldeval simulate --scenario "
                             "nasir2023_table4 --out table4.mcap`)")
    cols = [c for c in ss.columns if c.startswith("open_") and c != "open_valves"]
    rows = [{"states": tuple(int(r[c]) for c in cols), "pwm": float(r["pwm"]), "flow_lpm": float(r["flow_lpm"]),
             "pressure_pa": float(r["pressure_pa"])} for _, r in ss.iterrows()]
    params, report = identify_steady_state(rows)
    paper = {tuple(r["states"]): r for r in NASIR_TABLE4}
    print(f"{args.log}: {len(rows)} steady states (valve states held >= {args.min_hold:g} s)")
    print(f"  {'open':>4} {'states':>11} {'PWM':>7} {'flow l/min':>10} {'psi':>6}   paper PWM / flow")
    for r in rows:
        ref = paper.get(r["states"])
        ref_txt = f"{ref['pwm']:>5} / {ref['flow_lpm']:.3f}" if ref else "   -"
        print(f"  {sum(r['states']):>4} {''.join(map(str, r['states'])):>11} {r['pwm']:7.1f} {r['flow_lpm']:10.3f} "
              f"{r['pressure_pa'] / 6894.757:6.2f}   {ref_txt}")
    print("identified: nozzle k (l/min per sqrt Pa) " + ", ".join(f"{k:.3e}" for k in report["nozzle_k_lpm_per_sqrt_pa"]))
    n_k = len(report["nozzle_k_lpm_per_sqrt_pa"])
    if len(rows) <= n_k:   # as many equations as unknowns: the fit passes through every point
        fit_txt = (f"nozzle flow fit exact by construction ({len(rows)} steady states for {n_k} nozzle "
                   "coefficients: no residual is left to judge it; hold more valve combinations to test it)")
    else:
        fit_txt = (f"nozzle flow fit R^2 {report['nozzle_flow_r2']:.4f} over {len(rows)} steady states for {n_k} "
                   f"coefficients (max rel err {report['nozzle_flow_max_rel_err']:.3%})")
    print(f"  {fit_txt}")
    print(f"  pump dead band {report['pump_dead_band_pwm']:.1f} PWM, free flow at PWM max "
          f"{report['pump_free_flow_at_max_lpm']:.3f} l/min")
    if args.json:
        write_json(args.json, {"steady_states": rows, "report": report})
        print(f"wrote {args.json}")
    return 0


def cmd_simulate_table4(args: argparse.Namespace) -> int:
    from ..sim.table4_bench import simulate_table4_bench

    simulate_table4_bench(args.out, seed=args.seed)
    print(f"wrote {args.out}: Nasir Table 4 experiment, 5 valve combinations at 20 psi (seed {args.seed})")
    return 0


def add_subcommands(subparsers) -> None:
    valve = subparsers.add_parser("valve", help="solenoid valve response time: pulse experiment and its fit",
                                  epilog="example:\n  fieldeval valve fit bench.mcap --json fit.json")
    vsub = valve.add_subparsers(dest="valve_command", metavar="VALVE_COMMAND")

    def _help(_args: argparse.Namespace) -> int:
        valve.print_help()
        return 1

    valve.set_defaults(func=_help)

    fit = vsub.add_parser("fit", help="fit Zhou's response surface (Eq 4) to a pulse log or a trials CSV",
                          description="Fit Zhou et al. 2021's second-order response surface (Eq 4) of the valve "
                                      "response time Y = Y1 + Y2 to a pulse-experiment log or a CSV of trials, "
                                      "and find the smallest Y over the tested box. `valve_fit = \"fit.json\"` "
                                      "in a pipeline's [schedule] or [actuate] uses the result.",
                          epilog="example:\n"
                                 "  fieldeval simulate --scenario zhou2021_valve_bench --out bench.mcap\n"
                                 "  fieldeval valve fit bench.mcap --json fit.json")
    fit.add_argument("input", metavar="INPUT",
                     help=".mcap pulse-experiment log, or .csv with columns "
                          "voltage_v, initial_pulse_ms, hold_duty_pct, y1_ms, y2_ms (one row per trial)")
    fit.add_argument("--json", metavar="OUT", help="also write the fit (coefficients, r2, optimum) as JSON")
    fit.set_defaults(func=cmd_fit)

    sim = vsub.add_parser("simulate-bench", help="write a simulated valve pulse experiment (Box-Behnken design)",
                          epilog="example:\n  fieldeval valve simulate-bench --out bench.mcap --seed 1\n"
                                 "  fieldeval valve fit bench.mcap")
    sim.add_argument("--out", required=True, metavar="FILE", help="output .mcap")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--pulses-per-trial", type=int, default=3)
    sim.add_argument("--rate-hz", type=float, default=2000.0, help="pressure sample rate (>= 1000)")
    sim.set_defaults(func=cmd_simulate_bench)

    boom = subparsers.add_parser("boom", help="boom hydraulics: identify the pump and nozzles from a log",
                                 epilog="example:\n  fieldeval boom identify table4.mcap")
    bsub = boom.add_subparsers(dest="boom_command", metavar="BOOM_COMMAND")
    boom.set_defaults(func=lambda _a: (boom.print_help(), 1)[1])
    ident = bsub.add_parser("identify", help="steady states of a Table 4 experiment log -> nozzle and pump parameters",
                            description="Find the steady states of a Nasir et al. 2023 Table 4 experiment (each "
                                        "valve combination held for seconds, with a flow meter) and identify the "
                                        "nozzle orifice coefficients and the pump curve from them.",
                            epilog="example:\n"
                                   "  fieldeval simulate --scenario nasir2023_table4 --out table4.mcap\n"
                                   "  fieldeval boom identify table4.mcap --json boom.json")
    ident.add_argument("log", metavar="LOG", help="log with /boom/pressure, /pump/command, /valves/command (+ /boom/flow)")
    ident.add_argument("--min-hold", type=float, default=1.0, help="shortest valve state used as a steady state, s")
    ident.add_argument("--json", metavar="OUT", help="also write the steady states and the identification as JSON")
    ident.set_defaults(func=cmd_identify)
    t4 = bsub.add_parser("simulate-table4", help="write a simulated Table 4 experiment log",
                         epilog="example:\n  fieldeval boom simulate-table4 --out table4.mcap\n"
                                "  fieldeval boom identify table4.mcap")
    t4.add_argument("--out", required=True, metavar="FILE")
    t4.add_argument("--seed", type=int, default=0)
    t4.set_defaults(func=cmd_simulate_table4)
