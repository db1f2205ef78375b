"""The fast paths of the classical detector give what the plain ones give.

* fieldeval.detection.exg.components: OpenCV's BBDT labelling gives what the default
  ``cv2.connectedComponentsWithStats(connectivity=8)`` gives (labels, order, stats), and the
  components are those of an independent labelling (scipy.ndimage.label, 8-connected);
* fieldeval.detection.exg.on_half_pixels: the table gives the camera model's values, on the
  grid, at its edges and above the horizon (within an ulp: BLAS may sum the rotation's three
  products differently by batch size on another CPU), and every other point goes to the model;
  the detector gives the same boxes with and without tables.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import ndimage

from fieldeval import geometry
from fieldeval.detection import exg
from fieldeval.detection.exg import components, exg_otsu_detector, on_half_pixels


def assert_as_opencv_default(mask: np.ndarray) -> None:
    n, labels, stats = components(mask)
    n_ref, labels_ref, stats_ref, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    assert n == n_ref
    np.testing.assert_array_equal(labels, labels_ref)
    np.testing.assert_array_equal(stats, stats_ref)


def assert_as_scipy(mask: np.ndarray) -> None:
    n, labels, stats = components(mask)
    lab, n_sp = ndimage.label(mask > 0, structure=np.ones((3, 3), int))
    assert n - 1 == n_sp
    ours = sorted(tuple(int(v) for v in row) for row in stats[1:])
    theirs = []
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        ys, xs = sl
        theirs.append((xs.start, ys.start, xs.stop - xs.start, ys.stop - ys.start,
                       int(np.count_nonzero(lab[sl] == k))))
    assert ours == sorted(theirs)
    assert int(stats[0, cv2.CC_STAT_AREA]) == int(np.count_nonzero(mask == 0))
    # same partition: a pixel pair is in one component in both labellings or in neither
    fg = mask > 0
    pairs = np.unique(np.column_stack([labels[fg], lab[fg]]), axis=0)
    assert len(pairs) == n_sp == len(np.unique(pairs[:, 0])) == len(np.unique(pairs[:, 1]))


@settings(max_examples=300, deadline=None)
@given(arrays(np.uint8, st.tuples(st.integers(1, 70), st.integers(1, 70)),
              elements=st.sampled_from([0, 0, 1, 255])))
def test_random_masks(mask):
    assert_as_opencv_default(mask)
    assert_as_scipy(mask)


@pytest.mark.parametrize("name", ["empty", "full", "checkerboard", "odd checkerboard", "diagonals", "one pixel",
                                  "one row", "one column", "dense noise 320x240"])
def test_edge_masks(name):
    rng = np.random.default_rng(7)
    yy, xx = np.mgrid[:241, :321]
    mask = {"empty": np.zeros((240, 320)), "full": np.ones((240, 320)),
            "checkerboard": (yy + xx) % 2 == 0, "odd checkerboard": (yy + xx) % 2 == 1,
            "diagonals": (xx - yy) % 5 == 0, "one pixel": np.pad([[1]], ((0, 0), (0, 0))),
            "one row": rng.random((1, 500)) < 0.5, "one column": rng.random((500, 1)) < 0.5,
            "dense noise 320x240": rng.random((240, 320)) < 0.45}[name]
    mask = np.ascontiguousarray(mask, dtype=np.uint8)
    assert_as_opencv_default(mask)
    assert_as_scipy(mask)


def tilted_camera(width_px: int, height_px: int, tilt_deg: float):
    """A pinhole camera (decoded at half size) looking down at ``tilt_deg`` from the vertical;
    at 95 degrees part of the image sees the sky (NaN on the ground)."""
    K = np.array([[300.0, 0, width_px / 2], [0, 300.0, height_px / 2], [0, 0, 1]])
    R, C = geometry.camera_rotation(np.radians(tilt_deg)), geometry.camera_centre(0.8)
    return lambda u, v: geometry.pixel_to_ground(np.asarray(u) * 2 - 0.5, np.asarray(v) * 2 - 0.5, K, R, C)


@pytest.mark.parametrize("tilt_deg", [0.0, 30.0, 95.0])
def test_half_pixel_table_gives_the_models_values(tilt_deg):
    w, h = 64, 48
    to_ground = tilted_camera(w, h, tilt_deg)
    table = on_half_pixels(to_ground, w, h)
    rng = np.random.default_rng(3)
    grid = [(np.array([0.0, w, 0.0, w]), np.array([0.0, 0.0, h, h])),   # the four corners
            (np.array([w / 2]), np.array([0.5])), (np.zeros(0), np.zeros(0))]
    grid += [(rng.integers(0, 2 * w + 1, n) / 2, rng.integers(0, 2 * h + 1, n) / 2) for n in (1, 2, 5, 30)]
    off = [(np.array([0.25]), np.array([3.0])), (np.array([-0.5]), np.array([1.0])),
           (np.array([w + 0.5]), np.array([1.0])), (np.array([1.0, 2.0]), np.array([h + 1.0, 2.0])),
           (np.array([np.nan]), np.array([1.0]))]
    for u, v in grid:
        for a, b in zip(table(u, v), to_ground(u, v)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)   # a picometre; NaN where the model gives NaN
    for u, v in off:   # the model itself
        for a, b in zip(table(u, v), to_ground(u, v)):
            np.testing.assert_array_equal(a, b)
    if tilt_deg == 95.0:
        uu, vv = np.meshgrid(np.arange(2 * w + 1) / 2, np.arange(2 * h + 1) / 2)
        x, _ = table(uu.ravel(), vv.ravel())
        assert 0 < np.isnan(x).sum() < x.size


def test_the_detector_gives_the_same_boxes_with_and_without_tables(monkeypatch):
    """Frames of five sizes (more than a detector keeps tables of), some coming back: the boxes
    are those of a detector that never makes a table, and the model is called for the tables
    only (one band of rows at a time), never per frame, below the size limit."""
    model = tilted_camera(80, 60, 20.0)
    calls = []

    def to_ground(u, v):
        calls.append(np.size(u))
        return model(u, v)

    def detector():
        return exg_otsu_detector(min_area_px=3, min_exg=10, min_contrast_exg=20, max_vegetation_fraction=0.7,
                                 merge_distance_m=0.08, merge_min_fill=0.0, to_ground=to_ground)

    def frame(w, h):
        img = np.full((h, w, 3), (40, 60, 90), np.uint8)            # soil, BGR
        for x0, y0 in ((5, 5), (14, 9), (40, 30), (w - 12, h - 10)):
            img[y0:y0 + 6, x0:x0 + 6] = (30, 170, 40)                # leaves, two of them close
        return img

    sizes = [(80, 60), (96, 60), (80, 72), (64, 50), (100, 80), (80, 60), (96, 60)]
    with_tables = detector()
    got = [with_tables(frame(w, h)) for w, h in sizes]
    assert all(n > 100 for n in calls)                               # table bands only
    monkeypatch.setattr(exg, "TABLE_MAX_PIXELS", 0)
    plain = detector()
    want = [plain(frame(w, h)) for w, h in sizes]
    assert any(len(b) < 4 for b in want)                             # a merge happened
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
