"""The simulated machine's boom pressure: the calibrated hydraulics of fieldeval.hydraulics
(pump, boom compliance, orifice nozzles, valves, sensor; Nasir et al. 2023 Table 4) scaled to
the rig, under the scenario's pressure controller (Nasir Eq 10 ``cascaded`` or Eq 11
``df_cascaded``), driven by the valves the on-board system opened.

The log gets the sensor at ``sensor_period_s`` and the pump PWM at ``pump_period_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..hydraulics import boom, control
from ..hydraulics.simulate import simulate
from ..units import PA_PER_PSI
from .truth import valve_opening

DT_S = 0.001


@dataclass(frozen=True)
class BoomTrace:
    """Time series in seconds from the start of the log."""

    t_s: np.ndarray            # model grid (DT_S)
    pressure_pa: np.ndarray    # true boom pressure on the grid
    sensor_t_s: np.ndarray     # sensor samples
    sensor_pa: np.ndarray      # sensed pressure (lag, noise, pump ripple)
    control_t_s: np.ndarray    # pump command samples
    pwm: np.ndarray            # pump command, 0..255
    sensor_variance_pa2: float


def boom_params(rig) -> boom.BoomParams:
    """Nasir's calibrated plant as is for a five-nozzle boom at 20 psi, else scaled to the rig."""
    base = boom.BoomParams()
    if rig.n_nozzles == base.n_nozzles and math.isclose(rig.nominal_pressure_pa, 20 * PA_PER_PSI, rel_tol=1e-3):
        return base
    return boom.params_for_rig(rig.n_nozzles, rig.nozzle_flow_lpm, rig.nominal_pressure_pa)


def boom_trace(sc, rig, intervals: list[list[tuple[float, float]]], t_end_s: float, seed: int) -> BoomTrace:
    """Simulate the boom over [0, t_end_s] under the commanded valve intervals (s)."""
    hs = sc.hydraulics
    params = boom.with_relief(boom_params(rig), rig.nominal_pressure_pa, hs.relief_crack_frac, hs.relief_nozzles).with_(
        valve_latency_s=sc.machine.command_latency_s, valve_open_s=sc.machine.valve_open_s,
        valve_close_s=sc.machine.valve_close_s)
    grid = np.arange(int(math.floor(t_end_s / DT_S)) + 1) * DT_S
    opening = valve_opening(intervals, grid, sc.machine)
    n_open = np.zeros(len(grid), np.int64)
    for pairs in intervals:
        for t_on, t_off in pairs:
            n_open += (grid >= t_on) & (grid < t_off)
    ctrl = control.make_controller(sc.hydraulics.controller, params, rig.nominal_pressure_pa)
    out = simulate(opening, params, DT_S, controller=ctrl, n_open=n_open, initial="steady", seed=seed)
    ks = max(1, round(sc.hydraulics.sensor_period_s / DT_S))
    kp = max(1, round(sc.hydraulics.pump_period_s / DT_S))
    return BoomTrace(t_s=grid, pressure_pa=np.asarray(out["pressure_pa"]), sensor_t_s=grid[::ks],
                     sensor_pa=np.asarray(out["pressure_meas_pa"])[::ks], control_t_s=grid[::kp],
                     pwm=np.asarray(out["pwm"])[::kp], sensor_variance_pa2=float(params.sensor_noise_pa) ** 2)
