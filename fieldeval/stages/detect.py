"""detect: plant boxes in pixels for every frame (Zhou et al. 2021, Eq 1-3).

A detector is any callable ``image_bgr (H x W x 3 uint8) -> (n, 5) float array`` of
``x_min, y_min, x_max, y_max, score`` in pixel-edge coordinates of the image it was given
(pixel i covers [i, i+1), as OpenCV's component stats and COCO boxes). The stage converts
them to the camera model's convention, where pixel centres sit at integers, at full
resolution: ``u = r * edge - 0.5`` for a decode reduction r. The classical
one is ExG + Otsu + connected components + merging by centre distance; a learned detector
plugs in through :func:`make_detector`.
"""

from __future__ import annotations

import itertools
import sys
from typing import Callable

import cv2
import numpy as np
import pandas as pd
from tqdm import tqdm

from ..errors import FieldevalError
from ..logs import roles
from ..pipeline import stage

Detector = Callable[[np.ndarray], np.ndarray]

_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}


def excess_green(image_bgr: np.ndarray) -> np.ndarray:
    """ExG = 2G - R - B (Eq 1), clipped to 0..255 as uint8 (soil and shadows go to 0)."""
    b, g, r = cv2.split(image_bgr)
    exg = cv2.subtract(cv2.add(g, g, dtype=cv2.CV_16S), cv2.add(r, b, dtype=cv2.CV_16S), dtype=cv2.CV_16S)
    return cv2.convertScaleAbs(np.maximum(exg, 0))


def otsu_mask(exg: np.ndarray, min_threshold: float) -> np.ndarray:
    """Foreground mask B of Eq 2 with Otsu's threshold T_h.

    On a frame with no plant Otsu still splits the soil noise in two; ``min_threshold``
    (an ExG floor) keeps such frames empty.
    """
    t_otsu, _ = cv2.threshold(exg, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    _, mask = cv2.threshold(exg, max(t_otsu, min_threshold), 255, cv2.THRESH_BINARY)
    return mask


def merge_by_centre_distance(boxes: np.ndarray, max_distance_px: float) -> np.ndarray:
    """Merge boxes whose centres are closer than ``max_distance_px`` (Eq 3), until stable.

    ``boxes`` is (n, 4+) with x_min, y_min, x_max, y_max first; extra columns are summed
    (used for foreground pixel counts). The order of the result is deterministic.
    """
    boxes = np.asarray(boxes, float)
    changed = True
    while changed and len(boxes) > 1:
        changed = False
        c = np.column_stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2])
        d = np.hypot(c[:, None, 0] - c[None, :, 0], c[:, None, 1] - c[None, :, 1])
        np.fill_diagonal(d, np.inf)
        parent = np.arange(len(boxes))

        def find(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for i, j in zip(*np.nonzero(np.triu(d < max_distance_px))):
            ri, rj = find(i), find(j)
            if ri != rj:
                parent[max(ri, rj)] = min(ri, rj)
                changed = True
        if changed:
            groups: dict[int, list[int]] = {}
            for i in range(len(boxes)):
                groups.setdefault(find(i), []).append(i)
            merged = []
            for root in sorted(groups):
                g = boxes[groups[root]]
                merged.append(np.concatenate([[g[:, 0].min(), g[:, 1].min(), g[:, 2].max(), g[:, 3].max()],
                                              g[:, 4:].sum(axis=0)]))
            boxes = np.array(merged)
    return boxes


def exg_otsu_detector(*, merge_distance_px: float, min_area_px: int, min_exg: float) -> Detector:
    """The classical detector of Zhou et al. (Eq 1-3). Score = foreground fill of the box."""

    def detect(image_bgr: np.ndarray) -> np.ndarray:
        mask = otsu_mask(excess_green(image_bgr), min_exg)
        n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_16U if mask.size < 65535 * 64 else cv2.CV_32S)
        st = stats[1:]
        st = st[st[:, cv2.CC_STAT_AREA] >= min_area_px]
        if len(st) == 0:
            return np.zeros((0, 5))
        x, y, w, h, area = (st[:, k].astype(float) for k in range(5))
        boxes = merge_by_centre_distance(np.column_stack([x, y, x + w, y + h, area]), merge_distance_px)
        fill = boxes[:, 4] / np.maximum((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), 1.0)
        return np.column_stack([boxes[:, :4], np.clip(fill, 0.0, 1.0)])

    return detect


def make_detector(params: dict, scale: float = 1.0) -> Detector:
    """The detector named by ``[detect].detector``; pixel thresholds are given at full
    resolution and scaled by ``scale`` (decode reduction)."""
    if params["detector"] == "exg-otsu":
        return exg_otsu_detector(merge_distance_px=params["merge_distance_px"] * scale,
                                 min_area_px=max(1, int(round(params["min_area_px"] * scale * scale))),
                                 min_exg=params["min_exg"])
    if params["detector"] == "exg-improved":
        from ..detection.classical import exg_improved_detector, params_from

        return exg_improved_detector(**params_from(params, scale))
    if params["detector"] == "cnn":
        # the network letterboxes whatever it is given: no pixel thresholds to scale
        from ..detection.detectors import pipeline_cnn

        return pipeline_cnn(params)
    raise FieldevalError(f"[detect].detector = {params['detector']!r} is not built in this version "
                         "(available: 'exg-otsu', 'exg-improved', 'cnn')")


def decode_frame(frame: roles.Frame, reduction: int) -> np.ndarray | None:
    """BGR image of a frame, decoded at 1/reduction size (DCT-domain for JPEG); None if undecodable."""
    if isinstance(frame.data, np.ndarray):
        img = frame.data
        return img if reduction == 1 else cv2.resize(img, None, fx=1 / reduction, fy=1 / reduction,
                                                     interpolation=cv2.INTER_AREA)
    buf = np.frombuffer(frame.data, np.uint8)
    if buf.size == 0:
        return None
    return cv2.imdecode(buf, _REDUCED[reduction])


def decode_reduction_for(frame: roles.Frame | None, params: dict) -> int:
    """``[detect].decode_reduction``, or for ``"auto"`` the largest of 1, 2, 4, 8 that keeps
    the decoded width at least ``detect_width_px`` (JPEG decodes 2-8x smaller almost for free)."""
    r = params["decode_reduction"]
    if r != "auto":
        return int(r)
    img = decode_frame(frame, 1) if frame is not None else None
    if img is None:
        return 1
    width = img.shape[1]
    return max([k for k in (1, 2, 4, 8) if width / k >= params["detect_width_px"]] or [1])


@stage(version=2, sections=("topics", "detect"))
def detect(log, cfg) -> dict:
    """Detect plants in every frame. Outputs ``frames`` (one row per frame with its status)
    and ``detections`` (boxes in full-resolution pixels)."""
    params = cfg["detect"]
    topic = cfg["topics"]["frames"]
    roles.require(log, cfg["topics"], "frames")
    frames_iter = roles.iter_frames(log, topic)
    first = next(frames_iter, None)
    reduction = decode_reduction_for(first, params)
    detector = make_detector(params, 1.0 / reduction)
    frame_rows, det_rows = [], []
    frames = itertools.chain([first] if first else [], frames_iter)
    total = log.topics()[topic].message_count
    for frame in tqdm(frames, total=total, unit="frame", desc="detect", leave=False, disable=not sys.stderr.isatty()):
        img = decode_frame(frame, reduction)
        if img is None:
            frame_rows.append((frame.index, frame.stamp_ns, frame.log_time_ns, 0, 0, "undecodable", 0))
            continue
        boxes = detector(img)
        h, w = img.shape[:2]
        frame_rows.append((frame.index, frame.stamp_ns, frame.log_time_ns, w * reduction, h * reduction, "ok", len(boxes)))
        for b in boxes:
            x0, y0, x1, y1 = (float(c) * reduction - 0.5 for c in b[:4])
            det_rows.append((frame.index, frame.stamp_ns, x0, y0, x1, y1, float(b[4])))
    frames = pd.DataFrame(frame_rows, columns=["frame_index", "stamp_ns", "log_time_ns", "width_px",
                                               "height_px", "status", "n_detections"])
    frames = frames.astype({"frame_index": "int64", "stamp_ns": "int64", "log_time_ns": "int64",
                            "width_px": "int64", "height_px": "int64", "n_detections": "int64"})
    detections = pd.DataFrame(det_rows, columns=["frame_index", "stamp_ns", "x_min_px", "y_min_px",
                                                 "x_max_px", "y_max_px", "score"])
    detections = detections.astype({"frame_index": "int64", "stamp_ns": "int64"})
    return {"frames": frames, "detections": detections}
