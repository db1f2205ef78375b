"""Which pipeline runs (fieldeval issue 10, item 4): a path the user gives must exist; a bare
name resolves to the shipped pipelines/ file only when no such path exists; a log's metadata
names a shipped file by bare name only, and the current folder never shadows it. The
manifest records the resolved file and its sha256."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
from logfactory import write_tiny_log

from fieldeval.config import resolve_pipeline_path, shipped_pipeline
from fieldeval.errors import FieldevalError
from fieldeval.run import pipeline_for_log

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = (ROOT / "pipelines" / "zhou2021.toml").resolve()


class FakeLog:
    """What pipeline_for_log reads of a log: its path and metadata."""

    def __init__(self, pipeline: str | None):
        self.path = Path("/logs/x.mcap")
        self._meta = {"fieldeval": {"pipeline": pipeline}} if pipeline is not None else {}

    def metadata(self) -> dict:
        return self._meta


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    """Run in an empty folder that holds a decoy zhou2021.toml (and pipelines/zhou2021.toml)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "zhou2021.toml").write_text("decoy = true\n")
    (tmp_path / "pipelines").mkdir()
    (tmp_path / "pipelines" / "zhou2021.toml").write_text("decoy = true\n")
    return tmp_path


def test_explicit_missing_path_never_falls_back(in_tmp):
    with pytest.raises(FieldevalError) as exc:
        resolve_pipeline_path("my_rig/zhou2021.toml")
    line = str(exc.value)
    assert "\n" not in line and "pipeline file my_rig/zhou2021.toml does not exist" in line
    assert "the shipped one of that name is pipelines/zhou2021.toml" in line
    with pytest.raises(FieldevalError) as exc:
        resolve_pipeline_path("my_rig/own.toml")
    assert "shipped one of that name" not in str(exc.value)


def test_explicit_bare_name_resolves_to_shipped_only_when_no_such_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_pipeline_path("zhou2021.toml") == SHIPPED
    assert resolve_pipeline_path("zhou2021") == SHIPPED
    with pytest.raises(FieldevalError, match="pipeline file nope.toml does not exist"):
        resolve_pipeline_path("nope.toml")
    own = tmp_path / "zhou2021.toml"          # an existing path is what the user named
    own.write_text("x = 1\n")
    assert resolve_pipeline_path("zhou2021.toml") == own.resolve()
    assert resolve_pipeline_path(str(own)).is_absolute()


def test_explicit_directory_is_refused(tmp_path):
    with pytest.raises(FieldevalError, match="is not a regular file"):
        resolve_pipeline_path(str(tmp_path))


def test_log_metadata_resolves_to_shipped_despite_a_decoy_here(in_tmp):
    assert pipeline_for_log(FakeLog("zhou2021.toml"), None) == SHIPPED
    assert shipped_pipeline("zhou2021", "x") == SHIPPED


@pytest.mark.parametrize("name", ["../zhou2021.toml", "pipelines/zhou2021.toml", "/etc/passwd", "..",
                                  "sub\\zhou2021.toml", str(SHIPPED)])
def test_log_metadata_may_name_only_a_bare_file_name(in_tmp, name):
    with pytest.raises(FieldevalError) as exc:
        pipeline_for_log(FakeLog(name), None)
    line = str(exc.value)
    assert "\n" not in line and line.startswith("/logs/x.mcap: ") and "by its bare name" in line


def test_log_metadata_naming_an_unknown_pipeline(in_tmp):
    with pytest.raises(FieldevalError, match=r"names pipeline 'other.toml', which is not under pipelines/"):
        pipeline_for_log(FakeLog("other.toml"), None)
    with pytest.raises(FieldevalError, match="the log names no pipeline"):
        pipeline_for_log(FakeLog(None), None)


def test_explicit_pipeline_wins_over_metadata(in_tmp):
    # "zhou2021" is no path here: the shipped file; "zhou2021.toml" is one: that file
    assert pipeline_for_log(FakeLog("../evil.toml"), "zhou2021") == SHIPPED
    assert pipeline_for_log(FakeLog("../evil.toml"), "zhou2021.toml") == (in_tmp / "zhou2021.toml").resolve()


def test_manifest_records_the_resolved_shipped_pipeline(in_tmp):
    from fieldeval.run import run_log

    log = ROOT / "sample_logs" / "zhou2021_E2.mcap"
    m = run_log(log, in_tmp / "out").metrics
    manifest = json.loads((in_tmp / "out" / "manifest.json").read_text())
    sha = hashlib.sha256(SHIPPED.read_bytes()).hexdigest()
    assert manifest["pipeline"]["path"] == str(SHIPPED)
    assert manifest["pipeline"]["sha256"] == sha == m["pipeline"]["sha256"]
    assert m["pipeline"]["file"] == "zhou2021.toml"


def test_cli_missing_explicit_pipeline_is_one_line(tmp_path):
    from test_cli import fieldeval, one_line_error

    tiny = write_tiny_log(tmp_path / "t.mcap", 3)
    line = one_line_error(fieldeval("run", str(tiny.path), "--pipeline", "my_rig/zhou2021.toml",
                                    "--out", str(tmp_path / "o"), cwd=tmp_path))
    assert "pipeline file my_rig/zhou2021.toml does not exist" in line
