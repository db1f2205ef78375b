"""fieldeval.detection.exg.components: OpenCV's BBDT labelling gives what the default
``cv2.connectedComponentsWithStats(connectivity=8)`` gives (labels, order, stats), and the
components are those of an independent labelling (scipy.ndimage.label, 8-connected)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import ndimage

from fieldeval.detection.exg import components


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
