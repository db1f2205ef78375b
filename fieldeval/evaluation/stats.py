"""Descriptive statistics of spray deviation (Zhou 2021 Table 1), correct-spray rate with a
Wilson interval, and chemical saving versus broadcast spraying (Zhou Fig 16, Nasir abstract).

Every function returns plain Python numbers (``float('nan')`` where a value is undefined)
so that its result drops straight into ``metrics.json`` (``fieldeval.io.to_jsonable``
writes NaN as ``null``).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from .deviation import require_columns

#: z = ndtri(0.5 + c / 2) (scipy.special) for the confidences the metrics use, so a replay
#: does not import scipy.special (0.5 s); tests/test_evaluation.py checks them against scipy.
Z_OF_CONFIDENCE = {0.8: float.fromhex("0x1.4813c36e26d32p+0"), 0.9: float.fromhex("0x1.a515209676abbp+0"),
                   0.95: float.fromhex("0x1.f5c0331eeff84p+0"), 0.99: float.fromhex("0x1.49b4c64d69160p+1")}

#: Elements drawn per bootstrap block (bounds memory: the block is [rows, n] int64).
_BOOT_BLOCK_ELEMENTS = 1 << 20


def _clean(values_mm) -> np.ndarray:
    x = np.asarray(values_mm, dtype=float).ravel()
    if np.isinf(x).any():
        i = int(np.flatnonzero(np.isinf(x))[0])
        raise FieldevalError(f"deviation values must be finite or NaN, got {x[i]} at index {i}")
    return x[~np.isnan(x)]


def bootstrap_mean_ci(x: np.ndarray, *, seed: int, n_boot: int = 2000, confidence: float = 0.95) -> list[float]:
    """Percentile-bootstrap interval of the mean of ``x`` (Efron's percentile method).

    ``n_boot`` resamples of size ``n`` with replacement, drawn from
    ``numpy.random.default_rng(seed)`` in blocks (vectorised, memory bounded); the interval is
    the ``(1-c)/2`` and ``(1+c)/2`` percentiles (numpy linear interpolation) of the resampled
    means. ``[nan, nan]`` for an empty ``x``.
    """
    x = np.asarray(x, dtype=float).ravel()
    if n_boot < 1:
        raise FieldevalError(f"n_boot must be >= 1, got {n_boot}")
    if not 0.0 < confidence < 1.0:
        raise FieldevalError(f"confidence must be in (0, 1), got {confidence}")
    n = x.size
    if n == 0:
        return [math.nan, math.nan]
    rng = np.random.default_rng(seed)
    means = np.empty(n_boot)
    rows = max(1, _BOOT_BLOCK_ELEMENTS // n)
    for start in range(0, n_boot, rows):
        stop = min(n_boot, start + rows)
        idx = rng.integers(0, n, size=(stop - start, n))
        means[start:stop] = x[idx].mean(axis=1)
    alpha = 1.0 - confidence
    lo, hi = np.percentile(means, [100.0 * alpha / 2.0, 100.0 * (1.0 - alpha / 2.0)])
    return [float(lo), float(hi)]


def deviation_summary(values_mm, *, seed: int, n_boot: int = 2000) -> dict:
    """Zhou 2021 Table 1 statistics of signed deviations (mm).

    ``n``; ``AE`` = mean |d| (average error); ``ME`` = max |d| (maximum error);
    ``RMSE`` = sqrt(mean d^2); ``mean``; ``sd`` (sample, ddof=1; NaN for n < 2);
    ``ci80`` = [P10, P90] and ``ci95`` = [P2.5, P97.5]: central intervals of the deviations
    themselves (the share of plants whose deviation lies inside), as Zhou's "0.80CI/0.95CI"
    are used in the article's prose ("80 % of the crop had a deviation from 0 mm to 28 mm"),
    computed with ``numpy.percentile`` default linear interpolation (Hyndman-Fan type 7);
    ``mean_ci95``: percentile-bootstrap 95 % interval of the mean (:func:`bootstrap_mean_ci`).

    NaNs are dropped first; with n = 0 every statistic is NaN and every interval [NaN, NaN].
    """
    x = _clean(values_mm)
    n = int(x.size)
    if n == 0:
        nan2 = [math.nan, math.nan]
        return {"n": 0, "AE": math.nan, "ME": math.nan, "RMSE": math.nan, "mean": math.nan, "sd": math.nan,
                "ci80": nan2, "ci95": list(nan2), "mean_ci95": list(nan2)}
    # math.fsum: correctly rounded sums, so the figures do not depend on summation order.
    mean = math.fsum(x) / n
    p10, p90, p025, p975 = np.percentile(x, [10.0, 90.0, 2.5, 97.5])
    return {
        "n": n,
        "AE": math.fsum(np.abs(x)) / n,
        "ME": float(np.abs(x).max()),
        "RMSE": math.sqrt(math.fsum(x * x) / n),
        "mean": mean,
        "sd": math.sqrt(math.fsum((x - mean) ** 2) / (n - 1)) if n > 1 else math.nan,
        "ci80": [float(p10), float(p90)],
        "ci95": [float(p025), float(p975)],
        "mean_ci95": bootstrap_mean_ci(x, seed=seed, n_boot=n_boot),
    }


def spray_deviation_metrics(deviations: pd.DataFrame, *, seed: int, n_boot: int = 2000) -> dict:
    """The ``spray_deviation`` section of metrics.json from :func:`plant_deviations` output:
    ``d_u_mm``, ``d_l_mm`` and ``pooled_mm`` (d_u and d_l of all sprayed plants together, as
    Zhou's Table 1 pools them), each a :func:`deviation_summary` with the same ``seed``."""
    require_columns(deviations, ("d_u_mm", "d_l_mm"), "deviations")
    d_u = deviations["d_u_mm"].to_numpy(float)
    d_l = deviations["d_l_mm"].to_numpy(float)
    return {
        "d_u_mm": deviation_summary(d_u, seed=seed, n_boot=n_boot),
        "d_l_mm": deviation_summary(d_l, seed=seed, n_boot=n_boot),
        "pooled_mm": deviation_summary(np.concatenate([d_u, d_l]), seed=seed, n_boot=n_boot),
    }


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion k/n (no continuity correction):

        (p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n),  z = Phi^-1((1+c)/2).

    ``(nan, nan)`` for n = 0.
    """
    k, n = int(k), int(n)
    if n < 0 or k < 0 or k > n:
        raise FieldevalError(f"wilson_interval: expected 0 <= k <= n, got k={k}, n={n}")
    if not 0.0 < confidence < 1.0:
        raise FieldevalError(f"wilson_interval: confidence must be in (0, 1), got {confidence}")
    if n == 0:
        return (math.nan, math.nan)
    z = Z_OF_CONFIDENCE.get(confidence)
    if z is None:
        from scipy.special import ndtri

        z = float(ndtri(0.5 + confidence / 2.0))
    p = k / n
    z2n = z * z / n
    centre = (p + z2n / 2.0) / (1.0 + z2n)
    half = z * math.sqrt(p * (1.0 - p) / n + z2n / (4.0 * n)) / (1.0 + z2n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def correct_spray(deviations: pd.DataFrame, stray: pd.DataFrame | None = None) -> dict:
    """Correct spray action (Zhou 2021: 525/530 = 99.1 %): the share of target plants that
    their own nozzle sprayed, with its Wilson 95 % interval, and the share fully covered.

    ``deviations`` is :func:`plant_deviations` output; ``stray`` (optional,
    :func:`stray_bands` output) gives ``n_stray_sprays`` (None when not given).
    """
    require_columns(deviations, ("sprayed", "full_coverage"), "deviations")
    n = int(len(deviations))
    k = int(deviations["sprayed"].astype(bool).sum())
    full = int((deviations["sprayed"].astype(bool) & deviations["full_coverage"].astype(bool)).sum())
    return {
        "n_targets": n,
        "n_correct": k,
        "rate": k / n if n else math.nan,
        "rate_ci95": list(wilson_interval(k, n)),
        "n_full_coverage": full,
        "full_coverage_rate": full / n if n else math.nan,
        "n_stray_sprays": None if stray is None else int(len(stray)),
    }


def chemical_saving(target_l: float, broadcast_l: float) -> dict:
    """Saving of targeted versus broadcast (uniform) spraying: ``1 - target_l / broadcast_l``
    (Zhou 2021 Fig 16: 46.8 %). NaN saving when nothing would have been broadcast."""
    target_l, broadcast_l = float(target_l), float(broadcast_l)
    for name, v in (("target_l", target_l), ("broadcast_l", broadcast_l)):
        if not math.isfinite(v) or v < 0.0:
            raise FieldevalError(f"chemical_saving: {name} must be a finite volume >= 0 L, got {v!r}")
    saving = 1.0 - target_l / broadcast_l if broadcast_l > 0.0 else math.nan
    return {"target_l": target_l, "broadcast_l": broadcast_l, "saving": saving}


def cumulative_volume_l(t_s, flow_lpm) -> np.ndarray:
    """Accumulated volume (L) of a flow rate sampled in L/min: trapezoidal rule, 0 at t_s[0]."""
    t = np.asarray(t_s, dtype=float).ravel()
    q = np.asarray(flow_lpm, dtype=float).ravel()
    if t.shape != q.shape:
        raise FieldevalError(f"cumulative_volume_l: t_s has {t.size} samples but flow_lpm has {q.size}")
    if t.size and (not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0)):
        raise FieldevalError("cumulative_volume_l: t_s must be finite and strictly increasing")
    if t.size == 0:
        return np.zeros(0)
    inc = np.diff(t) * (q[1:] + q[:-1]) / 2.0 / 60.0
    return np.concatenate([[0.0], np.cumsum(inc)])
