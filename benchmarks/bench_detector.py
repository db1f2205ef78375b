"""Detector speed end to end (issue 3): letterbox/resize, network, decoding, NMS.

Measures frames/s of the CNN at 320 and 416 px (and of the two classical detectors) on the
frames of a sample log (640 x 480), single process, torch/OpenCV on ``--threads`` threads
(default 2), after a warm-up; with a breakdown of the CNN's time per step. The model is
``--model`` (default: the committed models/nasir2023_sim.pt; speed does not depend on the
weights, so without it a freshly initialized network of the default architecture is used).

Usage: python benchmarks/bench_detector.py [--model FILE] [--threads 2] [--repeats 3]
Target: CNN >= 100 FPS at 320 px on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def frames(log: Path, n: int) -> list[np.ndarray]:
    from fieldeval.detection.data import load_log_samples

    samples, _ = load_log_samples([log])
    return [s.image_bgr for s in samples[:n]]


def default_model(tmp: Path) -> Path:
    from fieldeval.detection.checkpoint import save_checkpoint
    from fieldeval.detection.model import GridDetector, default_arch

    arch = default_arch(1, [[20, 20], [40, 40], [80, 80]], 320)
    path = tmp / "init.pt"
    save_checkpoint(path, GridDetector(arch).state_dict(), {"arch": arch, "classes": ["plant"], "input_size_px": 320,
                                                            "confidence": 0.3, "nms_iou": 0.45})
    return path


def fps_of(fn, images, repeats: int) -> float:
    for im in images[:5]:
        fn(im)
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        for im in images:
            fn(im)
        best = max(best, len(images) / (time.perf_counter() - t0))
    return best


def breakdown(det, images) -> dict[str, float]:
    from fieldeval.detection.infer import postprocess, to_blob

    t = {"letterbox": 0.0, "network+decode": 0.0, "threshold+nms": 0.0}
    for im in images:
        t0 = time.perf_counter()
        blob, lb = to_blob(im, det.input_size_px)
        t1 = time.perf_counter()
        xywh, scores = det.raw(blob)
        t2 = time.perf_counter()
        postprocess(xywh, scores, lb, im.shape[1], im.shape[0], confidence=det.confidence, nms_iou=det.nms_iou)
        t3 = time.perf_counter()
        t["letterbox"] += t1 - t0
        t["network+decode"] += t2 - t1
        t["threshold+nms"] += t3 - t2
    return {k: 1000 * v / len(images) for k, v in t.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(ROOT / "models" / "nasir2023_sim.pt"))
    ap.add_argument("--log", default=str(ROOT / "sample_logs" / "nasir2023_tobacco.mcap"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=124)
    args = ap.parse_args()

    import cv2
    import torch

    from fieldeval.detection.detectors import classical
    from fieldeval.detection.infer import GridCnnDetector

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    images = frames(Path(args.log), args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        model = Path(args.model) if Path(args.model).is_file() else default_model(Path(tmp))
        print(f"{len(images)} frames {images[0].shape[1]}x{images[0].shape[0]} from {args.log}; model {model.name}; "
              f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), best of {args.repeats}")
        for size in (320, 416):
            det = GridCnnDetector(model, input_size_px=size, threads=args.threads)
            fps = fps_of(det, images, args.repeats)
            parts = ", ".join(f"{k} {v:.2f} ms" for k, v in breakdown(det, images).items())
            print(f"  cnn {size} px: {fps:7.1f} FPS end to end ({parts})")
    for name in ("exg-otsu", "exg-improved"):
        from fieldeval.config import load_pipeline
        section = load_pipeline(ROOT / "pipelines" / "nasir2023.toml")["detect"]
        print(f"  {name} (640x480, nasir2023 parameters): {fps_of(classical(name, section), images, args.repeats):7.1f} FPS")


if __name__ == "__main__":
    main()
