"""Calibrated scores and the flat operating point (issue 23), against hand-computed values
and a second implementation (scipy's optimizer on the same likelihood, brute-force windows)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from fieldeval.detection.calibration import (
    GRID,
    apply,
    expected_calibration_error,
    f1_at,
    fit_platt,
    flat_operating_point,
)


def test_f1_at_by_hand():
    """Scores 0.9 (TP), 0.8 (FP), 0.6 (TP), two plants: Nasir Eq 12 at each threshold."""
    s, tp = np.array([0.9, 0.8, 0.6]), np.array([True, False, True])
    got = f1_at(s, tp, 2, np.array([0.95, 0.85, 0.8, 0.7, 0.6, 0.5]))
    assert got == pytest.approx([0.0, 2 / 3, 2 / 4, 2 / 4, 4 / 5, 4 / 5])


def test_flat_operating_point_by_hand():
    """Four plants, TPs at 0.95, 0.9, 0.5, 0.45, one FP at 0.1: F1 is 1 for c in (0.1, 0.45],
    so the peak is at 0.45 but only c <= 0.35 keeps F1 = 1 over +-0.1."""
    s = np.array([0.95, 0.9, 0.5, 0.45, 0.1])
    tp = np.array([1, 1, 1, 1, 0], bool)
    op = flat_operating_point(s, tp, 4, window=0.1)
    assert op["peak_confidence"] == 0.45 and op["peak_f1"] == 1.0
    assert op["confidence"] == 0.35 and op["f1"] == 1.0 and op["f1_window_min"] == 1.0


def _brute_force_flat(s, tp, n_gt, window):
    def f1(c):
        keep = s >= c
        return 2 * tp[keep].sum() / (keep.sum() + n_gt)

    best = None
    for c in GRID:
        lo = min(f1(max(0.0, round(c + d, 6))) for d in np.round(np.arange(-window, window + 1e-9, 0.005), 6))
        if best is None or lo >= best[1]:
            best = (float(c), lo)
    return best


@pytest.mark.parametrize("seed", range(4))
def test_flat_operating_point_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    n_gt = 40
    s = np.r_[rng.beta(5, 2, 35), rng.beta(1.5, 4, 60)]
    tp = np.r_[np.ones(35, bool), np.zeros(60, bool)]
    op = flat_operating_point(s, tp, n_gt, window=0.1)
    c, lo = _brute_force_flat(s, tp, n_gt, 0.1)
    assert (op["confidence"], op["f1_window_min"]) == (c, round(lo, 4))


def test_expected_calibration_error_by_hand():
    """Bins of 0.1: two detections at 0.15 (one TP), two at 0.85 (both TP), one below the
    floor: ECE = 1/2 |0.15 - 0.5| + 1/2 |0.85 - 1| = 0.25."""
    s = np.array([0.15, 0.15, 0.85, 0.85, 0.01])
    tp = np.array([0, 1, 1, 1, 1], bool)
    assert expected_calibration_error(s, tp) == pytest.approx(0.25)
    assert np.isnan(expected_calibration_error(np.array([0.01]), np.array([True])))


def _nll(w, x, y, ridge):
    z = w[0] * x + w[1]
    return np.sum(np.logaddexp(0, z) - y * z) + 0.5 * ridge * ((w[0] - 1) ** 2 + w[1] ** 2)


def test_platt_fit_recovers_a_known_model_and_agrees_with_scipy():
    rng = np.random.default_rng(0)
    x = rng.normal(0, 2, 20000)
    y = rng.random(x.size) < 1 / (1 + np.exp(-(1.7 * x - 0.6)))
    s = 1 / (1 + np.exp(-x))
    keep = s >= 0.01                              # fit_platt uses the detections scored >= FIT_FLOOR
    cal = fit_platt(s, y)
    assert cal["a"] == pytest.approx(1.7, abs=0.08) and cal["b"] == pytest.approx(-0.6, abs=0.08)
    ref = minimize(_nll, [1.0, 0.0], args=(x[keep], y[keep].astype(float), 1e-6 * keep.sum()), method="BFGS",
                   options={"gtol": 1e-8})
    assert [cal["a"], cal["b"]] == pytest.approx(ref.x, abs=1e-4)


def test_calibration_is_monotone_and_identity_at_one_zero():
    s = np.linspace(0.001, 0.999, 200)
    assert apply(s, {"kind": "platt", "a": 1.0, "b": 0.0}) == pytest.approx(s, rel=1e-9)
    out = apply(s, {"kind": "platt", "a": 2.3, "b": 0.7})
    assert np.all(np.diff(out) > 0) and apply(s, None) is s
    with pytest.raises(ValueError, match="unknown score calibration"):
        apply(s, {"kind": "isotonic"})


def test_separable_scores_give_a_finite_steep_calibration():
    s = np.array([0.05, 0.1, 0.2, 0.6, 0.7, 0.9])
    cal = fit_platt(s, s > 0.5)
    p = apply(s, cal)
    assert np.isfinite([cal["a"], cal["b"]]).all() and cal["a"] > 1
    assert p[:3].max() < 0.5 < p[3:].min()
