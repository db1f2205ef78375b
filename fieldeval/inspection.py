"""``fieldeval inspect``: what is in a log, how regular its topics are, which roles it has.

``inspect_log(path)`` returns a JSON-ready dict; ``format_inspection(d)`` renders it as text.
Roles are checked against the ``[topics]`` of, in this order: the ``topics`` argument, the
``pipeline`` file argument, the pipeline named in the log's ``fieldeval`` metadata record
(when that file exists under pipelines/), else DEFAULT_TOPICS.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .config import load_topics
from .errors import FieldevalError
from .logs.reader import LogDamageWarning, iso_ns, open_log
from .logs.roles import DEFAULT_TOPICS, ROLE_TYPES, role_problem, topic_stats
from .resources import shipped_pipeline


def pipeline_topics(path: str | Path) -> dict[str, str]:
    """The ``[topics]`` table of a pipeline file, or of a file holding only ``[topics]`` (a
    topic map), read by :func:`fieldeval.config.load_topics`; roles it does not name keep the
    defaults."""
    return load_topics(path)


def _roles_from_metadata(meta: Mapping[str, Mapping[str, str]], where: str) -> tuple[dict[str, str], str] | None:
    """Topics of the shipped pipeline the log's metadata names (by bare name only, as
    ``fieldeval run`` resolves it: the current folder never shadows it)."""
    name = meta.get("fieldeval", {}).get("pipeline")
    if not name:
        return None
    try:
        path = shipped_pipeline(str(name), where)
    except FieldevalError:
        return None
    return pipeline_topics(path), f"{name} (named in the log's fieldeval metadata)"


def _num(x: float) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def inspect_log(path: str | Path, topics: Mapping[str, str] | None = None,
                pipeline: str | Path | None = None) -> dict[str, Any]:
    """Summary of a log: file, format, size, time span, metadata, per-topic counts / rates /
    gaps (``topic_stats``), role status, and the damage found when it was opened: ``damage``
    (one line per damaged part) and ``damage_report`` (:meth:`Log.damage_report`). A damaged
    log is inspected as far as it reads (inspect never stops on damage)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogDamageWarning)   # reported under "damage"
        with open_log(path, salvage=True) as log:
            stats = topic_stats(log)
            meta = log.metadata()
            if topics is not None:
                bound, source = {**DEFAULT_TOPICS, **topics}, "given"
            elif pipeline is not None:
                bound, source = pipeline_topics(pipeline), str(pipeline)
            else:
                found = _roles_from_metadata(meta, str(path))
                bound, source = found if found else (dict(DEFAULT_TOPICS), "defaults")
            known = log.topics()
            roles = {}
            for role in ROLE_TYPES:
                topic = bound[role]
                problem = role_problem(log, bound, role)
                status = "found" if problem is None else ("missing" if topic not in known else "wrong type")
                roles[role] = {"topic": topic, "status": status,
                               "type": known[topic].msgtype if topic in known else None}
            start, end = log.start_ns, log.end_ns
            out = {
                "file": str(log.path), "format": log.format, "size_bytes": log.size_bytes,
                "start_ns": start, "end_ns": end, "start_utc": iso_ns(start) if start is not None else None,
                "end_utc": iso_ns(end) if end is not None else None,
                "duration_s": (end - start) / 1e9 if start is not None else None,
                "message_count": int(stats["count"].sum()),
                "metadata": meta,
                "topics": [{"topic": r.topic, "type": r.msgtype, "count": int(r.count),
                            "first_ns": None if r.count == 0 else int(r.first_ns),
                            "last_ns": None if r.count == 0 else int(r.last_ns),
                            "rate_hz": _num(r.rate_hz), "gaps": int(r.gaps),
                            "longest_gap_s": _num(r.longest_gap_s)} for r in stats.itertuples()],
                "roles_from": source,
                "roles": roles,
                "damage": log.damage,
                "damage_report": log.damage_report(),
            }
    return out


def _rate(r: float | None) -> str:
    if r is None:
        return "-"
    return f"{r:.1f}" if r >= 1 else f"{r:.3g}"


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} B" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


def format_inspection(d: Mapping[str, Any]) -> str:
    """The dict of :func:`inspect_log` as aligned text."""
    lines = [f"file      {d['file']}",
             f"format    {d['format']}",
             f"size      {_size(d['size_bytes'])} ({d['size_bytes']} bytes)"]
    if d["start_ns"] is None:
        lines.append("time      (no messages)")
    else:
        lines += [f"start     {d['start_utc']}", f"end       {d['end_utc']}",
                  f"duration  {d['duration_s']:.3f} s, {d['message_count']} messages"]
    if d["metadata"]:
        for name, kv in sorted(d["metadata"].items()):
            lines.append(f"metadata  {name}: " + ", ".join(f"{k}={v}" for k, v in sorted(kv.items())))
    else:
        lines.append("metadata  (none)")
    rows = [("topic", "type", "count", "rate Hz", "gaps", "longest gap s")]
    for t in d["topics"]:
        gap = "-" if t["longest_gap_s"] is None else f"{t['longest_gap_s']:.3f}"
        rows.append((t["topic"], t["type"], str(t["count"]), _rate(t["rate_hz"]), str(t["gaps"]), gap))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines.append(f"topics ({len(d['topics'])}):")
    for r in rows:
        cells = [r[0].ljust(widths[0]), r[1].ljust(widths[1])] + [c.rjust(w) for c, w in zip(r[2:], widths[2:])]
        lines.append("  " + "  ".join(cells).rstrip())
    lines.append(f"roles (topics from {d['roles_from']}):")
    rw = max(len(r) for r in d["roles"])
    tw = max(len(v["topic"]) for v in d["roles"].values())
    for role, v in d["roles"].items():
        extra = f" ({v['type']})" if v["status"] == "wrong type" else ""
        lines.append(f"  {role.ljust(rw)}  {v['topic'].ljust(tw)}  {v['status']}{extra}")
    report = d.get("damage_report") or {}
    if d["damage"]:
        lines.append(f"damage ({len(d['damage'])}):")
        lines += [f"  {x}" for x in d["damage"]]
        if report.get("damaged"):
            exact = "" if report["messages_lost_exact"] else "at least "
            lines.append(f"  lost: {exact}{report['messages_lost_total']} messages, {report['bytes_lost']} bytes"
                         + (f"; topics lost entirely: {', '.join(report['topics_lost'])}" if report["topics_lost"] else "")
                         + "; `fieldeval run --salvage` evaluates what survives")
    else:
        lines.append("damage    none found")
    lines += [f"note      {n}" for n in report.get("notes", []) if not n.startswith("channel records")]
    return "\n".join(lines) + "\n"
