"""The committed real-photo model ``models/tobacco_real.pt`` and the pipeline that runs it.

Its header must carry what the card in models/README.md states (domain, data, the whole-scene
cross-validation and the operating point chosen from it). On the real-photo log of
tests/realfield.py (ARAL photos tiled along a track, written with mcap directly) the CNN must
find the plants and stay silent about its domain. That log is
made of the photos the model was trained on: an in-sample check that the model, its
operating point and the pipeline work together, not a measure of generalisation (that is the
cross-validation's job). The sim-only model must do far worse on it.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import realfield
from conftest import aral_tobacco_present, skip_reason

from fieldeval.config import load_pipeline
from fieldeval.detection.checkpoint import load_checkpoint
from fieldeval.detection.detectors import DomainWarning
from fieldeval.run import run_log

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "models" / "tobacco_real.pt"


def test_header_records_the_cross_validated_operating_point():
    header, _ = load_checkpoint(MODEL)
    cv = header["cross_validation"]
    assert header["domain"] == "real" and header["training"]["train_images"] == 195
    assert (header["confidence"], header["nms_iou"]) == (cv["operating_point"]["confidence"],
                                                         cv["operating_point"]["nms_iou"])
    assert cv["folds"] == 3 and sum(f["images"] for f in cv["per_fold"]) == 195
    names = [n for f in cv["per_fold"] for n in f["names"]]
    assert len(set(names)) == 195                       # every photo held out exactly once
    tp, fp, fn = (sum(f[k] for f in cv["per_fold"]) for k in ("tp", "fp", "fn"))
    assert (cv["pooled"]["tp"], cv["pooled"]["fp"], cv["pooled"]["fn"]) == (tp, fp, fn)
    # issue 23: calibrated scores, the flat point and how far each fold's own best lies from it
    assert header["calibration"] == {k: cv["calibration"][k] for k in ("kind", "a", "b")}
    op = cv["operating_point"]
    assert op["f1_window_min"] <= op["f1"] <= op["peak_f1"] and op["window"] == 0.1
    for f in cv["per_fold"]:
        assert abs(f["best_confidence"] - op["confidence"] - f["confidence_gap"]) < 1e-3
    assert cv["calibration"]["ece_cross_fitted"] < cv["calibration"]["ece_raw"]


def test_real_pipeline_runs_the_real_model():
    cfg = load_pipeline(ROOT / "pipelines" / "nasir2023_real.toml")
    assert cfg.detect.detector == "cnn" and Path(cfg.detect.model).resolve() == MODEL.resolve()
    nasir = load_pipeline(ROOT / "pipelines" / "nasir2023.toml")
    assert cfg.rig == nasir.rig and cfg.schedule == nasir.schedule and cfg.actuate == nasir.actuate


def _cnn_pipeline(model: Path) -> str:
    """The real-photo log's own rig (zhou2021.toml) with the CNN detector."""
    text = realfield.PIPELINE_FILE.read_text()
    return text.replace('detector = "exg-otsu"', f'detector = "cnn"\nmodel = "{model}"\nthreads = 1')


@pytest.mark.skipif(not aral_tobacco_present(), reason=skip_reason())
def test_real_model_on_the_real_photo_log(tmp_path):
    log = realfield.write_tobacco_log(tmp_path / "tobacco_real.mcap")
    (tmp_path / "real.toml").write_text(_cnn_pipeline(MODEL))
    (tmp_path / "sim.toml").write_text(_cnn_pipeline(ROOT / "models" / "nasir2023_sim.pt"))
    with warnings.catch_warnings():
        warnings.simplefilter("error", DomainWarning)
        real = run_log(log.path, tmp_path / "real", pipeline=str(tmp_path / "real.toml")).metrics
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DomainWarning)
        sim = run_log(log.path, tmp_path / "sim", pipeline=str(tmp_path / "sim.toml")).metrics
    # measured: F1 0.76 (P 0.76, 64 FP / 65 FN over 405 frames), correct spray 0.87; sim model F1 0.0
    assert real["detection"]["f1"] >= 0.70, real["detection"]
    assert real["detection"]["f1"] > sim["detection"]["f1"] + 0.5
    assert real["correct_spray"]["rate"] >= 0.80
