"""Whole-scene cross-validation, the pooled operating point, and the augmentations for new fields."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_detection_model import SMALL, synthetic

from fieldeval.commands.detection import augment_settings
from fieldeval.detection.augment import AugmentConfig, augment, tilt, white_balance
from fieldeval.detection.calibration import apply, fit_platt, flat_operating_point
from fieldeval.detection.checkpoint import load_checkpoint
from fieldeval.detection.crossval import NMS_IOUS, operating_point, scene_folds, train_cross_validated
from fieldeval.detection.data import Sample
from fieldeval.detection.infer import GridCnnDetector
from fieldeval.detection.train import TrainConfig
from fieldeval.errors import FieldevalError

ROOT = Path(__file__).resolve().parent.parent


def _one_box(name: str) -> Sample:
    return Sample(name, None, np.array([[10.0, 10, 30, 30]]), np.zeros(1, np.int64), np.zeros(1, bool), 64, 64)


def test_operating_point_by_hand():
    """Two images, one plant each. At NMS 0.45 image 0 also keeps a duplicate (score 0.8):
    thresholds 0.9 / 0.8 / 0.6 give F1 2/3, 1/2, 4/5. At NMS 0.3 the duplicate is gone: F1 1
    from the lowest score down, held over a whole window: the pair chosen, at the flat point
    of its calibrated scores."""
    s = [_one_box("a"), _one_box("b")]
    tp = [10, 10, 30, 30]
    dup = [40, 40, 60, 60]
    with_dup = [np.array([[*tp, 0.9, 0], [*dup, 0.8, 0]]), np.array([[*tp, 0.6, 0]])]
    clean = [np.array([[*tp, 0.9, 0]]), np.array([[*tp, 0.6, 0]])]
    op = operating_point(s, {0.45: with_dup, 0.3: clean, 0.6: with_dup})
    assert (op["nms_iou"], op["f1"], op["f1_window_min"]) == (0.3, 1.0, 1.0)
    cal = fit_platt(np.array([0.9, 0.6]), np.array([True, True]))
    assert op["calibration"] == cal
    assert op["confidence"] == flat_operating_point(apply(np.array([0.9, 0.6]), cal), np.ones(2, bool), 2)["confidence"]
    op = operating_point(s, {t: with_dup for t in NMS_IOUS})     # a tie keeps the default NMS IoU
    assert op["nms_iou"] == 0.45 and op["peak_f1"] == 0.8


def test_folds_need_as_many_scenes_as_folds():
    s = synthetic(4, 0)
    for x in s:
        x.group = "one-log"
    with pytest.raises(FieldevalError, match="needs at least 3 scenes.*found 1"):
        scene_folds(s, 3, 0)


def test_cross_validated_model_carries_the_pooled_operating_point(tmp_path):
    samples = synthetic(12, 3)
    for i, s in enumerate(samples):
        s.group = "abc"[i % 3]
    cfg = TrainConfig(input_size_px=64, epochs=2, batch_size=4, seed=0, threads=1, warmup_epochs=0.5,
                      close_mosaic_epochs=0, patience_epochs=100, **SMALL)
    header = train_cross_validated(samples, ["plant"], tmp_path / "m.pt", cfg, folds=3, progress=False,
                                   log=lambda m: None)
    cv = header["cross_validation"]
    op = cv["operating_point"]
    assert (header["confidence"], header["nms_iou"]) == (op["confidence"], op["nms_iou"])
    # every image held out exactly once, each fold a whole scene
    names = [n for f in cv["per_fold"] for n in f["names"]]
    assert sorted(names) == sorted(s.name for s in samples)
    by_name = {s.name: s.group for s in samples}
    assert all(len({by_name[n] for n in f["names"]}) == 1 for f in cv["per_fold"])
    # the pool is the sum of the folds (P/R/F1 from the summed counts, Nasir Eq 12-14)
    tp, fp, fn = (sum(f[k] for f in cv["per_fold"]) for k in ("tp", "fp", "fn"))
    assert tp + fn == sum(len(s.boxes_px) for s in samples)
    assert (cv["pooled"]["tp"], cv["pooled"]["fp"], cv["pooled"]["fn"]) == (tp, fp, fn)
    if tp + fp:     # a 2-epoch model may keep nothing at the calibrated point: F1 undefined (NaN), as prf says
        assert cv["pooled"]["f1"] == pytest.approx(2 * tp / max(2 * tp + fp + fn, 1), abs=1e-4)
    else:
        assert np.isnan(cv["pooled"]["f1"])
    # the final model saw every image, validated on none; the file reads back with that point
    tr = header["training"]
    assert tr["train_images"] == 12 and tr["validation_images"] == 0 and tr["val_map50"] is None
    # ... for the folds' median best epoch of the same schedule
    assert cv["final_epochs"] == max(1, int(np.median([f["best_epoch"] for f in cv["per_fold"]])))
    assert tr["epochs_run"] == cv["final_epochs"] and tr["config"]["epochs"] == cfg.epochs
    file_header, _ = load_checkpoint(tmp_path / "m.pt")
    assert json.dumps(file_header["cross_validation"]["pooled"], sort_keys=True) == json.dumps(cv["pooled"], sort_keys=True)
    det = GridCnnDetector(tmp_path / "m.pt")
    assert (det.confidence, det.nms_iou) == (op["confidence"], op["nms_iou"])
    # the file's scores are the calibrated ones; each fold says how far its own best point lies
    cal = cv["calibration"]
    assert header["calibration"] == {"kind": "platt", "a": cal["a"], "b": cal["b"]} == det.calibration
    blob = np.random.default_rng(0).random((1, 3, 64, 64), np.float32)
    _, calibrated_scores = det.raw(blob)
    det.calibration = None
    _, raw_scores = det.raw(blob)
    assert calibrated_scores == pytest.approx(apply(raw_scores, cal), rel=1e-6)
    for f in cv["per_fold"]:
        assert f["confidence_gap"] == pytest.approx(f["best_confidence"] - op["confidence"], abs=1e-4)
        assert all(np.isnan(f[k]) or 0 <= f[k] <= 1 for k in ("ece_raw", "ece", "ece_cross_fitted"))
    # each fold also scored at the point chosen from the other folds alone; the pool sums them
    without = cv["calibration"]["pooled_chosen_without_fold"]
    for rule, get in (("flat", lambda f: f["chosen_without_fold"]), ("peak", lambda f: f["chosen_without_fold"]["peak"])):
        assert [without[rule][k] for k in ("tp", "fp", "fn")] == [sum(get(f)[k] for f in cv["per_fold"])
                                                                  for k in ("tp", "fp", "fn")]
        assert without[rule]["tp"] + without[rule]["fn"] == sum(len(s.boxes_px) for s in samples)
    assert cal["best_confidence_spread"] == pytest.approx(
        max(f["best_confidence"] for f in cv["per_fold"]) - min(f["best_confidence"] for f in cv["per_fold"]), abs=1e-4)


@pytest.mark.parametrize("seed", range(5))
def test_tilt_moves_the_box_with_the_plant(seed):
    img = np.full((160, 160, 3), 114, np.uint8)
    cv2.rectangle(img, (40, 50), (99, 89), (20, 200, 20), -1)          # pixel edges 40..100, 50..90
    out, boxes = tilt(img, np.array([[40.0, 50, 100, 90]]), np.random.default_rng(seed),
                      AugmentConfig(perspective=0.08))
    ys, xs = np.nonzero((out[..., 1] > 120) & (out[..., 0] < 80))
    assert np.abs(boxes[0] - [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]).max() <= 1.5


def test_white_balance_gains_stay_in_range():
    img = np.full((8, 8, 3), 100, np.uint8)
    rng = np.random.default_rng(0)
    for _ in range(50):
        out = white_balance(img, rng, AugmentConfig(white_balance=0.2))
        assert ((out >= 79) & (out <= 121)).all()
        assert len(np.unique(out.reshape(-1, 3), axis=0)) == 1        # one gain per channel


def test_augmentations_that_are_off_draw_nothing():
    """Off (the defaults) the new augmentations leave the random stream of older settings as it was."""
    s = synthetic(4, 1)
    a, b = np.random.default_rng(7), np.random.default_rng(7)
    augment(s, 0, 64, a, AugmentConfig())
    augment(s, 0, 64, b, AugmentConfig(white_balance=0.0, blur=0.0, perspective=0.0))
    assert a.random() == b.random()
    on = AugmentConfig(white_balance=0.1, blur=1.0, perspective=0.05)
    img, boxes, _ = augment(s, 0, 64, np.random.default_rng(7), on)
    assert img.shape == (64, 64, 3) and ((boxes >= 0) & (boxes <= 64)).all()


def test_augment_settings_from_the_command_line():
    cfg = augment_settings("white_balance=0.15, scale=0.6:1.4,blur=0.3")
    assert (cfg.white_balance, cfg.scale, cfg.blur) == (0.15, (0.6, 1.4), 0.3)
    with pytest.raises(FieldevalError, match="unknown setting 'whitebalance'"):
        augment_settings("whitebalance=0.1")
    with pytest.raises(FieldevalError, match="scale takes a range"):
        augment_settings("scale=0.5")
    with pytest.raises(FieldevalError, match="not a number"):
        augment_settings("blur=lots")


def test_cli_trains_cross_validated_and_eval_shows_the_card(tmp_path, capsys):
    from fieldeval.cli import main

    logs = [str(ROOT / "sample_logs" / f"zhou2021_E{k}.mcap") for k in (1, 2)]
    out = tmp_path / "m.pt"
    assert main(["detector", "train", "--data", *logs, "--every", "12", "--epochs", "1", "--cv-folds", "2",
                 "--input-size", "64", "--threads", "1", "--quiet", "--out", str(out),
                 "--augment", "white_balance=0.1,perspective=0.03"]) == 0
    said = capsys.readouterr().out
    header, _ = load_checkpoint(out)
    assert "pooled held-out F1" in said and header["cross_validation"]["folds"] == 2
    assert header["training"]["augment"]["white_balance"] == 0.1
    assert main(["detector", "eval", "--model", str(out), "--data", logs[0], "--every", "12", "--no-fps",
                 "--quiet"]) == 0
    assert "model card: pooled held-out F1" in capsys.readouterr().out
    assert main(["detector", "train", "--data", logs[0], "--cv-folds", "1", "--out", str(out)]) == 2
    assert "--cv-folds must be 0 (off) or at least 2" in capsys.readouterr().err


@pytest.mark.parametrize("flags,said", [
    (["--obj-iou-ratio", "1.5"], "--obj-iou-ratio must be in [0, 1], got 1.5"),
    (["--freeze-backbone", "5"], "--freeze-backbone applies to a pretrained backbone"),
])
def test_cli_refuses_training_settings_that_cannot_apply(tmp_path, capsys, flags, said):
    from fieldeval.cli import main

    log = str(ROOT / "sample_logs" / "zhou2021_E1.mcap")
    assert main(["detector", "train", "--data", log, "--out", str(tmp_path / "m.pt"), *flags]) == 2
    err = capsys.readouterr().err
    assert said in err and "Traceback" not in err and not (tmp_path / "m.pt").exists()

