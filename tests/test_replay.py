"""Replays of the committed sample logs: determinism, caching, formats, simulator truth."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest
from logfactory import convert_log
from numeric import assert_runs_agree

from fieldeval.run import run_log

SAMPLES = Path(__file__).resolve().parent.parent / "sample_logs"
E1 = SAMPLES / "zhou2021_E1.mcap"


def deterministic_part(metrics_path: Path) -> dict:
    m = json.loads(metrics_path.read_text())
    m.pop("performance")
    return m


def tables_bytes(run_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((run_dir / "tables").glob("*.parquet"))}


@pytest.fixture(scope="module")
def e1_runs(tmp_path_factory):
    """E1 replayed cold twice (separate caches) and once warm."""
    d = tmp_path_factory.mktemp("e1")
    run_log(E1, d / "a")
    run_log(E1, d / "b")
    warm = run_log(E1, d / "a2", cache_dir=d / "a" / ".fieldeval-cache").metrics
    return d, warm


def test_same_log_same_bytes(e1_runs):
    d, _ = e1_runs
    a = (d / "a" / "metrics.json").read_text()
    b = (d / "b" / "metrics.json").read_text()
    strip = lambda s: {k: v for k, v in json.loads(s).items() if k != "performance"}  # noqa: E731
    assert strip(a) == strip(b)
    ja = json.dumps(strip(a), sort_keys=True)
    assert ja == json.dumps(strip(b), sort_keys=True)
    assert tables_bytes(d / "a") == tables_bytes(d / "b")


def test_warm_run_equals_cold_and_uses_cache(e1_runs):
    d, warm = e1_runs
    assert all(warm["performance"]["stages_from_cache"].values())
    assert deterministic_part(d / "a" / "metrics.json") == deterministic_part(d / "a2" / "metrics.json")
    assert tables_bytes(d / "a") == tables_bytes(d / "a2")


def test_changing_an_evaluation_parameter_reruns_only_evaluate(tmp_path, e1_runs):
    d, _ = e1_runs
    pipe = tmp_path / "zhou2021_boot.toml"
    text = (Path(__file__).resolve().parent.parent / "pipelines" / "zhou2021.toml").read_text()
    pipe.write_text(text.replace("bootstrap_samples = 2000", "bootstrap_samples = 500"))
    shutil.copytree(d / "a" / ".fieldeval-cache", tmp_path / "cache")
    m = run_log(E1, tmp_path / "out", pipeline=str(pipe), cache_dir=tmp_path / "cache").metrics
    cached = m["performance"]["stages_from_cache"]
    assert cached.pop("evaluate") is False and cached.pop("summary") is False   # summary: evaluate's figures in
    assert all(cached.values()), cached


@pytest.mark.parametrize("target", ["ros2_sqlite3", "ros2_mcap", "ros1.bag"])
def test_bag_formats_give_the_same_results(tmp_path, e1_runs, target):
    """Another container, another reader (rosbags): the same metrics and tables (tests/numeric.py)."""
    d, _ = e1_runs
    if target.endswith(".bag"):
        bag = convert_log(E1, tmp_path / target)
    else:
        bag = convert_log(E1, tmp_path / target, storage=target.split("_")[1])
    m = run_log(bag, tmp_path / "out", pipeline="zhou2021").metrics
    assert_runs_agree(tmp_path / "out", d / "a", ignore=("log",))
    assert m["log"]["format"] == ("ros1-bag" if target.endswith(".bag") else "ros2-bag")


@pytest.mark.parametrize("name", ["zhou2021_E1", "zhou2021_E2", "zhou2021_E3", "nasir2023_tobacco"])
def test_replay_against_simulator_truth(tmp_path, name):
    """Properties that must hold on every sample log, checked against what the simulator
    wrote: every plant registered once, the footprint model reproduces the true stains of
    the recorded commands, the replay sprays nearly every plant and saves chemical."""
    m = run_log(SAMPLES / f"{name}.mcap", tmp_path).metrics
    truth = pd.read_parquet(tmp_path / "tables" / "read.gt_plants.parquet")
    reg = m["registration"]
    assert reg["n_true_plants"] == len(truth)
    assert reg["n_true_missed"] == 0
    assert reg["n_true_split"] <= 0.05 * len(truth)
    assert reg["mean_iou"] > 0.6
    assert m["detection"]["recall"] >= 0.8
    assert m["footprint_check"]["mean_abs_edge_error_mm"] < 1.0
    assert m["correct_spray"]["rate"] >= 0.9
    assert 0.2 < m["chemical"]["saving"] < 0.9
    assert m["spray_deviation"]["pooled_mm"]["n"] >= 2 * 0.9 * len(truth)
    agree = m["command_agreement"]
    assert agree["n_matched"] >= 0.8 * agree["n_recorded"]
