"""``fieldeval detector eval``: a detector over a data set, with Nasir Table 5's figures.

P, R, F1 (Eq 12-14) at the detector's operating confidence (for a fieldeval model the
one that maximized F1 on its validation split, recorded in the model file), mAP@50 and
mAP@50:95 (pycocotools) over all detections down to ``MAP_FLOOR``, and ``fps``: images
per second of the detector end to end (letterbox, network, decoding, NMS; for the
classical ones the whole segmentation) at the operating confidence, single process, on
the thread count reported. Truncated ground-truth boxes (logs) are ignored the COCO way.
Both passes show a progress bar on a terminal (``progress``).
"""

from __future__ import annotations

import sys
import time

import numpy as np
from tqdm import tqdm

from .data import Sample
from .metrics import coco_map, prf_at

MAP_FLOOR = 0.001


def _bar(items, desc: str, progress: bool):
    return tqdm(items, desc=desc, unit="image", leave=False, file=sys.stderr,
                disable=not (progress and sys.stderr.isatty()))


def run_detector(detector, samples: list[Sample], confidence: float | None = None, *,
                 progress: bool = False) -> list[np.ndarray]:
    """Detections ``(n, 6)`` of every sample (``confidence`` overrides the detector's)."""
    return [detector.detect(s.image_bgr, confidence=confidence) for s in _bar(samples, "detector eval", progress)]


def measure_fps(detector, samples: list[Sample], *, max_images: int = 200, warmup: int = 3,
                progress: bool = False) -> float:
    """Images per second over (up to) ``max_images`` samples after ``warmup`` calls."""
    imgs = [s.image_bgr for s in samples[:max_images]]
    for im in imgs[:warmup]:
        detector.detect(im)
    t0 = time.perf_counter()
    for im in _bar(imgs, "timing", progress):
        detector.detect(im)
    dt = time.perf_counter() - t0
    return len(imgs) / dt if dt > 0 else float("nan")


def evaluate_detector(detector, samples: list[Sample], *, n_classes: int = 1, iou: float = 0.5,
                      ignore_truncated: bool = True, fps: bool = True, fps_images: int = 200,
                      progress: bool = False, where: str = "") -> dict:
    """The figures of ``fieldeval detector eval`` (module docstring); the timing pass runs
    over the first ``fps_images`` samples. A model trained on simulated frames only that
    finds next to nothing in frames with plants gets one warning line and ``domain_warning``
    (:class:`.detectors.DomainWatch`); ``where`` names the data in it."""
    from .detectors import DomainWatch

    floor = MAP_FLOOR if getattr(detector, "input_size_px", None) else None
    dets = run_detector(detector, samples, confidence=floor, progress=progress)
    conf = float(getattr(detector, "confidence", 0.0) or 0.0)
    watch = DomainWatch(detector, where or "detector eval")
    for s, d in zip(samples, dets):
        if watch.done:
            break
        watch.see(s.image_bgr, int((d[:, 4] >= conf).sum()) if len(d) else 0)
    warning = watch.finish()
    m = coco_map(samples, dets, n_classes=n_classes, ignore_truncated=ignore_truncated)
    p = prf_at(samples, dets, conf, iou=iou, ignore_truncated=ignore_truncated, n_classes=n_classes)
    out = {"precision": p["precision"], "recall": p["recall"], "f1": p["f1"], "map50": m["map50"],
           "map50_95": m["map50_95"], "tp": p["tp"], "fp": p["fp"], "fn": p["fn"], "confidence": conf,
           "iou_threshold": iou, "images": len(samples), "boxes": int(sum(len(s.boxes_px) for s in samples)),
           "ignore_truncated": ignore_truncated, "input_size_px": getattr(detector, "input_size_px", None),
           "threads": getattr(detector, "threads", None), "domain": getattr(detector, "domain", None),
           "domain_warning": warning}
    out["fps"] = measure_fps(detector, samples, max_images=fps_images, progress=progress) if fps else None
    return out
