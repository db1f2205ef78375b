"""``fieldeval detector eval``: a detector over a data set, with Nasir Table 5's figures.

P, R, F1 (Eq 12-14) at the detector's operating confidence (for a fieldeval model the
one that maximized F1 on its validation split, recorded in the model file), mAP@50 and
mAP@50:95 (pycocotools) over all detections down to ``MAP_FLOOR``, and ``fps``: images
per second of the detector end to end (letterbox, network, decoding, NMS; for the
classical ones the whole segmentation) at the operating confidence, single process, on
the thread count reported. Truncated ground-truth boxes (logs) are ignored the COCO way.
"""

from __future__ import annotations

import time

import numpy as np

from .data import Sample
from .metrics import coco_map, prf_at

MAP_FLOOR = 0.001


def run_detector(detector, samples: list[Sample], confidence: float | None = None) -> list[np.ndarray]:
    return [detector.detect(s.image_bgr, confidence=confidence) for s in samples]


def measure_fps(detector, samples: list[Sample], *, max_images: int = 200, warmup: int = 3) -> float:
    """Images per second over (up to) ``max_images`` samples after ``warmup`` calls."""
    imgs = [s.image_bgr for s in samples[:max_images]]
    for im in imgs[:warmup]:
        detector.detect(im)
    t0 = time.perf_counter()
    for im in imgs:
        detector.detect(im)
    dt = time.perf_counter() - t0
    return len(imgs) / dt if dt > 0 else float("nan")


def evaluate_detector(detector, samples: list[Sample], *, n_classes: int = 1, iou: float = 0.5,
                      ignore_truncated: bool = True, fps: bool = True, fps_images: int = 200) -> dict:
    """The figures of ``fieldeval detector eval`` (module docstring); the timing pass runs
    over the first ``fps_images`` samples."""
    floor = MAP_FLOOR if getattr(detector, "input_size_px", None) else None
    dets = run_detector(detector, samples, confidence=floor)
    conf = float(getattr(detector, "confidence", 0.0) or 0.0)
    m = coco_map(samples, dets, n_classes=n_classes, ignore_truncated=ignore_truncated)
    p = prf_at(samples, dets, conf, iou=iou, ignore_truncated=ignore_truncated, n_classes=n_classes)
    out = {"precision": p["precision"], "recall": p["recall"], "f1": p["f1"], "map50": m["map50"],
           "map50_95": m["map50_95"], "tp": p["tp"], "fp": p["fp"], "fn": p["fn"], "confidence": conf,
           "iou_threshold": iou, "images": len(samples), "boxes": int(sum(len(s.boxes_px) for s in samples)),
           "ignore_truncated": ignore_truncated, "input_size_px": getattr(detector, "input_size_px", None),
           "threads": getattr(detector, "threads", None)}
    out["fps"] = measure_fps(detector, samples, max_images=fps_images) if fps else None
    return out
