"""The run registry: a real DuckDB file whose rows hold exactly what metrics.json says."""

from __future__ import annotations

import copy
import hashlib
import json
import subprocess
import sys
import time
from pathlib import Path

import duckdb
import pytest

from fieldeval.cli import main
from fieldeval.run import run_log
from fieldeval.runs.registry import flatten_metrics, record_run, record_runs

REPO = Path(__file__).resolve().parent.parent
E1 = REPO / "sample_logs" / "zhou2021_E1.mcap"


@pytest.fixture(scope="session")
def e1_run(tmp_path_factory):
    """One replay of the E1 sample log (stage cache shared by this session's test files)."""
    cache = tmp_path_factory.getbasetemp() / "shared-stage-cache"
    return run_log(E1, tmp_path_factory.mktemp("registry") / "e1", cache_dir=cache)


def _rows(path: Path, sql: str) -> list[tuple]:
    con = duckdb.connect(str(path), read_only=True)
    try:
        return con.execute(sql).fetchall()
    finally:
        con.close()


def _fake_run(folder: Path, base: Path, *, extra: dict | None = None, overrides: dict | None = None) -> Path:
    """A run folder made from a real one's JSON, with ``extra`` metrics and other overrides."""
    folder.mkdir(parents=True)
    metrics = json.loads((base / "metrics.json").read_text())
    manifest = json.loads((base / "manifest.json").read_text())
    metrics.update(copy.deepcopy(extra or {}))
    if overrides:
        manifest["pipeline"]["overrides"] = overrides
    (folder / "metrics.json").write_text(json.dumps(metrics))
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


def test_row_equals_metrics_json(e1_run, tmp_path):
    reg = tmp_path / "runs.duckdb"
    rid = record_run(e1_run.out_dir, reg)
    metrics = json.loads((e1_run.out_dir / "metrics.json").read_text())
    manifest = json.loads((e1_run.out_dir / "manifest.json").read_text())
    text = "\0".join([manifest["log"]["sha256"], manifest["pipeline"]["sha256"], "{}", manifest["fieldeval_version"]])
    assert rid == hashlib.sha256(text.encode()).hexdigest()[:16]
    con = duckdb.connect(str(reg), read_only=True)
    cur = con.execute("SELECT * FROM runs")
    names = [d[0] for d in cur.description]
    (row,) = cur.fetchall()
    con.close()
    got = dict(zip(names, row))
    assert got["log_sha256"] == metrics["log"]["sha256"] == manifest["log"]["sha256"]
    assert got["pipeline_sha256"] == metrics["pipeline"]["sha256"]
    assert got["overrides"] == "{}" and got["fieldeval_version"] == manifest["fieldeval_version"]
    assert Path(got["run_dir"]) == e1_run.out_dir.resolve()
    assert (Path(got["run_dir"]) / "tables" / "evaluate.plant_deviations.parquet").is_file()
    # every scalar of metrics.json, by hand: the dotted path into the JSON
    assert got["spray_deviation.pooled_mm.RMSE"] == metrics["spray_deviation"]["pooled_mm"]["RMSE"]
    assert got["correct_spray.rate_ci95.0"] == metrics["correct_spray"]["rate_ci95"][0]
    assert got["data_quality.pose_span_ns.1"] == metrics["data_quality"]["pose_span_ns"][1]  # BIGINT: exact
    assert got["performance.total_seconds"] == metrics["performance"]["total_seconds"]
    flat = flatten_metrics(metrics)
    assert len(flat) > 300
    for name, value in flat.items():
        assert got[name] == value, name


def test_upsert_is_idempotent(e1_run, tmp_path):
    reg = tmp_path / "runs.duckdb"
    first = record_run(e1_run.out_dir, reg)
    before = _rows(reg, "SELECT * FROM runs")
    assert record_runs([e1_run, e1_run], reg) == [first, first]
    assert _rows(reg, "SELECT * FROM runs") == before
    assert _rows(reg, "SELECT count(*) FROM runs") == [(1,)]


def test_schema_evolution_adds_and_widens_columns(e1_run, tmp_path):
    reg = tmp_path / "runs.duckdb"
    a = _fake_run(tmp_path / "a", e1_run.out_dir, extra={"newstage": {"count": 3}})
    b = _fake_run(tmp_path / "b", e1_run.out_dir, overrides={"schedule.margin_m": 0.02},
                  extra={"newstage": {"count": 3.5, "label": "x"}, "later": {"flag": True}})
    id_a = record_run(a, reg)
    assert "newstage.label" not in [r[0] for r in _rows(reg, "DESCRIBE runs")]
    id_b = record_run(b, reg)
    assert id_a != id_b
    types = dict((r[0], r[1]) for r in _rows(reg, "DESCRIBE runs"))
    assert types["newstage.count"] == "DOUBLE"  # BIGINT widened for 3.5
    assert types["newstage.label"] == "VARCHAR" and types["later.flag"] == "BOOLEAN"
    got = _rows(reg, 'SELECT run_id, "newstage.count", "newstage.label", "later.flag", overrides FROM runs '
                     'ORDER BY "newstage.count"')
    assert got == [(id_a, 3.0, None, None, "{}"), (id_b, 3.5, "x", True, '{"schedule.margin_m":0.02}')]


_WRITER = """
import sys
from fieldeval.runs.registry import record_run
reg, folders = sys.argv[1], sys.argv[2:]
print("ready", flush=True)
for f in folders:
    record_run(f, reg)
"""


def test_two_processes_write_one_registry(e1_run, tmp_path):
    reg = tmp_path / "runs.duckdb"
    folders = [_fake_run(tmp_path / f"r{i}", e1_run.out_dir, overrides={"schedule.margin_m": i / 1000})
               for i in range(6)]
    procs = [subprocess.Popen([sys.executable, "-c", _WRITER, str(reg), *map(str, folders[k::2])],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for k in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    assert _rows(reg, "SELECT count(*), count(DISTINCT run_id) FROM runs") == [(6, 6)]


def test_a_writer_waits_for_the_lock(e1_run, tmp_path):
    """Another process holds the file for writing: record_run retries until it is free."""
    reg = tmp_path / "runs.duckdb"
    record_run(e1_run.out_dir, reg)
    other = _fake_run(tmp_path / "other", e1_run.out_dir, overrides={"schedule.margin_m": 0.03})
    holder = duckdb.connect(str(reg))  # this process now holds DuckDB's write lock on the file
    try:
        proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(reg), str(other)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(1.0)  # it is trying to open the file now
        assert proc.poll() is None, proc.stderr.read()
    finally:
        holder.close()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert _rows(reg, "SELECT count(*) FROM runs") == [(2,)]


def test_runs_cli(e1_run, tmp_path, capsys):
    reg = tmp_path / "runs.duckdb"
    rid = record_run(e1_run.out_dir, reg)
    rmse = e1_run.metrics["spray_deviation"]["pooled_mm"]["RMSE"]
    assert main(["runs", "sql", 'SELECT run_id, "spray_deviation.pooled_mm.RMSE" AS r FROM runs', "--registry",
                 str(reg), "--csv"]) == 0
    assert capsys.readouterr().out.splitlines() == ["run_id,r", f"{rid},{rmse!r}"]
    assert main(["runs", "sql", 'SELECT count(*) AS n FROM runs', "--registry", str(reg)]) == 0
    assert capsys.readouterr().out.split() == ["n", "1"]
    assert main(["runs", "list", "--registry", str(reg)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 2 and out[1].startswith(rid) and "zhou2021_E1.mcap" in out[1]
    assert main(["runs", "show", rid[:6], "--registry", str(reg)]) == 0
    shown = dict(line.split(" = ", 1) for line in capsys.readouterr().out.splitlines())
    assert shown["run_id"] == rid and float(shown["spray_deviation.pooled_mm.RMSE"]) == pytest.approx(rmse, rel=1e-5)


def test_runs_cli_errors_are_one_line(tmp_path, e1_run, capsys):
    reg = tmp_path / "runs.duckdb"
    assert main(["runs", "list", "--registry", str(reg)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0]
    record_run(e1_run.out_dir, reg)
    assert main(["runs", "sql", "SELEKT 1", "--registry", str(reg)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "syntax error" in err[0].lower()
    assert main(["runs", "show", "zzz", "--registry", str(reg)]) == 2
    assert "no run with an id starting 'zzz'" in capsys.readouterr().err
