"""``fieldeval sweep``: the grid, its outputs, and the cache doing its job."""

from __future__ import annotations

import json
from pathlib import Path

import duckdb
import pandas as pd
import pytest

from fieldeval.cli import main
from fieldeval.errors import FieldevalError
from fieldeval.run import run_log
from fieldeval.runs.sweep import HEADLINE, grid, parse_set, parse_value, run_sweep

REPO = Path(__file__).resolve().parent.parent
E1 = REPO / "sample_logs" / "zhou2021_E1.mcap"
SETS = ["evaluate.bootstrap_samples=2000,500"]


@pytest.fixture(scope="session")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "s"
    cache = tmp_path_factory.getbasetemp() / "shared-stage-cache"
    rows = run_sweep(E1, SETS, out, cache_dir=cache)
    return out, rows


def _without_performance(path: Path) -> str:
    m = json.loads(path.read_text())
    m.pop("performance")
    return json.dumps(m, sort_keys=True)


def test_grid_order_and_values():
    keys, points = grid(["schedule.margin_m=0,0.01", "detect.detector=exg-otsu,'cnn'", "control.enabled=true"])
    assert keys == ["schedule.margin_m", "detect.detector", "control.enabled"]
    assert points == [
        {"schedule.margin_m": 0, "detect.detector": "exg-otsu", "control.enabled": True},
        {"schedule.margin_m": 0, "detect.detector": "cnn", "control.enabled": True},
        {"schedule.margin_m": 0.01, "detect.detector": "exg-otsu", "control.enabled": True},
        {"schedule.margin_m": 0.01, "detect.detector": "cnn", "control.enabled": True},
    ]
    assert [type(parse_value(v, "x")) for v in ["3", "3.5", "1e-3", '"a b"', "false", "exg"]] == \
        [int, float, float, str, bool, str]


@pytest.mark.parametrize("text, message", [
    ("schedule.margin_m", "expected SECTION.KEY=V1,V2"),
    ("margin_m=0.1", "expected SECTION.KEY=V1,V2"),
    ("schedule.margin_m=0.1,", "empty value"),
    ("schedule.margin_m=nan", "finite number"),
    ("schedule.margin_m=[1, 2]", "not a TOML number"),
    ("schedule.margin_m=1,1", "repeated"),
])
def test_parse_set_errors(text, message):
    with pytest.raises(FieldevalError, match=message):
        parse_set(text)


def test_point_metrics_equal_a_direct_run(sweep, tmp_path):
    out, rows = sweep
    direct = run_log(E1, tmp_path / "direct", overrides={"evaluate.bootstrap_samples": 500})  # its own cold cache
    assert rows[1]["evaluate.bootstrap_samples"] == 500
    assert _without_performance(out / "points" / "001" / "metrics.json") == \
        _without_performance(direct.out_dir / "metrics.json")
    for f in sorted((direct.out_dir / "tables").glob("*.parquet")):
        assert f.read_bytes() == (out / "points" / "001" / "tables" / f.name).read_bytes(), f.name


def test_an_evaluate_only_change_reruns_only_evaluate(sweep):
    out, _ = sweep
    perf = json.loads((out / "points" / "001" / "metrics.json").read_text())["performance"]
    cached = perf["stages_from_cache"]
    assert cached.pop("evaluate") is False and cached.pop("summary") is False   # summary: evaluate's figures in
    assert cached and all(cached.values()), cached


def test_sweep_table_registry_and_plots(sweep):
    out, rows = sweep
    for df in (pd.read_csv(out / "sweep.csv"), pd.read_parquet(out / "sweep.parquet")):
        assert list(df.columns) == ["point", "evaluate.bootstrap_samples", *HEADLINE, "run_id", "run_dir", "error"]
        assert df["point"].tolist() == [0, 1] and df["evaluate.bootstrap_samples"].tolist() == [2000, 500]
        for _, r in df.iterrows():
            m = json.loads((out / r["run_dir"] / "metrics.json").read_text())
            assert r["spray_deviation.pooled_mm.RMSE"] == m["spray_deviation"]["pooled_mm"]["RMSE"]
            assert r["correct_spray.rate"] == m["correct_spray"]["rate"]
            assert r["chemical.saving"] == m["chemical"]["saving"] and r["detection.f1"] == m["detection"]["f1"]
    con = duckdb.connect(str(out / "runs.duckdb"), read_only=True)
    got = con.execute("SELECT run_id, overrides FROM runs").fetchall()
    con.close()
    want = [(r["run_id"], json.dumps({"evaluate.bootstrap_samples": r["evaluate.bootstrap_samples"]},
                                     separators=(",", ":"))) for r in rows]
    assert sorted(got) == sorted(want)
    pngs = sorted(p.name for p in (out / "plots").glob("*.png"))
    assert pngs == sorted(f"{m}--evaluate.bootstrap_samples.png" for m in HEADLINE)
    assert all((out / "plots" / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


@pytest.mark.parametrize("setting, message", [
    ("schedule.margin_m", "expected SECTION.KEY=V1,V2"),
    ("schedule.nope=1,2", "nope"),
    ("schedule.margin_m=abc", "margin_m"),
])
def test_bad_set_is_one_line(tmp_path, capsys, setting, message):
    out = tmp_path / "s"
    assert main(["sweep", str(E1), "--set", setting, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (out / "points").exists()


def test_no_lock_file_outlives_the_sweep(sweep):
    out, _ = sweep
    left = sorted(str(p.relative_to(out)) for p in out.rglob(".*.fieldeval-lock"))
    left += [p.name for p in out.parent.glob(".*.fieldeval-lock")]
    assert left == []
