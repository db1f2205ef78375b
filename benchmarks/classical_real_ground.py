"""The ``exg-otsu`` detector on real ground (fieldeval issue 9, item 5): real photos at the
scale of a field log, and bare-soil crops of them, before and after the split test and the
ground-distance merge.

Data: ``<shared>/data/aral-tobacco`` (195 real 640 x 480 photos of tobacco seedlings with
grass weeds, cracked soil, shadows; YOLO labels), ``<shared>`` = ``$FIELDEVAL_SHARED_DATA``'s
parent or ``<repo>/../shared``.

* **Photos**: each photo downscaled to 320 x 240 (INTER_AREA) and taken as the frame of a
  downward camera 0.8 m high, fx = fy = 533.33 px, cx = 159.5, cy = 119.5 (1.5 mm/px on the
  ground), as a field log at ``detect_width_px = 320`` decodes it. P / R / F1 at IoU 0.5
  (``fieldeval.evaluation.detection.detection_prf``, COCO-style greedy matching) against the
  tobacco boxes. Grass weeds are vegetation but not labelled: ExG cannot tell them apart,
  so precision here is a floor of what a weeded row gives.
* **Bare soil**: 160 x 120 crops of the 640 x 480 photos (0.75 mm/px, 12 x 9 cm of ground)
  at least 10 px from every label box and with almost no green pixel by an index other than
  ExG (HSV hue 30-90 with saturation >= 50 in at most 0.1 % of the crop; every such crop
  was checked by eye to be soil, shadow, cracks, dry stalks). Also the same crops with a
  green colour cast (G + 12, which puts 8-26 % of soil pixels above ExG 20, as the carrot
  field log of the issue) and with their ExG noise doubled. A detector should give no box.

"before" is the detector as shipped up to this change (floor ``min_exg`` = 20 under Otsu,
Eq 3 in pixels, ``merge_distance_px`` = 30); "after" is the pipeline's ``[detect]`` now.

Usage: python benchmarks/classical_real_ground.py [--data DIR] [--pipeline pipelines/zhou2021.toml]
       [--grid]   (also print F1 over merge_distance_m x merge_min_fill and min_contrast_exg)
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from fieldeval import geometry  # noqa: E402
from fieldeval.config import load_pipeline  # noqa: E402
from fieldeval.detection import exg as D  # noqa: E402
from fieldeval.evaluation.detection import detection_prf  # noqa: E402
from fieldeval.frames.detector import make_detector  # noqa: E402
from fieldeval.sections import Detect  # noqa: E402

W, H = 320, 240
FX = FY = 533.33
CX, CY = 159.5, 119.5
CAM_H_M = 0.8


def default_data() -> Path:
    env = os.environ.get("FIELDEVAL_SHARED_DATA")
    base = Path(env) if env else ROOT.parent / "shared" / "data"
    return base / "aral-tobacco"


def labels(path: Path, w: int, h: int) -> np.ndarray:
    """YOLO label file -> (n, 4) pixel-edge boxes in an image of w x h."""
    rows = []
    for line in path.read_text().splitlines():
        if line.strip():
            _, cx, cy, bw, bh = map(float, line.split())
            rows.append([(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h])
    return np.array(rows, float).reshape(-1, 4)


def camera_ground(fx: float, cx: float, cy: float, height_m: float = CAM_H_M):
    """Downward pinhole camera (Nasir Eq 1-5) for images of the size the photos are used at."""
    K = geometry.intrinsic_matrix(fx, fx, cx, cy)
    R = geometry.camera_rotation(0.0)
    C = geometry.camera_centre(height_m)
    return lambda u, v: geometry.pixel_to_ground(np.asarray(u) - 0.5, np.asarray(v) - 0.5, K, R, C)


def before_detector(merge_distance_px: float = 30.0, min_area_px: int = 40, min_exg: float = 20.0):
    """The exg-otsu detector as shipped before issue 9 (floor under Otsu, Eq 3 in pixels)."""

    def detect(img: np.ndarray) -> np.ndarray:
        mask = D.otsu_mask(D.excess_green(img), min_exg)
        _, _, st, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        st = st[1:][st[1:, 4] >= min_area_px]
        if len(st) == 0:
            return np.zeros((0, 5))
        x, y, w, h, a = (st[:, k].astype(float) for k in range(5))
        b = D.merge_by_centre_distance(np.column_stack([x, y, x + w, y + h, a]), merge_distance_px)
        return np.column_stack([b[:, :4], np.clip(b[:, 4] / np.maximum((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]), 1), 0, 1)])

    return detect


def after_detector(params: dict, to_ground, **over):
    return make_detector(Detect(**{**params, **over, "detector": "exg-otsu"}), 1.0, to_ground)


def load_photos(data: Path):
    out = []
    for f in sorted(glob.glob(str(data / "images" / "*.jpg"))):
        img = cv2.resize(cv2.imread(f), (W, H), interpolation=cv2.INTER_AREA)
        out.append((img, labels(Path(f.replace("images", "labels")).with_suffix(".txt"), W, H)))
    return out


def bare_crops(data: Path, max_green: float = 0.001):
    """160 x 120 soil crops of the 640 x 480 photos (see the module doc)."""
    crops = []
    for f in sorted(glob.glob(str(data / "images" / "*.jpg"))):
        big = cv2.imread(f)
        h, w = big.shape[:2]
        lab = labels(Path(f.replace("images", "labels")).with_suffix(".txt"), w, h)
        for y0 in range(0, h - 120 + 1, 60):
            for x0 in range(0, w - 160 + 1, 80):
                if len(lab) and ((lab[:, 0] < x0 + 170) & (lab[:, 2] > x0 - 10)
                                 & (lab[:, 1] < y0 + 130) & (lab[:, 3] > y0 - 10)).any():
                    continue
                c = big[y0:y0 + 120, x0:x0 + 160]
                hsv = cv2.cvtColor(c, cv2.COLOR_BGR2HSV)
                green = ((hsv[..., 0] >= 30) & (hsv[..., 0] <= 90) & (hsv[..., 1] >= 50)).mean()
                if green <= max_green:
                    crops.append(c.copy())
    return crops


def cast(img: np.ndarray, dg: int = 12) -> np.ndarray:
    """A green colour cast: G + dg (ExG + 2 dg for every pixel)."""
    out = img.astype(np.int16)
    out[..., 1] += dg
    return np.clip(out, 0, 255).astype(np.uint8)


def noisier(img: np.ndarray, factor: float = 2.0) -> np.ndarray:
    """Each pixel's colour deviation from its grey level times ``factor`` (ExG spread x factor)."""
    f = img.astype(np.float32)
    grey = f.mean(axis=2, keepdims=True)
    return np.clip(grey + factor * (f - grey), 0, 255).astype(np.uint8)


def touches(b: np.ndarray, gt: np.ndarray) -> bool:
    """Whether box ``b`` overlaps any labelled plant (else it is on a weed or soil)."""
    return bool(len(gt)) and bool(((gt[:, 0] < b[2]) & (gt[:, 2] > b[0]) & (gt[:, 1] < b[3]) & (gt[:, 3] > b[1])).any())


def score(detector, photos, weeded: bool = False) -> dict:
    """P / R / F1 at IoU 0.5; ``weeded``: detections that touch no labelled plant are left
    out (as if the weeds were gone: what remains judges splitting and merging)."""
    det_rows, gt_rows = [], []
    for k, (img, gt) in enumerate(photos):
        for b in detector(img):
            if weeded and not touches(b, gt):
                continue
            det_rows.append((k, *b[:4], b[4]))
        for b in gt:
            gt_rows.append((k, *b, k * 100 + len(gt_rows), False))
    cols = ["frame_index", "x_min_px", "y_min_px", "x_max_px", "y_max_px"]
    dets = pd.DataFrame(det_rows, columns=cols + ["score"])
    gts = pd.DataFrame(gt_rows, columns=cols + ["plant_id", "truncated"])
    return detection_prf(dets, gts, 0.5, frame_indices=range(len(photos)))


def bare_counts(detector, crops) -> tuple[int, int]:
    """(crops with a box, boxes in all)."""
    n = [len(detector(c)) for c in crops]
    return sum(1 for k in n if k), sum(n)


def fmt(r: dict) -> str:
    return f"P {r['precision']:.3f}  R {r['recall']:.3f}  F1 {r['f1']:.3f}  (tp {r['tp']}, fp {r['fp']}, fn {r['fn']})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=default_data())
    ap.add_argument("--pipeline", type=Path, default=ROOT / "pipelines" / "zhou2021.toml")
    ap.add_argument("--grid", action="store_true")
    args = ap.parse_args()
    if not (args.data / "images").is_dir():
        sys.exit(f"no photos under {args.data}/images (set --data or FIELDEVAL_SHARED_DATA)")
    params = load_pipeline(args.pipeline).detect.to_dict()
    photos = load_photos(args.data)
    crops = bare_crops(args.data)
    sets = {"bare": crops, "bare + green cast": [cast(c) for c in crops],
            "bare, noise x2": [noisier(c) for c in crops],
            "bare, cast + noise x2": [cast(noisier(c)) for c in crops]}
    g_photo = camera_ground(FX, CX, CY)
    g_crop = camera_ground(2 * FX, 79.5, 59.5)          # 0.75 mm/px, the crops' native scale
    exg = np.concatenate([D.excess_green_signed(c).ravel() for c in sets["bare + green cast"]])
    print(f"{len(photos)} photos at {W}x{H} (1.5 mm/px); {len(crops)} bare-soil crops 160x120 (0.75 mm/px); "
          f"with the cast {100 * (exg > 20).mean():.1f} % of soil pixels have ExG > 20")
    print(f"[detect] now: { {k: params[k] for k in sorted(params) if k != 'exg_improved'} }")
    for name, before, after in (("before", before_detector(), None), ("after", None, params)):
        if before is None:
            det_p, det_c = after_detector(after, g_photo), after_detector(after, g_crop)
        else:
            det_p = det_c = before
        print(f"{name:6s} photos: {fmt(score(det_p, photos))}")
        print(f"{name:6s} photos, weeded: {fmt(score(det_p, photos, weeded=True))}")
        for label, cs in sets.items():
            hit, n = bare_counts(det_c, cs)
            print(f"{name:6s} {label:24s}: {hit}/{len(cs)} crops with a box, {n} boxes")
    if args.grid:
        for d_m in (0.0, 0.03, 0.06, 0.10, 0.15):
            line = [f"merge_distance_m {d_m:.2f}:"]
            for fill in (0.0, 0.2, 0.3, 0.4, 0.5):
                r = score(after_detector(params, g_photo, merge_distance_m=d_m, merge_min_fill=fill), photos, True)
                line.append(f"fill>={fill:.1f} F1w {r['f1']:.3f}")
            print("  ".join(line))
        for c in (20, 25, 30, 35, 40):
            r = score(after_detector(params, g_photo, min_contrast_exg=c), photos)
            hit = [bare_counts(after_detector(params, g_crop, min_contrast_exg=c), cs)[0] for cs in sets.values()]
            print(f"min_contrast_exg {c}: photos F1 {r['f1']:.3f} R {r['recall']:.3f}; bare crops with a box {hit}")


if __name__ == "__main__":
    main()
