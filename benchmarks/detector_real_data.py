"""Real-data experiment (issue 3): the detectors on the ARAL tobacco photos, validated on
whole scenes the detectors never saw.

The 195 photos come from few scenes, photographed again and again. Scenes are found by
feature matching (:mod:`fieldeval.detection.scenes`: ORB + RANSAC homography, >= 25
inliers, connected components) and split into ``--folds`` folds (seeded, largest scenes
first, balanced by "several plants in view"). For every fold, each detector is fitted on
the other folds only: plain ExG + Otsu (Zhou Eq 1-3, its defaults; nothing to fit), the
improved variant (its parameters chosen on a grid by F1 over the other folds, the flattest
optimum: see ``tune_improved``), and the CNN (trained on the other folds, from scratch or
from ``--init``, ``--minutes`` cap; its own validation split is again whole scenes).
Predictions on the held-out fold are pooled over folds and scored once (P, R, F1 at each
detector's operating point; mAP@50, mAP@50:95 with pycocotools).

Usage: python benchmarks/detector_real_data.py [--data $FIELDEVAL_SHARED_DATA/aral-tobacco]
       [--folds 3] [--minutes 30] [--epochs 300] [--only-fold K] [--init MODEL]
       [--no-cnn | --no-classical] [--train k=v,...] [--augment k=v,...] [--out results.json]
Long: ~20 min on 2 cores for 3 folds with ``--init models/nasir2023_sim.pt`` (early stops);
at most ``folds x minutes`` of training. Run it with ``nice``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

GRID = {"index": [0, 2], "open_px": [21, 27, 35], "close_px": [21, 31], "min_area_px": [2500, 5000],
        "border_area_factor": [0.25, 1.0], "max_texture": [0, 120, 140, 160], "merge_gap_px": [0, 30]}


def improved_grid_counts(samples, section):
    """Every grid point of the improved variant run once over all images: per grid point the
    detections and the per-image (tp, fp, fn), so that tuning on any set of images is a sum."""
    from fieldeval.detection.detectors import classical
    from fieldeval.detection.metrics import matches

    out = []
    for vals in itertools.product(*GRID.values()):
        p = dict(zip(GRID, vals))
        det = classical("exg-improved", {**section, "exg_improved": p})
        dets = [det.detect(s.image_bgr) for s in samples]
        m = matches(samples, dets)
        counts = np.stack([np.bincount(m["frame_index"][m["outcome"] == k], minlength=len(samples))
                           for k in ("tp", "fp", "fn")], axis=1)
        out.append((p, dets, counts))
    return out


def tune_improved(grid, train_idx):
    """The grid point whose neighbourhood (itself and the points one step away in one
    parameter) has the best mean F1 on the training images: a flat optimum, which moves
    less from one set of scenes to another than the sharpest one."""
    keys = list(GRID)
    pos = {tuple(GRID[k].index(p[k]) for k in keys): i for i, (p, _, _) in enumerate(grid)}
    f1 = np.empty(len(grid))
    for i, (_, _, counts) in enumerate(grid):
        tp, fp, fn = counts[train_idx].sum(0)
        f1[i] = 2 * tp / max(2 * tp + fp + fn, 1)
    best = None
    for q, i in pos.items():
        near = [i] + [pos[r] for d in range(len(q)) for step in (-1, 1)
                      if (r := q[:d] + (q[d] + step,) + q[d + 1:]) in pos]
        value = float(f1[near].mean())
        if best is None or value > best[0]:
            best = (value, i)
    p, dets, _ = grid[best[1]]
    return f1[best[1]], p, dets


def overrides(text: str) -> dict:
    """``"a=1,b=0.5"`` -> ``{"a": 1, "b": 0.5}`` (ints stay ints)."""
    out = {}
    for kv in filter(None, text.split(",")):
        k, v = kv.split("=")
        out[k.strip()] = int(v) if v.strip().lstrip("-").isdigit() else float(v)
    return out


def score(samples, dets, conf):
    from fieldeval.detection.metrics import coco_map, prf_at

    m = coco_map(samples, dets)
    p = prf_at(samples, dets, conf)
    return {"precision": p["precision"], "recall": p["recall"], "f1": p["f1"], "map50": m["map50"],
            "map50_95": m["map50_95"], "tp": p["tp"], "fp": p["fp"], "fn": p["fn"], "images": len(samples)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    shared = os.environ.get("FIELDEVAL_SHARED_DATA") or str(ROOT.parent / "shared" / "data")
    ap.add_argument("--data", default=str(Path(shared) / "aral-tobacco"),
                    help="the ARAL photos (default: $FIELDEVAL_SHARED_DATA/aral-tobacco, else ../shared/data/aral-tobacco)")
    ap.add_argument("--folds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--epochs", type=int, default=300)
    ap.add_argument("--only-fold", type=int, default=None)
    ap.add_argument("--no-cnn", action="store_true")
    ap.add_argument("--no-classical", action="store_true")
    ap.add_argument("--init", default="", help="start every fold's CNN from this model (e.g. models/nasir2023_sim.pt)")
    ap.add_argument("--train", default="", help="training overrides, e.g. ema_decay=0.99,val_fraction=0.15")
    ap.add_argument("--augment", default="", help="augmentation overrides, e.g. translate=0.3,min_visible=0.1")
    ap.add_argument("--out", default="detector_real_data.json")
    args = ap.parse_args()

    import torch

    from fieldeval.config import DEFAULTS
    from fieldeval.detection.augment import AugmentConfig
    from fieldeval.detection.data import load_yolo_folder
    from fieldeval.detection.detectors import classical
    from fieldeval.detection.infer import GridCnnDetector
    from fieldeval.detection.scenes import group_folds, scene_groups
    from fieldeval.detection.train import TrainConfig, train

    warnings.simplefilter("ignore")
    samples, _ = load_yolo_folder(args.data, classes=["tobacco"])
    groups = scene_groups(samples)
    multi = np.array([len(s.boxes_px) > 1 for s in samples], int)
    fold = group_folds(groups, args.folds, args.seed, multi)
    section = dict(DEFAULTS["detect"])
    report = {"data": args.data, "images": len(samples), "scenes": int(groups.max() + 1),
              "folds": {int(k): [s.name for s, f in zip(samples, fold) if f == k] for k in range(args.folds)},
              "per_fold": {}, "pooled": {}}
    held: dict[str, list] = {}
    if not args.no_classical:
        t0 = time.perf_counter()
        grid = improved_grid_counts(samples, section)
        print(f"exg-improved grid: {len(grid)} parameter sets over {len(samples)} images in "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    for k in range(args.folds):
        if args.only_fold is not None and k != args.only_fold:
            continue
        tr = [s for s, f in zip(samples, fold) if f != k]
        te = [s for s, f in zip(samples, fold) if f == k]
        res = {}
        if not args.no_classical:
            plain = classical("exg-otsu", section)
            plain_te = [plain.detect(s.image_bgr) for s in te]
            res["exg-otsu"] = (score(te, plain_te, 0.0), {})
            held.setdefault("exg-otsu", []).append((te, plain_te, 0.0))
            fit, params, imp_dets = tune_improved(grid, np.flatnonzero(fold != k))
            imp_te = [imp_dets[i] for i in np.flatnonzero(fold == k)]
            res["exg-improved"] = (score(te, imp_te, 0.0), {"params": params, "train_f1": round(float(fit), 4)})
            held.setdefault("exg-improved", []).append((te, imp_te, 0.0))
        if not args.no_cnn:
            model = Path(args.out).with_suffix(f".fold{k}.pt")
            t0 = time.perf_counter()
            cfg = TrainConfig(epochs=args.epochs, minutes=args.minutes, seed=args.seed, patience_epochs=60,
                              init_from=args.init, augment=AugmentConfig(**overrides(args.augment)),
                              **overrides(args.train))
            header = train(tr, ["tobacco"], model, cfg, progress=False)
            took = time.perf_counter() - t0
            for size in (320, 416):
                det = GridCnnDetector(model, input_size_px=size, threads=2)
                d = [det.detect(s.image_bgr, confidence=0.001) for s in te]
                res[f"cnn-{size}"] = (score(te, d, det.confidence),
                                      {"train_minutes": round(took / 60, 1), "confidence": det.confidence,
                                       "stop": header["training"]["stop"], "best_epoch": header["training"]["best_epoch"]})
                held.setdefault(f"cnn-{size}", []).append((te, d, det.confidence))
        report["per_fold"][k] = {n: {**r, **extra} for n, (r, extra) in res.items()}
        for n, (r, extra) in res.items():
            print(f"fold {k} ({len(te)} images) {n:13s} P {r['precision']:.3f} R {r['recall']:.3f} F1 {r['f1']:.3f} "
                  f"mAP@50 {r['map50']:.3f} mAP@50:95 {r['map50_95']:.3f} {extra}", flush=True)
        torch.set_num_threads(2)
    # pooled: every image scored by the detector fitted without its scene. F1 uses each
    # fold's own operating point (the one its validation split chose)
    for n, parts in held.items():
        allsamp = [s for te, _, _ in parts for s in te]
        alld = [d for _, ds, conf in parts for d in (x[x[:, 4] >= conf] if n.startswith("cnn") else x for x in ds)]
        allmap = [d for _, ds, _ in parts for d in ds]
        from fieldeval.detection.metrics import coco_map, prf_at
        p = prf_at(allsamp, alld, 0.0)
        m = coco_map(allsamp, allmap)
        report["pooled"][n] = {"precision": p["precision"], "recall": p["recall"], "f1": p["f1"],
                               "map50": m["map50"], "map50_95": m["map50_95"], "images": len(allsamp)}
        print(f"pooled {n:13s} P {p['precision']:.3f} R {p['recall']:.3f} F1 {p['f1']:.3f} mAP@50 {m['map50']:.3f} "
              f"mAP@50:95 {m['map50_95']:.3f} ({len(allsamp)} images)", flush=True)
        if n.startswith("cnn"):   # one confidence for all folds, chosen on the pooled held-out predictions
            from fieldeval.detection.metrics import best_f1_confidence
            conf, f1 = best_f1_confidence(allsamp, allmap, floor=0.001)
            report["pooled"][n]["pooled_operating_point"] = {"confidence": conf, "f1": f1}
            print(f"pooled {n:13s} F1 {f1:.3f} at one pooled confidence {conf:.3f} (fieldeval.detection.crossval)",
                  flush=True)
    Path(args.out).write_text(json.dumps(report, indent=1, default=float))
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
