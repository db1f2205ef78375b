"""Simple boom hydraulics: pump -> boom (one lumped compliance) -> nozzles, under a PI
pressure controller. A stand-in that a full model (Nasir Eq 8-11) replaces later; the
interface is only ``simulate_boom(valve_open, params, rng) -> BoomTrace``.

Model (SI units inside, litres per minute and Pa in the parameters):

* nozzle flow, orifice law: ``q = f * Q_n * sqrt(P / P_n)`` for opening fraction f in [0, 1];
* pump flow: ``Q_p = Q_max * clip((u - u_0) / (255 - u_0), 0, 1) * (1 - P / P_shut)`` with the
  motor lagging the PWM command ``u`` by a first-order ``tau_pump``; linear in PWM above a dead
  band, falling with head like a diaphragm pump;
* a small laminar bypass ``Q_leak = k_leak * Q_n * P / P_n`` and a relief valve above
  ``relief_pa`` that caps the spikes when all valves close;
* boom: ``C dP/dt = Q_p - sum q - Q_leak - Q_relief``; the compliance C is set from the
  pressure time constant with all nozzles open, ``tau = C / (N Q_n / (2 P_n))``;
* controller: PI on the sensed pressure every ``control_period_s``, PWM clamped to 0..255,
  integrator frozen while clamped (anti-windup); the sensor adds Gaussian noise.

Opening a valve lowers the pressure (a dip) until the integrator catches up; closing one
raises it (a spike): the disturbances that Nasir's feed-forward (Eq 11) attenuates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LPM = 1e-3 / 60.0  # m^3/s per litre per minute


@dataclass(frozen=True)
class BoomParams:
    nominal_pressure_pa: float      # set point P_ref and the orifice-law reference P_n
    nozzle_flow_lpm: float          # Q_n, one open nozzle at P_n
    n_nozzles: int
    pump_flow_max_lpm: float        # Q_max: PWM 255 against zero head
    pump_deadband_pwm: float        # u_0: below it the pump delivers nothing
    pump_shutoff_pa: float          # P_shut: head at which the pump delivers nothing
    kp_pwm_per_pa: float
    ki_pwm_per_pa_s: float
    sensor_noise_pa: float
    pump_tau_s: float = 0.05
    boom_tau_s: float = 0.15
    leak_fraction: float = 0.30
    relief_factor: float = 1.35     # relief valve cracks at relief_factor * P_ref
    control_period_s: float = 0.02
    sensor_period_s: float = 0.005
    dt_s: float = 0.001

    @property
    def compliance_m3_per_pa(self) -> float:
        return self.boom_tau_s * self.n_nozzles * self.nozzle_flow_lpm * LPM / (2.0 * self.nominal_pressure_pa)


@dataclass(frozen=True)
class BoomTrace:
    """Time series on three clocks, all in seconds from the start of the valve array."""

    t_s: np.ndarray            # model grid
    pressure_pa: np.ndarray    # true boom pressure on the grid
    sensor_t_s: np.ndarray     # sensor samples (sensor_period_s)
    sensor_pa: np.ndarray      # sensed pressure, with noise
    control_t_s: np.ndarray    # controller updates (control_period_s)
    pwm: np.ndarray            # pump command, 0..255


def nozzle_flow_m3_s(open_fraction: float, p_pa: float, params: BoomParams) -> float:
    """Orifice law Q = f * Q_n * sqrt(P / P_n)."""
    return open_fraction * params.nozzle_flow_lpm * LPM * math.sqrt(max(p_pa, 0.0) / params.nominal_pressure_pa)


def pump_flow_m3_s(pwm: float, p_pa: float, params: BoomParams) -> float:
    frac = min(max((pwm - params.pump_deadband_pwm) / (255.0 - params.pump_deadband_pwm), 0.0), 1.0)
    return params.pump_flow_max_lpm * LPM * frac * max(1.0 - p_pa / params.pump_shutoff_pa, 0.0)


def outflow_m3_s(open_sum: float, p_pa: float, params: BoomParams) -> float:
    """Nozzles + bypass leak + relief valve at boom pressure p."""
    q_n = params.nozzle_flow_lpm * LPM
    q = nozzle_flow_m3_s(open_sum, p_pa, params) + params.leak_fraction * q_n * p_pa / params.nominal_pressure_pa
    p_relief = params.relief_factor * params.nominal_pressure_pa
    if p_pa > p_relief:  # stiff relief: one nozzle's worth of flow per 2 % over its cracking pressure
        q += q_n * params.n_nozzles * (p_pa - p_relief) / (0.02 * p_relief)
    return q


def steady_pwm(open_sum: float, params: BoomParams) -> float:
    """PWM that holds P_ref with ``open_sum`` nozzles open (pump flow = outflow), solved from
    the pump law; the PI controller's integrator must converge to it."""
    p = params.nominal_pressure_pa
    need = outflow_m3_s(open_sum, p, params)
    per_pwm = params.pump_flow_max_lpm * LPM * (1.0 - p / params.pump_shutoff_pa) / (255.0 - params.pump_deadband_pwm)
    return params.pump_deadband_pwm + need / per_pwm


def simulate_boom(valve_open: np.ndarray, params: BoomParams, rng: np.random.Generator) -> BoomTrace:
    """Integrate the boom over ``valve_open`` (n_steps x n_nozzles opening fractions in [0, 1]
    on the grid ``dt_s``), starting in equilibrium at P_ref with the initial valve state."""
    valve_open = np.asarray(valve_open, dtype=float)
    n = valve_open.shape[0]
    open_sum = valve_open.sum(axis=1) if valve_open.ndim == 2 else valve_open
    dt = params.dt_s
    sensor_every = max(1, round(params.sensor_period_s / dt))
    control_every = max(1, round(params.control_period_s / dt))
    t_ctrl = control_every * dt
    c = params.compliance_m3_per_pa
    p_ref = params.nominal_pressure_pa

    p = p_ref
    u = steady_pwm(float(open_sum[0]) if n else 0.0, params)
    integ, motor = u, u
    meas = p
    n_sensor = (n + sensor_every - 1) // sensor_every
    n_ctrl = (n + control_every - 1) // control_every
    noise = rng.normal(0.0, params.sensor_noise_pa, n_sensor)
    pressure = np.empty(n)
    sensor_pa = np.empty(n_sensor)
    pwm = np.empty(n_ctrl)
    a_motor = dt / (params.pump_tau_s + dt)
    for i in range(n):
        if i % sensor_every == 0:
            meas = p + noise[i // sensor_every]
            sensor_pa[i // sensor_every] = meas
        if i % control_every == 0:
            e = p_ref - meas
            new_integ = integ + params.ki_pwm_per_pa_s * e * t_ctrl
            raw = new_integ + params.kp_pwm_per_pa * e
            u = min(max(raw, 0.0), 255.0)
            if raw == u or (raw > 255.0 and e < 0) or (raw < 0.0 and e > 0):
                integ = new_integ  # anti-windup: integrate only while not pushing into a clamp
            pwm[i // control_every] = u
        motor += (u - motor) * a_motor
        q_in = pump_flow_m3_s(motor, p, params)
        p = max(p + (q_in - outflow_m3_s(float(open_sum[i]), p, params)) * dt / c, 0.0)
        pressure[i] = p
    t = np.arange(n) * dt
    return BoomTrace(t_s=t, pressure_pa=pressure,
                     sensor_t_s=np.arange(n_sensor) * sensor_every * dt, sensor_pa=sensor_pa,
                     control_t_s=np.arange(n_ctrl) * control_every * dt, pwm=pwm)
