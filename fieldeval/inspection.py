"""``fieldeval inspect``: what is in a log, how regular its topics are, which roles it has.

``inspect_log(path)`` returns a JSON-ready dict; ``format_inspection(d)`` renders it as text.
Roles are checked against the ``[topics]`` of, in this order: the ``topics`` argument, the
``pipeline`` file argument, the pipeline named in the log's ``fieldeval`` metadata record
(when that file exists under pipelines/), else DEFAULT_TOPICS.
"""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .config import load_topics
from .errors import FieldevalError
from .logs.bindings import resolve
from .logs.identify import RoleDraft, identify_roles, toml_string, toml_value
from .logs.reader import LogDamageWarning, iso_ns, open_log
from .logs.roles import DEFAULT_TOPICS, OPTIONAL_ROLE_TYPES, ROLE_TYPES, role_problem, topic_stats
from .resources import shipped_pipeline
from .sections import BINDABLE_ROLES, OPTIONAL_TOPICS


def pipeline_topics(path: str | Path) -> dict[str, Any]:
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
                value = bound[role]
                topic = value if isinstance(value, str) else (value.get("topic") or value["topics"][0])
                problem = role_problem(log, bound, role)
                status = "found" if problem is None else ("missing" if topic not in known else
                                                          "wrong type" if isinstance(value, str) else "does not fit")
                roles[role] = {"topic": topic, "status": status,
                               "type": known[topic].msgtype if topic in known else None}
                if role in BINDABLE_ROLES and problem is None:     # how the role is read
                    try:
                        roles[role]["binding"] = resolve(log, value, role).describe()
                    except FieldevalError as exc:
                        status, problem = "does not fit", str(exc)
                        roles[role].update(status=status)
                if status == "does not fit":
                    roles[role]["problem"] = problem
            for role in OPTIONAL_ROLE_TYPES:              # listed only where the log has the topic
                topic = bound.get(role) or OPTIONAL_TOPICS[role]
                if topic in known:
                    ok = role_problem(log, bound, role) is None
                    roles[role] = {"topic": topic, "status": "found" if ok else "wrong type", "type": known[topic].msgtype}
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
        extra = f" ({v['type']})" if v["status"] == "wrong type" else f": {v['binding']}" if v.get("binding") else \
            f": {v['problem']}" if v.get("problem") else ""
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


# --------------------------------------------------------------------------------------
# fieldeval inspect LOG --draft-pipeline OUT.toml --like BASE.toml

def _comment_text(text: str) -> str:
    """``text`` safe on one TOML comment line (control characters shown escaped)."""
    return "".join(f"\\x{ord(c):02x}" if ord(c) < 0x20 or ord(c) == 0x7F else c for c in text)


_HEADER = re.compile(r"^\s*\[\s*([A-Za-z0-9_-]+)\s*\]\s*(#.*)?$")


def _sections(lines: list[str]) -> list[tuple[str | None, int, int]]:
    """(section name, first line, end line) of a TOML text's top-level tables; the preamble is
    None. Comment lines attached to a header (no blank line between) belong to its section."""
    heads = [(i, m.group(1)) for i, ln in enumerate(lines) if (m := _HEADER.match(ln))]
    starts = []
    for i, name in heads:
        j = i
        while j > 0 and lines[j - 1].lstrip().startswith("#"):
            j -= 1
        starts.append((name, j))
    out, prev_name, prev = [], None, 0
    for name, j in starts:
        j = max(j, prev)
        out.append((prev_name, prev, j))
        prev_name, prev = name, j
    out.append((prev_name, prev, len(lines)))
    return out


def _with_absolute_paths(lines: list[str], section: str, base: Path, out: Path) -> list[str]:
    """Relative file names that BASE resolves next to itself (detect.model, valve_fit), made
    absolute when the draft lives in another folder."""
    keys = {"detect": ("model",), "schedule": ("valve_fit",), "actuate": ("valve_fit",)}.get(section, ())
    if not keys or base.parent.resolve() == out.parent.resolve():
        return lines
    pattern = re.compile(r"^(\s*(" + "|".join(keys) + r")\s*=\s*)(\"([^\"\\]*)\"|'([^']*)')(.*)$")
    result = []
    for ln in lines:
        m = pattern.match(ln)
        name = (m.group(4) if m.group(4) is not None else m.group(5)) if m else None
        if name and not Path(name).is_absolute() and (base.parent / name).is_file():
            ln = f"{m.group(1)}{toml_string(str((base.parent / name).resolve()))}{m.group(6)}"
        result.append(ln)
    return result


def draft_pipeline_text(log_path: str | Path, like: str | Path, out: str | Path) -> tuple[str, list[RoleDraft]]:
    """The text of a drafted pipeline for ``log_path`` (see :func:`write_draft_pipeline`) and its roles."""
    from .config import load_pipeline
    from .resources import resolve_pipeline_path

    base_path = resolve_pipeline_path(str(like))
    base = load_pipeline(base_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogDamageWarning)
        with open_log(log_path, salvage=True) as log:
            drafts = identify_roles(log, base)
            log_name = Path(log.path).name
    topics = ["[topics]",
              f"# Bound by `fieldeval inspect --draft-pipeline` from the message types and shapes in {_comment_text(log_name)};",
              "# a role left out keeps its default topic (docs/conventions.md), absent from this log unless named so."]
    for d in drafts:
        topics.append(f"# {d.role}: {_comment_text(d.why)}" if d.bound else f"# {d.role}: NOT BOUND: {_comment_text(d.why)}")
        if d.bound:
            topics.append(f"{d.role} = {toml_value(d.value)}")
        topics += [f"# {line}" for line in d.ready]
    lines = base_path.read_text(encoding="utf-8").splitlines()
    body: list[str] = []
    placed = False
    for name, a, b in _sections(lines):
        chunk = lines[a:b]
        if name == "topics":
            chunk = topics + [""]
            placed = True
        elif name == "survey":
            chunk = ["# BASE's [survey] is of its own field run, left out: give this log's with",
                     "# `fieldeval run --truth plants.csv --truth stains.csv` or a [survey] section here.", ""]
        elif name == "pipeline":
            chunk = [re.sub(r"^(\s*name\s*=\s*).*$", lambda m: m.group(1) + toml_string(
                f"{Path(log_name).stem} (draft like {base.info.name})"), ln) for ln in chunk]
        chunk = _with_absolute_paths(chunk, name or "", base_path, Path(out))
        body += chunk
        if name == "pipeline" and not placed and "[topics]" not in "\n".join(lines):
            body += topics + [""]
            placed = True
    head = [f"# Drafted by `fieldeval inspect {_comment_text(log_name)} --draft-pipeline {_comment_text(Path(out).name)} "
            f"--like {_comment_text(base_path.name)}`:",
            f"# [topics] from the log; every other section as in {_comment_text(str(base_path))}",
            "# (rig, timing, detector). Check each [topics] comment before trusting a run.", ""]
    return "\n".join(head + body).rstrip("\n") + "\n", drafts


def write_draft_pipeline(log_path: str | Path, out: str | Path, like: str | Path,
                         force: bool = False) -> list[RoleDraft]:
    """``fieldeval inspect LOG --draft-pipeline OUT --like BASE``: a pipeline that starts from
    BASE (its rig, timing and detector: every section but ``[topics]`` as BASE spells it,
    comments included; BASE's ``[survey]`` left out) and binds every role it can identify from
    the log's types and shapes: exactly one image topic -> frames; one CameraInfo (or the one
    beside the frames); one JointState with BASE's wheel joints, else one Odometry,
    TwistStamped or NavSatFix -> wheels with its default adapter; one FluidPressure -> pressure;
    one ValveCommand, else one multi-array whose first message is as long as BASE's nozzle list
    -> valves per_nozzle; ground-truth JSON topics by their schema. Each role gets a comment:
    why it was bound, or why not, with lines ready to uncomment; a unit the type does not state
    is never guessed. The file is checked with :func:`fieldeval.config.load_pipeline` before it
    is put in place atomically; an existing OUT is an error unless ``force``."""
    import os

    from .config import load_pipeline
    from .io import unique_name, write_new_file

    out = Path(out)
    if out.exists() and not force:
        raise FieldevalError(f"--draft-pipeline {out}: the file exists; pass --force to replace it")
    if out.exists() and not out.is_file():
        raise FieldevalError(f"--draft-pipeline {out}: is not a regular file")
    if not out.parent.is_dir():
        raise FieldevalError(f"--draft-pipeline {out}: folder {out.parent} does not exist")
    text, drafts = draft_pipeline_text(log_path, like, out)
    tmp = out.with_name(unique_name(f".{out.name}") + ".toml")
    try:
        write_new_file(tmp, text.encode("utf-8"), fsync=True)
        try:
            load_pipeline(tmp)
        except FieldevalError as exc:
            raise FieldevalError(f"the drafted pipeline does not load (a bug in the draft writer; BASE "
                                 f"{like}): {exc}") from None
        if force:
            os.replace(tmp, out)
        else:
            try:
                os.link(tmp, out)          # atomic, and never over a file that appeared meanwhile
            except FileExistsError:
                raise FieldevalError(f"--draft-pipeline {out}: the file exists; pass --force to replace it") from None
    finally:
        tmp.unlink(missing_ok=True)
    return drafts
