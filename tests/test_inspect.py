"""`fieldeval inspect` and topic_stats: counts, rates and gaps of tiny logs with known timing."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from logfactory import T0_NS, convert_log, make_tiny_log, write_mcap, write_tiny_log

from fieldeval import cli
from fieldeval.errors import FieldevalError
from fieldeval.inspection import format_inspection, inspect_log, pipeline_topics
from fieldeval.logs import open_log, roles


@pytest.fixture(scope="module")
def gap_log(tmp_path_factory):
    """100 frames at 10 Hz; pressure at 100 Hz with log times t0 + 3 ms + k * 10 ms and the
    samples of [0.5 s, 1.0 s) dropped: k = 50..99 missing, one gap of 1.003 - 0.493 = 0.51 s."""
    d = tmp_path_factory.mktemp("inspect")
    return write_tiny_log(d / "gap.mcap", 100, frame_hz=10.0, drop={"pressure": (0.5, 1.0)})


def _row(d, topic):
    return next(t for t in d["topics"] if t["topic"] == topic)


def test_counts_rates_and_the_gap(gap_log):
    d = inspect_log(gap_log.path)
    assert d["format"] == "mcap" and d["size_bytes"] == gap_log.path.stat().st_size
    assert {t["topic"]: t["count"] for t in d["topics"]} == gap_log.counts
    frames = _row(d, "/camera/image/compressed")
    assert frames["count"] == 100 and frames["rate_hz"] == 10.0 and frames["gaps"] == 0
    press = _row(d, "/boom/pressure")
    assert press["count"] == 1000 - 50 and press["rate_hz"] == 100.0
    assert press["gaps"] == 1 and press["longest_gap_s"] == pytest.approx(0.51, abs=1e-12)
    assert press["first_ns"] == T0_NS + 3_000_000 and press["last_ns"] == T0_NS + 3_000_000 + 999 * 10_000_000
    assert _row(d, "/ground_truth/plants")["rate_hz"] is None        # one message: no rate
    assert d["start_ns"] == gap_log.start_ns and d["end_ns"] == gap_log.end_ns
    assert d["duration_s"] == (gap_log.end_ns - gap_log.start_ns) / 1e9
    assert d["start_utc"] == "2023-11-14T22:13:20.000000000Z"
    assert d["message_count"] == sum(gap_log.counts.values()) and d["damage"] == []


def test_topic_stats_matches_numpy_on_irregular_times(tmp_path):
    """Independent recomputation from the written log times (seeded jitter, two gaps)."""
    from fieldeval.logs.writer import McapLogWriter

    rng = np.random.default_rng(3)
    times = T0_NS + np.cumsum(rng.integers(9_000_000, 11_000_000, 300))
    times[100:] += 80_000_000
    times[200:] += 35_000_000
    with McapLogWriter(tmp_path / "j.mcap") as w:
        for t in times:
            w.write("/pump/command", "std_msgs/msg/Float32", {"data": 1.0}, int(t))
    with open_log(tmp_path / "j.mcap") as log:
        s = roles.topic_stats(log).iloc[0]
    diffs = np.diff(times)
    med = np.median(diffs)
    assert s["count"] == 300 and s["rate_hz"] == pytest.approx(1e9 / med, rel=1e-12)
    assert s["gaps"] == int((diffs > 3 * med).sum()) == 2
    assert s["longest_gap_s"] == pytest.approx(diffs.max() / 1e9, rel=1e-12)


def test_roles_found_missing_and_wrong_type(tmp_path):
    tiny = write_tiny_log(tmp_path / "a.mcap", 5, roles=["frames", "pressure", "pump"],
                          topics={"pump": "/valves/command"}, pipeline="nonexistent.toml")
    d = inspect_log(tiny.path)
    assert d["roles_from"] == "defaults"           # named pipeline file does not exist
    assert d["roles"]["frames"] == {"topic": "/camera/image/compressed", "status": "found",
                                    "type": "sensor_msgs/msg/CompressedImage"}
    assert d["roles"]["gt_plants"]["status"] == "missing" and d["roles"]["gt_plants"]["type"] is None
    assert d["roles"]["valves"] == {"topic": "/valves/command", "status": "wrong type",
                                    "type": "std_msgs/msg/Float32"}
    text = format_inspection(d)
    assert "valves       /valves/command           wrong type (std_msgs/msg/Float32)" in text
    custom = tmp_path / "custom.toml"
    custom.write_text('[topics]\nframes = "/cam/other"\n')
    d2 = inspect_log(tiny.path, pipeline=custom)
    assert d2["roles"]["frames"]["status"] == "missing" and d2["roles"]["pressure"]["status"] == "found"
    assert d2["roles_from"] == str(custom)
    d3 = inspect_log(tiny.path, topics={"valves": "/camera/image/compressed"})
    assert d3["roles"]["valves"]["status"] == "wrong type" and d3["roles_from"] == "given"


def test_pipeline_named_in_metadata_is_used(gap_log):
    d = inspect_log(gap_log.path)
    assert d["roles_from"].startswith("zhou2021.toml")
    assert d["metadata"]["fieldeval"]["pipeline"] == "zhou2021.toml"
    assert all(v["status"] == "found" for v in d["roles"].values())


def test_bag_inspection_matches_mcap(gap_log, tmp_path):
    bag = convert_log(gap_log.path, tmp_path / "g.bag")
    a, b = inspect_log(gap_log.path), inspect_log(bag)
    assert b["format"] == "ros1-bag" and b["metadata"] == {} and b["roles_from"] == "defaults"
    assert a["topics"] == [{**t, "type": t["type"]} for t in b["topics"]]


def test_damage_is_reported(tmp_path):
    tiny = write_tiny_log(tmp_path / "ok.mcap", 20, chunk_size=8 * 1024)
    data = tiny.path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    with warnings.catch_warnings():
        warnings.simplefilter("error")             # inspect reports, does not warn
        d = inspect_log(tmp_path / "cut.mcap")
    assert len(d["damage"]) == 1 and "truncated" in d["damage"][0]
    assert "damage (1):" in format_inspection(d)


def test_format_inspection_text(gap_log):
    text = format_inspection(inspect_log(gap_log.path))
    lines = text.splitlines()
    assert lines[0] == f"file      {gap_log.path}" and lines[1] == "format    mcap"
    assert "duration  10.060 s, " in text          # stains message at t0 + 10 s + 60 ms
    line = next(ln for ln in lines if ln.strip().startswith("/camera/image/compressed"))
    assert line.split()[1:] == ["sensor_msgs/msg/CompressedImage", "100", "10.0", "0", "0.100"]
    line = next(ln for ln in lines if ln.strip().startswith("/boom/pressure"))
    assert line.split()[2:] == ["950", "100.0", "1", "0.510"]
    assert "metadata  fieldeval: fieldeval_version=0.1.0, pipeline=zhou2021.toml, scenario=tiny, seed=0" in text


def _main(monkeypatch, argv):
    if "fieldeval.commands.logs" not in cli.SUBCOMMAND_MODULES:
        monkeypatch.setattr(cli, "SUBCOMMAND_MODULES", [*cli.SUBCOMMAND_MODULES, "fieldeval.commands.logs"])
    return cli.main(argv)


def test_cli_text_json_and_errors(gap_log, tmp_path, monkeypatch, capsys):
    assert _main(monkeypatch, ["inspect", str(gap_log.path)]) == 0
    assert capsys.readouterr().out == format_inspection(inspect_log(gap_log.path))
    assert _main(monkeypatch, ["inspect", str(gap_log.path), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    want = json.loads(json.dumps(inspect_log(gap_log.path)))
    assert got == want
    assert _main(monkeypatch, ["inspect", str(tmp_path / "missing.mcap")]) == 2
    err = capsys.readouterr().err
    assert err == f"fieldeval inspect: error: log {tmp_path / 'missing.mcap'}: no such file or folder\n"
    (tmp_path / "bad.toml").write_text("[topics]\nfrmes = '/x'\n")
    assert _main(monkeypatch, ["inspect", str(gap_log.path), "--pipeline", str(tmp_path / "bad.toml")]) == 2
    assert "bad.toml:2: [topics].frmes: unknown key (allowed here: camera_info, detections, frames," in capsys.readouterr().err


def test_pipeline_topics_reads_the_shipped_pipelines():
    from fieldeval.resources import pipelines_dir

    shipped = pipelines_dir()
    topics = pipeline_topics(shipped / "nasir2023.toml")
    assert topics == roles.DEFAULT_TOPICS
    with pytest.raises(FieldevalError, match="no such file"):
        pipeline_topics(shipped / "missing.toml")


def test_empty_log(tmp_path):
    tiny = make_tiny_log(1, roles=["pressure"])
    tiny.events.clear()
    write_mcap(tmp_path / "empty.mcap", tiny)
    d = inspect_log(tmp_path / "empty.mcap")
    assert d["topics"] == [] and d["start_ns"] is None and d["message_count"] == 0
    assert "time      (no messages)" in format_inspection(d)
