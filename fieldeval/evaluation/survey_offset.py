"""Along-track offset between the surveyed plants and the replay's own registered plants
(issue 20 point 3): a check of the survey's declared origin (``[survey].boom_start_y_m``),
reported in metrics.json ``survey_offset``, never applied to the evaluation.

Method (a robust 1-D registration, per row): a plant's along-track centre ``c``;
differences ``d = c_surveyed - c_registered`` of every pair of the same row (registered
``nozzle`` = surveyed ``row``) with ``|d| <= window_m`` are the candidate offsets. A candidate
scores the number of registered plants that, moved by it, lie within ``gate_m`` of a surveyed
plant of their row (metrics.json: half the surveyed plants' median length); the highest score
wins (ties: the smaller ``|d|``). The offset is then refined as the median of the matched
pairs' ``d`` (one surveyed plant to the nearest registered one), the pairs re-matched at it
and the median taken again, until the matched set no longer changes (at most 10 rounds).
The residual is the RMS of the matched ``d`` about the offset (mm); ``trend_mm_per_m``, the
least-squares slope of the matched ``d`` against the registered position, tells an odometry
scale error (wheel slip, a wrong wheel radius: the difference grows along the run) from a
misplaced origin (a constant difference). Extra detections (weeds) and missed plants find no
partner within the gate and do not move the median.

The offset is in the field frame the bands are placed in: when the pipeline's declared
origin is right it is 0 up to the registration's own along-track bias. A positive offset
means the surveyed plants lie further along the track than the replay saw them, i.e. the
survey's true origin is ``declared + offset``.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

#: Candidate offsets are searched within +- this of the declared origin (m).
WINDOW_M = 1.0
MAX_REFINE_ROUNDS = 10


def _nearest(sorted_c: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index into ``sorted_c``, signed ``sorted_c[index] - q``) of the nearest value to each ``q``."""
    i = np.clip(np.searchsorted(sorted_c, q), 1, len(sorted_c) - 1) if len(sorted_c) > 1 else np.zeros(q.shape, int)
    lo = np.maximum(i - 1, 0)
    pick = np.where(np.abs(sorted_c[lo] - q) <= np.abs(sorted_c[i] - q), lo, i)
    return pick, sorted_c[pick] - q


def _residuals(reg_c: np.ndarray, reg_row: np.ndarray, sv: dict, offset_m: float, gate_m: float) -> np.ndarray:
    """Per registered plant: surveyed centre of its row nearest to ``c + offset`` minus ``c``,
    NaN when none is within ``gate_m``; one surveyed plant serves at most one registered one
    (the nearest)."""
    d = np.full(len(reg_c), np.nan)
    for row, idx in pd.Series(np.arange(len(reg_c))).groupby(reg_row).indices.items():
        cs = sv.get(int(row))
        if cs is None:
            continue
        pick, err = _nearest(cs, reg_c[idx] + offset_m)
        ok = np.abs(err) <= gate_m
        order = np.argsort(np.abs(err), kind="stable")
        taken: set[int] = set()
        for k in order:
            if ok[k] and pick[k] not in taken:
                taken.add(int(pick[k]))
                d[idx[k]] = cs[pick[k]] - reg_c[idx[k]]
    return d


def _pairs_within(reg_c: np.ndarray, reg_row: np.ndarray, sv: dict, reach_m: float) -> tuple[np.ndarray, np.ndarray]:
    """``(registered index, d = surveyed - registered)`` of every same-row pair with
    ``|d| <= reach_m``, by binary search: memory and time grow with the pairs, not with the
    product of the plant counts (a field log has thousands of plants per row)."""
    regs, ds = [np.zeros(0, np.int64)], [np.zeros(0)]
    for row in np.unique(reg_row):
        cs = sv.get(int(row))
        if cs is None:
            continue
        idx = np.flatnonzero(reg_row == row)
        c = reg_c[idx]
        lo = np.searchsorted(cs, c - reach_m, side="left")
        n = np.searchsorted(cs, c + reach_m, side="right") - lo
        rep = np.repeat(np.arange(len(idx)), n)
        j = lo[rep] + (np.arange(len(rep)) - np.repeat(np.cumsum(n) - n, n))
        dd = cs[j] - c[rep]
        keep = np.abs(dd) <= reach_m
        regs.append(idx[rep][keep])
        ds.append(dd[keep])
    return np.concatenate(regs), np.concatenate(ds)


def _scores(reg_of: np.ndarray, d: np.ndarray, cand: np.ndarray, gate_m: float) -> np.ndarray:
    """Per candidate offset ``c``: how many registered plants have a pair with
    ``|d - c| <= gate_m`` (each plant counted once). A plant's pairs give intervals
    ``[d - gate, d + gate]``; merged per plant they are disjoint, so the count at ``c`` is
    the intervals begun at or before ``c`` minus those ended before it."""
    order = np.lexsort((d, reg_of))
    r, dd = reg_of[order], d[order]
    new = np.r_[True, (r[1:] != r[:-1]) | (dd[1:] - dd[:-1] > 2 * gate_m)] if len(r) else np.zeros(0, bool)
    first = np.flatnonzero(new)
    last = np.r_[first[1:] - 1, len(r) - 1] if len(first) else first
    starts, ends = np.sort(dd[first] - gate_m), np.sort(dd[last] + gate_m)
    return np.searchsorted(starts, cand, side="right") - np.searchsorted(ends, cand, side="left")


def estimate_offset(reg_centre_m: np.ndarray, reg_row: np.ndarray, survey_centre_m: np.ndarray,
                    survey_row: np.ndarray, *, gate_m: float, window_m: float = WINDOW_M) -> dict:
    """The along-track offset ``survey - registered`` (module docstring):
    ``{"available": True, "offset_m", "residual_mm", "n_matched"}``, or
    ``{"available": False, "reason"}`` when no pair of the same row is within the window."""
    reg_c = np.asarray(reg_centre_m, float)
    reg_row = np.asarray(reg_row, np.int64)
    sv_c = np.asarray(survey_centre_m, float)
    sv_row = np.asarray(survey_row, np.int64)
    if len(reg_c) == 0 or len(sv_c) == 0:
        return {"available": False, "reason": "no registered plants" if len(reg_c) == 0 else "no surveyed plants"}
    sv = {int(r): np.sort(sv_c[sv_row == r]) for r in np.unique(sv_row)}
    reg_of, d = _pairs_within(reg_c, reg_row, sv, window_m + gate_m)
    cand = np.unique(d[np.abs(d) <= window_m])
    if len(cand) == 0:
        return {"available": False, "reason": f"no registered plant lies within {window_m} m of a surveyed plant of its row"}
    score = _scores(reg_of, d, cand, gate_m)
    best = np.flatnonzero(score == score.max())
    offset = float(cand[best[np.argmin(np.abs(cand[best]))]])
    matched = None
    for _ in range(MAX_REFINE_ROUNDS):
        d = _residuals(reg_c, reg_row, sv, offset, gate_m)
        now = ~np.isnan(d)
        if not now.any():
            break
        offset = float(np.median(d[now]))
        if matched is not None and np.array_equal(now, matched):
            break
        matched = now
    d = _residuals(reg_c, reg_row, sv, offset, gate_m)
    ok = ~np.isnan(d)
    trend = None
    if ok.sum() >= 3 and np.ptp(reg_c[ok]) > 0:
        trend = float(np.polyfit(reg_c[ok], d[ok], 1)[0]) * 1000.0
    return {"available": True, "offset_m": offset,
            "residual_mm": float(np.sqrt(np.mean((d[ok] - offset) ** 2)) * 1000.0) if ok.any() else None,
            "n_matched": int(ok.sum()), "trend_mm_per_m": trend}


def registered_centres_m(plants: pd.DataFrame, odo_t_ns: np.ndarray, odo_s_m: np.ndarray, track_t_ns: np.ndarray,
                         track_y_m: np.ndarray) -> np.ndarray:
    """Along-track centre of each registered plant in the field frame the bands are placed in:
    its extent over all observations (odometry frame, ``s_near_all_m``/``s_far_all_m``) moved by
    the boom track minus the odometry at its decision frame (zero when the track is the odometry)."""
    t = plants["trigger_stamp_ns"].to_numpy(np.float64)
    shift = np.interp(t, np.asarray(track_t_ns, np.float64), track_y_m) - np.interp(t, np.asarray(odo_t_ns, np.float64), odo_s_m)
    return (plants["s_near_all_m"].to_numpy(float) + plants["s_far_all_m"].to_numpy(float)) / 2 + shift


def survey_offset(registered: pd.DataFrame, centre_m: np.ndarray, surveyed: pd.DataFrame, declared_m: float,
                  margin_m: float, truth_source: str, window_m: float = WINDOW_M) -> dict:
    """metrics.json ``survey_offset``: the survey origin the registered plants imply
    (``estimated_m = declared_m + offset``), its residual and whether it agrees with the
    declared origin: within the spray margin, or within twice the estimate's standard error
    (residual / sqrt(n)) when that is larger, so that a margin of 0 does not flag the
    estimate's own noise (``tolerance_mm``). ``registered``: the register stage's plants
    (``nozzle``) with their field-frame centres ``centre_m``; ``surveyed``: read.gt_plants
    (after the declared origin was subtracted). ``truth_source``: ``survey`` or ``log``."""
    length = (surveyed["y_max_m"] - surveyed["y_min_m"]).to_numpy(float)
    gate_m = float(np.median(length)) / 2 if len(length) else 0.0
    est = estimate_offset(centre_m, registered["nozzle"].to_numpy(np.int64),
                          ((surveyed["y_min_m"] + surveyed["y_max_m"]) / 2).to_numpy(float),
                          surveyed["row"].to_numpy(np.int64), gate_m=gate_m, window_m=window_m)
    if not est["available"]:
        return est
    out = {"truth_source": truth_source, "declared_m": float(declared_m),
           "estimated_m": float(declared_m) + est["offset_m"], "difference_mm": est["offset_m"] * 1000.0,
           "residual_mm": est["residual_mm"], "n_matched": est["n_matched"], "n_registered": int(len(registered)),
           "n_surveyed": int(len(surveyed)), "gate_m": gate_m, "window_m": float(window_m), "margin_m": float(margin_m)}
    n = max(est["n_matched"], 1)
    out["trend_mm_per_m"] = est["trend_mm_per_m"]
    out["tolerance_mm"] = max(float(margin_m) * 1000.0, 2.0 * (est["residual_mm"] or 0.0) / np.sqrt(n))
    out["agrees"] = bool(abs(out["difference_mm"]) <= out["tolerance_mm"])
    return out


def disagreement(report: dict) -> str | None:
    """One line for a ``survey_offset`` report whose estimate disagrees with the declared
    origin by more than the spray margin; None otherwise."""
    if not report.get("available", True) or report["agrees"]:
        return None
    slope = report["trend_mm_per_m"]
    trend = f"; the difference drifts {slope:+.1f} mm per m of travel (odometry scale?)" if slope and abs(slope) >= 1.0 else ""
    where = ("[survey].boom_start_y_m" if report["truth_source"] == "survey"
             else "the log's ground-truth frame (origin 0)")
    return (f"survey origin: the registered plants put it at y = {report['estimated_m']:.4f} m "
            f"({report['difference_mm']:+.1f} mm from {where} = {report['declared_m']:.4f} m; residual "
            f"{report['residual_mm']:.1f} mm over {report['n_matched']} plants), more than the tolerance "
            f"{report['tolerance_mm']:.1f} mm (spray margin {report['margin_m'] * 1000:.1f} mm){trend}; "
            "reported in metrics.json survey_offset, not applied")
