"""Test-time flip of a fold model (issue 23): does averaging each prediction with that of the
mirrored photo rank held-out plants better?

The network sees the photo and its left-right mirror in one batch of two. A grid detector's
prediction for anchor a in cell (row, col) of the mirror covers the same ground as the one in
cell (row, S - 1 - col) of the photo, so the two are averaged cell for cell: objectness and
class scores as they are, centre x mirrored back (``size - cx``), y, width and height as they
are. NMS and the letterbox then run as for one image (``fieldeval.detection.infer``).

The held-out photos are the ``--fold``-th fold of whole scenes, drawn as
``benchmarks/detector_real_data.py`` draws them (same ``--folds`` and ``--seed``), so a model
that script trained with ``--only-fold K`` (it writes ``<out>.foldK.pt``) is scored on scenes
it never saw. A second variant keeps the union of both views' detections, then NMS. Prints,
for each: P, R, F1 at the model's stored confidence and at the fold's own best one, mAP@50
and mAP@50:95 (pycocotools), and milliseconds per photo on one thread.

Usage: python benchmarks/detector_tta.py --model /tmp/stride32.fold2.pt --fold 2
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))


def flipped_detect(det, image_bgr: np.ndarray, confidence: float) -> np.ndarray:
    """``det.detect`` with each grid prediction averaged with its mirror's (module doc)."""
    from fieldeval.detection.infer import postprocess, to_blob

    blob, lb = to_blob(image_bgr, det.input_size_px)
    pair = np.concatenate([blob, blob[..., ::-1]]).copy()
    xywh, scores = det.raw(pair)              # (2 N, 4), (2 N, C): photo, then mirror
    n = len(xywh) // 2
    s = det.input_size_px // det.stride
    mirror = np.arange(n).reshape(-1, s, s)[..., ::-1].ravel()   # anchor, row, col -> col mirrored
    m_xywh = xywh[n:][mirror].copy()
    m_xywh[:, 0] = det.input_size_px - m_xywh[:, 0]
    return postprocess((xywh[:n] + m_xywh) / 2, (scores[:n] + scores[n:][mirror]) / 2, lb,
                       image_bgr.shape[1], image_bgr.shape[0], confidence=confidence, nms_iou=det.nms_iou)


def union_detect(det, image_bgr: np.ndarray, confidence: float) -> np.ndarray:
    """The photo's detections and the mirror's (mirrored back) together, then NMS: a plant
    found in either view is kept at its higher score."""
    from fieldeval.detection.boxes import nms

    w = image_bgr.shape[1]
    a = det.detect(image_bgr, confidence=confidence)
    b = det.detect(np.ascontiguousarray(image_bgr[:, ::-1]), confidence=confidence)
    b[:, [0, 2]] = w - b[:, [2, 0]]
    both = np.concatenate([a, b])
    return both[nms(both[:, :4], both[:, 4], det.nms_iou)]


def raw_batch(det):
    """``det.raw`` for a batch (GridCnnDetector.raw decodes ``[0]`` only)."""
    from fieldeval.detection.calibration import apply
    from fieldeval.detection.model import decode
    from fieldeval.detection.torch_state import torch_threads

    def raw(blob):
        torch = det._torch
        with torch_threads(det._threads), torch.inference_mode():
            out = decode(det.model(torch.from_numpy(blob)), det.model.anchors, det.stride, det.model.n_classes)
        out = out.reshape(-1, out.shape[-1]).numpy()
        return out[:, :4], apply(out[:, 5:], det.calibration)
    return raw


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    shared = os.environ.get("FIELDEVAL_SHARED_DATA") or str(ROOT.parent / "shared" / "data")
    ap.add_argument("--data", default=str(Path(shared) / "aral-tobacco"))
    ap.add_argument("--model", required=True, help="a fold model of detector_real_data.py --only-fold K")
    ap.add_argument("--fold", type=int, required=True, help="K: the fold that model did not see")
    ap.add_argument("--folds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if not Path(args.data).is_dir():
        raise SystemExit(f"no photos at {args.data} (give --data)")

    from detector_real_data import score

    from fieldeval.detection.data import load_yolo_folder
    from fieldeval.detection.infer import GridCnnDetector
    from fieldeval.detection.metrics import best_f1_confidence
    from fieldeval.detection.scenes import group_folds, scene_groups

    warnings.simplefilter("ignore")
    samples, _ = load_yolo_folder(args.data, classes=["tobacco"])
    groups = scene_groups(samples)
    fold = group_folds(groups, args.folds, args.seed, np.array([len(s.boxes_px) > 1 for s in samples], int))
    held = [s for s, f in zip(samples, fold) if f == args.fold]
    det = GridCnnDetector(args.model, threads=1)
    det.raw = raw_batch(det)
    print(f"{args.model}: fold {args.fold}, {len(held)} photos of {len(set(groups[fold == args.fold]))} scenes; "
          f"stored confidence {det.confidence:.3f}")
    for name, fn in (("plain", lambda img: det.detect(img, confidence=0.001)),
                     ("flip", lambda img: flipped_detect(det, img, 0.001)),
                     ("union", lambda img: union_detect(det, img, 0.001))):
        fn(held[0].image_bgr)                                   # warm-up
        t0 = time.perf_counter()
        dets = [fn(s.image_bgr) for s in held]
        ms = 1e3 * (time.perf_counter() - t0) / len(held)
        at = score(held, dets, det.confidence)
        best, f1_best = best_f1_confidence(held, dets, floor=0.001)
        print(f"{name:5s} P {at['precision']:.3f} R {at['recall']:.3f} F1 {at['f1']:.3f} (at {det.confidence:.3f}) | "
              f"F1 {f1_best:.3f} at the fold's best {best:.3f} | mAP@50 {at['map50']:.3f} mAP@50:95 {at['map50_95']:.3f} | "
              f"{ms:.1f} ms/photo", flush=True)


if __name__ == "__main__":
    main()
