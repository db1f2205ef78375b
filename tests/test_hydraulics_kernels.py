"""The hydraulics kernels (fieldeval.hydraulics.kernels): the numba and the pure-Python path
give bit-identical arrays, equal to independent implementations (the controller class step by
step; scipy's sosfiltfilt), on ordinary and edge-case inputs."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy.signal import butter, sosfilt_zi, sosfiltfilt

from fieldeval.hydraulics import kernels
from fieldeval.hydraulics.boom import BoomParams, open_count, valve_opening, with_relief
from fieldeval.hydraulics.control import ANTI_WINDUP, CascadedController, make_controller
from fieldeval.hydraulics.indices import lowpass, lowpass_segments
from fieldeval.hydraulics.simulate import simulate
from fieldeval.units import PA_PER_PSI

P_REF = 20 * PA_PER_PSI
numba = pytest.importorskip("numba")


def same(a, b) -> bool:
    """Bit for bit: dtype, shape and bytes."""
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def valves_at(times_s, states, n_nozzles=5) -> pd.DataFrame:
    st = np.asarray(states, bool).reshape(len(times_s), n_nozzles)
    return pd.DataFrame({"t_ns": (np.asarray(times_s) * 1e9).round().astype(np.int64),
                         **{f"open_{i}": st[:, i] for i in range(n_nozzles)}})


def reference_simulate(a_open, params, dt_s, cfg, n_open, seed):
    """An independent closed-loop run from the rest: the plant steps written out with the
    controller class's own ``step`` (the loop ``simulate`` had before the kernels)."""
    from fieldeval.hydraulics.boom import pump_table
    from fieldeval.units import LPM_PER_M3_S

    n = len(a_open)
    k_eff = (a_open @ np.asarray(params.nozzle_k_lpm_per_sqrt_pa)).tolist()
    rng = np.random.default_rng(seed)
    noise = (rng.normal(0.0, 1.0, n) * params.sensor_noise_pa).tolist()
    phase = float(rng.uniform(0.0, 2 * math.pi))
    ctrl = CascadedController(cfg)
    ctrl.reset(0.0, 0.0, int(n_open[0]))
    ctrl.integral, ctrl.u = 0.0, cfg.pwm_min
    m_ctrl = min(max(1, n), max(1, int(round(1.0 / (cfg.rate_hz * dt_s)))))
    table = pump_table(params).tolist()
    h = dt_s / (params.compliance_m3_per_pa * LPM_PER_M3_S)
    a_p, a_s = 1.0 - math.exp(-dt_s / params.pump_tau_s), 1.0 - math.exp(-dt_s / params.sensor_tau_s)
    a_f = 1.0 - math.exp(-2 * math.pi * cfg.filter_cutoff_hz * dt_s)
    w_r, g_rel = 2 * math.pi * params.ripple_hz_per_lpm * dt_s, h * params.relief_lpm_per_pa
    p = q = y = f = 0.0
    out_p, out_m, u_hold, u_prev, s_u = [], [], [], math.nan, 0.0
    for i in range(n):
        if i % m_ctrl == 0:
            u = ctrl.step(f, int(n_open[i]))
            u_hold.append(u)
            if u != u_prev:
                x = max((u if u < params.pwm_max else params.pwm_max) * (1.0 / 0.05), 0.0)
                j = int(x)
                s_u = table[j] + (x - j) * (table[j + 1] - table[j]) if j < len(table) - 1 else table[-1]
                u_prev = u
        qs = s_u - params.pump_droop_lpm_per_pa * p
        q += a_p * ((qs if qs > 0.0 else 0.0) - q)
        b, cc = h * k_eff[i], p + h * q
        r = 0.5 * (math.sqrt(b * b + 4.0 * cc) - b) if cc > 0.0 else 0.0
        p = r * r
        if p > params.relief_crack_pa:
            p = (p + g_rel * params.relief_crack_pa) / (1.0 + g_rel)
        y += a_s * (p - y)
        phase += w_r * q
        meas = y + noise[i] + params.ripple_pa * math.sin(phase)
        f += a_f * (meas - f)
        out_p.append(p)
        out_m.append(meas)
    return np.asarray(out_p), np.asarray(out_m), np.repeat(np.asarray(u_hold), m_ctrl)[:n]


def run_both(monkeypatch, *args, **kw):
    """``simulate`` on the pure-Python and on the numba path."""
    monkeypatch.setenv(kernels.NO_NUMBA_ENV, "1")
    py = simulate(*args, **kw)
    monkeypatch.delenv(kernels.NO_NUMBA_ENV)
    monkeypatch.setenv(kernels.FORCE_NUMBA_ENV, "1")
    nb = simulate(*args, **kw)
    monkeypatch.delenv(kernels.FORCE_NUMBA_ENV)
    return py, nb


# valve sequences over 3 s at 1 ms: (name, times in s, states), incl. the edge cases
SEQUENCES = [
    ("random", np.arange(0.0, 3.0, 0.25), np.random.default_rng(4).random((12, 5)) < 0.5),
    ("one switch", [0.0, 1.2], [[False] * 5, [True, False, True, False, False]]),
    ("switch at the first sample", [0.0], [[True] * 5]),
    ("switch at the last sample", [0.0, 2.999], [[True] * 5, [False] * 5]),
    ("never open", [0.0], [[False] * 5]),
]


@pytest.mark.parametrize("name,times,states", SEQUENCES, ids=[s[0] for s in SEQUENCES])
def test_closed_loop_paths_bit_identical_and_equal_to_the_controller_class(monkeypatch, name, times, states):
    p = BoomParams()
    t = np.arange(3000, dtype=np.int64) * 1_000_000
    v = valves_at(times, states)
    a, nn = valve_opening(t, v, p), open_count(t, v)
    for ctl in ("cascaded", "df_cascaded"):
        cfg = make_controller(ctl, p, P_REF)
        py, nb = run_both(monkeypatch, a, p, 0.001, controller=cfg, n_open=nn, seed=7)
        for key in py:
            assert same(py[key], nb[key]), (ctl, key)
        ref_p, ref_m, ref_u = reference_simulate(a, p, 0.001, cfg, nn, seed=7)
        assert same(py["pressure_pa"], ref_p) and same(py["pressure_meas_pa"], ref_m) and same(py["pwm"], ref_u)


@pytest.mark.parametrize("anti_windup", ANTI_WINDUP)
def test_every_anti_windup_rate_and_start_bit_identical(monkeypatch, anti_windup):
    p = with_relief(BoomParams(), P_REF, 1.25, 2.0)           # relief valve in the loop too
    t = np.arange(2500, dtype=np.int64) * 1_000_000
    v = valves_at([0.0, 0.5, 1.0, 1.7], [[True] * 5, [False] * 5, [True, True] + [False] * 3, [True] * 5])
    a, nn = valve_opening(t, v, p), open_count(t, v)
    for rate, initial, noise in ((100.0, "rest", True), (1000.0, "steady", True), (37.0, "steady", False)):
        cfg = make_controller("df_cascaded", p, P_REF, rate_hz=rate, anti_windup=anti_windup)
        py, nb = run_both(monkeypatch, a, p, 0.001, controller=cfg, n_open=nn, initial=initial, noise=noise)
        assert all(same(py[k], nb[k]) for k in py), (rate, initial)


def test_open_loop_bit_identical_with_saturating_and_negative_duty(monkeypatch):
    p = BoomParams()
    n = 2000
    a = np.full((n, 5), 0.7)
    pwm = np.concatenate([np.linspace(-20.0, 300.0, n // 2), np.full(n // 2, 120.0)])
    for initial in ("rest", "steady"):
        py, nb = run_both(monkeypatch, a, p, 0.0005, pwm=pwm, initial=initial, seed=1)
        assert all(same(py[k], nb[k]) for k in py)
        assert py["pwm"].max() == p.pwm_max and py["pwm"].min() == 0.0


@pytest.mark.parametrize("n", [0, 1, 2])
def test_zero_and_one_step_runs(monkeypatch, n):
    p = BoomParams()
    cfg = make_controller("cascaded", p, P_REF)
    a = np.ones((n, 5))
    for kw in (dict(controller=cfg, n_open=np.full(n, 5)), dict(pwm=np.full(n, 200.0))):
        py, nb = run_both(monkeypatch, a, p, 0.001, **kw)
        assert all(same(py[k], nb[k]) for k in py)
        assert py["pressure_pa"].shape == (n,) and py["pwm"].shape == (n,)


def test_kernel_on_lists_and_arrays_directly():
    """The kernel itself: Python over lists vs compiled over arrays, incl. zero length."""
    rng = np.random.default_rng(2)
    table = np.linspace(0.0, 5.0, 5101)
    for n, m_ctrl, closed in ((0, 1, True), (1, 10, True), (997, 10, True), (500, 1, False)):
        k_eff, noise, pwm = rng.random(n) * 0.01, rng.normal(size=n) * 2000, rng.random(n) * 260
        nn = rng.integers(-1, 7, n)
        ff = np.array([0.0, 90.0, 120.0, 150.0, 180.0, 210.0])
        consts = (6.2e-6, 0.016, 0.22, 0.12, 1.6e3, 0.5, 2e5, 0.01, 255.0, 3000.0, m_ctrl, 20.0)
        gains = (1e-3, 2e-5, 100.0, 1e-5, 0.1, 0.0, 255.0, 1.38e5, 2, 2700.0, 3.0, 1.3e5, True)
        n_hold = -(-n // m_ctrl)
        arrays = [np.empty(n), np.empty(n), np.empty(n_hold)]
        lists = [[0.0] * n, [0.0] * n, [0.0] * n_hold]
        k1 = kernels.compiled(kernels.boom_loop)(table, *consts, k_eff, noise, 1e5, 2.0, 0.3, closed, pwm, nn,
                                                 ff, *gains, *arrays)
        k2 = kernels.boom_loop(table.tolist(), *consts, k_eff.tolist(), noise.tolist(), 1e5, 2.0, 0.3, closed,
                               pwm.tolist(), nn.tolist(), ff.tolist(), *gains, *lists)
        assert k1 == k2 == n_hold
        assert all(same(x, np.asarray(y, float)) for x, y in zip(arrays, lists))


def scipy_segments(x, bounds, fs, fc, order):
    out = np.empty_like(x)
    for a, b in zip(bounds[:-1], bounds[1:]):
        seg = x[a:b]
        out[a:b] = lowpass(seg, fs, fc, order=order, padtype="even") if seg.size >= 8 else seg
    return out


@pytest.mark.parametrize("order,fs,fc", [(1, 100.0, 10.0), (1, 1000.0, 10.0), (2, 250.0, 7.3), (4, 50.0, 20.0)])
def test_segment_filter_bit_identical_to_scipy(monkeypatch, order, fs, fc):
    rng = np.random.default_rng(order)
    x = np.cumsum(rng.normal(size=3000)) * 500 + 2e5
    cuts = sorted(set(rng.choice(np.arange(1, 3000), 30).tolist()) | {5, 6, 13, 2990, 2999})
    for bounds in ([0, 3000], [0] + cuts + [3000], [0, 1, 3000], [0, 2999, 3000]):
        ref = scipy_segments(x, bounds, fs, fc, order)
        monkeypatch.setenv(kernels.FORCE_NUMBA_ENV, "1")
        nb = lowpass_segments(x, bounds, fs, fc, order=order)
        monkeypatch.delenv(kernels.FORCE_NUMBA_ENV)
        monkeypatch.setenv(kernels.NO_NUMBA_ENV, "1")
        py = lowpass_segments(x, bounds, fs, fc, order=order)
        monkeypatch.delenv(kernels.NO_NUMBA_ENV)
        if order == 1:
            # first order: numpy scans (indices._filtfilt_first_order) sum in another order than
            # scipy's loop: measured <= 2.3e-15 relative on 1 kHz and 100 Hz records; 1e-13 allows
            # for longer records (the scan's rounding grows with log2 of the length)
            assert same(nb, py) and np.allclose(py, ref, rtol=1e-13, atol=0.0)
        else:
            assert same(nb, ref) and same(py, ref)
        # and the kernel's own Python path (lists), against scipy's sosfiltfilt directly
        sos = butter(order, fc, fs=fs, output="sos")
        b = np.asarray(bounds)
        base = max(3 * (2 * len(sos) + 1), int(3 * fs / (2 * math.pi * fc)))
        edges = np.minimum(base, np.diff(b) - 1)
        out = [0.0] * x.size
        kernels.filtfilt_segments(sos.ravel().tolist(), sosfilt_zi(sos).ravel().tolist(), x.tolist(), b[:-1].tolist(),
                                  b[1:].tolist(), edges.tolist(), [0.0] * (x.size + 2 * base), [0.0] * 2 * len(sos),
                                  out)
        assert same(np.asarray(out), ref)
        a0, a1 = bounds[-2], bounds[-1]
        if a1 - a0 >= 8:
            direct = sosfiltfilt(sos, x[a0:a1], padtype="even", padlen=int(edges[-1]))
            assert same(np.asarray(out)[a0:a1], direct)


def test_known_filters_equal_scipy():
    from fieldeval.hydraulics.indices import _KNOWN_SOS, sos_and_zi

    for order, fc, fs in _KNOWN_SOS:
        sos, zi = sos_and_zi(order, fc, fs)
        ref = butter(order, fc, btype="low", fs=fs, output="sos")
        assert same(sos, ref) and same(zi, sosfilt_zi(ref)), (order, fc, fs)


def test_backend_choice(monkeypatch):
    monkeypatch.setenv(kernels.NO_NUMBA_ENV, "1")
    assert not kernels.use_numba() and kernels.jit_for(kernels.boom_loop, 10 ** 9) is None
    monkeypatch.setenv(kernels.NO_NUMBA_ENV, "0")
    monkeypatch.delenv(kernels.FORCE_NUMBA_ENV, raising=False)
    monkeypatch.setattr(kernels, "_compiled", {})               # a fresh process
    assert kernels.use_numba()
    assert kernels.jit_for(kernels.boom_loop, kernels.NUMBA_MIN_WORK - 1) is None   # Python: cheaper
    assert kernels.jit_for(kernels.boom_loop, kernels.NUMBA_MIN_WORK) is not None
    assert kernels.jit_for(kernels.boom_loop, 1) is not None    # loaded: used for any size
    monkeypatch.setenv(kernels.FORCE_NUMBA_ENV, "1")
    assert kernels.jit_for(kernels.filtfilt_segments, 1) is not None


def test_no_writable_cache_location_compiles_in_memory(monkeypatch):
    """A read-only install without a writable user cache: numba cannot cache, the kernel still
    compiles (per process) and gives the same result."""
    import numba.core.caching as caching

    monkeypatch.setattr(caching.CacheImpl, "_locator_classes", [])
    monkeypatch.setattr(kernels, "_compiled", {})
    jit = kernels.compiled(kernels.filtfilt_segments)
    assert jit._cache.__class__.__name__ == "NullCache"
    sos = butter(1, 10.0, fs=1000.0, output="sos")
    x = np.random.default_rng(5).normal(size=400)
    out = np.empty_like(x)
    jit(sos.ravel(), sosfilt_zi(sos).ravel(), x, np.array([0]), np.array([400]), np.array([47]), np.empty(494),
        np.empty(2), out)
    assert same(out, sosfiltfilt(sos, x, padtype="even", padlen=47))


def test_pchip_bit_identical_to_scipy():
    """The pump curve's monotone cubic without scipy.interpolate: scipy's values bit for bit,
    on the Table 4 curve, scaled rig curves and random (also non-monotone) knots."""
    from scipy.interpolate import PchipInterpolator

    from fieldeval.hydraulics.boom import params_for_rig, pchip, pump_table

    rng = np.random.default_rng(3)
    d = BoomParams()
    curves = [(d.pump_curve_pwm, d.pump_curve_lpm),
              (d.pump_curve_pwm, params_for_rig(3, 0.8, 3e5).pump_curve_lpm), ((0.0, 255.0), (0.0, 5.0))]
    for k in range(60):
        n = int(rng.integers(3, 9))
        x = np.sort(rng.choice(np.arange(0.0, 260.0, 0.5), n, replace=False))
        y = rng.normal(size=n) if k % 3 == 0 else np.cumsum(rng.random(n) * (rng.random(n) < 0.7))
        curves.append((tuple(x), tuple(y)))
    for x, y in curves:
        x, y = np.asarray(x, float), np.asarray(y, float)
        u = np.concatenate([np.clip(np.arange(0.0, 255.025, 0.05), x[0], x[-1]), x])
        assert same(pchip(x, y, u), PchipInterpolator(x, y, extrapolate=False)(u))
    table = pump_table(d)
    u = np.arange(len(table)) * 0.05
    ref = PchipInterpolator(np.asarray(d.pump_curve_pwm), np.asarray(d.pump_curve_lpm), extrapolate=False)(
        np.clip(u, d.pump_curve_pwm[0], d.pump_curve_pwm[-1]))
    inside = (u > d.pump_curve_pwm[0]) & (u <= d.pump_curve_pwm[-1])
    assert same(table[inside], ref[inside])


def test_brentq_bit_identical_to_scipy_and_ultimate_gain_unchanged():
    from scipy.optimize import brentq as scipy_brentq

    from fieldeval.errors import FieldevalError
    from fieldeval.hydraulics.control import brentq, linearized_loop, ultimate_gain

    rng = np.random.default_rng(8)
    for _ in range(200):
        a, b, r = rng.normal(size=3)
        fns = [lambda x, a=a, b=b, r=r: (x - r) * (1 + a * a) + b * (x - r) ** 3,
               lambda x, a=a, r=r: math.atan(x - r) + 0.1 * a * math.sin(5 * x),
               lambda x, r=r: math.exp(x) - math.exp(r)]
        for f in fns:
            lo, hi = r - 3 - rng.random(), r + 2 + rng.random()
            for xtol in (2e-12, 1e-10, 1e-3):
                try:
                    ref = scipy_brentq(f, lo, hi, xtol=xtol)
                except ValueError:
                    continue
                assert brentq(f, lo, hi, xtol=xtol) == ref
    with pytest.raises(FieldevalError, match="different signs"):
        brentq(lambda x: x * x + 1.0, -1.0, 1.0)
    # the Ziegler-Nichols ultimate point, as it was computed with scipy's brentq
    p = BoomParams()
    ku, tu = ultimate_gain(p, P_REF)
    G, _ = linearized_loop(p, P_REF)
    w = np.logspace(-1, np.log10(math.pi * 100.0), 4000)
    ph = np.unwrap(np.angle(G(w)))
    i = int(np.flatnonzero((ph[:-1] > -math.pi) & (ph[1:] <= -math.pi))[0])
    w180 = scipy_brentq(lambda x: float(np.unwrap(np.angle(G(np.array([w[i], x, w[i + 1]]))))[1] + math.pi),
                        w[i], w[i + 1], xtol=1e-10)
    assert (ku, tu) == (float(1.0 / abs(G(w180))), float(2 * math.pi / w180))
