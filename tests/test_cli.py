"""The ``fieldeval`` command: bad input gets one specific line and a non-zero exit."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from logfactory import write_tiny_log

ROOT = Path(__file__).resolve().parent.parent


def fieldeval(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fieldeval.cli", *args], capture_output=True, text=True,
                          cwd=cwd or ROOT)


def one_line_error(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if "error:" in ln]
    assert len(errors) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    return errors[0]


def test_help_lists_commands():
    out = fieldeval("--help").stdout
    for cmd in ("run", "tables", "inspect", "simulate", "spray"):
        assert cmd in out


def test_run_missing_file(tmp_path):
    line = one_line_error(fieldeval("run", str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "o")))
    assert "nope.mcap" in line and "no such file" in line


def test_run_not_a_log(tmp_path):
    p = tmp_path / "notes.mcap"
    p.write_text("hello, I am a text file\n")
    line = one_line_error(fieldeval("run", str(p), "--out", str(tmp_path / "o")))
    assert "notes.mcap" in line


def test_run_missing_required_topic_names_existing_topics(tmp_path):
    log = tmp_path / "nowheels.mcap"
    write_tiny_log(log, roles=["frames", "camera_info", "pressure"])
    line = one_line_error(fieldeval("run", str(log), "--pipeline", "zhou2021", "--out", str(tmp_path / "o")))
    assert "/wheel/joint_states" in line and "wheels" in line and "/boom/pressure" in line


def test_run_without_pipeline_in_metadata(tmp_path):
    log = tmp_path / "plain.mcap"
    write_tiny_log(log, metadata=False)
    line = one_line_error(fieldeval("run", str(log), "--out", str(tmp_path / "o")))
    assert "--pipeline" in line


def test_pipeline_error_names_key_and_line(tmp_path):
    log = tmp_path / "plain.mcap"
    write_tiny_log(log)
    bad = tmp_path / "bad.toml"
    text = (ROOT / "pipelines" / "zhou2021.toml").read_text().replace("margin_m = 0.010", "margin_m = -0.5")
    bad.write_text(text)
    line_no = next(i for i, ln in enumerate(text.splitlines(), 1) if ln.startswith("margin_m"))
    line = one_line_error(fieldeval("run", str(log), "--pipeline", str(bad), "--out", str(tmp_path / "o")))
    assert f"bad.toml:{line_no}" in line and "[schedule].margin_m" in line


def test_pipeline_unknown_key(tmp_path):
    log = tmp_path / "plain.mcap"
    write_tiny_log(log)
    bad = tmp_path / "bad.toml"
    bad.write_text((ROOT / "pipelines" / "zhou2021.toml").read_text().replace("margin_m =", "margn_m ="))
    line = one_line_error(fieldeval("run", str(log), "--pipeline", str(bad), "--out", str(tmp_path / "o")))
    assert "margn_m" in line and "unknown key" in line


def test_run_writes_metrics_and_prints_summary(tmp_path):
    proc = fieldeval("run", str(ROOT / "sample_logs" / "zhou2021_E1.mcap"), "--out", str(tmp_path), "-q")
    assert proc.returncode == 0, proc.stderr
    assert "correct spray" in proc.stdout
    m = json.loads((tmp_path / "metrics.json").read_text())
    from fieldeval.report import validate_metrics

    validate_metrics(m)


@pytest.mark.parametrize("args", [["tables", "--paper", "nope"], ["simulate", "--scenario", "nope", "--out", "x.mcap"]])
def test_bad_choices_fail_cleanly(args, tmp_path):
    proc = fieldeval(*args, cwd=tmp_path)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
