"""Boom hydraulics (Nasir et al. 2023 Eq 8-11, Tables 4, 6, 7): plant, identification,
controllers, indices, replay and the paper's experiments."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from fieldeval.errors import FieldevalError
from fieldeval.hydraulics import experiments as ex
from fieldeval.hydraulics.boom import (
    BoomParams,
    nozzle_flow_lpm,
    open_count,
    params_for_rig,
    pump_flow_lpm,
    pump_free_flow_lpm,
    pwm_for_flow,
    valve_opening,
)
from fieldeval.hydraulics.control import (
    CascadedController,
    CascadeGains,
    ControllerConfig,
    cascade_gains_from_pid,
    feedforward_from_plant,
    feedforward_from_table,
    linearized_loop,
    make_controller,
    ultimate_gain,
    ziegler_nichols,
    ziegler_nichols_step,
)
from fieldeval.hydraulics.identify import (
    NASIR_TABLE4,
    fit_fopdt,
    fit_step_response,
    identify_steady_state,
    nozzle_coefficients,
    steady_states,
)
from fieldeval.hydraulics.indices import error_indices, lowpass, settle_time, snr_db, step_metrics
from fieldeval.hydraulics.replay import (
    control_metrics,
    evaluate_pressure,
    nozzle_volumes_l,
    resimulate,
    sprayed_volume_l,
)
from fieldeval.hydraulics.simulate import simulate
from fieldeval.papers.nasir2023 import plot_fig12, write_hydraulics_tables
from fieldeval.units import NS, PA_PER_PSI

P20 = 20.0 * PA_PER_PSI


def valves_table(times_s, states):
    st = np.asarray(states, bool)
    return pd.DataFrame({"t_ns": [int(round(t * NS)) for t in times_s],
                         **{f"open_{i}": st[:, i] for i in range(st.shape[1])}})


# --------------------------------------------------------------------------- plant

def test_orifice_hand_values():
    # Q = k sqrt(P): k = 0.002 l/min/sqrt(Pa) at 20 psi = 137895.15 Pa -> 0.002 * 371.3424 = 0.742685 l/min
    assert nozzle_flow_lpm(P20, 0.002) == pytest.approx(0.002 * math.sqrt(137895.14586), rel=1e-9)
    assert nozzle_flow_lpm(P20, 0.002) == pytest.approx(0.742685, abs=1e-6)
    assert nozzle_flow_lpm(4 * P20, 0.002) == pytest.approx(2 * nozzle_flow_lpm(P20, 0.002))
    assert nozzle_flow_lpm(-5.0, 0.002) == 0.0


def test_table4_identification_gives_the_defaults_and_hand_values():
    params, rep = identify_steady_state(NASIR_TABLE4)
    d = BoomParams()
    assert params.nozzle_k_lpm_per_sqrt_pa == pytest.approx(d.nozzle_k_lpm_per_sqrt_pa, rel=1e-12)
    assert params.pump_curve_pwm == pytest.approx(d.pump_curve_pwm, rel=1e-12)
    assert params.pump_curve_lpm == pytest.approx(d.pump_curve_lpm, rel=1e-12)
    assert params.pump_droop_lpm_per_pa == pytest.approx(d.pump_droop_lpm_per_pa, rel=1e-12)
    # row 1 of Table 4 has only valve 3 open: k_3 = 0.856 / sqrt(20.22 psi)
    assert d.nozzle_k_lpm_per_sqrt_pa[2] == pytest.approx(0.856 / math.sqrt(20.22 * PA_PER_PSI), rel=1e-9)
    # rows 5 - 4 differ by valve 1 only: k_1 = 4.161/sqrt(19.89 psi) - 3.501/sqrt(20.79 psi)
    k1 = 4.161 / math.sqrt(19.89 * PA_PER_PSI) - 3.501 / math.sqrt(20.79 * PA_PER_PSI)
    assert d.nozzle_k_lpm_per_sqrt_pa[0] == pytest.approx(k1, rel=1e-9)
    assert rep["nozzle_flow_max_rel_err"] < 1e-12
    # pump: 120 psi shutoff at full duty, zero flow in the dead band
    assert pump_free_flow_lpm(255.0, d) / d.pump_droop_lpm_per_pa == pytest.approx(120 * PA_PER_PSI, rel=1e-9)
    assert pump_free_flow_lpm(0.5 * d.pump_curve_pwm[0], d) == 0.0
    assert pump_free_flow_lpm(300.0, d) == pump_free_flow_lpm(255.0, d)          # duty saturates
    u = np.linspace(0, 255, 500)
    assert np.all(np.diff(pump_free_flow_lpm(u, d)) >= -1e-12)
    # the steady-state PWM at each Table 4 row's own pressure reproduces the row
    for r in NASIR_TABLE4:
        assert pwm_for_flow(r["flow_lpm"], r["pressure_psi"] * PA_PER_PSI, d) == pytest.approx(r["pwm"], rel=1e-6)


def test_nozzle_coefficients_need_separating_states():
    with pytest.raises(FieldevalError, match="determine only 1 of 2 nozzles"):
        nozzle_coefficients([[1, 1], [1, 1]], [1.0, 1.0], [P20, P20])


def test_valve_opening_timing_hand_values():
    p = BoomParams(valve_latency_s=0.005, valve_open_s=0.030, valve_close_s=0.020, valve_stroke_s=0.010)
    v = valves_table([0.0, 0.1], [[True] + [False] * 4, [False] * 5])
    t = np.array([0, 24, 25, 30, 35, 50, 114, 120, 125, 130], dtype=np.int64) * 1_000_000
    a = valve_opening(t, v, p)[:, 0]
    # full flow from t_c + t_e + Y1 = 35 ms (stroke from 25 ms); shut from 100 + 5 + 20 = 125 ms (stroke from 115)
    assert a == pytest.approx([0, 0, 0, 0.5, 1, 1, 1, 0.5, 0, 0])
    assert np.all(valve_opening(t, v, p)[:, 1:] == 0)
    assert open_count(t, v).tolist() == [1] * 6 + [0] * 4


def test_open_loop_steady_state_and_mass_balance():
    p = BoomParams().with_(sensor_noise_pa=0.0, ripple_pa=0.0)
    n = 4000
    a = np.ones((n, 5))
    sim = simulate(a, p, 0.001, pwm=np.full(n, 200.0), noise=False)
    # analytic steady state: S(u) - beta P = K sqrt(P)  ->  beta r^2 + K r - S = 0, r = sqrt(P)
    s = float(pump_free_flow_lpm(200.0, p))
    k = sum(p.nozzle_k_lpm_per_sqrt_pa)
    r = (-k + math.sqrt(k * k + 4 * p.pump_droop_lpm_per_pa * s)) / (2 * p.pump_droop_lpm_per_pa)
    assert sim["pressure_pa"][-1] == pytest.approx(r * r, rel=1e-6)
    assert sim["pressure_meas_pa"][-1] == pytest.approx(r * r, rel=1e-6)
    # mass balance at the end: nozzle flows = pump flow
    assert sim["flow_lpm"][-1].sum() == pytest.approx(float(pump_flow_lpm(200.0, r * r, p)), rel=1e-6)
    # the per-nozzle split follows the orifice coefficients
    assert sim["flow_lpm"][-1] == pytest.approx(np.array(p.nozzle_k_lpm_per_sqrt_pa) * r)


def test_linear_pressure_response_matches_first_order_theory():
    """Pump lag -> 0, no droop, no sensor lag: a small PWM step near a steady state relaxes with
    tau = C dP/dQ = 2 C P / Q (linearized orifice)."""
    p = BoomParams().with_(pump_tau_s=1e-6, sensor_tau_s=1e-6, pump_droop_lpm_per_pa=1e-15)
    n = 3000
    dt = 0.0005
    u = np.full(n, 230.0)
    u[200:] = 231.0
    sim = simulate(np.ones((n, 5)), p, dt, pwm=u, initial="steady", noise=False)
    y = sim["pressure_pa"][200:] - sim["pressure_pa"][199]
    t = np.arange(y.size) * dt
    p0 = sim["pressure_pa"][199]
    q0 = sum(p.nozzle_k_lpm_per_sqrt_pa) * math.sqrt(p0)
    tau = 2 * p.compliance_m3_per_pa * 60_000 * p0 / q0
    fo = fit_fopdt(t, y, 1.0)
    assert fo["time_constant_s"] == pytest.approx(tau, rel=0.03)
    assert fo["dead_time_s"] < 2 * dt


def test_params_for_rig_holds_nominal_pressure():
    p = params_for_rig(4, 0.80, 300_000.0)
    assert p.n_nozzles == 4
    assert nozzle_flow_lpm(300_000.0, p.nozzle_k_lpm_per_sqrt_pa[0]) == pytest.approx(0.80)
    ff = feedforward_from_plant(p, 300_000.0)
    assert ff[-1] < p.pwm_max                                   # the pump can hold it with all open
    with pytest.raises(FieldevalError):
        params_for_rig(0, 0.8, 3e5)


# --------------------------------------------------------------------------- indices

def test_error_indices_hand_values():
    t = np.linspace(0.0, 2.0, 2001)
    c = 3.0
    r = error_indices(t, np.full_like(t, c))
    assert r["ISE"] == pytest.approx(c * c * 2.0)
    assert r["IAE"] == pytest.approx(c * 2.0)
    assert r["ITSE"] == pytest.approx(c * c * 2.0 ** 2 / 2, rel=1e-6)
    assert r["ITAE"] == pytest.approx(c * 2.0 ** 2 / 2, rel=1e-6)
    # e = -exp(-t/tau): ISE = tau/2 (1 - e^-2T/tau), ITAE = tau^2 (1 - (1 + T/tau) e^-T/tau)
    tau, T = 0.2, 2.0
    e = -np.exp(-t / tau)
    r = error_indices(t, e)
    assert r["ISE"] == pytest.approx(tau / 2 * (1 - math.exp(-2 * T / tau)), rel=1e-4)
    assert r["IAE"] == pytest.approx(tau * (1 - math.exp(-T / tau)), rel=1e-4)
    assert r["ITSE"] == pytest.approx((tau / 2) ** 2 * (1 - (1 + 2 * T / tau) * math.exp(-2 * T / tau)), rel=1e-4)
    assert r["ITAE"] == pytest.approx(tau ** 2 * (1 - (1 + T / tau) * math.exp(-T / tau)), rel=1e-4)
    # t counts from the first sample
    assert error_indices(t + 5.0, e)["ITSE"] == pytest.approx(r["ITSE"])
    with pytest.raises(FieldevalError):
        error_indices(t, e[:-1])


def test_first_order_step_metrics_hand_values():
    tau = 0.1
    t = np.linspace(0, 1.5, 15001)
    y = 20.0 * (1 - np.exp(-t / tau))
    m = step_metrics(t, y, y_final=20.0, y_initial=0.0)
    assert m["rise_time_s"] == pytest.approx(tau * math.log(9), abs=1e-5)          # 10-90 %: tau ln 9
    assert m["settling_time_s"] == pytest.approx(tau * math.log(50), abs=1e-5)     # 2 %: tau ln 50
    assert m["overshoot_pct"] == 0.0
    # a step that starts at 5 and goes down to 1
    yd = 1.0 + 4.0 * np.exp(-t / tau)
    md = step_metrics(t, yd, y_final=1.0, y_initial=5.0)
    assert md["rise_time_s"] == pytest.approx(tau * math.log(9), abs=1e-5)
    assert md["overshoot_pct"] == 0.0


def test_settle_time_with_and_without_hold():
    t = np.arange(0, 3.0, 0.001)
    dev = np.exp(-t / 0.1)                       # inside |dev| < 0.02 from 0.1 ln 50 = 0.391 s
    dev[2500] = 0.5                              # one late spike at 2.5 s
    assert settle_time(t, dev, 0.02) == pytest.approx(2.501, abs=1e-3)         # last exit
    assert settle_time(t, dev, 0.02, hold_s=0.2) == pytest.approx(0.1 * math.log(50), abs=1e-4)
    dev[-1] = 0.5
    assert math.isnan(settle_time(t, dev, 0.02))
    assert math.isnan(settle_time(t, np.ones_like(t), 0.02, hold_s=0.2))
    assert settle_time(t, np.zeros_like(t), 0.02, hold_s=0.2) == 0.0


def test_step_metrics_against_python_control():
    control = pytest.importorskip("control")
    for zeta, wn in ((0.3, 10.0), (0.7, 6.0), (1.2, 8.0)):
        sys = control.tf([wn * wn], [1, 2 * zeta * wn, wn * wn])
        T = np.linspace(0, 6, 60001)
        resp = control.step_response(sys, T)
        info = control.step_info(resp.outputs, T)
        m = step_metrics(T, resp.outputs, y_final=1.0, y_initial=0.0)
        dt = T[1] - T[0]
        assert m["rise_time_s"] == pytest.approx(info["RiseTime"], abs=2 * dt)
        assert m["settling_time_s"] == pytest.approx(info["SettlingTime"], abs=2 * dt)
        assert m["overshoot_pct"] == pytest.approx(info["Overshoot"], abs=1e-3)
        if zeta < 1:
            assert m["overshoot_pct"] == pytest.approx(100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta ** 2)),
                                                       rel=1e-4)


def test_lowpass_and_snr():
    fs = 1000.0
    t = np.arange(20000) / fs
    slow, fast = np.sin(2 * np.pi * 0.5 * t), np.sin(2 * np.pi * 50.0 * t)
    # zero-phase first order at 10 Hz: |H|^2 = 1 / (1 + (f/fc)^2)
    core = slice(2000, -2000)
    assert np.std(lowpass(fast, fs, 10.0, order=1)[core]) / np.std(fast[core]) == pytest.approx(1 / 26, rel=0.02)
    assert np.max(np.abs(lowpass(slow, fs, 10.0, order=1) - slow)[core]) < 0.01
    rng = np.random.default_rng(0)
    x = slow + rng.normal(0, 0.5, t.size)
    # signal power 1/2, noise power 1/4: 3.01 dB (the in-band noise, ~2 %, stays in the "signal")
    assert snr_db(x, lowpass(x, fs, 10.0, order=2)) == pytest.approx(10 * math.log10(2.0), abs=0.3)
    assert snr_db(x + 5.0, lowpass(x + 5.0, fs, 10.0, order=2), include_mean=True) > 20
    with pytest.raises(FieldevalError, match="cutoff"):
        lowpass(x, fs, 600.0)


# --------------------------------------------------------------------------- controllers

def test_cascaded_law_hand_values_and_clamp():
    g = CascadeGains(c_p_per_s=10.0, c_v_pwm_s_per_pa=1e-4, c_i_pwm_per_pa_s=1e-2)
    cfg = ControllerConfig(gains=g, p_ref_pa=100_000.0, rate_hz=100.0, feedforward_pwm=(0.0, 50.0, 90.0))
    c = CascadedController(cfg)
    c.reset(90_000.0, 100.0, 2)                     # bumpless: output 100 at e = 10 kPa, rate 0
    assert c.integral == pytest.approx(100.0 - 90.0 - 1e-4 * 10 * 10_000)
    # next sample 91 kPa: e = 9 kPa, rate = 1000 Pa / 0.01 s = 1e5 Pa/s
    # Eq 11: u = ff + C_v (C_p e - rate) + I = 90 + 1e-4 (10 * 9000 - 1e5) + 0 = 89
    u = c.step(91_000.0, 2)
    assert u == pytest.approx(90.0 + 1e-4 * (10 * 9000 - 1e5) + 0.0)
    assert c.integral == pytest.approx(0.0 + 1e-2 * 9000 * 0.01)
    # saturation: huge error -> 255, integrator frozen while it would push further up
    cfg = cfg.with_(p_ref_pa=1e6)                     # C_v C_p e = 1000 PWM at P = 0
    c2 = CascadedController(cfg.with_(feedforward_pwm=None))
    c2.reset(0.0, 0.0, 0)
    c2.integral = 0.0
    for _ in range(50):
        assert c2.step(0.0, 0) == 255.0
    assert c2.integral == 0.0
    c3 = CascadedController(cfg.with_(feedforward_pwm=None, anti_windup="none"))
    c3.reset(0.0, 0.0, 0)
    c3.integral = 0.0
    for _ in range(50):
        c3.step(0.0, 0)
    assert c3.integral == pytest.approx(50 * 1e-2 * 1e6 * 0.01)
    # the integrator input limit (feed-forward controller): the error is clipped to +-2 kPa
    c4 = CascadedController(cfg.with_(integral_error_limit_pa=2000.0, anti_windup="none"))
    c4.reset(0.0, 0.0, 0)
    c4.integral = 0.0
    c4.step(0.0, 0)
    assert c4.integral == pytest.approx(1e-2 * 2000.0 * 0.01)
    with pytest.raises(FieldevalError, match="anti_windup"):
        CascadedController(cfg.with_(anti_windup="magic"))


def test_feedforward_from_table4():
    ff = feedforward_from_table([{"open_valves": r["states"].count(1), "pwm": r["pwm"]} for r in NASIR_TABLE4])
    assert ff == (0.0, 113.0, 164.0, 194.0, 224.0, 250.0)
    ff2 = feedforward_from_table([{"open_valves": 1, "pwm": 100}, {"open_valves": 3, "pwm": 200}], n_max=4)
    assert ff2 == (0.0, 100.0, 150.0, 200.0, 200.0)
    with pytest.raises(FieldevalError, match="open_valves and pwm"):
        feedforward_from_table([{"pwm": 1}])


def test_ziegler_nichols_tables_and_cascade_mapping():
    z = ziegler_nichols(2.0, 0.5, "pid")                 # Kp = 0.6 Ku, Ti = Tu/2, Td = Tu/8
    assert (z["kp"], z["ti_s"], z["td_s"]) == pytest.approx((1.2, 0.25, 0.0625))
    assert (z["ki"], z["kd"]) == pytest.approx((4.8, 0.075))
    assert ziegler_nichols(2.0, 0.5, "pi")["ki"] == pytest.approx(0.9 / (0.5 / 1.2))
    assert ziegler_nichols(2.0, 0.5, "no_overshoot")["kp"] == pytest.approx(0.4)
    s = ziegler_nichols_step(2.0, 0.1, 1.0, "pid")        # Kp = 1.2 T / (K L), Ti = 2 L, Td = L / 2
    assert (s["kp"], s["ti_s"], s["td_s"]) == pytest.approx((6.0, 0.2, 0.05))
    g = cascade_gains_from_pid(1.2, 4.8, 0.075)
    got = (g.c_v_pwm_s_per_pa * g.c_p_per_s, g.c_v_pwm_s_per_pa, g.c_i_pwm_per_pa_s)
    assert got == pytest.approx((1.2, 0.075, 4.8))
    with pytest.raises(FieldevalError, match="unknown rule"):
        ziegler_nichols(1, 1, "magic")


def test_ultimate_gain_against_python_control_margin():
    control = pytest.importorskip("control")
    p = BoomParams()
    ku, tu = ultimate_gain(p, P20, rate_hz=100.0, filter_cutoff_hz=20.0)
    _, k = linearized_loop(p, P20, rate_hz=100.0, filter_cutoff_hz=20.0)
    s = control.tf("s")
    plant = k["ds_du_lpm_per_pwm"] / ((k["c_lpm_s_per_pa"] * s + k["g_nozzle_lpm_per_pa"]) * (k["pump_tau_s"] * s + 1)
                                      + k["beta_lpm_per_pa"])
    num, den = control.pade(k["delay_s"], 8)
    loop = plant / (k["sensor_tau_s"] * s + 1) / (k["filter_tau_s"] * s + 1) * control.tf(num, den)
    gm, _pm, wcg, _wcp = control.margin(loop * 1e-3)           # in kPa: a loop gain of order 1
    assert ku * 1e3 == pytest.approx(gm, rel=1e-3)
    assert tu == pytest.approx(2 * math.pi / wcg, rel=1e-3)


def test_ultimate_gain_makes_the_simulated_loop_oscillate():
    """A P controller near K_u sits at the edge of stability on the simulated (nonlinear, 1 kHz)
    plant sampled at 100 Hz: at 0.8 K_u a small disturbance dies out, at 1.3 K_u it grows."""
    p = BoomParams().with_(sensor_noise_pa=0.0, ripple_pa=0.0)
    ku, tu = ultimate_gain(p, P20)
    n, w = 5000, int(round(tu * 1000))
    u0 = pwm_for_flow(sum(p.nozzle_k_lpm_per_sqrt_pa) * math.sqrt(P20), P20, p)
    amp = {}
    for f in (0.8, 1.3):
        # P only: C_i = 0; C_v C_p = f K_u with a negligible rate term
        g = CascadeGains(c_p_per_s=1e6, c_v_pwm_s_per_pa=f * ku / 1e6, c_i_pwm_per_pa_s=0.0)
        cfg = ControllerConfig(gains=g, p_ref_pa=P20, feedforward_pwm=(u0,) * 6)
        a = np.ones((n, 5))
        a[500:, 0] = 0.99                                 # a small disturbance
        x = simulate(a, p, 0.001, controller=cfg, n_open=np.full(n, 5), initial="steady", noise=False)["pressure_pa"]
        amp[f] = [np.ptp(x[k:k + w]) for k in range(600, n - w, w)]
    assert amp[0.8][10] < 0.25 * amp[0.8][0]
    assert amp[1.3][3] > 2.0 * amp[1.3][0]


def _plain_closed_loop(a, p, dt_s, cfg, nn, seed):
    """A second, plain implementation of ``simulate``'s closed loop from rest (its module doc):
    the pump curve by np.interp, the backward-Euler boom step by the quadratic formula, and a
    hand-written Eq 10/11 controller with conditional-integration, freeze or back-calculation
    anti-windup."""
    n = len(a)
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, 1.0, n) * p.sensor_noise_pa
    phase = float(rng.uniform(0.0, 2 * math.pi))
    k_eff = a @ np.asarray(p.nozzle_k_lpm_per_sqrt_pa)
    g = cfg.gains
    kp, kd, ki, ts = g.c_v_pwm_s_per_pa * g.c_p_per_s, g.c_v_pwm_s_per_pa, g.c_i_pwm_per_pa_s, 1 / cfg.rate_hz
    per = round(1 / (cfg.rate_hz * dt_s))
    ff = cfg.feedforward_pwm or (0.0,)
    c_lpm = p.compliance_m3_per_pa * 60_000.0
    a_p, a_s = 1 - math.exp(-dt_s / p.pump_tau_s), 1 - math.exp(-dt_s / p.sensor_tau_s)
    a_f = 1 - math.exp(-2 * math.pi * cfg.filter_cutoff_hz * dt_s)
    P = q = y = f = f_prev = integ = 0.0
    u = cfg.pwm_min
    pressure, pwm = np.zeros(n), np.zeros(n)
    for i in range(n):
        if i % per == 0:
            e = cfg.p_ref_pa - f
            v_out = ff[min(nn[i], len(ff) - 1)] * (cfg.feedforward_pwm is not None) + kp * e \
                - kd * (f - f_prev) / ts + integ
            f_prev = f
            u = min(max(v_out, cfg.pwm_min), cfg.pwm_max)
            lim = cfg.integral_error_limit_pa
            di = ki * ts * (e if lim is None else min(max(e, -lim), lim))
            saturated_further = (v_out > cfg.pwm_max and di > 0) or (v_out < cfg.pwm_min and di < 0)
            if cfg.anti_windup == "back_calculation":
                integ += di + (u - v_out) * ts / cfg.tracking_time_s
            elif not ((cfg.anti_windup == "clamp" and saturated_further) or (cfg.anti_windup == "freeze" and v_out != u)):
                integ += di
        s_u = float(pump_free_flow_lpm(u, p))
        q += a_p * (max(0.0, s_u - p.pump_droop_lpm_per_pa * P) - q)
        h = dt_s / c_lpm
        r = (-h * k_eff[i] + math.sqrt((h * k_eff[i]) ** 2 + 4 * (P + h * q))) / 2
        P = r * r
        y += a_s * (P - y)
        phase += 2 * math.pi * p.ripple_hz_per_lpm * dt_s * q
        f += a_f * (y + noise[i] + p.ripple_pa * math.sin(phase) - f)
        pressure[i], pwm[i] = P, u
    return pressure, pwm


def test_simulate_agrees_with_a_plain_second_implementation():
    p = BoomParams()
    t = np.arange(0, 2 * NS, 1_000_000, dtype=np.int64)
    v = valves_table([0.0, 0.7, 1.4], [[True] * 5, [False, False, True, True, True], [True] * 5])
    a, nn = valve_opening(t, v, p), open_count(t, v)
    for name, aw in (("cascaded", "clamp"), ("df_cascaded", "clamp"), ("cascaded", "back_calculation"),
                     ("df_cascaded", "freeze"), ("cascaded", "none")):
        cfg = make_controller(name, p, P20, anti_windup=aw)
        got = simulate(a, p, 0.001, controller=cfg, n_open=nn, seed=3)
        pressure, pwm = _plain_closed_loop(a, p, 0.001, cfg, nn, seed=3)
        assert np.max(np.abs(got["pressure_pa"] - pressure)) < 1e-6, (name, aw)   # Pa; ~1e-10 seen
        assert np.max(np.abs(got["pwm"] - pwm)) < 1e-9, (name, aw)


def test_closed_loop_holds_the_reference_and_anti_windup_helps():
    p = BoomParams()
    n = 5000
    a = np.ones((n, 5))
    nn = np.full(n, 5)
    out = {}
    for aw in ("clamp", "none"):
        cfg = make_controller("cascaded", p, P20, anti_windup=aw)
        sim = simulate(a, p, 0.001, controller=cfg, n_open=nn, seed=0)
        out[aw] = sim["pressure_pa"]
    assert np.mean(out["clamp"][-1000:]) == pytest.approx(P20, rel=0.005)
    assert out["none"].max() > out["clamp"].max()


# --------------------------------------------------------------------------- identification

def test_fit_step_response_recovers_dynamics():
    true = BoomParams().with_(pump_tau_s=0.08, compliance_m3_per_pa=1.5e-11, sensor_tau_s=0.006)
    t = np.arange(0, 3 * NS, 1_000_000, dtype=np.int64)
    u = np.where(t < 1 * NS, 180.0, np.where(t < 2 * NS, 230.0, 150.0))
    v = valves_table([-10.0], [[True] * 5])                         # open long before the log starts
    sim = simulate(valve_opening(t, v, true), true, 0.001, pwm=u, seed=4, initial="steady")
    guess = BoomParams()
    fitted, rep = fit_step_response(t, u, sim["pressure_meas_pa"], v, guess)
    assert rep["r2"] > 0.98
    assert fitted.pump_tau_s == pytest.approx(0.08, rel=0.05)
    assert fitted.compliance_m3_per_pa == pytest.approx(1.5e-11, rel=0.05)
    assert fitted.sensor_tau_s == pytest.approx(0.006, rel=0.5)
    assert all(rep["stderr"][k] > 0 for k in rep["stderr"])


def test_fopdt_fit_of_an_analytic_curve():
    t = np.linspace(0, 2, 2001)
    y = 3.0 + 2.5 * 4.0 * (1 - np.exp(-np.clip(t - 0.15, 0, None) / 0.3))
    f = fit_fopdt(t, y, 4.0)
    got = (f["gain"], f["dead_time_s"], f["time_constant_s"], f["y0"])
    assert got == pytest.approx((2.5, 0.15, 0.3, 3.0), rel=1e-4)


def test_steady_states_from_a_log():
    pr = pd.DataFrame({"t_ns": np.arange(0, 4 * NS, 10_000_000), "pressure_pa": 1.0})
    pr.loc[pr["t_ns"] >= 2 * NS, "pressure_pa"] = 3.0
    pump = pr[["t_ns"]].assign(pwm=np.where(pr["t_ns"] >= 2 * NS, 200.0, 100.0))
    v = valves_table([0.0, 2.0, 3.9], [[1, 0], [1, 1], [0, 0]])
    ss = steady_states(pr, pump, v, min_hold_s=1.0, tail_s=0.5)
    assert ss[["open_valves", "pwm", "pressure_pa"]].to_numpy().tolist() == [[1, 100.0, 1.0], [2, 200.0, 3.0]]
    with pytest.raises(FieldevalError, match="pump table lacks"):
        steady_states(pr, pump.rename(columns={"pwm": "duty"}), v)


# --------------------------------------------------------------------------- replay

def test_evaluate_pressure_hand_values_and_errors():
    from scipy.optimize import brentq

    fs = 1000
    t = np.arange(0, 3 * fs) / fs
    # a surge 50 ms after the valve event at 1 s: a (e^-s/t1 - e^-s/t2), rise 20 ms, decay 0.3 s
    a, t1, t2, t0 = 4.0, 0.3, 0.02, 1.05
    sr = np.clip(t - t0, 0, None)
    dev_psi = a * (np.exp(-sr / t1) - np.exp(-sr / t2))
    pr = pd.DataFrame({"t_ns": (t * NS).astype(np.int64), "pressure_pa": P20 + dev_psi * PA_PER_PSI})
    v = valves_table([0.0, 1.0], [[True] * 5, [False] + [True] * 4])
    r = evaluate_pressure(pr, v, P20, cutoff_hz=40.0)          # a light filter: the test is about the indices
    assert r["overall"]["startup"] is False
    assert r["filter"]["cutoff_hz"] == 40.0
    ev = r["events"][0]
    assert ev["closed"] == [0] and ev["n_open_after"] == 4
    # analytic integrals (the tail beyond 3 s is negligible: e^-6.5)
    ise = a * a * (t1 / 2 + t2 / 2 - 2 * t1 * t2 / (t1 + t2))
    iae = a * (t1 - t2)
    assert ev["ISE"] == pytest.approx(ise, rel=0.01)
    assert ev["IAE"] == pytest.approx(iae, rel=0.005)
    ts = math.log(t1 / t2) * t1 * t2 / (t1 - t2)
    peak = a * (math.exp(-ts / t1) - math.exp(-ts / t2))
    assert ev["peak_deviation_psi"] == pytest.approx(peak, rel=0.01)
    assert ev["peak_time_s"] == pytest.approx(0.05 + ts, abs=0.01)
    # back inside +-2 % (0.4 psi) for good on the falling side
    t_in = brentq(lambda s: a * (math.exp(-s / t1) - math.exp(-s / t2)) - 0.4, ts, 2.0)
    assert ev["recovery_time_s"] == pytest.approx(0.05 + t_in, abs=0.01)
    assert r["overall"]["ISE"] == pytest.approx(ev["ISE"], rel=1e-3)
    with pytest.raises(FieldevalError, match="no pressure samples"):
        evaluate_pressure(pr.iloc[:0], v, P20)
    with pytest.raises(FieldevalError, match="lacks columns"):
        evaluate_pressure(pr.rename(columns={"pressure_pa": "p"}), v, P20)
    slow = pr.iloc[::50]                                                       # 20 Hz
    with pytest.raises(FieldevalError, match="sampled at 20.0 Hz"):
        evaluate_pressure(slow, v, P20)


def test_resimulate_recorded_sequence_and_volume():
    v = valves_table([0.0, 1.0, 2.0], [[True] * 5, [True, True, False, False, False], [True] * 5])
    out = {}
    for c in ("cascaded", "df_cascaded"):
        sim = resimulate(v, c, P20, t_end_ns=3 * NS, seed=1)
        assert list(sim.columns[:4]) == ["t_ns", "pressure_pa", "pressure_meas_pa", "pwm"]
        assert [f"flow_lpm_{i}" for i in range(5)] == list(sim.columns[4:])
        assert sim["pressure_pa"].iloc[0] == pytest.approx(P20)
        out[c] = sim
    # closing 3 of 5 valves makes the pressure surge; the feed-forward keeps it smaller
    surge = {c: out[c]["pressure_pa"][(out[c]["t_ns"] > NS) & (out[c]["t_ns"] < 2 * NS)].max() - P20 for c in out}
    assert surge["cascaded"] > 0.1 * P20
    assert 0 < surge["df_cascaded"] < surge["cascaded"]
    # volume: flows integrated; nozzle 0 open all the time at about P_ref for 3 s
    vol = nozzle_volumes_l(out["df_cascaded"])
    k0 = BoomParams().nozzle_k_lpm_per_sqrt_pa[0]
    assert vol[0] == pytest.approx(k0 * math.sqrt(P20) * 3.0 / 60.0, rel=0.05)
    k2 = BoomParams().nozzle_k_lpm_per_sqrt_pa[2]
    assert vol[2] / k2 < 0.75 * vol[0] / k0                          # open 2 of the 3 s
    # hand check of the integration on a constant table
    const = pd.DataFrame({"t_ns": np.arange(0, 61) * NS, "flow_lpm_0": 1.2})
    assert nozzle_volumes_l(const)[0] == pytest.approx(1.2)
    with pytest.raises(FieldevalError, match="4 nozzles but the boom model has 5"):
        resimulate(valves_table([0.0], [[True] * 4]), "cascaded", P20)
    with pytest.raises(FieldevalError, match="unknown controller"):
        resimulate(v, "bang-bang", P20)


def test_sprayed_volume_feels_the_switching_pressure():
    v = valves_table([0.0, 0.5, 1.5, 2.0], [[True] + [False] * 4, [True] * 5, [True] + [False] * 4, [False] * 5])
    r = sprayed_volume_l(v, P20, controller="cascaded", t_end_ns=3 * NS)
    nominal = sum(nozzle_flow_lpm(P20, k) for k in BoomParams().nozzle_k_lpm_per_sqrt_pa[1:]) * 1.0 / 60 \
        + nozzle_flow_lpm(P20, BoomParams().nozzle_k_lpm_per_sqrt_pa[0]) * 2.0 / 60
    assert r["target_l"] == pytest.approx(nominal, rel=0.1)
    assert r["target_l"] != pytest.approx(nominal, rel=1e-3)       # the pressure dips count
    assert 0 < r["saving"] < 1
    assert r["broadcast_l"] == pytest.approx(sum(nozzle_flow_lpm(P20, k) for k in BoomParams().nozzle_k_lpm_per_sqrt_pa)
                                             * 3.0 / 60, rel=0.05)


def test_control_metrics_structure_and_unavailable_parts():
    v = valves_table([0.0, 1.0], [[True] * 5, [True, True, True, False, False]])
    sim = resimulate(v, "cascaded", P20, t_end_ns=2 * NS)
    pr = sim[["t_ns"]].assign(pressure_pa=sim["pressure_meas_pa"])
    m = control_metrics(pr, v, P20)
    assert m["recorded"]["available"] and m["resimulated"]["available"]
    assert set(m["resimulated"]) == {"available", "cascaded", "df_cascaded"}
    assert m["recorded"]["events"][0]["n_open_after"] == 3
    assert np.isfinite(m["recorded"]["snr_db"])
    none = control_metrics(None, None, P20)
    assert none["recorded"] == {"available": False, "reason": "the log has no boom pressure messages"}
    assert none["resimulated"]["available"] is False


# --------------------------------------------------------------------------- paper experiments

def test_table4_reproduced_within_5_percent():
    rows = ex.table4_rows()
    assert [set(r) for r in rows] == [set(ex.TABLE4_COLUMNS)] * 5
    for r, paper in zip(rows, NASIR_TABLE4):
        assert r["open_valves"] == sum(paper["states"])
        assert r["pwm"] == pytest.approx(paper["pwm"], rel=0.05)
        assert r["flow_lpm"] == pytest.approx(paper["flow_lpm"], rel=0.05)
        assert r["pressure_psi"] == pytest.approx(20.0, abs=0.2)


def test_identification_from_the_simulated_table4_log_recovers_the_plant():
    rows = [dict(r, states=paper["states"], pressure_pa=r["pressure_psi"] * PA_PER_PSI)
            for r, paper in zip(ex.table4_rows(), NASIR_TABLE4)]
    ident, rep = identify_steady_state(rows)
    d = BoomParams()
    assert ident.nozzle_k_lpm_per_sqrt_pa == pytest.approx(d.nozzle_k_lpm_per_sqrt_pa, rel=0.01)
    assert rep["nozzle_flow_max_rel_err"] < 0.01
    for n in (1, 3, 5):                       # the identified pump needs the same duty for a flow
        q = n * 0.83
        assert pwm_for_flow(q, P20, ident) == pytest.approx(pwm_for_flow(q, P20, d), rel=0.02)


def test_tables_6_7_have_the_papers_shape():
    t6 = {r["controller"]: r for r in ex.table6_rows()}
    t7 = {r["controller"]: r for r in ex.table7_rows()}
    assert set(t6) == set(t7) == {"cascaded", "df_cascaded"}
    assert all(set(r) == set(ex.TABLE6_COLUMNS) for r in t6.values())
    assert all(set(r) == set(ex.TABLE7_COLUMNS) for r in t7.values())
    c, d = t6["cascaded"], t6["df_cascaded"]
    assert d["ISE"] < c["ISE"] and d["IAE"] < c["IAE"]
    assert t7["df_cascaded"]["settling_time_s"] < t7["cascaded"]["settling_time_s"]
    assert t7["df_cascaded"]["overshoot_pct"] <= t7["cascaded"]["overshoot_pct"]
    assert t7["df_cascaded"]["rise_time_s"] < t7["cascaded"]["rise_time_s"]
    assert t7["cascaded"]["ISE"] == c["ISE"]
    # the filtered-pressure SNR of the simulated sensor is of the paper's order (11.4 dB)
    snr = ex._fig12_eval("cascaded", 2)["snr_db"]
    assert 5.0 < snr < 20.0


def test_fig12_plot_and_table_files(tmp_path):
    pytest.importorskip("fieldeval.report.tables")
    paths = write_hydraulics_tables(tmp_path)
    names = sorted(p.name for p in paths)
    assert names == sorted([f"table{n}.{e}" for n in (4, 6, 7) for e in ("md", "tex", "csv")]
                           + ["fig12_pressure.png", "tables.json"])
    png = (tmp_path / "fig12_pressure.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    plot_fig12(tmp_path / "again.png")
    assert (tmp_path / "again.png").read_bytes() == png
    import json
    j = json.loads((tmp_path / "tables.json").read_text())
    assert set(j) == {"table4", "table6", "table7"}
    assert [r["controller"] for r in j["table7"]] == ["cascaded", "df_cascaded"]
