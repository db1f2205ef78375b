"""Simulated solenoid-valve pulse experiment (Zhou et al. 2021, Fig 2, Eq 4-5) written as an MCAP log.

A Box-Behnken design over drive voltage X1, initial pulse width X2 and holding duty cycle
X3 (the trials in random order); each trial opens the valve ``pulses_per_trial`` times.
Topics: ``/valve_bench/trial`` (std_msgs/msg/String, JSON with the factors, at the start of
each trial), ``/valves/command`` (fieldeval_msgs/msg/ValveCommand, one valve, on each
change), ``/boom/pressure`` (sensor_msgs/msg/FluidPressure near the nozzle, ``rate_hz``), and
``/ground_truth/valve_response`` (String, JSON: the true Y1, Y2 of every pulse, at the end).

Valve model: after the drive signal starts, an electromechanical dead time passes (coil
current build-up to the pull-in current, armature travel), then the valve opens and the
pressure near the nozzle rises to the regulated supply pressure with the first-order time
constant of the nozzle line; after the signal ends, the coil current decays from the
holding level (proportional to voltage x duty) to the drop-out current, the armature
travels back and the pressure decays with the same line time constant. The closing time
follows that release model, Y2 = tau_off ln(I_hold / I_drop) + travel + line decay to P_b;
the total Y1 + Y2 follows Zhou's Eq 5 surface (the paper publishes only the total) plus
trial-to-trial and pulse-to-pulse noise, which sets the opening dead time.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from .. import __version__
from ..errors import FieldevalError
from ..hydraulics.valve_rsm import FACTORS, TOPIC_PRESSURE, TOPIC_TRIAL, TOPIC_VALVES, ZHOU_EQ5, box_behnken, predict
from ..logs.writer import McapLogWriter, header

T0_NS = 1_700_000_000_000_000_000
TOPIC_TRUTH = "/ground_truth/valve_response"
#: Release model of the coil and the nozzle line (plausible values for a 12 V direct-acting valve).
COIL_TAU_OFF_S = 0.005          # coil current decay after switch-off (freewheel)
DROP_OUT_V = 0.3                # drop-out current expressed as the equivalent mean drive voltage
ARMATURE_TRAVEL_S = 0.006
LINE_TAU_S = 0.003              # pressure near the nozzle: first-order time constant
OPEN_FRACTION, CLOSE_FRACTION = 0.9, 0.1   # the thresholds P_a, P_b of the extraction


def closing_time_s(voltage_v: float, hold_duty_pct: float) -> float:
    """Y2 of the release model: current decay to drop-out, armature travel, line decay to P_b."""
    hold_v = voltage_v * hold_duty_pct / 100.0
    if hold_v <= DROP_OUT_V:
        raise FieldevalError(f"valve bench: {voltage_v} V at {hold_duty_pct} % holds {hold_v:.2f} V, below the "
                             f"{DROP_OUT_V} V drop-out level: the valve would not stay open")
    return (COIL_TAU_OFF_S * math.log(hold_v / DROP_OUT_V) + ARMATURE_TRAVEL_S
            + LINE_TAU_S * math.log(1 / CLOSE_FRACTION))


def _pressure_trace(t_s: np.ndarray, edges: list[tuple[float, float]], supply_pa: float) -> np.ndarray:
    """Line pressure near the nozzle: first order towards supply_pa while the valve is open
    (from each pulse's open instant to its close instant), towards 0 otherwise; exact
    exponential between switching instants, 0 before the first."""
    sw = sorted([(a, supply_pa) for a, _ in edges] + [(b, 0.0) for _, b in edges])
    p = np.zeros_like(t_s)
    level, target, s_prev = 0.0, 0.0, None
    for k, (s, tgt) in enumerate(sw):
        if s_prev is not None:
            level = target + (level - target) * math.exp(-(s - s_prev) / LINE_TAU_S)
        target, s_prev = tgt, s
        s_next = sw[k + 1][0] if k + 1 < len(sw) else math.inf
        j0, j1 = int(np.searchsorted(t_s, s, side="left")), int(np.searchsorted(t_s, s_next, side="left"))
        p[j0:j1] = target + (level - target) * np.exp(-(t_s[j0:j1] - s) / LINE_TAU_S)
    return p


#: The valve bench as a ``fieldeval simulate`` scenario.
BENCH_SCENARIO = "zhou2021_valve_bench"
BENCH_DESCRIPTION = ("Zhou Fig 2 / Eq 4-5: solenoid-valve pulse experiment, Box-Behnken design over drive "
                     "voltage, initial pulse width and hold duty, nozzle pressure at 2 kHz")


def simulate_valve_bench(out: str | Path, seed: int = 0, *, design: pd.DataFrame | None = None,
                         pulses_per_trial: int = 3, center_points: int = 3, replicates: int = 1,
                         rate_hz: float = 2000.0, on_s: float = 0.20, off_s: float = 0.15,
                         supply_pa: float = 300_000.0, noise_pa: float = 1500.0,
                         trial_noise_ms: float = 1.0, pulse_noise_ms: float = 0.3,
                         coefficients: dict | None = None) -> pd.DataFrame:
    """Write the pulse-experiment log to ``out``; return the truth per pulse (trial, factors,
    y1_ms, y2_ms). ``coefficients``: the true total-response surface (default Zhou Eq 5)."""
    if pulses_per_trial < 1 or rate_hz < 1000:
        raise FieldevalError(f"valve bench: need >= 1 pulse per trial and >= 1000 Hz, got {pulses_per_trial}, "
                             f"{rate_hz}")
    rng = np.random.default_rng(seed)
    d = (box_behnken(center_points=center_points, replicates=replicates) if design is None else design).copy()
    missing = [f for f in FACTORS if f not in d.columns]
    if missing:
        raise FieldevalError(f"valve bench: design lacks columns {missing}")
    d = d.iloc[rng.permutation(len(d))].reset_index(drop=True)          # randomized run order
    coef = coefficients or ZHOU_EQ5
    y_true = predict(coef, d[list(FACTORS)].to_numpy(float)) + rng.normal(0.0, trial_noise_ms, len(d))
    period = on_s + off_s
    dt_ns = int(round(1e9 / rate_hz))
    truth, edges, cmds, trial_msgs = [], [], [], []
    t = 0.1                                                             # s after T0
    for k, row in d.iterrows():
        y2_base = closing_time_s(row["voltage_v"], row["hold_duty_pct"]) * 1000.0
        y1_base = y_true[k] - y2_base
        rise_ms = LINE_TAU_S * 1000.0 * math.log(1 / (1 - OPEN_FRACTION))
        if y1_base <= rise_ms:
            raise FieldevalError(f"valve bench: trial {k}: total response {y_true[k]:.1f} ms leaves no "
                                 "opening dead time")
        trial_msgs.append((t - 0.05, {"trial": int(k), **{f: float(row[f]) for f in FACTORS}}))
        for _ in range(pulses_per_trial):
            y1 = y1_base + rng.normal(0.0, pulse_noise_ms / math.sqrt(2))
            y2 = y2_base + rng.normal(0.0, pulse_noise_ms / math.sqrt(2))
            t1, t3 = t, t + on_s
            # dead times so that the line pressure crosses P_a at t1 + Y1 and P_b at t3 + Y2
            edges.append((t1 + y1 / 1000.0 - rise_ms / 1000.0,
                          t3 + y2 / 1000.0 - LINE_TAU_S * math.log(1 / CLOSE_FRACTION)))
            cmds += [(t1, True), (t3, False)]
            truth.append({"trial": int(k), **{f: float(row[f]) for f in FACTORS}, "t1_s": t1, "t3_s": t3,
                          "y1_ms": float(y1), "y2_ms": float(y2)})
            t += period
    t_end = t + 0.05
    n = int(t_end * rate_hz)
    ts_ns = np.arange(n, dtype=np.int64) * dt_ns
    p = _pressure_trace(ts_ns / 1e9, edges, supply_pa) + rng.normal(0.0, noise_pa, n)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    events = [(int(round(tm * 1e9)), 0, ("trial", msg)) for tm, msg in trial_msgs]
    events += [(int(round(tm * 1e9)), 1, ("cmd", st)) for tm, st in cmds]
    events.sort(key=lambda e: (e[0], e[1]))
    var = float(noise_pa) ** 2
    with McapLogWriter(out) as w:
        w.add_metadata("fieldeval", {"pipeline": "zhou2021.toml", "scenario": "valve_bench", "seed": str(seed),
                                     "fieldeval_version": __version__})
        j = 0
        for i in range(n):
            tn = int(ts_ns[i])
            while j < len(events) and events[j][0] <= tn:
                te, _, (kind, val) = events[j]
                if kind == "trial":
                    w.write(TOPIC_TRIAL, "std_msgs/msg/String", {"data": json.dumps(val, sort_keys=True)}, T0_NS + te)
                else:
                    w.write(TOPIC_VALVES, "fieldeval_msgs/msg/ValveCommand",
                            {"header": header(T0_NS + te, "boom"), "open": [bool(val)]}, T0_NS + te)
                j += 1
            w.write(TOPIC_PRESSURE, "sensor_msgs/msg/FluidPressure",
                    {"header": header(T0_NS + tn, "nozzle"), "fluid_pressure": float(p[i]), "variance": var},
                    T0_NS + tn)
        w.write("/ground_truth/valve_response", "std_msgs/msg/String",
                {"data": json.dumps({"schema": "fieldeval/ground_truth_valve_response/1", "pulses": truth},
                                    sort_keys=True)}, T0_NS + int(ts_ns[-1]) + 1)
    return pd.DataFrame(truth)
