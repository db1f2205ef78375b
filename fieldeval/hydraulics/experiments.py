"""Nasir et al. 2023's hydraulic experiments on the simulated boom: Table 4, Fig 12, Tables 6-7.

- Table 4: the five valve combinations of the paper held one after another (3 s each) under
  the cascaded controller (no feed-forward, as the paper measured it) at 20 psi; the steady
  states are extracted from the simulated log with ``identify.steady_states`` (PWM, flow
  meter, pressure sensor over the last 0.5 s of each combination).
- Fig 12: start-up from rest with all 5 valves open, close 1, 2 or 3 valves at 2 s, reopen
  them at 5 s, end at 8 s; the cascaded controller with and without the feed-forward.
- Tables 6-7: ``replay.evaluate_pressure`` of the Fig 12 run with 2 valves closed (the case
  the paper discusses), error in psi, time in s. Table 7's rise time, settling time (2 %) and
  % overshoot are those of the start-up step; its ISE column repeats Table 6's.

Table 6 in the paper prints ISE = 13386.85 for the cascaded controller; with e in psi the
start-up alone (a 20 psi step, rise ~0.2 s) gives an ISE of order 10-100 psi^2 s, so the
paper's numbers are presumably sums over samples (about 1 kHz) or use other units; the
absolute values here are therefore not comparable, the comparison between the controllers is.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from ..units import NS, PA_PER_PSI
from .boom import BoomParams, open_count, valve_opening
from .control import CONTROLLERS, feedforward_from_table, make_controller
from .identify import NASIR_TABLE4, steady_states
from .replay import evaluate_pressure
from .simulate import simulate

P_REF_PA = 20.0 * PA_PER_PSI
N_VALVES = 5
TABLE4_HOLD_S = 3.0
FIG12_CLOSE_S, FIG12_REOPEN_S, FIG12_END_S = 2.0, 5.0, 8.0
TABLE67_CLOSED = 2
DT_S = 0.001

TABLE4_COLUMNS = ["open_valves", "pwm", "flow_lpm", "pressure_psi"]
TABLE6_COLUMNS = ["controller", "ISE", "IAE", "ITSE", "ITAE"]
TABLE7_COLUMNS = ["controller", "rise_time_s", "settling_time_s", "overshoot_pct", "ISE"]


def _valves(times_s, states) -> pd.DataFrame:
    st = np.asarray(states, bool)
    return pd.DataFrame({"t_ns": [int(round(t * NS)) for t in times_s],
                         **{f"open_{i}": st[:, i] for i in range(st.shape[1])}})


def _run(valves: pd.DataFrame, end_s: float, cfg, params: BoomParams, seed: int) -> pd.DataFrame:
    grid = np.arange(0, int(round(end_s * NS)), int(round(DT_S * NS)), dtype=np.int64)
    sim = simulate(valve_opening(grid, valves, params), params, DT_S, controller=cfg,
                   n_open=open_count(grid, valves), initial="rest", seed=seed)
    df = pd.DataFrame({"t_ns": sim["t_ns"], "pressure_pa": sim["pressure_pa"],
                       "pressure_meas_pa": sim["pressure_meas_pa"], "pwm": sim["pwm"]})
    df["flow_lpm"] = sim["flow_lpm"].sum(axis=1)
    return df


def table4_experiment(params: BoomParams | None = None, p_ref_pa: float = P_REF_PA, seed: int = 0) -> list[dict]:
    """Simulated Table 4: rows open_valves, pwm, flow_lpm, pressure_psi (one per combination)."""
    params = params or BoomParams()
    if params.n_nozzles != N_VALVES:
        raise FieldevalError(f"Table 4 experiment: needs the 5-nozzle boom, the params have {params.n_nozzles}")
    states = [r["states"] for r in NASIR_TABLE4]
    times = [i * TABLE4_HOLD_S for i in range(len(states))]
    valves = _valves(times, states)
    cfg = make_controller("cascaded", params, p_ref_pa)
    df = _run(valves, len(states) * TABLE4_HOLD_S, cfg, params, seed)
    ss = steady_states(df[["t_ns"]].assign(pressure_pa=df["pressure_meas_pa"]), df[["t_ns", "pwm"]], valves,
                       flow=df[["t_ns", "flow_lpm"]], min_hold_s=1.0, tail_s=0.5)
    return [{"open_valves": int(r.open_valves), "pwm": float(r.pwm), "flow_lpm": float(r.flow_lpm),
             "pressure_psi": float(r.pressure_pa / PA_PER_PSI)} for r in ss.itertuples()]


@lru_cache(maxsize=1)
def _table4_default() -> tuple:
    return tuple(tuple(sorted(r.items())) for r in table4_experiment())


def table4_rows() -> list[dict]:
    """Table 4 of the default (paper-calibrated) plant."""
    return [dict(r) for r in _table4_default()]


def fig12_valves(closed: int) -> pd.DataFrame:
    """All 5 open at 0 s, ``closed`` of them (the first ones) closed at 2 s, reopened at 5 s."""
    if not 1 <= closed <= N_VALVES - 1:
        raise FieldevalError(f"Fig 12 experiment: close 1..{N_VALVES - 1} valves, got {closed}")
    mid = [i >= closed for i in range(N_VALVES)]
    return _valves([0.0, FIG12_CLOSE_S, FIG12_REOPEN_S], [[True] * N_VALVES, mid, [True] * N_VALVES])


def fig12_experiment(closed: int = TABLE67_CLOSED, controller: str = "cascaded", params: BoomParams | None = None,
                     seed: int = 0, feedforward: str = "table4") -> tuple[pd.DataFrame, pd.DataFrame]:
    """The disturbance test of Fig 12: (simulated log table, valve table).

    feedforward (df_cascaded): ``table4`` builds f(N_n) from the simulated Table 4 (as the paper
    did), ``plant`` from the plant model.
    """
    params = params or BoomParams()
    valves = fig12_valves(closed)
    ff = None
    if controller == "df_cascaded" and feedforward == "table4":
        rows = table4_rows() if params == BoomParams() else table4_experiment(params)
        ff = feedforward_from_table(rows, n_max=N_VALVES)
    cfg = make_controller(controller, params, P_REF_PA, feedforward_pwm=ff)
    return _run(valves, FIG12_END_S, cfg, params, seed), valves


@lru_cache(maxsize=4)
def _fig12_eval(controller: str, closed: int) -> dict:
    df, valves = fig12_experiment(closed, controller)
    return evaluate_pressure(df[["t_ns"]].assign(pressure_pa=df["pressure_meas_pa"]), valves, P_REF_PA)


def table6_rows() -> list[dict]:
    """Table 6: ISE, IAE, ITSE, ITAE of the Fig 12 run (2 valves closed) per controller."""
    return [{"controller": c, **{k: _fig12_eval(c, TABLE67_CLOSED)["overall"][k] for k in TABLE6_COLUMNS[1:]}}
            for c in CONTROLLERS]


def table7_rows() -> list[dict]:
    """Table 7: rise time, settling time, % overshoot of the start-up step, and ISE, per controller."""
    out = []
    for c in CONTROLLERS:
        o = _fig12_eval(c, TABLE67_CLOSED)["overall"]
        out.append({"controller": c, "rise_time_s": o["rise_time_s"], "settling_time_s": o["settling_time_s"],
                    "overshoot_pct": o["overshoot_pct"], "ISE": o["ISE"]})
    return out
