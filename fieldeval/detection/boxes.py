"""Letterboxing, box conversions and non-maximum suppression (OpenCV's NMSBoxes).

Boxes are ``x_min, y_min, x_max, y_max`` in pixel-edge coordinates (pixel i covers
[i, i+1)), the convention of COCO and of :mod:`fieldeval.stages.detect`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

PAD_VALUE = 114  # grey padding, as the YOLO family uses


@dataclass(frozen=True, slots=True)
class Letterbox:
    """How an image was fitted into the square network input: ``input = image * scale + (dx, dy)``."""
    scale: float
    dx_px: float
    dy_px: float
    size_px: int


def letterbox(image_bgr: np.ndarray, size_px: int) -> tuple[np.ndarray, Letterbox]:
    """Resize keeping the aspect ratio so the longer side is ``size_px``, pad to a square
    ``size_px`` x ``size_px`` with grey, content centred."""
    h, w = image_bgr.shape[:2]
    scale = size_px / max(h, w)
    nw, nh = max(1, int(round(w * scale))), max(1, int(round(h * scale)))
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    resized = image_bgr if (nw, nh) == (w, h) else cv2.resize(image_bgr, (nw, nh), interpolation=interp)
    left, top = (size_px - nw) // 2, (size_px - nh) // 2
    out = cv2.copyMakeBorder(resized, top, size_px - nh - top, left, size_px - nw - left,
                             cv2.BORDER_CONSTANT, value=(PAD_VALUE,) * 3)
    # the effective scale per axis differs from `scale` by the rounding of nw, nh; use the exact one
    return out, Letterbox(scale=float(nw / w), dx_px=float(left), dy_px=float(top), size_px=size_px)


def to_input(boxes: np.ndarray, lb: Letterbox) -> np.ndarray:
    """Image boxes -> network-input boxes."""
    b = np.asarray(boxes, float).reshape(-1, 4) * lb.scale
    return b + np.array([lb.dx_px, lb.dy_px, lb.dx_px, lb.dy_px])


def from_input(boxes: np.ndarray, lb: Letterbox, width_px: int, height_px: int) -> np.ndarray:
    """Network-input boxes -> image boxes, clipped to the image."""
    b = (np.asarray(boxes, float).reshape(-1, 4) - np.array([lb.dx_px, lb.dy_px, lb.dx_px, lb.dy_px])) / lb.scale
    b[:, [0, 2]] = b[:, [0, 2]].clip(0.0, width_px)
    b[:, [1, 3]] = b[:, [1, 3]].clip(0.0, height_px)
    return b


def cxcywh_to_xyxy(b: np.ndarray) -> np.ndarray:
    b = np.asarray(b, float).reshape(-1, 4)
    half = b[:, 2:4] / 2
    return np.concatenate([b[:, :2] - half, b[:, :2] + half], axis=1)


def nms(boxes_xyxy: np.ndarray, scores: np.ndarray, iou_threshold: float, classes: np.ndarray | None = None,
        max_detections: int = 300) -> np.ndarray:
    """Indices kept by greedy NMS (OpenCV ``dnn.NMSBoxes``; per class with
    ``NMSBoxesBatched`` when ``classes`` is given), best score first."""
    b = np.asarray(boxes_xyxy, np.float64).reshape(-1, 4)
    s = np.asarray(scores, np.float64).reshape(-1)
    if len(b) == 0:
        return np.zeros(0, np.int64)
    # OpenCV's rect IoU uses width = x_max - x_min (no +1): pixel-edge boxes as given
    rects = np.column_stack([b[:, 0], b[:, 1], b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]])
    if classes is None or len(np.unique(classes)) == 1:
        keep = cv2.dnn.NMSBoxes(rects.tolist(), s.tolist(), 0.0, float(iou_threshold))
    else:
        keep = cv2.dnn.NMSBoxesBatched(rects.tolist(), s.tolist(), np.asarray(classes, np.int32).tolist(),
                                       0.0, float(iou_threshold))
    keep = np.asarray(keep, np.int64).reshape(-1)
    # NMSBoxes returns them sorted by descending score; make ties deterministic (lower index first)
    order = np.lexsort((keep, -s[keep]))
    return keep[order][:max_detections]
