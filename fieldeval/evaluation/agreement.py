"""Agreement of replayed valve commands with the recorded ones (is the replay faithful?).

Intervals are matched per nozzle, one-to-one, greedily by overlap: all (recorded, replayed)
pairs of the same nozzle that overlap by a positive time are taken in order of decreasing
overlap (ties: lower recorded row, then lower replayed row), and a pair is kept when neither
interval is matched yet. So each recorded interval gets the replayed interval it overlaps
most unless a larger overlap claimed that one first. Intervals that do not overlap any
interval of the other table stay unmatched, whatever the tolerance.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from .deviation import overlap_pairs, require_columns

INTERVAL_COLUMNS = ("nozzle", "t_open_ns", "t_close_ns")


def _intervals(df: pd.DataFrame, what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    require_columns(df, INTERVAL_COLUMNS, what)
    noz = df["nozzle"].to_numpy(np.int64)
    t0 = df["t_open_ns"].to_numpy(np.int64)
    t1 = df["t_close_ns"].to_numpy(np.int64)
    bad = t1 < t0
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise FieldevalError(f"{what}: row {i}: t_close_ns {t1[i]} is before t_open_ns {t0[i]}")
    return noz, t0, t1


def match_intervals(recorded: pd.DataFrame, replayed: pd.DataFrame) -> pd.DataFrame:
    """Matched pairs (module docstring): ``nozzle, recorded_index, replayed_index, overlap_ns,
    open_error_ns, close_error_ns`` (errors = replayed - recorded), ordered by recorded row."""
    rn, r0, r1 = _intervals(recorded, "recorded valve intervals")
    pn, p0, p1 = _intervals(replayed, "replayed valve intervals")
    pairs: list[tuple[int, int, int]] = []
    for noz in np.intersect1d(rn, pn):
        ri = np.flatnonzero(rn == noz)
        pi = np.flatnonzero(pn == noz)
        a, b = overlap_pairs(r0[ri], r1[ri], p0[pi], p1[pi])
        if a.size == 0:
            continue
        o = np.minimum(r1[ri][a], p1[pi][b]) - np.maximum(r0[ri][a], p0[pi][b])
        order = np.lexsort((pi[b], ri[a], -o))
        used_r: set[int] = set()
        used_p: set[int] = set()
        for k in order:
            i, j = int(ri[a[k]]), int(pi[b[k]])
            if i in used_r or j in used_p:
                continue
            used_r.add(i)
            used_p.add(j)
            pairs.append((i, j, int(o[k])))
    pairs.sort()
    i = np.array([p[0] for p in pairs], np.int64)
    j = np.array([p[1] for p in pairs], np.int64)
    return pd.DataFrame({
        "nozzle": rn[i],
        "recorded_index": i,
        "replayed_index": j,
        "overlap_ns": np.array([p[2] for p in pairs], np.int64),
        "open_error_ns": p0[j] - r0[i],
        "close_error_ns": p1[j] - r1[i],
    })


def _error_stats_ms(err_ns: np.ndarray) -> dict:
    if err_ns.size == 0:
        return {"mean": math.nan, "mean_abs": math.nan, "max_abs": math.nan}
    e = err_ns.astype(float) / 1e6
    n = e.size  # math.fsum: correctly rounded, independent of summation order
    return {"mean": math.fsum(e) / n, "mean_abs": math.fsum(np.abs(e)) / n, "max_abs": float(np.abs(e).max())}


def command_agreement(recorded: pd.DataFrame, replayed: pd.DataFrame, tolerance_s: float = 0.05) -> dict:
    """Recorded vs replayed valve intervals (``nozzle, t_open_ns, t_close_ns`` each):
    ``n_recorded, n_replayed, n_matched``; ``open_error_ms`` and ``close_error_ms`` (dicts
    ``mean, mean_abs, max_abs`` of replayed - recorded over matched pairs);
    ``n_within_tolerance`` (matched pairs with both edges within ``tolerance_s``);
    ``unmatched_recorded, unmatched_replayed`` (counts) and ``tolerance_s``."""
    if not (math.isfinite(tolerance_s) and tolerance_s >= 0.0):
        raise FieldevalError(f"command_agreement: tolerance_s must be a finite number >= 0 s, got {tolerance_s!r}")
    pairs = match_intervals(recorded, replayed)
    tol_ns = round(tolerance_s * 1e9)
    oe = pairs["open_error_ns"].to_numpy(np.int64)
    ce = pairs["close_error_ns"].to_numpy(np.int64)
    n_m = int(len(pairs))
    return {
        "n_recorded": int(len(recorded)),
        "n_replayed": int(len(replayed)),
        "n_matched": n_m,
        "open_error_ms": _error_stats_ms(oe),
        "close_error_ms": _error_stats_ms(ce),
        "n_within_tolerance": int(((np.abs(oe) <= tol_ns) & (np.abs(ce) <= tol_ns)).sum()),
        "unmatched_recorded": int(len(recorded)) - n_m,
        "unmatched_replayed": int(len(replayed)) - n_m,
        "tolerance_s": float(tolerance_s),
    }
