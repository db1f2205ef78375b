"""Control performance indices and the pressure filter (Nasir et al. 2023, Tables 6-7, Fig 13).

- ``error_indices``: ISE = int e^2 dt, IAE = int |e| dt, ITSE = int t e^2 dt, ITAE = int t |e| dt
  (trapezoidal rule; t counted from the first sample). The paper's ITAE column is labelled "IATE".
- ``step_metrics``: rise time (first crossings of 10 % and 90 % of the step), settling time
  (after which the response stays within 2 % of the step size around the final value),
  % overshoot, with the conventions of python-control's ``step_info`` but crossing times
  interpolated between samples and a non-zero initial value allowed.
- ``lowpass``: Butterworth low-pass (zero-phase by default) of the measured pressure;
  ``snr_db``: 10 log10 of the filtered signal's power over the residual's power.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from ..errors import FieldevalError


def _trapz(y: np.ndarray, t: np.ndarray) -> float:
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t))) if y.size > 1 else 0.0


def error_indices(t_s, e) -> dict:
    """ISE, IAE, ITSE, ITAE of the error ``e`` sampled at ``t_s`` (t measured from t_s[0])."""
    t = np.asarray(t_s, float)
    e = np.asarray(e, float)
    if t.shape != e.shape or t.ndim != 1:
        raise FieldevalError(f"indices: t and e must be 1-D of equal length, got {t.shape} and {e.shape}")
    if t.size and np.any(np.diff(t) < 0):
        raise FieldevalError("indices: times must be non-decreasing")
    tr = t - t[0] if t.size else t
    e2, ea = e * e, np.abs(e)
    return {"ISE": _trapz(e2, t), "IAE": _trapz(ea, t), "ITSE": _trapz(tr * e2, t), "ITAE": _trapz(tr * ea, t)}


def _first_crossing(t, y, level, sign) -> float:
    """Interpolated time of the first sample with sign*(y - level) >= 0 (NaN if none)."""
    hit = np.flatnonzero(sign * (y - level) >= 0)
    if hit.size == 0:
        return math.nan
    j = int(hit[0])
    if j == 0:
        return float(t[0])
    y0, y1 = y[j - 1], y[j]
    return float(t[j - 1] + (level - y0) / (y1 - y0) * (t[j] - t[j - 1])) if y1 != y0 else float(t[j])


def settle_time(t_s, dev, band: float, hold_s: float | None = None) -> float:
    """When |dev| enters the band for good, from t_s[0], interpolated between samples.

    hold_s None: after the last sample outside the band (python-control's definition; NaN if
    the last sample is outside). hold_s given: the first entry after which |dev| stays inside
    for hold_s (or to the end of the record if that is shorter), so that a later noise spike
    does not count; NaN if there is none.
    """
    t = np.asarray(t_s, float)
    a = np.abs(np.asarray(dev, float)) - band              # >= 0: outside
    outside = a >= 0
    if not outside.any():
        return 0.0
    if hold_s is None:
        if outside[-1]:
            return math.nan
        starts = [int(np.flatnonzero(outside)[-1]) + 1]
    else:
        starts = (np.flatnonzero(outside[:-1] & ~outside[1:]) + 1).tolist()
        if not outside[0]:
            starts.insert(0, 0)
    for j in starts:
        if hold_s is not None:
            k = int(np.searchsorted(t, t[j] + hold_s, side="right"))
            if outside[j:k].any():
                continue
        if j == 0:
            return 0.0
        d0, d1 = a[j - 1], a[j]
        tj = t[j - 1] + d0 / (d0 - d1) * (t[j] - t[j - 1]) if d0 != d1 else t[j]
        return float(tj - t[0])
    return math.nan


def step_metrics(t_s, y, y_final: float | None = None, y_initial: float | None = None,
                 rise_limits: tuple[float, float] = (0.1, 0.9), settling_band: float = 0.02,
                 hold_s: float | None = None) -> dict:
    """Rise time, settling time, % overshoot (and peak) of a step response.

    y_final defaults to the last sample, y_initial to the first. Times are from t_s[0] (the
    step instant). Settling: when |y - y_final| < band * |y_final - y_initial| for good
    (``settle_time``; hold_s None = python-control's definition). Overshoot in % of the
    step size, 0 when the response never passes y_final.
    """
    t = np.asarray(t_s, float)
    y = np.asarray(y, float)
    if t.shape != y.shape or t.size < 2:
        raise FieldevalError(f"step metrics: need >= 2 samples of t and y of equal length, got {t.shape}, {y.shape}")
    yi = float(y[0]) if y_initial is None else float(y_initial)
    yf = float(y[-1]) if y_final is None else float(y_final)
    dy = yf - yi
    nan = math.nan
    if dy == 0 or not math.isfinite(dy):
        return {"rise_time_s": nan, "settling_time_s": nan, "overshoot_pct": nan, "peak": nan, "peak_time_s": nan}
    sgn = 1.0 if dy > 0 else -1.0
    t_lo = _first_crossing(t, y, yi + rise_limits[0] * dy, sgn)
    t_hi = _first_crossing(t, y, yi + rise_limits[1] * dy, sgn)
    t_set = settle_time(t, y - yf, settling_band * abs(dy), hold_s)
    k = int(np.argmax(sgn * y))
    peak = float(y[k])
    over = max(0.0, sgn * (peak - yf)) / abs(dy) * 100.0
    return {"rise_time_s": t_hi - t_lo, "settling_time_s": t_set, "overshoot_pct": over,
            "peak": peak, "peak_time_s": float(t[k] - t[0])}


@lru_cache(maxsize=64)
def _butter_sos(order: int, cutoff_hz: float, fs_hz: float) -> np.ndarray:
    from scipy.signal import butter

    return butter(order, cutoff_hz, btype="low", fs=fs_hz, output="sos")


def lowpass(x, fs_hz: float, cutoff_hz: float, order: int = 2, zero_phase: bool = True,
            padtype: str = "odd") -> np.ndarray:
    """Butterworth low-pass of ``x`` sampled at ``fs_hz``; zero-phase (forward-backward) by default.

    padtype (zero-phase): how the record is extended at its ends, ``odd`` (keeps slopes,
    scipy's default) or ``even`` (mirror: does not amplify the noise of the end samples,
    better where the signal is flat at the ends), over about three filter time constants.
    """
    from scipy.signal import sosfilt, sosfilt_zi, sosfiltfilt

    x = np.asarray(x, float)
    if not (0 < cutoff_hz < fs_hz / 2):
        raise FieldevalError(f"low-pass: cutoff {cutoff_hz} Hz must lie in (0, {fs_hz / 2:g}) Hz "
                             f"(half the {fs_hz:g} Hz sample rate)")
    sos = _butter_sos(int(order), float(cutoff_hz), float(fs_hz))
    if x.size == 0:
        return x.copy()
    if zero_phase:
        if padtype not in ("odd", "even"):
            raise FieldevalError(f"low-pass: padtype must be 'odd' or 'even', got {padtype!r}")
        padlen = min(max(3 * (2 * len(sos) + 1), int(3 * fs_hz / (2 * math.pi * cutoff_hz))), x.size - 1)
        return sosfiltfilt(sos, x, padlen=padlen, padtype=padtype)
    zi = sosfilt_zi(sos) * x[0]
    return sosfilt(sos, x, zi=zi)[0]


#: ``butter(order, cutoff, fs=rate, output="sos")`` and its ``sosfilt_zi`` (float.hex, flat) for
#: the evaluation filter (``replay.EVAL_CUTOFF_HZ``, ``EVAL_ORDER``) at common pressure rates and
#: at the 1 kHz re-simulation grid, so that a replay need not import scipy.signal (about a third
#: of a second); tests/test_hydraulics_kernels.py checks them against scipy bit for bit.
_KNOWN_SOS = {
    (1, 10.0, 50.0): (("0x1.aee83c1138c1bp-2", "0x1.aee83c1138c1bp-2", "0x0.0p+0", "0x1.0000000000000p+0",
                       "-0x1.445f0fbb1cf91p-3", "0x0.0p+0"), ("0x1.288be1f7639f1p-1", "0x0.0p+0")),
    (1, 10.0, 100.0): (("0x1.f63ef5e7c4547p-3", "0x1.f63ef5e7c4547p-3", "0x0.0p+0", "0x1.0000000000000p+0",
                        "-0x1.04e0850c1dd5cp-1", "0x0.0p+0"), ("0x1.827042860eeaep-1", "0x0.0p+0")),
    (1, 10.0, 200.0): (("0x1.18053c4c4157ap-3", "0x1.18053c4c4157ap-3", "0x0.0p+0", "0x1.0000000000000p+0",
                        "-0x1.73fd61d9df544p-1", "0x0.0p+0"), ("0x1.b9feb0ecefaa5p-1", "0x0.0p+0")),
    (1, 10.0, 250.0): (("0x1.cb688a5eeac8fp-4", "0x1.cb688a5eeac8fp-4", "0x0.0p+0", "0x1.0000000000000p+0",
                        "-0x1.8d25dd68454dcp-1", "0x0.0p+0"), ("0x1.c692eeb422a6dp-1", "0x0.0p+0")),
    (1, 10.0, 500.0): (("0x1.e4e3e72412a05p-5", "0x1.e4e3e72412a05p-5", "0x0.0p+0", "0x1.0000000000000p+0",
                        "-0x1.c363831b7dabep-1", "0x0.0p+0"), ("0x1.e1b1c18dbed54p-1", "0x0.0p+0")),
    (1, 10.0, 1000.0): (("0x1.f3333013a6628p-6", "0x1.f3333013a6628p-6", "0x0.0p+0", "0x1.0000000000000p+0",
                         "-0x1.e0ccccfec599dp-1", "0x0.0p+0"), ("0x1.f066667f62cc7p-1", "0x0.0p+0")),
}


def sos_and_zi(order: int, cutoff_hz: float, fs_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Butterworth low-pass second-order sections (n, 6) and ``sosfilt_zi`` (n, 2), from
    :data:`_KNOWN_SOS` where listed, else from scipy.signal."""
    known = _KNOWN_SOS.get((int(order), float(cutoff_hz), float(fs_hz)))
    if known is not None:
        sos = np.array([float.fromhex(v) for v in known[0]]).reshape(-1, 6)
        return sos, np.array([float.fromhex(v) for v in known[1]]).reshape(-1, 2)
    from scipy.signal import sosfilt_zi

    sos = _butter_sos(int(order), float(cutoff_hz), float(fs_hz))
    return sos, sosfilt_zi(sos)


def _first_order_scan(u: np.ndarray, c: float, start: np.ndarray) -> np.ndarray:
    """``y[i] = c y[i-1] + u[i]``, restarted (``y[i] = u[i]``) where ``start`` is true (and at 0),
    as a Hillis-Steele scan: log2(n) numpy passes instead of n Python steps. Summation order
    differs from the sequential loop, so the result agrees with it to a few ulp, not bit for bit."""
    y = u.copy()
    a = np.where(start, 0.0, c)
    a[0] = 0.0
    s = 1
    while s < y.size and a[s:].any():
        y[s:] += a[s:] * y[:-s]
        a[s:] = a[s:] * a[:-s]
        s *= 2
    return y


def _filtfilt_first_order(sos: np.ndarray, zi: np.ndarray, x: np.ndarray, starts: np.ndarray, ends: np.ndarray,
                          edges: np.ndarray) -> np.ndarray:
    """``kernels.filtfilt_segments`` for one first-order section (b2 = a2 = 0), vectorized over
    all segments at once: the even extensions laid end to end, the forward pass as one scan,
    the backward pass as one scan of the reversed buffer (its segments reversed, in reverse
    order). Agrees with scipy's ``sosfiltfilt`` to ~1e-15 relative (summation order)."""
    b0, b1, a1, z0 = float(sos[0, 0]), float(sos[0, 1]), float(sos[0, 4]), float(zi[0, 0])
    out = x.copy()                                       # segments under 8 samples: unfiltered
    long_ = (ends - starts) >= 8
    st, m, e = starts[long_], (ends - starts)[long_], edges[long_]
    if st.size == 0:
        return out
    n_ext = m + 2 * e
    first = np.cumsum(n_ext) - n_ext                     # where each extension starts in the buffer
    seg = np.repeat(np.arange(st.size), n_ext)
    i = np.arange(seg.size) - first[seg]                 # index inside the extension
    ee, mm, aa = e[seg], m[seg], st[seg]
    src = np.where(i < ee, aa + ee - i, np.where(i < ee + mm, aa + i - ee, aa + mm - 2 - (i - ee - mm)))
    head = np.zeros(seg.size, bool)
    head[first] = True

    def one_pass(v: np.ndarray, is_start: np.ndarray) -> np.ndarray:
        u = np.empty_like(v)
        u[0] = (b0 + z0) * v[0]
        u[1:] = b0 * v[1:] + b1 * v[:-1]
        u[is_start] = b0 * v[is_start] + z0 * v[is_start]
        return _first_order_scan(u, -a1, is_start)

    fwd = one_pass(x[src], head)
    tail = np.zeros(seg.size, bool)
    tail[first + n_ext - 1] = True
    bwd = one_pass(fwd[::-1].copy(), tail[::-1].copy())[::-1]
    keep = (i >= ee) & (i < ee + mm)
    out[aa[keep] + i[keep] - ee[keep]] = bwd[keep]
    return out


def lowpass_segments(x, bounds, fs_hz: float, cutoff_hz: float, order: int = 2, padtype: str = "even") -> np.ndarray:
    """``lowpass`` (zero-phase) of each segment ``x[bounds[k]:bounds[k + 1]]`` separately;
    segments of fewer than 8 samples are copied unfiltered. With even padding: a first-order
    filter (the evaluation filter) in numpy scans over all segments at once
    (``_filtfilt_first_order``, scipy's ``sosfiltfilt`` to ~1e-15 relative), higher orders in
    one pass of ``kernels.filtfilt_segments`` (bit-identical to ``sosfiltfilt``; compiled for
    long records where numba is installed); otherwise scipy per segment."""
    from . import kernels

    x = np.asarray(x, float)
    b = np.asarray(bounds, np.int64)
    if not (0 < cutoff_hz < fs_hz / 2):
        raise FieldevalError(f"low-pass: cutoff {cutoff_hz} Hz must lie in (0, {fs_hz / 2:g}) Hz "
                             f"(half the {fs_hz:g} Hz sample rate)")
    if padtype != "even" or b.size < 2:
        out = np.empty_like(x)
        for a, e in zip(b[:-1].tolist(), b[1:].tolist()):
            seg = x[a:e]
            out[a:e] = lowpass(seg, fs_hz, cutoff_hz, order=order, padtype=padtype) if seg.size >= 8 else seg
        return out
    sos, zi = sos_and_zi(order, cutoff_hz, fs_hz)
    starts, ends = np.ascontiguousarray(b[:-1]), np.ascontiguousarray(b[1:])
    base = max(3 * (2 * len(sos) + 1), int(3 * fs_hz / (2 * math.pi * cutoff_hz)))
    edges = np.maximum(np.minimum(base, ends - starts - 1), 0)
    if sos.shape[0] == 1 and sos[0, 2] == 0.0 and sos[0, 5] == 0.0 and sos[0, 3] == 1.0:
        return _filtfilt_first_order(sos, zi, x, starts, ends, edges)
    n_buf = int(np.max(ends - starts + 2 * edges))
    jit = kernels.jit_for(kernels.filtfilt_segments, x.size)
    if jit is not None:
        out = np.empty_like(x)
        jit(np.ascontiguousarray(sos.ravel()), np.ascontiguousarray(zi.ravel()), x, starts, ends, edges,
            np.empty(n_buf), np.empty(2 * len(sos)), out)
        return out
    res = [0.0] * x.size
    kernels.filtfilt_segments(sos.ravel().tolist(), zi.ravel().tolist(), x.tolist(), starts.tolist(), ends.tolist(),
                              edges.tolist(), [0.0] * n_buf, [0.0] * (2 * len(sos)), res)
    out = np.empty_like(x)
    out[:] = res
    return out


def snr_db(raw, filtered, include_mean: bool = False) -> float:
    """SNR of a filtered measurement: 10 log10(power(filtered) / power(raw - filtered)).

    ``include_mean=False`` (default) uses the filtered signal's variation about its mean as the
    signal (the operating pressure itself carries no information about the response);
    ``include_mean=True`` counts the mean too (MATLAB's ``snr(x, y)`` convention).
    """
    r = np.asarray(raw, float)
    f = np.asarray(filtered, float)
    if r.shape != f.shape or r.size < 2:
        raise FieldevalError(f"SNR: raw and filtered must have equal length >= 2, got {r.shape}, {f.shape}")
    noise = float(np.mean((r - f) ** 2))
    sig = float(np.mean(f ** 2)) if include_mean else float(np.var(f))
    if noise == 0:
        return math.inf
    if sig == 0:
        return -math.inf
    return 10.0 * math.log10(sig / noise)
