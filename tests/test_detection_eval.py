"""Detector evaluation against hand-made cases with known answers, pycocotools against the
project's own matcher, NMS/letterbox geometry, YOLO label parsing and its errors."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from fieldeval.detection.boxes import Letterbox, from_input, letterbox, nms, to_input
from fieldeval.detection.data import DegenerateBoxWarning, Sample, load_yolo_folder, parse_yolo_labels, read_image
from fieldeval.detection.metrics import best_f1_confidence, coco_map, interpolated_ap, prf_at
from fieldeval.errors import FieldevalError


def sample(boxes, truncated=None, w=200, h=100, name="s"):
    b = np.asarray(boxes, float).reshape(-1, 4)
    t = np.zeros(len(b), bool) if truncated is None else np.asarray(truncated, bool)
    return Sample(name, None, b, np.zeros(len(b), np.int64), t, w, h)


def dets(rows):
    """rows: (x0, y0, x1, y1, score) -> (n, 6) with class 0."""
    r = np.asarray(rows, float).reshape(-1, 5)
    return np.column_stack([r, np.zeros(len(r))])


# ---------------------------------------------------------------- known answers

def test_perfect_detections_give_one_everywhere():
    gts = [sample([[10, 10, 50, 40], [100, 20, 150, 90]]), sample([[5, 5, 30, 30]])]
    d = [dets([[10, 10, 50, 40, 0.9], [100, 20, 150, 90, 0.8]]), dets([[5, 5, 30, 30, 0.7]])]
    p = prf_at(gts, d, 0.5)
    assert (p["precision"], p["recall"], p["f1"]) == (1.0, 1.0, 1.0)
    m = coco_map(gts, d)
    assert m["map50"] == pytest.approx(1.0) and m["map50_95"] == pytest.approx(1.0)


def test_shifted_box_below_iou_half_is_a_false_positive_and_a_miss():
    # 40 x 40 box shifted by 20 px: overlap 20 x 40 = 800, union 2400, IoU 1/3 < 0.5
    gts = [sample([[10, 10, 50, 50]])]
    d = [dets([[30, 10, 70, 50, 0.9]])]
    p = prf_at(gts, d, 0.0)
    assert (p["tp"], p["fp"], p["fn"]) == (0, 1, 1)
    assert p["precision"] == 0.0 and p["recall"] == 0.0 and p["f1"] == 0.0
    assert coco_map(gts, d)["map50"] == 0.0
    # shifted by 10 px: IoU 30*40 / (2*1600 - 1200) = 0.6 -> a hit at IoU 0.5, a miss at IoU 0.75
    d2 = [dets([[20, 10, 60, 50, 0.9]])]
    assert prf_at(gts, d2, 0.0)["tp"] == 1
    assert prf_at(gts, d2, 0.0, iou=0.75)["tp"] == 0


def test_average_precision_by_hand():
    """2 plants, detections TP (0.9), FP (0.8), TP (0.7): precision 1 up to recall 0.5,
    then 2/3 up to recall 1; COCO's 101-point AP = (51 * 1 + 50 * 2/3) / 101."""
    gts = [sample([[0, 0, 20, 20], [100, 0, 120, 20]])]
    d = [dets([[0, 0, 20, 20, 0.9], [50, 50, 70, 70, 0.8], [100, 0, 120, 20, 0.7]])]
    expected = (51 + 50 * 2 / 3) / 101
    assert coco_map(gts, d)["map50"] == pytest.approx(expected, abs=1e-12)
    assert interpolated_ap(gts, d) == pytest.approx(expected, abs=1e-12)
    # best F1: t=0.9 -> 2/3, t=0.8 -> 1/2, t=0.7 -> P 2/3, R 1 -> F1 0.8
    conf, f1 = best_f1_confidence(gts, d)
    assert conf == 0.7 and f1 == pytest.approx(0.8)
    assert prf_at(gts, d, 0.85)["f1"] == pytest.approx(2 / 3)
    assert prf_at(gts, d, 0.75)["f1"] == pytest.approx(0.5)


def test_pycocotools_agrees_with_own_matcher_on_a_random_case():
    rng = np.random.default_rng(7)
    gts, d = [], []
    for i in range(12):
        n = int(rng.integers(0, 5))
        xy = rng.uniform(0, 300, (n, 2))
        wh = rng.uniform(10, 60, (n, 2))
        boxes = np.column_stack([xy, xy + wh])
        gts.append(sample(boxes, w=400, h=400, name=str(i)))
        jitter = boxes + rng.normal(0, 6, boxes.shape)
        extra = rng.uniform(0, 350, (int(rng.integers(0, 3)), 2))
        fp = np.column_stack([extra, extra + 30])
        allb = np.vstack([jitter, fp]) if len(fp) else jitter
        allb[:, 2:] = np.maximum(allb[:, 2:], allb[:, :2] + 1)
        d.append(dets(np.column_stack([allb, rng.uniform(0.05, 1, len(allb))])) if len(allb) else np.zeros((0, 6)))
    ours = interpolated_ap(gts, d)
    coco = coco_map(gts, d)["map50"]
    assert 0.2 < coco < 1.0            # a non-trivial case
    assert ours == pytest.approx(coco, abs=1e-9)


def test_truncated_boxes_are_ignored_alike_in_both():
    # a regular plant found, a truncated one found, a truncated one missed
    gts = [sample([[0, 0, 20, 20], [180, 0, 200, 20], [0, 80, 10, 100]], truncated=[False, True, True])]
    d = [dets([[0, 0, 20, 20, 0.9], [180, 0, 200, 20, 0.95]])]
    p = prf_at(gts, d, 0.0, ignore_truncated=True)
    assert (p["tp"], p["fp"], p["fn"]) == (1, 0, 0)
    assert coco_map(gts, d, ignore_truncated=True)["map50"] == pytest.approx(1.0)
    # without ignoring: the missed truncated plant is an FN (recall 2/3)
    p2 = prf_at(gts, d, 0.0, ignore_truncated=False)
    assert (p2["tp"], p2["fp"], p2["fn"]) == (2, 0, 1)
    assert coco_map(gts, d)["map50"] == pytest.approx(interpolated_ap(gts, d))


def test_no_detections_and_no_ground_truth():
    gts = [sample([[0, 0, 20, 20]])]
    assert coco_map(gts, [np.zeros((0, 6))])["map50"] == 0.0
    assert prf_at(gts, [np.zeros((0, 6))], 0.0)["recall"] == 0.0
    assert math.isnan(coco_map([sample([])], [dets([[0, 0, 5, 5, 0.5]])])["map50"])


# ---------------------------------------------------------------- geometry

def test_nms_keeps_the_best_of_overlapping_boxes():
    b = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [20, 20, 30, 30], [0, 0, 10, 10.5]])
    s = np.array([0.8, 0.95, 0.5, 0.7])
    # IoU(0, 1) = 90 / 110 = 0.818; box 3 overlaps 0 (IoU 0.952) and 1 (0.78)
    assert nms(b, s, 0.5).tolist() == [1, 2]
    assert nms(b, s, 0.85).tolist() == [1, 0, 2]
    assert nms(b, s, 0.5, classes=np.array([0, 1, 0, 1])).tolist() == [1, 0, 2]


def test_letterbox_round_trip():
    img = np.zeros((480, 640, 3), np.uint8)
    boxed, lb = letterbox(img, 320)
    assert boxed.shape == (320, 320, 3)
    assert lb == Letterbox(scale=0.5, dx_px=0.0, dy_px=40.0, size_px=320)
    assert (boxed[:40] == 114).all() and (boxed[40:280] == 0).all() and (boxed[280:] == 114).all()
    b = np.array([[10.0, 20.0, 300.0, 470.0]])
    np.testing.assert_allclose(to_input(b, lb), [[5, 50, 150, 275]])
    np.testing.assert_allclose(from_input(to_input(b, lb), lb, 640, 480), b)


# ---------------------------------------------------------------- YOLO labels

def test_labels_without_trailing_newline_and_blank_lines():
    boxes, cls = parse_yolo_labels("0 0.5 0.5 0.2 0.4\n\n1 0.25 0.75 0.1 0.1", "x.txt", 200, 100)
    np.testing.assert_allclose(boxes, [[80, 30, 120, 70], [40, 70, 60, 80]])
    assert cls.tolist() == [0, 1]


@pytest.mark.parametrize("text, needle", [
    ("0 0.5 0.5 0.2", "x.txt:1: expected 5 numbers"),
    ("0 0.5 0.5 0.2 0.2\n0 a 0.5 0.2 0.2", "x.txt:2: not numbers"),
    ("0.5 0.5 0.5 0.2 0.2", "x.txt:1: class '0.5'"),
    ("0 1.5 0.5 0.2 0.2", "x.txt:1: cx cy w h must be normalized"),
])
def test_malformed_labels_name_file_and_line(text, needle):
    with pytest.raises(FieldevalError, match=needle):
        parse_yolo_labels(text, "x.txt", 100, 100)


def test_degenerate_box_dropped_with_warning():
    with pytest.warns(DegenerateBoxWarning, match="y.txt:2"):
        boxes, _ = parse_yolo_labels("0 0.5 0.5 0.2 0.2\n0 0.5 0.5 0.1 0.0\n", "y.txt", 100, 100)
    assert len(boxes) == 1


def _folder(tmp_path, labels: dict[str, str | None], corrupt: str | None = None):
    (tmp_path / "images").mkdir()
    (tmp_path / "labels").mkdir()
    for stem, text in labels.items():
        img = np.full((40, 60, 3), 90, np.uint8)
        cv2.imwrite(str(tmp_path / "images" / f"{stem}.png"), img)
        if text is not None:
            (tmp_path / "labels" / f"{stem}.txt").write_text(text)
    if corrupt:
        (tmp_path / "images" / f"{corrupt}.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    return tmp_path


def test_yolo_folder_empty_and_missing_labels_and_class_names(tmp_path):
    root = _folder(tmp_path, {"a": "0 0.5 0.5 0.5 0.5", "b": "", "c": None})
    (root / "classes.txt").write_text("tobacco\n")
    samples, names = load_yolo_folder(root)
    assert names == ["tobacco"]
    assert [len(s.boxes_px) for s in samples] == [1, 0, 0]
    np.testing.assert_allclose(samples[0].boxes_px, [[15, 10, 45, 30]])


def test_corrupt_image_and_bad_label_name_the_file(tmp_path):
    root = _folder(tmp_path, {"a": "0 0.5 0.5 0.5 0.5"}, corrupt="broken")
    with pytest.raises(FieldevalError, match=r"broken\.jpg: not a readable image"):
        load_yolo_folder(root)
    (root / "images" / "broken.jpg").unlink()
    (root / "labels" / "a.txt").write_text("0 0.5 0.5 0.5 0.5\n3 0.5 0.5 0.5\n")
    with pytest.raises(FieldevalError, match=r"a\.txt:2: expected 5 numbers"):
        load_yolo_folder(root)
    with pytest.raises(FieldevalError, match="no images/ folder"):
        load_yolo_folder(tmp_path / "labels")
    with pytest.raises(FieldevalError, match="no such file"):
        read_image(tmp_path / "nothing.png")
