"""The CNN in the pipeline (model path resolution, cache key, deterministic detect stage),
``fieldeval detector train`` / ``eval`` end to end on tiny data, and their errors."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from logfactory import write_tiny_log
from test_detection_model import SMALL, synthetic

from fieldeval.commands import detection as cli
from fieldeval.config import load_pipeline
from fieldeval.detection.train import TrainConfig, train
from fieldeval.errors import FieldevalError
from fieldeval.logs.reader import open_log
from fieldeval.pipeline import stage_key
from fieldeval.stages.detect import detect as detect_stage
from fieldeval.stages.read import read as read_stage

ROOT = Path(__file__).resolve().parent.parent


def run_cli(*argv: str) -> int:
    p = argparse.ArgumentParser(prog="fieldeval")
    sub = p.add_subparsers(dest="command")
    cli.add_subcommands(sub)
    args = p.parse_args(list(argv))
    return args.func(args)


def yolo_folder(root: Path, samples) -> Path:
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    for s in samples:
        cv2.imwrite(str(root / "images" / f"{s.name}.png"), s.image_bgr)
        lines = [f"0 {(b[0] + b[2]) / 2 / s.width_px:.6f} {(b[1] + b[3]) / 2 / s.height_px:.6f} "
                 f"{(b[2] - b[0]) / s.width_px:.6f} {(b[3] - b[1]) / s.height_px:.6f}" for b in s.boxes_px]
        (root / "labels" / f"{s.name}.txt").write_text("\n".join(lines))     # no trailing newline
    (root / "classes.txt").write_text("plant\n")
    return root


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("model")
    samples = synthetic(10, 0)
    cfg = TrainConfig(input_size_px=64, epochs=2, batch_size=4, seed=0, threads=1, close_mosaic_epochs=0, **SMALL)
    train(samples[:8], ["plant"], d / "tiny.pt", cfg, val_samples=samples[8:], progress=False, log=lambda m: None)
    return d / "tiny.pt"


def cnn_pipeline(folder: Path, model_line: str) -> Path:
    text = (ROOT / "pipelines" / "zhou2021.toml").read_text()
    assert 'detector = "exg-otsu"' in text
    text = text.replace('detector = "exg-otsu"', f'detector = "cnn"\n{model_line}\nthreads = 1', 1)
    path = folder / "cnn.toml"
    path.write_text(text)
    return path


def test_pipeline_resolves_the_model_next_to_it_and_hashes_it(tmp_path, tiny_model):
    shutil.copy(tiny_model, tmp_path / "m.pt")
    cfg = load_pipeline(cnn_pipeline(tmp_path, 'model = "m.pt"'))
    assert Path(cfg.detect.model) == (tmp_path / "m.pt").resolve()
    import hashlib
    assert cfg.detect.model_sha256 == hashlib.sha256((tmp_path / "m.pt").read_bytes()).hexdigest()
    key1 = stage_key(detect_stage, cfg, {"log": "x"})
    with open(tmp_path / "m.pt", "ab") as f:            # a different model file, same name
        f.write(b"\0")
    key2 = stage_key(detect_stage, load_pipeline(tmp_path / "cnn.toml"), {"log": "x"})
    assert key1 != key2


def test_pipeline_without_the_model_file_says_where_it_looked(tmp_path):
    with pytest.raises(FieldevalError, match=r"cnn\.toml:\d+: \[detect\]\.model: model file 'nope\.pt' not found"):
        load_pipeline(cnn_pipeline(tmp_path, 'model = "nope.pt"'))
    (tmp_path / "cnn.toml").write_text((tmp_path / "cnn.toml").read_text().replace('model = "nope.pt"\n', ""))
    with pytest.raises(FieldevalError, match="needs model"):
        load_pipeline(tmp_path / "cnn.toml")


def test_detect_stage_with_the_cnn_is_deterministic(tmp_path, tiny_model):
    shutil.copy(tiny_model, tmp_path / "m.pt")
    cfg = load_pipeline(cnn_pipeline(tmp_path, 'model = "m.pt"\nconfidence = 0.001'))
    write_tiny_log(tmp_path / "log.mcap", 8)
    outs = []
    for _ in range(2):
        with open_log(tmp_path / "log.mcap") as log:
            outs.append(detect_stage.func(read_stage.func(log, cfg), log, cfg))
    a, b = outs
    assert (a["frames"]["status"] == "ok").all() and len(a["frames"]) == 8
    assert len(a["detections"]) > 0
    assert a["detections"].equals(b["detections"])


def test_cli_train_and_eval_end_to_end(tmp_path, capsys):
    data = yolo_folder(tmp_path / "data", synthetic(12, 3))
    assert run_cli("detector", "train", "--data", str(data), "--out", str(tmp_path / "m.pt"), "--epochs", "2",
                   "--input-size", "64", "--batch-size", "4", "--threads", "1", "--quiet") == 0
    assert (tmp_path / "m.pt").is_file()
    assert run_cli("detector", "eval", "--model", str(tmp_path / "m.pt"), "--data", str(data),
                   "--json", str(tmp_path / "e.json"), "--threads", "1") == 0
    res = json.loads((tmp_path / "e.json").read_text())
    for k in ("precision", "recall", "f1", "map50", "map50_95", "fps"):
        assert k in res
    assert res["images"] == 12 and res["threads"] == 1 and res["input_size_px"] == 64
    # the synthetic 128 x 96 images stand for 0.64 m x 0.48 m of ground (5 mm/px, discs of 10-20 cm):
    # exg-otsu's 5 cm merge distance is 10 px, less than two disjoint discs' centres ever are apart
    assert run_cli("detector", "eval", "--detector", "exg-otsu", "--data", str(data), "--json",
                   str(tmp_path / "c.json"), "--no-fps", "--mm-per-px", "5") == 0
    res = json.loads((tmp_path / "c.json").read_text())
    assert res["fps"] is None and res["recall"] > 0.9       # green discs on brown soil: ExG finds them
    out = capsys.readouterr().out
    assert "mAP@50" in out and "exg-otsu" in out
    # at the ARAL photos' scale (0.75 mm/px, the default) 5 cm is 67 px: neighbouring discs merge
    assert run_cli("detector", "eval", "--detector", "exg-otsu", "--data", str(data), "--json",
                   str(tmp_path / "d.json"), "--no-fps") == 0
    assert json.loads((tmp_path / "d.json").read_text())["recall"] < res["recall"]
    with pytest.raises(FieldevalError, match="--mm-per-px must be a positive number"):
        run_cli("detector", "eval", "--detector", "exg-otsu", "--data", str(data), "--mm-per-px", "0")


def test_log_samples_carry_the_ground_truth_boxes(tmp_path):
    from fieldeval.detection.data import load_log_samples

    tiny = write_tiny_log(tmp_path / "log.mcap", 10)
    gt = tiny.tables["gt_boxes"]
    samples, classes = load_log_samples([tmp_path / "log.mcap"])
    assert len(samples) == 10 and classes == ["plant"]
    boxes = np.vstack([s.boxes_px for s in samples])
    # ground truth has pixel centres at integers; samples use pixel edges (+0.5)
    np.testing.assert_allclose(boxes, gt[["x_min_px", "y_min_px", "x_max_px", "y_max_px"]].to_numpy() + 0.5)
    assert np.concatenate([s.truncated for s in samples]).tolist() == gt["truncated"].tolist()
    assert {s.group for s in samples} == {"log.mcap"}
    assert run_cli("detector", "eval", "--detector", "exg-otsu", "--data", str(tmp_path / "log.mcap"),
                   "--json", str(tmp_path / "e.json"), "--no-fps") == 0
    res = json.loads((tmp_path / "e.json").read_text())
    assert res["images"] == 10 and res["boxes"] == len(gt)
    assert res["tp"] + res["fn"] == int((~gt["truncated"]).sum())     # truncated boxes are ignored


def test_cli_errors_name_the_file(tmp_path):
    data = yolo_folder(tmp_path / "data", synthetic(3, 1))
    (data / "images" / "bad.jpg").write_bytes(b"\xff\xd8\xff garbage")
    with pytest.raises(FieldevalError, match=r"bad\.jpg: not a readable image"):
        run_cli("detector", "eval", "--detector", "exg-otsu", "--data", str(data))
    with pytest.raises(FieldevalError, match="model .*nothing.pt: no such file"):
        run_cli("detector", "eval", "--model", str(tmp_path / "nothing.pt"), "--data", str(data))


def test_table5_rows_keep_timing_apart(tmp_path, tiny_model):
    from fieldeval.papers.nasir2023_table5 import COLUMNS, table5_rows

    write_tiny_log(tmp_path / "log.mcap", 6)
    section = {**load_pipeline(ROOT / "pipelines" / "zhou2021.toml").detect.to_dict(), "model": str(tiny_model),
               "threads": 1}
    rows, fps_rows = table5_rows([tmp_path / "log.mcap"], section, sizes_px=(64, 128))
    assert [r["model"].split()[0] for r in rows] == ["exg-otsu", "exg-improved", "cnn", "cnn", "paper:"]
    assert [r["input_size_px"] for r in rows[2:4]] == [64, 128]
    assert all(set(r) == set(COLUMNS) for r in rows)          # no fps among the byte-compared columns
    assert rows[-1]["map50"] == 0.91 and rows[-1]["f1"] == 0.872
    assert all(r["fps"] > 0 for r in fps_rows[:-1]) and fps_rows[-1]["fps"] == 67.0
    again, _ = table5_rows([tmp_path / "log.mcap"], section, sizes_px=(64, 128), fps=False)
    assert again == rows


def test_model_files_record_their_training_domain(tmp_path, tiny_model, capsys):
    from fieldeval.detection.checkpoint import load_checkpoint
    from fieldeval.detection.detectors import model_domain

    assert load_checkpoint(tiny_model)[0]["domain"] == "real"          # images, not logs
    header, _ = load_checkpoint(ROOT / "models" / "nasir2023_sim.pt")   # written before the field existed
    assert "domain" not in header and model_domain(header) == "sim"     # trained on .mcap logs only
    assert model_domain({"training": {"data": "photos/ sim.mcap"}}) is None
    data = yolo_folder(tmp_path / "data", synthetic(6, 5))
    assert run_cli("detector", "train", "--data", str(data), "--out", str(tmp_path / "s.pt"), "--epochs", "1",
                   "--input-size", "64", "--batch-size", "4", "--threads", "1", "--quiet", "--domain", "sim") == 0
    assert load_checkpoint(tmp_path / "s.pt")[0]["domain"] == "sim"
    captured = capsys.readouterr()
    assert "domain sim" in captured.out and "stopped: schedule complete, after 1 epochs in" in captured.out
    assert "train: stopped after 1 epochs (schedule complete) in" in captured.err


def test_a_sim_only_model_that_finds_nothing_on_green_frames_says_so(tmp_path):
    """The domain test (detectors.DomainWatch): green discs on soil, which ExG's trust test
    sees as vegetation; a sim-only model that finds nothing in them warns once, the same model
    finding boxes, or a model trained on real photos, does not."""
    from fieldeval.detection.detectors import SIM_CHECK_FRAMES, DomainWarning, has_vegetation, load_model
    from fieldeval.detection.evaluate import evaluate_detector

    samples = synthetic(SIM_CHECK_FRAMES + 5, 7)
    assert all(has_vegetation(s.image_bgr) for s in samples)
    soil = np.full((96, 128, 3), (50, 80, 120), np.uint8)
    assert not has_vegetation(soil)
    cfg = TrainConfig(input_size_px=64, epochs=1, batch_size=4, seed=0, threads=1, close_mosaic_epochs=0, **SMALL)
    train(samples[:8], ["plant"], tmp_path / "sim.pt", cfg, val_samples=samples[8:10], progress=False,
          log=lambda m: None, domain="sim")
    blind = load_model(tmp_path / "sim.pt", confidence=1.01, threads=1)          # finds nothing
    assert blind.domain == "sim"
    with pytest.warns(DomainWarning, match=rf"sim\.pt was trained on simulated frames only and finds no plant in "
                                           rf"{SIM_CHECK_FRAMES} of the {SIM_CHECK_FRAMES} frames"):
        res = evaluate_detector(blind, samples, fps=False, where="discs")
    assert res["domain"] == "sim" and res["domain_warning"].startswith("discs: model sim.pt")
    seeing = load_model(tmp_path / "sim.pt", confidence=0.0, threads=1)         # boxes in every frame
    assert evaluate_detector(seeing, samples, fps=False)["domain_warning"] is None
    train(samples[:8], ["plant"], tmp_path / "real.pt", cfg, val_samples=samples[8:10], progress=False,
          log=lambda m: None)
    assert evaluate_detector(load_model(tmp_path / "real.pt", confidence=1.01, threads=1), samples,
                             fps=False)["domain_warning"] is None
