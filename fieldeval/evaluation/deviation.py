"""Spray deviation of the sprayed band from each plant (Zhou et al. 2021, Fig 4 and Table 1).

Along-track only (field frame, travel towards +y). For a plant with extent
``[y_min, y_max]`` and the hull ``[y_start, y_end]`` of the bands of its own nozzle that
overlap it:

    d_l = y_min - y_start      (lower / trailing edge)
    d_u = y_end - y_max        (upper / leading edge)

in millimetres; positive = the spray went beyond that plant edge, negative = that edge of
the plant was left dry (docs/conventions.md).

A band *overlaps* a plant when the two closed intervals share a stretch of positive length
(``min(ends) > max(starts)``); bands that merely touch a plant edge do not count.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import pandas as pd

from ..errors import FieldevalError

PLANT_COLUMNS = ("plant_id", "row", "x_min_m", "x_max_m", "y_min_m", "y_max_m")
BAND_COLUMNS = ("nozzle", "t_on_ns", "t_off_ns", "y_start_m", "y_end_m")
#: Deviations are rounded to 1e-6 mm (a nanometre): it removes binary noise such as
#: 1000 * (1.0 - 0.985) = 15.000000000000014 and keeps tables stable, losing nothing physical.
_MM_DECIMALS = 6

DEVIATION_COLUMNS = (
    "plant_id", "row", "sprayed", "n_bands", "y_start_m", "y_end_m", "d_l_mm", "d_u_mm", "full_coverage",
)


def require_columns(df: pd.DataFrame, columns: Iterable[str], what: str) -> None:
    """Raise FieldevalError naming the table and its missing columns."""
    if not isinstance(df, pd.DataFrame):
        raise FieldevalError(f"{what}: expected a pandas DataFrame, got {type(df).__name__}")
    missing = [c for c in columns if c not in df.columns]
    if missing:
        have = ", ".join(map(str, df.columns)) or "(none)"
        raise FieldevalError(f"{what}: missing column(s) {', '.join(missing)} (columns present: {have})")


def _check_intervals(lo: np.ndarray, hi: np.ndarray, what: str, lo_name: str, hi_name: str) -> None:
    """Every interval finite with positive length (a zero-length plant could never be hit)."""
    bad_nan = ~(np.isfinite(lo) & np.isfinite(hi))
    if bad_nan.any():
        i = int(np.flatnonzero(bad_nan)[0])
        raise FieldevalError(f"{what}: row {i}: {lo_name}/{hi_name} must be finite numbers, got {lo[i]!r}, {hi[i]!r}")
    bad = hi <= lo
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise FieldevalError(f"{what}: row {i}: expected {lo_name} < {hi_name}, got {lo[i]!r} and {hi[i]!r}")


def overlap_pairs(a_lo: np.ndarray, a_hi: np.ndarray,
                  b_lo: np.ndarray, b_hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All pairs (i, j) whose intervals [a_lo[i], a_hi[i]] and [b_lo[j], b_hi[j]] share a
    stretch of positive length, ordered by i then b_lo[j]. Sweep over the b intervals sorted
    by start with a running maximum of their ends, so the work grows with the candidate
    pairs, not with len(a) * len(b). Works for float and int64 arrays alike."""
    order = np.argsort(b_lo, kind="stable")
    bl, bh = b_lo[order], b_hi[order]
    if bl.size == 0 or a_lo.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    reach = np.maximum.accumulate(bh)
    first = np.searchsorted(reach, a_lo, side="right")   # before it every b ends at or before a_lo
    stop = np.searchsorted(bl, a_hi, side="left")       # from it on every b starts at or after a_hi
    counts = np.maximum(stop - first, 0)
    ia = np.repeat(np.arange(a_lo.size, dtype=np.int64), counts)
    offsets = np.cumsum(counts) - counts
    jb = first[ia] + (np.arange(ia.size, dtype=np.int64) - offsets[ia])
    keep = np.minimum(a_hi[ia], bh[jb]) > np.maximum(a_lo[ia], bl[jb])
    return ia[keep], order[jb[keep]].astype(np.int64)


def _covers(lo: float, hi: float, starts: np.ndarray, ends: np.ndarray) -> bool:
    """True if the union of [starts_i, ends_i] covers [lo, hi] with no gap (touching is no gap)."""
    order = np.lexsort((ends, starts))
    reached = lo
    for s, e in zip(starts[order], ends[order]):
        if s > reached:
            return False
        reached = max(reached, e)
        if reached >= hi:
            return True
    return reached >= hi


def _plants_and_bands(plants: pd.DataFrame, bands: pd.DataFrame):
    require_columns(plants, PLANT_COLUMNS, "plants")
    require_columns(bands, BAND_COLUMNS, "bands")
    p_lo = plants["y_min_m"].to_numpy(float)
    p_hi = plants["y_max_m"].to_numpy(float)
    b_lo = bands["y_start_m"].to_numpy(float)
    b_hi = bands["y_end_m"].to_numpy(float)
    _check_intervals(p_lo, p_hi, "plants", "y_min_m", "y_max_m")
    _check_intervals(b_lo, b_hi, "bands", "y_start_m", "y_end_m")
    return plants["row"].to_numpy(np.int64), p_lo, p_hi, bands["nozzle"].to_numpy(np.int64), b_lo, b_hi


def plant_deviations(plants: pd.DataFrame, bands: pd.DataFrame) -> pd.DataFrame:
    """One row per plant (input order): ``plant_id, row, sprayed, n_bands, y_start_m, y_end_m,
    d_l_mm, d_u_mm, full_coverage`` (Zhou 2021 Fig 4).

    ``sprayed``: some band of the plant's own nozzle (``nozzle == row``) overlaps the plant's
    ``[y_min_m, y_max_m]``; ``y_start_m, y_end_m``: hull of the overlapping bands;
    ``d_l_mm = 1000 (y_min - y_start)``, ``d_u_mm = 1000 (y_end - y_max)`` rounded to 1e-6 mm
    (NaN when not sprayed); ``full_coverage``: the union of the overlapping bands covers the
    whole plant extent without gaps.
    """
    row, p_lo, p_hi, nozzle, b_lo, b_hi = _plants_and_bands(plants, bands)
    n = len(plants)
    n_bands = np.zeros(n, np.int64)
    y_start = np.full(n, np.nan)
    y_end = np.full(n, np.nan)
    full = np.zeros(n, bool)
    for r in np.intersect1d(row, nozzle):
        pi = np.flatnonzero(row == r)
        bi = np.flatnonzero(nozzle == r)
        ia, jb = overlap_pairs(p_lo[pi], p_hi[pi], b_lo[bi], b_hi[bi])
        if ia.size == 0:
            continue
        plant, band = pi[ia], bi[jb]
        n_bands += np.bincount(plant, minlength=n)
        lo_acc = np.full(n, np.inf)
        hi_acc = np.full(n, -np.inf)
        np.minimum.at(lo_acc, plant, b_lo[band])
        np.maximum.at(hi_acc, plant, b_hi[band])
        hit = np.unique(plant)
        y_start[hit], y_end[hit] = lo_acc[hit], hi_acc[hit]
        # one band: covered iff it spans the plant; several: sweep their union
        full[hit] = (lo_acc[hit] <= p_lo[hit]) & (hi_acc[hit] >= p_hi[hit])
        bounds = np.flatnonzero(np.diff(plant)) + 1
        for grp in np.split(np.arange(plant.size), bounds):
            if grp.size > 1:
                k = plant[grp[0]]
                full[k] = full[k] and _covers(p_lo[k], p_hi[k], b_lo[band[grp]], b_hi[band[grp]])
    sprayed = n_bands > 0
    return pd.DataFrame({
        "plant_id": plants["plant_id"].to_numpy(np.int64),
        "row": row,
        "sprayed": sprayed,
        "n_bands": n_bands,
        "y_start_m": y_start,
        "y_end_m": y_end,
        "d_l_mm": np.round(1000.0 * (p_lo - y_start), _MM_DECIMALS),
        "d_u_mm": np.round(1000.0 * (y_end - p_hi), _MM_DECIMALS),
        "full_coverage": full,
    })


def stray_bands(plants: pd.DataFrame, bands: pd.DataFrame) -> pd.DataFrame:
    """The bands that overlap no plant of their nozzle's row (sprays that hit no plant).

    Returns the input band rows (all their columns, input order) with a leading
    ``band_index`` column: the band's position in ``bands``.
    """
    row, p_lo, p_hi, nozzle, b_lo, b_hi = _plants_and_bands(plants, bands)
    stray = np.ones(len(bands), bool)
    for r in np.intersect1d(row, nozzle):
        bi = np.flatnonzero(nozzle == r)
        pi = np.flatnonzero(row == r)
        _, jb = overlap_pairs(p_lo[pi], p_hi[pi], b_lo[bi], b_hi[bi])
        stray[bi[jb]] = False
    idx = np.flatnonzero(stray)
    out = bands.iloc[idx].reset_index(drop=True)
    out.insert(0, "band_index", idx.astype(np.int64))
    return out


def band_groups(plants: pd.DataFrame, bands: pd.DataFrame) -> pd.DataFrame:
    """Which plants share a sprayed band: the connected groups of plants and own-nozzle bands
    that overlap (a band serving two neighbours joins them; so does a chain of bands).

    One row per plant (input order): ``plant_id, group, n_plants_in_group, n_bands_in_group``;
    ``group`` is -1 for a plant no band overlaps. Zhou's d_u / d_l are defined for a plant
    and its own band: only plants with ``n_plants_in_group == 1`` have one.
    """
    row, p_lo, p_hi, nozzle, b_lo, b_hi = _plants_and_bands(plants, bands)
    n, m = len(plants), len(bands)
    parent = np.arange(n + m)   # union-find over plants 0..n-1 and bands n..n+m-1

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    touched = np.zeros(n, bool)
    for r in np.intersect1d(row, nozzle):
        pi = np.flatnonzero(row == r)
        bi = np.flatnonzero(nozzle == r)
        ia, jb = overlap_pairs(p_lo[pi], p_hi[pi], b_lo[bi], b_hi[bi])
        touched[pi[ia]] = True
        for a, b in zip(pi[ia], n + bi[jb]):
            ra, rb = find(int(a)), find(int(b))
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([find(i) for i in range(n + m)], dtype=np.int64)
    plant_root, band_root = roots[:n], roots[n:]
    plants_per_root = np.bincount(plant_root, minlength=n + m)
    bands_per_root = np.bincount(band_root, minlength=n + m)
    # groups numbered in order of their first plant (a root is its group's smallest index)
    number = np.cumsum(np.bincount(plant_root[touched], minlength=n + m) > 0) - 1
    group = np.where(touched, number[plant_root], -1).astype(np.int64)
    n_plants = np.where(touched, plants_per_root[plant_root], 0).astype(np.int64)
    n_bands = np.where(touched, bands_per_root[plant_root], 0).astype(np.int64)
    return pd.DataFrame({"plant_id": plants["plant_id"].to_numpy(np.int64), "group": group,
                         "n_plants_in_group": n_plants, "n_bands_in_group": n_bands})


def shared_band_deviations(plants: pd.DataFrame, bands: pd.DataFrame, groups: pd.DataFrame) -> pd.DataFrame:
    """The overshoot of each shared group's outer edges (mm): for a group of plants sprayed by
    bands they share, ``d_l = min y_min - min y_start`` and ``d_u = max y_end - max y_max``
    (Zhou Fig 4 applied to the group as one target). One row per group of >= 2 plants:
    ``group, n_plants, n_bands, d_l_mm, d_u_mm``."""
    row, p_lo, p_hi, nozzle, b_lo, b_hi = _plants_and_bands(plants, bands)
    rows = []
    shared = groups[groups["n_plants_in_group"] >= 2]
    for g, members in shared.groupby("group", sort=True):
        pi = members.index.to_numpy()
        r = row[pi[0]]
        bi = np.flatnonzero(nozzle == r)
        lo, hi = p_lo[pi].min(), p_hi[pi].max()
        ia, jb = overlap_pairs(p_lo[pi], p_hi[pi], b_lo[bi], b_hi[bi])
        band = np.unique(bi[jb])
        rows.append((int(g), len(pi), len(band), round(1000.0 * (lo - b_lo[band].min()), _MM_DECIMALS),
                     round(1000.0 * (b_hi[band].max() - hi), _MM_DECIMALS)))
    return pd.DataFrame(rows, columns=["group", "n_plants", "n_bands", "d_l_mm", "d_u_mm"]).astype(
        {"group": "int64", "n_plants": "int64", "n_bands": "int64", "d_l_mm": float, "d_u_mm": float})


def stain_edge_errors_m(bands: pd.DataFrame, stains: pd.DataFrame) -> np.ndarray:
    """Edge errors (m) of modelled bands against measured stains: for each stain (by nozzle,
    then row), the band of its nozzle that overlaps it most (the first on ties), if the overlap
    is positive, gives ``y_start(band) - y_start(stain)`` and ``y_end(band) - y_end(stain)``, in
    that order. All (stain, band) pairs of a nozzle at once, in numpy."""
    s_order = np.argsort(stains["nozzle"].to_numpy(np.int64), kind="stable")
    b_order = np.argsort(bands["nozzle"].to_numpy(np.int64), kind="stable")
    s_noz = stains["nozzle"].to_numpy(np.int64)[s_order]
    b_noz = bands["nozzle"].to_numpy(np.int64)[b_order]
    y0, y1 = stains["y_start_m"].to_numpy(float)[s_order], stains["y_end_m"].to_numpy(float)[s_order]
    b0, b1 = bands["y_start_m"].to_numpy(float)[b_order], bands["y_end_m"].to_numpy(float)[b_order]
    lo, n = np.searchsorted(b_noz, s_noz, "left"), np.searchsorted(b_noz, s_noz, "right")
    n -= lo
    has = np.flatnonzero(n > 0)
    start = np.cumsum(n[has]) - n[has]
    ps = np.repeat(has, n[has])                             # the stain of each (stain, band) pair
    pb = lo[ps] + np.arange(ps.size) - np.repeat(start, n[has])
    overlap = np.minimum(b1[pb], y1[ps]) - np.maximum(b0[pb], y0[ps])
    best = np.maximum.reduceat(overlap, start) if ps.size else overlap
    first_max = np.where(overlap == best[np.repeat(np.arange(has.size), n[has])], np.arange(ps.size), ps.size)
    k = pb[np.minimum.reduceat(first_max, start)] if ps.size else pb
    ok = best > 0
    st = has[ok]
    return np.column_stack([b0[k[ok]] - y0[st], b1[k[ok]] - y1[st]]).ravel()
