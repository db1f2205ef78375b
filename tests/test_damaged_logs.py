"""Damaged MCAP logs made from sample_logs/zhou2021_E1.mcap by code (cut at a byte, a byte
flipped inside a chunk, summary/footer removed, chunk 0 damaged with no summary): by
default a damaged log stops in one line before anything runs; ``salvage=True`` reads what
survives and ``damage_report()`` says what was lost. Truth comes from mcap's own reader
over the intact original."""

from __future__ import annotations

import io
import struct
import warnings
from pathlib import Path

import pytest

from fieldeval import cli
from fieldeval.errors import FieldevalError, format_warning
from fieldeval.logs import LogDamageWarning, open_log

SAMPLE = Path(__file__).resolve().parent.parent / "sample_logs" / "zhou2021_E1.mcap"


@pytest.fixture(scope="module")
def original():
    """Bytes, chunk indexes (file order), per-chunk messages and topic names of the sample."""
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    data = SAMPLE.read_bytes()
    summary = make_reader(io.BytesIO(data)).get_summary()
    cis = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    topic = {c.id: c.topic for c in summary.channels.values()}
    chunks = []
    for ci in cis:
        f = io.BytesIO(data)
        f.seek(ci.chunk_start_offset)
        chunk = next(r for r in StreamReader(f, skip_magic=True, emit_chunks=True).records if isinstance(r, Chunk))
        chunks.append([r for r in breakup_chunk(chunk) if isinstance(r, Message)])
    _, _, summary_start, _, _ = struct.unpack("<BQQQI", data[-8 - 29:-8])
    return {"data": data, "cis": cis, "chunks": chunks, "topic": topic, "summary_start": summary_start,
            "total": summary.statistics.message_count}


def _by_topic(msgs, topic):
    out: dict[str, int] = {}
    for m in msgs:
        out[topic[m.channel_id]] = out.get(topic[m.channel_id], 0) + 1
    return dict(sorted(out.items()))


def _salvaged(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogDamageWarning)
        log = open_log(path, salvage=True)
    return log


def test_healthy_log_reports_no_damage(original):
    with open_log(SAMPLE) as log:
        r = log.damage_report()
    assert r["damaged"] is False and r["bytes_lost"] == 0 and r["messages_lost"] == {}
    assert r["messages_lost_total"] == 0 and r["time_ranges_lost_ns"] == [] and r["reasons"] == []
    assert r["bytes_total"] == len(original["data"]) and r["messages_read"] == r["messages_total"] == original["total"]


@pytest.mark.parametrize("k", [3, 9])
def test_flipped_byte_stops_then_salvages_exactly(original, tmp_path, k):
    ci, lost = original["cis"][k], original["chunks"][k]
    data = bytearray(original["data"])
    data[ci.chunk_start_offset + ci.chunk_length // 2] ^= 0xFF
    bad = tmp_path / "flip.mcap"
    bad.write_bytes(data)
    with pytest.raises(FieldevalError) as err:
        open_log(bad)
    line = str(err.value)
    t0 = original["cis"][0].message_start_time
    assert "\n" not in line and line.startswith("flip.mcap: damaged log: chunk at byte "
                                                 f"{ci.chunk_start_offset}")
    assert f"{len(lost):,} of {original['total']:,} messages" in line and "rerun with --salvage" in line
    assert f"{(ci.message_start_time - t0) / 1e9:.1f}-{(ci.message_end_time - t0) / 1e9:.1f} s" in line
    with _salvaged(bad) as log:
        r = log.damage_report()
        n = sum(1 for _ in log.raw_messages())
        counts = {t: i.message_count for t, i in log.topics().items()}
    assert r["damaged"] and r["messages_lost_exact"]
    assert r["messages_lost"] == _by_topic(lost, original["topic"])
    assert r["messages_lost_total"] == len(lost) and n == r["messages_read"] == original["total"] - len(lost)
    assert sum(counts.values()) == n
    assert r["time_ranges_lost_ns"] == [[ci.message_start_time, ci.message_end_time]]
    assert r["bytes_lost"] == ci.chunk_length and len(r["reasons"]) == 1


def test_cut_file_stops_and_salvages_the_whole_chunks(original, tmp_path):
    cut = 800_000
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(original["data"][:cut])
    k = next(i for i, ci in enumerate(original["cis"])
             if ci.chunk_start_offset <= cut < ci.chunk_start_offset + ci.chunk_length)
    ci = original["cis"][k]
    whole = [m for msgs in original["chunks"][:k] for m in msgs]
    with pytest.raises(FieldevalError, match=rf"^cut\.mcap: damaged log: the file ends inside a chunk at byte "
                                             rf"{ci.chunk_start_offset}; .*original length is unknown; rerun with "
                                             rf"--salvage to evaluate the 0\.0-.* \({len(whole):,} messages\)"):
        open_log(bad)
    with _salvaged(bad) as log:
        r = log.damage_report()
        times = [t for _, t, _ in log.raw_messages()]
    assert sorted(times) == sorted(m.log_time for m in whole) and times == sorted(times)
    assert r["time_ranges_lost_ns"] == [[ci.message_start_time, None]]
    assert r["bytes_lost"] == cut - ci.chunk_start_offset and not r["messages_lost_exact"]
    assert r["messages_total"] is None and r["messages_read"] == len(whole)


@pytest.mark.parametrize("where", ["summary", "data_end"])
def test_removed_summary_loses_nothing(original, tmp_path, where):
    """Footer and summary removed (and the DataEnd record too): every chunk is intact, so
    nothing is reported lost and nothing stops."""
    end = original["summary_start"] - (13 if where == "data_end" else 0)   # DataEnd: 9 + 4 bytes
    path = tmp_path / "nosummary.mcap"
    path.write_bytes(original["data"][:end])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with open_log(path) as log:
            r = log.damage_report()
            n = sum(1 for _ in log.raw_messages())
            assert log.damage == []
    assert n == original["total"] and not r["damaged"] and r["messages_lost_total"] == 0
    assert r["time_ranges_lost_ns"] == [] and r["bytes_lost"] == 0
    assert bool(r["notes"]) == (where == "data_end")
    assert all("lost" not in x for x in r["notes"])


def test_chunk0_damaged_without_summary_recovers_channels(original, tmp_path):
    """The channel records live only in chunk 0 here: they are recovered from the part of
    the damaged chunk that still decompresses, so the later chunks stay usable; a topic
    whose only message was in chunk 0 is reported lost and left out of topics()."""
    ci, lost = original["cis"][0], original["chunks"][0]
    data = bytearray(original["data"][:original["summary_start"]])
    data[ci.chunk_start_offset + ci.chunk_length // 2] ^= 0xFF
    bad = tmp_path / "c0.mcap"
    bad.write_bytes(data)
    with _salvaged(bad) as log:
        r = log.damage_report()
        topics = log.topics()
        n = sum(1 for _ in log.raw_messages())
    only_in_0 = sorted(set(_by_topic(lost, original["topic"])) -
                       {original["topic"][m.channel_id] for c in original["chunks"][1:] for m in c})
    assert only_in_0 and r["topics_lost"] == only_in_0 and not set(only_in_0) & set(topics)
    assert r["messages_lost"] == _by_topic(lost, original["topic"])
    assert n == original["total"] - len(lost) and any("recovered" in x for x in r["notes"])
    with pytest.raises(FieldevalError, match=f"topic {only_in_0[0]} lost entirely"):
        open_log(bad)


def test_chunk0_unreadable_without_summary_says_what_is_unknown(original, tmp_path):
    """Chunk 0's compression name damaged: nothing in it decompresses, its channel records
    are gone, and every later message on those channels is counted as unusable."""
    ci = original["cis"][0]
    data = bytearray(original["data"][:original["summary_start"]])
    data[ci.chunk_start_offset + 9 + 32] ^= 0x01            # 'zstd' -> '{std'
    bad = tmp_path / "c0.mcap"
    bad.write_bytes(data)
    defined_in_0 = {m.channel_id for m in original["chunks"][0]}
    later = [m for c in original["chunks"][1:] for m in c]
    orphaned = [m for m in later if m.channel_id in defined_in_0]
    with pytest.raises(FieldevalError, match=f"{len(orphaned)} messages on channels .* cannot be used"):
        open_log(bad)
    with _salvaged(bad) as log:
        r = log.damage_report()
        n = sum(1 for _ in log.raw_messages())
    assert n == len(later) - len(orphaned) == r["messages_read"]
    assert r["messages_lost_total"] == original["total"] - n
    assert all(k.startswith("<channel ") for k in r["messages_lost"])


def test_cli_stops_by_default_even_when_cached_and_salvages_on_request(original, tmp_path, capsys):
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(original["data"][:1_500_000])
    out = tmp_path / "out"
    assert cli.main(["run", str(bad), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("fieldeval run: error: cut.mcap: damaged log:") and "Traceback" not in "".join(err)
    assert not (out / "metrics.json").exists()
    assert cli.main(["run", str(bad), "--out", str(out), "-q", "--salvage"]) == 0
    cap = capsys.readouterr()
    warn = [x for x in cap.err.splitlines() if "warning" in x]
    assert len(warn) == 1 and warn[0].startswith("fieldeval: warning: log ") and "LogDamageWarning" not in cap.err
    assert (out / "metrics.json").exists()
    assert cli.main(["run", str(bad), "--out", str(out), "-q"]) == 2      # stage cache full: still stops
    assert "damaged log" in capsys.readouterr().err


def test_damaged_ros1_bag_is_one_line(tmp_path):
    from logfactory import convert_log, write_tiny_log

    write_tiny_log(tmp_path / "ok.mcap", 20, chunk_size=8 * 1024)
    data = bytearray(Path(convert_log(tmp_path / "ok.mcap", tmp_path / "ok.bag")).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (tmp_path / "flip.bag").write_bytes(data)
    with pytest.raises(FieldevalError, match=r"flip\.bag.*MCAP files only") as err:
        open_log(tmp_path / "flip.bag", salvage=True)
    assert "\n" not in str(err.value)


def test_warnings_print_as_one_clean_line():
    line = format_warning(LogDamageWarning("a\nb  c"), LogDamageWarning, "/x/y.py", 12, "code()")
    assert line == "fieldeval: warning: a b c\n"
