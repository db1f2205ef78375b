"""Compiled step loops of the hydraulics: numba where it is installed, plain Python otherwise.

Each kernel is written once, as a plain Python function over indexable sequences and floats;
``numba.njit`` compiles that same source, so both paths perform the same IEEE-754 double
operations in the same order and give bit-identical results (no ``fastmath``: no
re-association, no fused multiply-add; ``math.sqrt`` is correctly rounded and ``math.sin``
is the C library's in both). The Python path runs the kernel over lists (fast element access
in CPython), the compiled path over numpy arrays.

Backend (:func:`jit_for`): numba for calls of at least :data:`NUMBA_MIN_WORK` steps (its
import costs time and memory that only long logs win back), unless the environment sets
``FIELDEVAL_NO_NUMBA=1`` or numba cannot be imported; ``FIELDEVAL_NUMBA=1`` uses it for any
size. Either way the results are the same. Compiled code is cached on disk (numba's
``cache=True``: next to this file in ``__pycache__``, or in the user's cache directory when the
package is read-only), so only the first process on a machine pays the compile time; where no
cache location is writable the kernels compile in memory in every process instead. The cache is keyed by this file's
modification time and numba's version, and holds the same machine code as an in-memory compile,
so it changes no result. numba is imported on the first kernel call, not with this module
(``fieldeval --help`` does not pay for it).
"""

from __future__ import annotations

import os
from math import nan, sin, sqrt

#: Environment variable that selects the pure-Python kernels (any value but "" and "0").
NO_NUMBA_ENV = "FIELDEVAL_NO_NUMBA"
#: Environment variable that selects numba whatever the size of the work (tests, benchmarks).
FORCE_NUMBA_ENV = "FIELDEVAL_NUMBA"
#: Smallest work (loop steps, samples) of one call for which a fresh process turns to numba.
#: numba's fixed costs: importing it (LLVM) takes ~0.4 s and ~100 MiB of resident memory, loading
#: a cached kernel ~0.05 s (compiling one ~1.5 s); the Python loops need ~1.3 us a boom step and
#: ~0.4 us a filtered sample. So numba pays for itself only on logs of a quarter of an hour and
#: more (10^6 steps at 1 kHz), where it saves seconds; below, Python keeps the memory of a
#: replay flat in log length and saves the start-up.
NUMBA_MIN_WORK = 1_000_000

_compiled: dict = {}
_modules: dict = {}


def boom_loop(table, beta, a_p, a_s, a_f, h, w_r, p_crack, g_rel, u_max, ripple_a, m_ctrl, inv_step,
              k_eff, noise, p, q, phase, closed, pwm, nn, ff,
              kp, kd, inv_ts, ki_ts, bc, lo, hi, pref, aw, e_lim, integral, p_prev, has_prev,
              out_p, out_m, u_hold):
    """The boom step loop of ``simulate`` (see its module doc), writing ``out_p``/``out_m`` (one
    per step) and ``u_hold`` (the pump duty per control period); returns the number of control
    periods. Closed loop (``closed``): every ``m_ctrl`` steps the duty is Nasir Eq 10 (+ Eq 11 with
    a non-empty feed-forward table ``ff``) of the filtered pressure, the operations of
    ``CascadedController.step`` in its order; open loop: ``pwm[i]``."""
    last = len(table) - 1
    n_ff = len(ff)
    y = p
    f = p
    s_u = 0.0
    u_prev = nan
    cnt = 0
    k = 0
    for i in range(len(k_eff)):
        if cnt == 0:
            cnt = m_ctrl
            if closed:
                e = pref - f                               # Eq 10: error, rate, PID with FF
                dp = f - p_prev if has_prev else 0.0
                p_prev = f
                has_prev = True
                ffv = 0.0
                if n_ff > 0:
                    j_ff = nn[i]
                    if j_ff < 0:
                        j_ff = 0
                    if j_ff > n_ff - 1:
                        j_ff = n_ff - 1
                    ffv = ff[j_ff]
                v = ffv + kp * e - kd * dp * inv_ts + integral
                u = hi if v > hi else (lo if v < lo else v)
                di = ki_ts * (e if e_lim < 0.0 else (e_lim if e > e_lim else (-e_lim if e < -e_lim else e)))
                if aw == 0:                                # clamp: conditional integration
                    if not ((v > hi and di > 0.0) or (v < lo and di < 0.0)):
                        integral += di
                elif aw == 1:                              # freeze while saturated
                    if v == u:
                        integral += di
                elif aw == 2:                              # back-calculation
                    integral += di + (u - v) * bc
                else:
                    integral += di
            else:
                u = pwm[i]
            u_hold[k] = u
            k += 1
            if u != u_prev:                                # free-delivery flow S(u) from the table
                x = (u if u < u_max else u_max) * inv_step
                if x < 0.0:
                    x = 0.0
                j = int(x)
                s_u = table[j] + (x - j) * (table[j + 1] - table[j]) if j < last else table[last]
                u_prev = u
        cnt -= 1
        # pump lag (exact for a held input), boom by backward Euler in sqrt(P):
        # p' = p + h (q - K sqrt(p')) -> sqrt(p') is the root of r^2 + h K r - (p + h q)
        qs = s_u - beta * p
        q += a_p * ((qs if qs > 0.0 else 0.0) - q)
        b = h * k_eff[i]
        cc = p + h * q
        if cc > 0.0:
            r = 0.5 * (sqrt(b * b + 4.0 * cc) - b)
            p = r * r
        else:
            p = 0.0
        if p > p_crack:                                    # relief valve above its crack pressure
            p = (p + g_rel * p_crack) / (1.0 + g_rel)
        y += a_s * (p - y)                                 # sensor lag, noise, pump pulsation
        phase += w_r * q
        meas = y + noise[i] + ripple_a * sin(phase)
        f += a_f * (meas - f)                              # the controller's low-pass filter
        out_p[i] = p
        out_m[i] = meas
    return k


def boom_loop_python(table, consts: tuple, k_eff, noise, p: float, q: float, phase: float, closed: bool,
                     pwm, nn, ff, gains: tuple, n_hold: int) -> tuple[list, list, list]:
    """:func:`boom_loop` by Python over lists made from these arrays (CPython's fast path for
    element access): the true and the measured pressure per step and the duty per control
    period, as lists. A module-level function of a module that imports no more than math, so
    that ``fieldeval run -j N`` can run it in its helper process (:mod:`fieldeval.helper_process`)."""
    n = len(k_eff)
    out = ([0.0] * n, [0.0] * n, [0.0] * n_hold)
    boom_loop(table.tolist(), *consts, k_eff.tolist(), noise.tolist(), p, q, phase, closed,
              pwm.tolist(), nn.tolist(), ff.tolist(), *gains, *out)
    return out


def filtfilt_segments(sos, zi, x, starts, ends, edges, buf, z, out):
    """Zero-phase filtering of each segment ``x[starts[k]:ends[k]]`` into ``out``: exactly
    ``scipy.signal.sosfiltfilt(sos, seg, padtype="even", padlen=edges[k])`` (forward and backward
    pass of the transposed direct form II of scipy's ``_sosfilt``, its operations in its order),
    segments of fewer than 8 samples copied unfiltered. ``sos`` (6 per section) and ``zi`` (2 per
    section, ``sosfilt_zi``) flat; ``buf`` scratch of at least the longest segment + 2 edges, ``z``
    of 2 per section."""
    n_sec = len(sos) // 6
    for k in range(len(starts)):
        a = starts[k]
        m = ends[k] - a
        if m < 8:
            for i in range(m):
                out[a + i] = x[a + i]
            continue
        e = edges[k]
        n_ext = m + 2 * e
        for i in range(n_ext):                             # even (mirror) extension
            if i < e:
                buf[i] = x[a + e - i]
            elif i < e + m:
                buf[i] = x[a + i - e]
            else:
                buf[i] = x[a + m - 2 - (i - e - m)]
        x0 = buf[0]
        for s in range(2 * n_sec):
            z[s] = zi[s] * x0
        for i in range(n_ext):                             # forward pass
            x_cur = buf[i]
            for s in range(n_sec):
                x_new = sos[6 * s] * x_cur + z[2 * s]
                z[2 * s] = sos[6 * s + 1] * x_cur - sos[6 * s + 4] * x_new + z[2 * s + 1]
                z[2 * s + 1] = sos[6 * s + 2] * x_cur - sos[6 * s + 5] * x_new
                x_cur = x_new
            buf[i] = x_cur
        y0 = buf[n_ext - 1]
        for s in range(2 * n_sec):
            z[s] = zi[s] * y0
        for i in range(n_ext - 1, -1, -1):                 # backward pass, in place
            x_cur = buf[i]
            for s in range(n_sec):
                x_new = sos[6 * s] * x_cur + z[2 * s]
                z[2 * s] = sos[6 * s + 1] * x_cur - sos[6 * s + 4] * x_new + z[2 * s + 1]
                z[2 * s + 1] = sos[6 * s + 2] * x_cur - sos[6 * s + 5] * x_new
                x_cur = x_new
            buf[i] = x_cur
        for i in range(m):
            out[a + i] = buf[e + i]
    return len(starts)


def use_numba() -> bool:
    """Whether the compiled kernels may run: numba importable and ``FIELDEVAL_NO_NUMBA`` unset/"0"."""
    if os.environ.get(NO_NUMBA_ENV, "") not in ("", "0"):
        return False
    return _numba() is not None


def jit_for(fn, work: int):
    """The compiled ``fn`` if the numba backend should do ``work`` elements (steps, samples), else
    None (run ``fn`` itself, or the caller's equivalent). Both give the same results, so this is
    a choice of speed alone: importing numba and loading (or compiling) a kernel costs a fixed
    fraction of a second and ~100 MiB per process, more than Python spends on fewer than
    :data:`NUMBA_MIN_WORK` elements; a kernel already loaded in this process is always used.
    ``FIELDEVAL_NUMBA=1`` uses numba for any size, ``FIELDEVAL_NO_NUMBA=1`` never."""
    if fn.__name__ in _compiled:
        return _compiled[fn.__name__] if use_numba() else None
    force = os.environ.get(FORCE_NUMBA_ENV, "") not in ("", "0")
    if not (force or work >= NUMBA_MIN_WORK) or not use_numba():
        return None
    return compiled(fn)


def _numba():
    """The numba module, or None where it cannot be imported (imported once, on first use)."""
    if "numba" not in _modules:
        try:
            import numba
        except ImportError:
            numba = None
        _modules["numba"] = numba
    return _modules["numba"]


def compiled(fn):
    """``fn`` compiled by numba (disk-cached where a cache directory is writable); numba must be
    importable."""
    name = fn.__name__
    if name not in _compiled:
        numba = _numba()
        if numba is None:
            raise ImportError("numba is not installed")
        try:
            _compiled[name] = numba.njit(cache=True, nogil=True)(fn)
        except RuntimeError:                   # no writable cache location: compile per process
            _compiled[name] = numba.njit(cache=False, nogil=True)(fn)
    return _compiled[name]
