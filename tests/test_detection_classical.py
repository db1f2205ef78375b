"""The improved classical detector: it keeps broad-leaved plants and drops thin grass that
plain ExG + Otsu (Zhou Eq 1-3) reports; pipeline selection of the variants."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from fieldeval.detection.classical import (
    DEFAULTS,
    exg_improved_detector,
    ground_metres_per_px,
    ground_scaled_detector,
    merge_within_gap,
    params_from,
)
from fieldeval.detection.exg import exg_otsu_detector, flat_ground
from fieldeval.errors import FieldevalError
from fieldeval.evaluation.detection import box_iou
from fieldeval.frames.detector import make_detector
from fieldeval.sections import Detect


def field_image(seed: int = 0, border_plant: bool = False):
    """640 x 480 soil with one rosette (four 45 x 25 px leaves around a centre, extent
    [230, 410] x [150, 330]) and 40 grass blades 2 px wide and 30-80 px long."""
    rng = np.random.default_rng(seed)
    img = np.empty((480, 640, 3), np.uint8)
    img[:] = (70, 100, 140)
    img = cv2.add(img, rng.integers(0, 20, img.shape, dtype=np.uint8))
    for _ in range(40):
        x, y = int(rng.integers(0, 640)), int(rng.integers(0, 480))
        a = rng.uniform(0, np.pi)
        length = rng.uniform(30, 80)
        cv2.line(img, (x, y), (int(x + length * np.cos(a)), int(y + length * np.sin(a))), (40, 150, 60), 2)
    for ang in (0, 90, 180, 270):
        dx, dy = 45 * np.cos(np.radians(ang)), 45 * np.sin(np.radians(ang))
        cv2.ellipse(img, (int(320 + dx), int(240 + dy)), (45, 25), ang, 0, 360, (60, 200, 90), -1)
    truth = [[230, 150, 411, 331]]
    if border_plant:   # a plant cut by the left border: a 30 x 60 px visible part
        cv2.ellipse(img, (0, 400), (30, 30), 0, 0, 360, (60, 200, 90), -1)
        truth.append([0, 370, 31, 431])
    return img, np.array(truth, float)


def test_plain_exg_fires_on_grass_the_improved_variant_does_not():
    img, truth = field_image()
    plain = exg_otsu_detector(min_area_px=40, min_exg=20, min_contrast_exg=30, max_vegetation_fraction=0.7,
                              merge_distance_m=0.05, merge_min_fill=0.4, to_ground=flat_ground(0.00075))(img)
    assert len(plain) > 5                                  # the blades come out as plants
    better = exg_improved_detector(open_px=21, close_px=21, min_area_px=4000)(img)
    assert len(better) == 1
    assert box_iou(better[:, :4], truth)[0, 0] > 0.9


def test_border_area_factor_keeps_cut_plants():
    img, truth = field_image(1, border_plant=True)
    strict = exg_improved_detector(open_px=21, close_px=21, min_area_px=4000)(img)
    assert len(strict) == 1                                # the cut plant (~1400 px) is too small
    lenient = exg_improved_detector(open_px=21, close_px=21, min_area_px=4000, border_area_factor=0.25)(img)
    assert len(lenient) == 2
    iou = box_iou(lenient[:, :4], truth)
    assert iou.max(axis=0).min() > 0.8


def test_gap_merge_joins_the_leaves_of_one_plant_but_not_plants_cut_by_the_border():
    boxes = np.array([[100, 100, 150, 150, 10], [160, 110, 200, 140, 5],    # 10 px apart
                      [0, 120, 90, 160, 7]], float)                          # at the border, 10 px away
    out = merge_within_gap(boxes, 20, 640, 480)
    assert out.tolist() == [[100, 100, 200, 150, 15], [0, 120, 90, 160, 7]]
    assert len(merge_within_gap(boxes, 5, 640, 480)) == 3
    # a plant split into a leaf and a smaller one 12 px apart comes out as one box
    img = np.full((480, 640, 3), (70, 100, 140), np.uint8)
    cv2.ellipse(img, (290, 240), (40, 22), 0, 0, 360, (60, 200, 90), -1)
    cv2.ellipse(img, (372, 240), (30, 16), 0, 0, 360, (60, 200, 90), -1)
    p = dict(open_px=9, close_px=0, min_area_px=1000, max_texture=0, merge_gap_px=0)
    assert len(exg_improved_detector(**p)(img)) == 2
    one = exg_improved_detector(**{**p, "merge_gap_px": 20})(img)
    assert len(one) == 1 and box_iou(one[:, :4], np.array([[250, 218, 403, 263]], float))[0, 0] > 0.9


def test_solidity_rejects_a_ragged_clump():
    img = np.full((240, 320, 3), (70, 100, 140), np.uint8)
    cv2.circle(img, (80, 120), 40, (60, 200, 90), -1)        # compact: solidity ~1
    for k in range(3):                                       # a 6-ray star of strokes: solidity ~0.4
        a = k * np.pi / 8
        cv2.line(img, (240 - int(50 * np.cos(a)), 120 - int(50 * np.sin(a))),
                 (240 + int(50 * np.cos(a)), 120 + int(50 * np.sin(a))), (60, 200, 90), 9)
    p = dict(open_px=7, close_px=0, min_area_px=500, process_max_side_px=0)
    assert len(exg_improved_detector(**p)(img)) == 2
    out = exg_improved_detector(**p, min_solidity=0.7)(img)
    assert len(out) == 1 and out[0, 2] < 160


def test_pipeline_selects_the_variant_and_scales_pixels():
    params = Detect(detector="exg-improved", exg_improved={"open_px": 21, "close_px": 21, "min_area_px": 4000})
    img, truth = field_image()
    full = make_detector(params, 1.0)(img)
    half_img = cv2.resize(img, (320, 240), interpolation=cv2.INTER_AREA)
    half = make_detector(params, 0.5)(half_img)
    assert len(full) == len(half) == 1
    np.testing.assert_allclose(half[0, :4] * 2, full[0, :4], atol=4)
    p = params_from(params, 0.5)
    assert p["open_px"] == 10.5 and p["min_area_px"] == 1000 and p["min_exg"] == DEFAULTS["min_exg"]
    with pytest.raises(TypeError, match="unknown exg-improved parameter"):
        exg_improved_detector(opening=3)


def test_gap_merge_leaves_two_plants_of_the_same_size_apart():
    """Two equal squares 4 px apart at a diagonal are two plants; a leaf (a third of the
    area) 4 px from a plant is part of it (GAP_MERGE_MAX_AREA_RATIO = 0.7)."""
    two = np.array([[100, 100, 140, 140, 1600], [144, 144, 184, 184, 1600]], float)
    assert len(merge_within_gap(two, 6, 640, 480)) == 2
    assert len(merge_within_gap(two, 6, 640, 480, max_area_ratio=1.0)) == 1
    leaf = np.array([[100, 100, 140, 140, 1600], [144, 110, 164, 130, 400]], float)
    assert merge_within_gap(leaf, 6, 640, 480).tolist() == [[100, 100, 164, 140, 2000]]


def test_default_sizes_follow_the_ground_scale():
    """Defaults are given at 0.75 mm/px: on a camera of 3 mm/px every length is a quarter
    and an area a sixteenth; values a pipeline sets itself stay pixels of its camera unless
    it says which ground scale they are for (pixel_size_mm)."""
    section = {"exg_improved": {"open_px": 13.0}}
    p = params_from(section, 0.5, metres_per_px=0.003)
    assert p["close_px"] == pytest.approx(DEFAULTS["close_px"] / 4)
    assert p["merge_gap_px"] == pytest.approx(DEFAULTS["merge_gap_px"] / 4)
    assert p["min_area_px"] == pytest.approx(DEFAULTS["min_area_px"] / 16)
    assert p["open_px"] == pytest.approx(13.0 * 0.5)              # own value: scaled by the decode only
    assert p["process_max_side_px"] == DEFAULTS["process_max_side_px"]
    own = params_from({"exg_improved": {"open_px": 12.0, "pixel_size_mm": 1.5}}, 1.0, metres_per_px=0.003)
    assert own["open_px"] == pytest.approx(6.0) and own["close_px"] == pytest.approx(DEFAULTS["close_px"] / 4)
    assert params_from({}, 1.0, metres_per_px=0.00075) == params_from({}, 1.0)    # the reference scale
    with pytest.raises(FieldevalError, match="pixel_size_mm must be a positive number"):
        params_from({"exg_improved": {"pixel_size_mm": 0}}, 1.0, metres_per_px=0.003)


def test_ground_scale_at_the_image_centre():
    assert ground_metres_per_px(flat_ground(0.0035), 320, 240) == pytest.approx(0.0035)

    def tilted(u, v):      # across: 2 mm/px; along: 8 mm/px -> geometric mean 4 mm/px
        return np.asarray(u, float) * 0.002, np.asarray(v, float) * 0.008

    assert ground_metres_per_px(tilted, 640, 480) == pytest.approx(0.004)


def test_the_same_plant_on_two_cameras_gives_the_same_box():
    """One rosette photographed at 0.75 mm/px (the reference) and, resampled, at 3 mm/px:
    with the camera model the ground-scaled detector finds it in both, at the same place."""
    img, truth = field_image(2)
    fine = ground_scaled_detector({}, flat_ground(0.00075))(img)
    coarse_img = cv2.resize(img, (160, 120), interpolation=cv2.INTER_AREA)
    coarse = ground_scaled_detector({}, flat_ground(0.003))(coarse_img)
    assert len(fine) == len(coarse) == 1
    assert box_iou(coarse[:, :4] * 4, truth)[0, 0] > 0.85 and box_iou(fine[:, :4], truth)[0, 0] > 0.9
    # the pixel defaults alone (no camera model) lose it on the coarse camera: 2500 px > the whole plant
    assert len(exg_improved_detector(**params_from({}, 1.0))(coarse_img)) == 0
