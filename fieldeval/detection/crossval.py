"""Whole-scene cross-validation of the grid detector, and an operating point that transfers.

A confidence picked on one small validation split fits those few scenes; on new fields
it is off (issue 11: held-out mAP@50 0.82 but F1 0.65). Here every image is predicted by a
model trained without its scene (:func:`.scenes.group_folds`), the held-out predictions of
all folds are pooled, and the confidence and NMS IoU are the pair that maximizes the pooled
F1 (Nasir Eq 12). The model file trained on all images then carries that operating point and
the figures per fold (header ``cross_validation``).
"""

from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import FieldevalError
from .data import Sample
from .scenes import group_folds, scene_groups
from .train import TrainConfig, train

#: NMS IoU thresholds tried for the operating point; the first is the default, kept on ties.
NMS_IOUS = (0.45, 0.3, 0.6)
#: Scores below this are never kept (the pooled predictions start here).
SCORE_FLOOR = 0.001


def scene_folds(samples: list[Sample], k: int, seed: int, groups: np.ndarray | None = None) -> np.ndarray:
    """Fold (0..k-1) of every sample: whole scenes (``groups``, default
    :func:`.scenes.scene_groups`), balanced by "several plants in view" so that the few
    crowded scenes land in different folds."""
    groups = scene_groups(samples) if groups is None else groups
    n_scenes = int(groups.max()) + 1 if len(groups) else 0
    if n_scenes < k:
        raise FieldevalError(f"cross-validation over {k} folds needs at least {k} scenes (logs, or groups of photos "
                             f"of one spot), found {n_scenes} in {len(samples)} images")
    multi = np.array([len(s.boxes_px) > 1 for s in samples], np.int64)
    return group_folds(groups, k, seed, multi)


def _held_out(model_path: Path, samples: list[Sample], threads: int) -> dict[float, list[np.ndarray]]:
    """Detections ``(n, 6)`` of the model file on the samples down to :data:`SCORE_FLOOR`,
    one list per NMS IoU of :data:`NMS_IOUS` (the file as deployed: fused BN, float16 weights)."""
    from .infer import GridCnnDetector, postprocess, to_blob

    det = GridCnnDetector(model_path, threads=threads)
    out: dict[float, list[np.ndarray]] = {t: [] for t in NMS_IOUS}
    for s in samples:
        blob, lb = to_blob(s.image_bgr, det.input_size_px)
        xywh, scores = det.raw(blob)
        for t in NMS_IOUS:
            out[t].append(postprocess(xywh, scores, lb, s.width_px, s.height_px, confidence=SCORE_FLOOR, nms_iou=t))
    return out


def _figures(samples: list[Sample], dets: list[np.ndarray], confidence: float, n_classes: int) -> dict:
    """P, R, F1 at ``confidence``; mAP@50, mAP@50:95 (pycocotools) of all detections."""
    from .metrics import coco_map, prf_at

    p = prf_at(samples, dets, confidence, n_classes=n_classes)
    m = coco_map(samples, dets, n_classes=n_classes)
    return {"images": len(samples), "precision": round(p["precision"], 4), "recall": round(p["recall"], 4),
            "f1": round(p["f1"], 4), "map50": round(m["map50"], 4), "map50_95": round(m["map50_95"], 4),
            "tp": p["tp"], "fp": p["fp"], "fn": p["fn"]}


def operating_point(samples: list[Sample], dets_by_nms: dict[float, list[np.ndarray]], n_classes: int = 1) -> dict:
    """``{"confidence", "nms_iou", "f1"}``: the pair that maximizes F1 over the (pooled)
    detections, ties to the earlier NMS IoU of :data:`NMS_IOUS` and the higher confidence."""
    from .metrics import best_f1_confidence

    best = None
    for t in NMS_IOUS:
        conf, f1 = best_f1_confidence(samples, dets_by_nms[t], n_classes=n_classes, floor=SCORE_FLOOR)
        if best is None or f1 > best["f1"]:
            best = {"confidence": round(conf, 6), "nms_iou": t, "f1": round(f1, 4)}
    return best


def cross_validate(samples: list[Sample], classes: list[str], cfg: TrainConfig, *, folds: int = 3,
                   work_dir: str | Path | None = None, progress: bool = False, log=None) -> dict:
    """Train one model per fold on the other folds (``cfg``, its own validation split again
    whole scenes), predict the held-out fold, pool, choose :func:`operating_point`, and score
    each fold and the pool at it. The record that goes into the final model's header."""
    say = log or (lambda m: None)
    groups = scene_groups(samples)
    fold = scene_folds(samples, folds, cfg.seed, groups)
    # scenes are found once: each fold's own validation split reuses them (a subset of whole
    # scenes has the same components) instead of matching its photos again
    samples = [s if s.group else replace(s, meta={**s.meta, "scene": f"scene-{g}"}) for s, g in zip(samples, groups)]
    pooled_samples: list[Sample] = []
    pooled: dict[float, list[np.ndarray]] = {t: [] for t in NMS_IOUS}
    per_fold = []
    with tempfile.TemporaryDirectory(prefix="fieldeval-cv-", dir=work_dir) as tmp:
        for k in range(folds):
            tr = [s for s, f in zip(samples, fold) if f != k]
            te = [s for s, f in zip(samples, fold) if f == k]
            say(f"cross-validation: fold {k + 1}/{folds}: training on {len(tr)} images, holding out {len(te)}")
            path = Path(tmp) / f"fold{k}.pt"
            header = train(tr, classes, path, cfg, progress=progress, log=say)
            dets = _held_out(path, te, cfg.threads)
            pooled_samples += te
            for t in NMS_IOUS:
                pooled[t] += dets[t]
            tr_rec = header["training"]
            per_fold.append({"fold": k, "images": len(te), "scenes": int(len(np.unique(scene_groups(te)))),
                             "names": [s.name for s in te], "_dets": dets, "_samples": te,
                             "best_epoch": tr_rec["best_epoch"], "epochs_run": tr_rec["epochs_run"],
                             "stop": tr_rec["stop"], "train_minutes": round(tr_rec["train_seconds"] / 60, 1),
                             "own_confidence": header["confidence"]})
    op = operating_point(pooled_samples, pooled, len(classes))
    for rec in per_fold:
        rec.update(_figures(rec.pop("_samples"), rec.pop("_dets")[op["nms_iou"]], op["confidence"], len(classes)))
    pooled_fig = _figures(pooled_samples, pooled[op["nms_iou"]], op["confidence"], len(classes))
    say(f"cross-validation: pooled held-out F1 {pooled_fig['f1']:.3f}, mAP@50 {pooled_fig['map50']:.3f} at "
        f"confidence {op['confidence']:.3f}, NMS IoU {op['nms_iou']}")
    return {"folds": folds, "split": "whole scenes (ORB + RANSAC homography), balanced by several plants in view",
            "seed": cfg.seed, "operating_point": op, "pooled": pooled_fig, "per_fold": per_fold}


def train_cross_validated(samples: list[Sample], classes: list[str], out_path: str | Path, cfg: TrainConfig, *,
                          folds: int = 3, data_label: str = "", progress: bool = True, log=None,
                          domain: str | None = None) -> dict:
    """:func:`cross_validate`, then train on every sample and write the model with the
    pooled operating point and the cross-validated figures in its header; returns the header.

    The fold models are the weights of their best validation epoch; with nothing held out,
    the final model takes the weights after the folds' median best epoch of the same
    schedule (``final_epochs`` in the record), so that the procedure the figures describe is
    the one that made the model."""
    cv = cross_validate(samples, classes, cfg, folds=folds, progress=progress, log=log)
    cv["final_epochs"] = max(1, int(np.median([f["best_epoch"] for f in cv["per_fold"]])))
    final = replace(cfg, val_fraction=0.0, stop_epoch=cv["final_epochs"])
    return train(samples, classes, out_path, final, data_label=data_label, progress=progress, log=log,
                 domain=domain, cross_validation=cv)
