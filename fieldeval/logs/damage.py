"""What damage to an MCAP file cost, in numbers and in words: the JSON-ready damage report
of a log (:func:`damage_report_of`, from the :class:`~.mcap_index.Damage` found when it
opened), the description of each damaged part, and the one line that stops a run on a
damaged log (:func:`stop_message`). Also :func:`iso_ns`, the log-time format they use."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .mcap_index import Damage, McapIndex


def iso_ns(t_ns: int | None) -> str:
    """Integer nanoseconds since the epoch as ISO 8601 UTC with nanoseconds."""
    if t_ns is None:
        return "-"
    return str(np.datetime64(int(t_ns), "ns")) + "Z"


def empty_damage_report(size_bytes: int) -> dict[str, Any]:
    """The damage report of a healthy log."""
    return {"damaged": False, "bytes_total": int(size_bytes), "bytes_lost": 0, "messages_lost": {},
            "messages_lost_total": 0, "messages_lost_exact": True, "messages_total": None,
            "messages_read": None, "topics_lost": [], "time_ranges_lost_ns": [],
            "log_start_ns": None, "log_end_ns": None, "reasons": [], "notes": []}


def _channel_name(index: McapIndex, cid: int) -> str:
    ch = index.channels.get(cid)
    return ch.topic if ch is not None else f"<channel {cid}, topic unknown>"


def _lost_range(d: Damage, index: McapIndex) -> list[int | None]:
    """[start_ns, end_ns] of a damaged part: its chunk's times where known, else bounded by
    the readable data around it by file position; end None: to the (unknown) end of the
    recording."""
    before = [u.end_ns for u in index.units if u.offset < d.offset]
    after = [u.start_ns for u in index.units if u.offset > d.offset]
    start = d.start_ns if d.start_ns is not None else (max(before) + 1 if before else
                                                       (index.start_ns or 0))
    if d.to_end_of_file:
        return [int(start), None]
    end = d.end_ns if d.end_ns is not None else (min(after) - 1 if after else None)
    return [int(start), None if end is None else int(end)]


def _merge_ranges(ranges: list[list[int | None]]) -> list[list[int | None]]:
    inf = 1 << 64
    out: list[list[int | None]] = []
    for a, b in sorted(ranges, key=lambda r: (r[0], inf if r[1] is None else r[1])):
        if out and (out[-1][1] is None or a <= out[-1][1] + 1):
            if out[-1][1] is not None and (b is None or b > out[-1][1]):
                out[-1][1] = b
        else:
            out.append([a, b])
    return out


def describe_damage(d: Damage, index: McapIndex, size: int) -> str:
    """One damaged part in words: where, why, what it cost."""
    if d.to_end_of_file:
        span = f" (a chunk of log time {iso_ns(d.start_ns)} .. {iso_ns(d.end_ns)})" if d.start_ns is not None else ""
        part = sum((d.partial_by_channel or {}).values())
        some = f", {part} messages seen in the cut part" if part else ""
        return (f"{d.reason} at byte {d.offset} of {size}{span}: nothing after that byte can be read{some}; "
                "how much of the recording followed is unknown")
    where = f"chunk at byte {d.offset} ({d.length} bytes): {d.reason}"
    counts, exact = (d.lost_by_channel, True) if d.lost_by_channel is not None else (d.partial_by_channel, False)
    if not counts:
        lost = "an unknown number of messages lost"
    else:
        by_topic: dict[str, int] = {}
        for cid, n in sorted(counts.items()):
            by_topic[_channel_name(index, cid)] = by_topic.get(_channel_name(index, cid), 0) + n
        lost = (f"{'' if exact else 'at least '}{sum(counts.values())} messages lost ("
                + ", ".join(f"{k} {v}" for k, v in by_topic.items()) + ")")
    return f"{where}: {lost}, log time {iso_ns(d.start_ns)} .. {iso_ns(d.end_ns)}"


def damage_report_of(index: McapIndex, size: int) -> dict[str, Any]:
    """What the damage found by :func:`salvage.verify` cost, JSON-ready:
    ``damaged``; ``bytes_total``, ``bytes_lost``; ``messages_lost`` per topic (exact from
    the chunks' message indexes, else a lower bound: ``messages_lost_exact``) and
    ``messages_lost_total``; ``messages_total`` (what the summary promised, None without
    one) and ``messages_read``; ``topics_lost`` (every message gone); ``time_ranges_lost_ns``
    (merged ``[start_ns, end_ns]``, inclusive; ``end_ns`` None: from there to the end of a
    cut recording, whose length is unknown); ``log_start_ns`` / ``log_end_ns`` (the
    recording's span as far as known); ``reasons`` (one line per damaged part) and ``notes``
    (what was recovered, or what is unknown without being lost)."""
    out = empty_damage_report(size)
    lost: dict[str, int] = {}
    exact = True
    for d in index.damage:
        counts = d.lost_by_channel
        if counts is None or d.to_end_of_file:
            exact = False
            counts = d.partial_by_channel or {}
        for cid, n in counts.items():
            lost[_channel_name(index, cid)] = lost.get(_channel_name(index, cid), 0) + n
        out["bytes_lost"] += d.length if d.length is not None else size - d.offset
        out["reasons"].append(describe_damage(d, index, size))
    orphans: dict[int, int] = {}          # messages in good chunks on channels nobody defines
    for cid, n in (index.channel_counts or {}).items():
        if cid not in index.channels:
            orphans[cid] = n
            lost[_channel_name(index, cid)] = lost.get(_channel_name(index, cid), 0) + n
    if orphans:
        where = sorted({d.offset for d in index.damage})
        out["reasons"].append(
            f"{sum(orphans.values())} messages on channel{'s' if len(orphans) > 1 else ''} "
            f"{', '.join(map(str, sorted(orphans)))} cannot be used: no readable channel record defines "
            + ("them" if len(orphans) > 1 else "it")
            + (f" (the records were in the damaged part at byte {', '.join(map(str, where))})" if where else ""))
    for offset in sorted(set(index.recovered_channels.values())):
        topics = sorted(index.channels[c].topic for c, o in index.recovered_channels.items() if o == offset)
        out["notes"].append(f"channel records of {', '.join(topics)} were recovered from the readable part of "
                            f"the damaged chunk at byte {offset} (no intact copy in the file)")
    if not index.clean_end and not index.damage:
        out["notes"].append(f"the file has no summary or footer: it ends at byte {size} at a record boundary, "
                            "so every record in it is intact; whether the recording went on is unknown")
    read_counts = {cid: n for cid, n in (index.channel_counts or {}).items() if cid in index.channels}
    read_by_topic: dict[str, int] = {}
    for cid, n in read_counts.items():
        read_by_topic[index.channels[cid].topic] = read_by_topic.get(index.channels[cid].topic, 0) + n
    out["messages_lost"] = dict(sorted(lost.items()))
    out["messages_lost_total"] = sum(lost.values())
    out["messages_lost_exact"] = exact
    out["messages_read"] = sum(read_counts.values())
    if index.expected_counts is not None:
        out["messages_total"] = sum(index.expected_counts.values())
    out["topics_lost"] = sorted(t for t, n in lost.items() if n and not read_by_topic.get(t)
                                and not t.startswith("<channel"))
    ranges = [_lost_range(d, index) for d in index.damage]
    orphan_units = [u for u in index.units if set(orphans) & set(u.channel_counts or {})]
    if orphan_units:      # the orphaned channels are lost over the span of their chunks
        ranges.append([min(u.start_ns for u in orphan_units), max(u.end_ns for u in orphan_units)])
    out["time_ranges_lost_ns"] = _merge_ranges(ranges)
    starts = [t for t in [index.start_ns] + [d.start_ns for d in index.damage] if t is not None]
    ends = [t for t in [index.end_ns] + [d.end_ns for d in index.damage] if t is not None]
    out["log_start_ns"] = min(starts, default=None)
    out["log_end_ns"] = max(ends, default=None)
    out["damaged"] = bool(index.damage or orphans)
    return out


def _seconds(t_ns: int, t0_ns: int) -> str:
    return f"{(t_ns - t0_ns) / 1e9:.1f}"


def surviving_ranges_ns(report: dict[str, Any]) -> list[tuple[int, int]]:
    """The recording's known span minus its lost time ranges."""
    lo, hi = report["log_start_ns"], report["log_end_ns"]
    if lo is None:
        return []
    out, cur = [], lo
    for a, b in report["time_ranges_lost_ns"]:
        if a > cur:
            out.append((cur, min(a - 1, hi)))
        cur = max(cur, (hi + 1) if b is None else b + 1)
    if cur <= hi:
        out.append((cur, hi))
    return [(a, b) for a, b in out if a <= b]


def short_reason(d: Damage) -> str:
    """A damaged part in a few words, for the line that stops a run."""
    if d.to_end_of_file:
        what = d.reason.removesuffix(" (truncated)").replace("file ends", "the file ends")
        return f"{what.replace('a Chunk record', 'a chunk')} at byte {d.offset}"
    return f"chunk at byte {d.offset}: {d.reason}"


def stop_message(path: Path, report: dict[str, Any], reasons: list[str]) -> str:
    """The one line that stops a run on a damaged log: what is wrong (``reasons``, short),
    what is lost, what survives, and how to go on."""
    t0 = report["log_start_ns"]
    reasons = ", ".join(reasons + [r for r in report["reasons"] if "cannot be used" in r])
    total, lost = report["messages_total"], report["messages_lost_total"]
    ranges = report["time_ranges_lost_ns"]
    open_end = any(e is None for _, e in ranges)
    if t0 is not None and ranges:
        end = report["log_end_ns"]
        when = ", ".join(f"{_seconds(a, t0)}-{_seconds(b, t0)} s" if b is not None else f"from {_seconds(a, t0)} s on"
                         for a, b in ranges) + ("" if open_end else f" of {_seconds(end, t0)} s")
    else:
        when = "log times unknown"
    if total and report["messages_lost_exact"]:
        count = f"{lost:,} of {total:,} messages ({100 * lost / total:.0f} %, {when})"
    elif report["messages_lost_exact"]:
        count = f"{lost:,} messages ({when})"
    else:
        count = f"{'at least ' + format(lost, ',') if lost else 'an unknown number of'} messages ({when})"
    what = f"{count} are lost" + ("; the recording's original length is unknown" if open_end else "")
    survive = surviving_ranges_ns(report)
    if survive and report["messages_read"]:
        keep = " and ".join(f"{_seconds(a, t0)}-{_seconds(b, t0)} s" for a, b in survive)
        n = report["messages_read"]
        go_on = f"rerun with --salvage to evaluate the {keep} ({n:,} message{'s' if n != 1 else ''}) that survive"
    else:
        go_on = "nothing readable survives"
    lost_topics = f"; topic{'s' if len(report['topics_lost']) > 1 else ''} " + ", ".join(report["topics_lost"]) + \
        " lost entirely" if report["topics_lost"] else ""
    return f"{path.name}: damaged log: {reasons}; {what}{lost_topics}; {go_on}"
