"""Whole-scene cross-validation of the grid detector, and an operating point that transfers.

A confidence picked on one small validation split fits those few scenes; on new fields
it is off (issue 11: held-out mAP@50 0.82 but F1 0.65; issue 23: a confidence at the peak
of the pooled F1 fell on the steep side of the curve on new scenes). Here every image is
predicted by a model trained without its scene (:func:`.scenes.group_folds`), the held-out
predictions of all folds are pooled, the scores are calibrated on them (Platt) and the
operating point is the calibrated confidence and NMS IoU whose F1 holds best over a window
of confidences (:mod:`.calibration`). The model file trained on all images then carries
the calibration, that operating point and the figures per fold (header ``cross_validation``),
with how far each fold's own best confidence lies from the chosen one.
"""

from __future__ import annotations

import io
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import FieldevalError
from .calibration import FIT_FLOOR, apply, calibrated, expected_calibration_error, fit_platt, flat_operating_point, labelled
from .data import Sample
from .metrics import best_f1_confidence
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
    from .metrics import coco_map, prf_at  # pycocotools: imported when scoring

    p = prf_at(samples, dets, confidence, n_classes=n_classes)
    m = coco_map(samples, dets, n_classes=n_classes)
    return {"images": len(samples), "precision": round(p["precision"], 4), "recall": round(p["recall"], 4),
            "f1": round(p["f1"], 4), "map50": round(m["map50"], 4), "map50_95": round(m["map50_95"], 4),
            "tp": p["tp"], "fp": p["fp"], "fn": p["fn"]}


def operating_point(samples: list[Sample], dets_by_nms: dict[float, list[np.ndarray]], n_classes: int = 1) -> dict:
    """For each NMS IoU of :data:`NMS_IOUS`: a Platt calibration fitted on the (pooled)
    detections, then the flat operating point on the calibrated scores
    (:func:`.calibration.flat_operating_point`); the NMS IoU whose worst F1 over the window
    is highest wins (ties: the earlier). ``{"confidence" (calibrated), "nms_iou", "f1",
    "f1_window_min", "window", "peak_confidence", "peak_f1", "calibration"}``."""
    best = None
    for t in NMS_IOUS:
        scores, tp, n_gt = labelled(samples, dets_by_nms[t], n_classes=n_classes)
        cal = fit_platt(scores, tp)
        op = flat_operating_point(apply(scores, cal), tp, n_gt)
        if best is None or op["f1_window_min"] > best["f1_window_min"]:
            best = {**op, "nms_iou": t, "calibration": cal}
    return best


def _chosen_without(per_fold: list[dict], k: int, n_classes: int) -> dict:
    """Fold ``k`` scored at the operating point (calibration, confidence, NMS IoU) that
    :func:`operating_point` chooses from the other folds' pooled detections alone: how the
    rule transfers to scenes it never saw; also at the peak of the same calibrated F1."""
    from .metrics import prf_at

    others = [f for j, f in enumerate(per_fold) if j != k]
    samples = [s for f in others for s in f["_samples"]]
    op = operating_point(samples, {t: [d for f in others for d in f["_dets"][t]] for t in NMS_IOUS}, n_classes)
    dets = calibrated(per_fold[k]["_dets"][op["nms_iou"]], op["calibration"])
    flat = prf_at(per_fold[k]["_samples"], dets, op["confidence"], n_classes=n_classes)
    peak = prf_at(per_fold[k]["_samples"], dets, op["peak_confidence"], n_classes=n_classes)
    return {"confidence": op["confidence"], "nms_iou": op["nms_iou"],
            **{k2: flat[k2] for k2 in ("tp", "fp", "fn")}, "f1": round(flat["f1"], 4),
            "peak_confidence": op["peak_confidence"], "peak": {k2: peak[k2] for k2 in ("tp", "fp", "fn")},
            "f1_at_peak": round(peak["f1"], 4)}


def _pooled_without(per_fold: list[dict]) -> dict:
    """Pooled P/R/F1 when every fold is scored at the point chosen without it (flat and peak rules)."""
    from ..evaluation.detection import prf

    out = {}
    for name, get in (("flat", lambda f: f["chosen_without_fold"]), ("peak", lambda f: f["chosen_without_fold"]["peak"])):
        tp, fp, fn = (sum(get(f)[k] for f in per_fold) for k in ("tp", "fp", "fn"))
        p, r, f1 = prf(tp, fp, fn)
        out[name] = {"precision": round(p, 4), "recall": round(r, 4), "f1": round(f1, 4), "tp": tp, "fp": fp, "fn": fn}
    return out


def _transfer(per_fold: list[dict], op: dict, n_classes: int) -> dict:
    """Each fold scored at the one operating point (its held-out detections calibrated by the
    pooled fit), its own best confidence and the gap to the chosen one, its ECE raw, with the
    pooled calibration and cross-fitted (calibration fitted on the other folds only), and at
    the point chosen without it (:func:`_chosen_without`); and the pooled ECEs. Fills the
    fold records in place; returns the pooled calibration record."""
    nms, cal = op["nms_iou"], op["calibration"]
    raw = [labelled(f["_samples"], f["_dets"][nms], n_classes=n_classes) for f in per_fold]
    without = [_chosen_without(per_fold, k, n_classes) for k in range(len(per_fold))]
    crossed = []
    for k, rec in enumerate(per_fold):
        rec["chosen_without_fold"] = without[k]
        te, dets = rec.pop("_samples"), calibrated(rec.pop("_dets")[nms], cal)
        rec.update(_figures(te, dets, op["confidence"], n_classes))
        own_c, own_f1 = best_f1_confidence(te, dets, n_classes=n_classes, floor=SCORE_FLOOR)
        others = [r for j, r in enumerate(raw) if j != k]
        fit = fit_platt(np.concatenate([r[0] for r in others]), np.concatenate([r[1] for r in others]))
        crossed.append((apply(raw[k][0], fit), raw[k][1]))
        rec.update(best_confidence=round(own_c, 4), best_f1=round(own_f1, 4),
                   confidence_gap=round(own_c - op["confidence"], 4),
                   ece_raw=round(expected_calibration_error(*raw[k][:2]), 4),
                   ece=round(expected_calibration_error(apply(raw[k][0], cal), raw[k][1]), 4),
                   ece_cross_fitted=round(expected_calibration_error(*crossed[k]), 4))
    every = [np.concatenate([r[i] for r in raw]) for i in (0, 1)]
    gaps = [f["confidence_gap"] for f in per_fold]
    return {**cal, "fitted_on": f"pooled held-out detections scored >= {FIT_FLOOR} at NMS IoU {nms}",
            "ece_raw": round(expected_calibration_error(*every), 4),
            "ece": round(expected_calibration_error(apply(every[0], cal), every[1]), 4),
            "ece_cross_fitted": round(expected_calibration_error(np.concatenate([c[0] for c in crossed]),
                                                                 np.concatenate([c[1] for c in crossed])), 4),
            "best_confidence_spread": round(max(f["best_confidence"] for f in per_fold)
                                            - min(f["best_confidence"] for f in per_fold), 4),
            "largest_confidence_gap": max(gaps, key=abs), "pooled_chosen_without_fold": _pooled_without(per_fold)}


def save_held_out(path: str | Path, names: list[str], dets_by_nms: dict[float, list[np.ndarray]]) -> Path:
    """The pooled held-out detections as ``.npz``: ``names`` (image order) and, per NMS IoU
    ``t``, ``nms_<t>`` ``(n, 7)`` rows ``image, x_min, y_min, x_max, y_max, score, class``
    (raw scores), so that the operating point can be studied without training again."""
    from ..io import atomic_write_bytes

    arrays = {"names": np.array(names)}
    for t, dets in dets_by_nms.items():
        rows = [np.column_stack([np.full(len(d), i), np.asarray(d, float).reshape(-1, 6)]) for i, d in enumerate(dets)]
        arrays[f"nms_{t}"] = np.concatenate(rows) if rows else np.zeros((0, 7))
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def cross_validate(samples: list[Sample], classes: list[str], cfg: TrainConfig, *, folds: int = 3,
                   work_dir: str | Path | None = None, progress: bool = False, log=None,
                   held_out_path: str | Path | None = None) -> dict:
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
    if held_out_path:
        save_held_out(held_out_path, [x.name for x in pooled_samples], pooled)
    op = operating_point(pooled_samples, pooled, len(classes))
    calibration = _transfer(per_fold, op, len(classes))
    pooled_fig = _figures(pooled_samples, calibrated(pooled[op["nms_iou"]], op["calibration"]), op["confidence"],
                          len(classes))
    say(f"cross-validation: pooled held-out F1 {pooled_fig['f1']:.3f}, mAP@50 {pooled_fig['map50']:.3f} at "
        f"calibrated confidence {op['confidence']:.3f} (F1 >= {op['f1_window_min']:.3f} within "
        f"+-{op['window']}), NMS IoU {op['nms_iou']}; ECE {calibration['ece_raw']:.3f} raw, "
        f"{calibration['ece_cross_fitted']:.3f} calibrated (cross-fitted)")
    return {"folds": folds, "split": "whole scenes (ORB + RANSAC homography), balanced by several plants in view",
            "seed": cfg.seed, "operating_point": {k: v for k, v in op.items() if k != "calibration"},
            "calibration": calibration, "pooled": pooled_fig, "per_fold": per_fold}


def train_cross_validated(samples: list[Sample], classes: list[str], out_path: str | Path, cfg: TrainConfig, *,
                          folds: int = 3, data_label: str = "", progress: bool = True, log=None,
                          domain: str | None = None, held_out_path: str | Path | None = None) -> dict:
    """:func:`cross_validate`, then train on every sample and write the model with the
    pooled operating point and the cross-validated figures in its header; returns the header.

    The fold models are the weights of their best validation epoch; with nothing held out,
    the final model takes the weights after the folds' median best epoch of the same
    schedule (``final_epochs`` in the record), so that the procedure the figures describe is
    the one that made the model."""
    cv = cross_validate(samples, classes, cfg, folds=folds, progress=progress, log=log, held_out_path=held_out_path)
    cv["final_epochs"] = max(1, int(np.median([f["best_epoch"] for f in cv["per_fold"]])))
    final = replace(cfg, val_fraction=0.0, stop_epoch=cv["final_epochs"])
    return train(samples, classes, out_path, final, data_label=data_label, progress=progress, log=log,
                 domain=domain, cross_validation=cv)
