"""One reader over ROS 2 MCAP files, ROS 2 bag folders and ROS 1 bags.

``open_log(path)`` returns a :class:`Log` (a context manager). MCAP files are read chunk by
chunk (``salvage.py``): a damaged chunk or a cut-off file loses only the messages it holds,
with a :class:`LogDamageWarning` saying how many and which log times (``strict=True`` makes
that an error). Bags go through ``rosbags.highlevel.AnyReader`` with fieldeval's typestore
(for the custom ``fieldeval_msgs/msg/ValveCommand``); rosbags cannot skip damage, so a bag
that fails mid-way raises a :class:`FieldevalError` naming the last log time read.

Decoded messages are the backends' own objects (mcap_ros2: ``bytes``/lists; rosbags: numpy
arrays, ROS 1 headers with ``seq``); ``roles.py`` turns them into plain tables.
Time windows are inclusive at both ends: ``messages(start_ns=log.start_ns, end_ns=log.end_ns)``
is every message.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Iterable, Iterator

import numpy as np

from ..errors import FieldevalError
from . import salvage

ROS1_MAGIC = b"#ROSBAG V2.0\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
FORMATS = ("mcap", "ros2-bag", "ros1-bag")


class LogDamageWarning(UserWarning):
    """Part of a log could not be read and was skipped."""


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    msgtype: str            # ROS 2 style name, e.g. "sensor_msgs/msg/CompressedImage"
    message_count: int
    serialization: str      # "cdr" (ROS 2) or "ros1"


def iso_ns(t_ns: int | None) -> str:
    """Integer nanoseconds since the epoch as ISO 8601 UTC with nanoseconds."""
    if t_ns is None:
        return "-"
    return str(np.datetime64(int(t_ns), "ns")) + "Z"


def normalize_msgtype(name: str) -> str:
    """'sensor_msgs/CompressedImage' (ROS 1 style) -> 'sensor_msgs/msg/CompressedImage'."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


class Log:
    """A log opened for reading. Use :func:`open_log`; close it (or use ``with``)."""

    path: Path
    format: str
    start_ns: int | None    # first log time, None for an empty log
    end_ns: int | None      # last log time (inclusive)
    size_bytes: int

    def topics(self) -> dict[str, TopicInfo]:
        raise NotImplementedError

    def metadata(self) -> dict[str, dict[str, str]]:
        return {}

    @property
    def damage(self) -> list[str]:
        """One line per damaged part found so far (MCAP only; bags raise instead)."""
        return []

    def raw_messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                     end_ns: int | None = None) -> Iterator[tuple[str, int, Any]]:
        """(topic, log_time_ns, serialized payload) in log-time order, without decoding: the
        fast path (payloads are buffers: memoryview or bytes; serialization per
        ``topics()[t].serialization``)."""
        raise NotImplementedError

    def decode(self, topic: str, payload: Any, log_time_ns: int) -> Any:
        """Decode one payload of ``topic``; FieldevalError naming topic and log time."""
        raise NotImplementedError

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[tuple[str, int, Any]]:
        """(topic, log_time_ns, decoded message) in log-time order; bounds inclusive."""
        for topic, t, payload in self.raw_messages(topics, start_ns, end_ns):
            yield topic, t, self.decode(topic, payload, t)

    def close(self) -> None:
        pass

    def __enter__(self) -> "Log":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_topics(self, topics: Iterable[str] | None) -> list[str] | None:
        if topics is None:
            return None
        if isinstance(topics, str):
            topics = [topics]
        topics = list(topics)
        known = self.topics()
        for t in topics:
            if t not in known:
                raise FieldevalError(f"log {self.path} has no topic {t!r}; topics in the log: "
                                     f"{', '.join(known) or '(none)'}")
        return topics

    def _decode_error(self, topic: str, log_time_ns: int, exc: BaseException) -> FieldevalError:
        info = self.topics().get(topic)
        what = info.msgtype if info else "?"
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return FieldevalError(f"log {self.path}: message on topic {topic} at log time {log_time_ns} "
                              f"({iso_ns(log_time_ns)}) does not decode as {what}: {detail}")


# --------------------------------------------------------------------------------------
# MCAP


class McapLog(Log):
    format = "mcap"

    def __init__(self, path: Path, strict: bool = False):
        self.path = path
        self.strict = strict
        self.size_bytes = path.stat().st_size
        self._file: IO[bytes] | None = open(path, "rb")
        self._damage: dict[int, salvage.Damage] = {}
        self._decoders: dict[str, Any] = {}       # topic -> decode function
        self._factory = None
        try:
            index = salvage.index_from_summary(self._file, self.size_bytes)
            if index is None:
                index = self._scan()
        except BaseException:
            self._file.close()
            raise
        self._index = index
        self.start_ns, self.end_ns = index.start_ns, index.end_ns
        self._topic_channels: dict[str, list[int]] = {}
        for cid in sorted(index.channels):
            self._topic_channels.setdefault(index.channels[cid].topic, []).append(cid)
        self._topics: dict[str, TopicInfo] | None = None

    # -- indexing ---------------------------------------------------------------------
    def _scan(self) -> salvage.McapIndex:
        """Index a file without a readable summary: walk it, then load every chunk once to
        count messages and find the damaged ones (all reported now, in one warning)."""
        try:
            index = salvage.index_by_scan(self._file, self.size_bytes)
        except salvage.UnitError as exc:
            raise FieldevalError(f"log {self.path}: not a readable MCAP file ({exc})") from None
        good, times = [], []
        for unit in index.units:
            try:
                data = salvage.unit_records(self._file, unit)
                msgs = salvage.parse_records(data, None, None, None,
                                             on_channel=lambda c: index.channels.setdefault(c.id, c),
                                             on_schema=lambda s: index.schemas.setdefault(s.id, s))
            except Exception as exc:
                reason = str(exc) if isinstance(exc, salvage.UnitError) else f"{type(exc).__name__}: {exc}"
                index.damage.append(salvage.Damage(unit.offset, reason, unit.start_ns, unit.end_ns,
                                                   salvage.message_index_counts(self._file, unit)))
                continue
            counts: dict[int, int] = {}
            for t, _, cid, _ in msgs:
                counts[cid] = counts.get(cid, 0) + 1
            if msgs:
                times.append((min(m[0] for m in msgs), max(m[0] for m in msgs)))
            unit.channel_counts = counts
            good.append(unit)
        index.units = good
        index.channel_counts = {}
        for unit in good:
            for cid, n in unit.channel_counts.items():
                index.channel_counts[cid] = index.channel_counts.get(cid, 0) + n
        index.start_ns = min((a for a, _ in times), default=None)
        index.end_ns = max((b for _, b in times), default=None)
        if index.damage:
            self._index = index
            for d in index.damage:
                self._damage[d.offset] = d
            text = self._describe_all(index)
            if self.strict:
                raise FieldevalError(text)
            warnings.warn(text, LogDamageWarning, stacklevel=4)
        return index

    def _describe_all(self, index: salvage.McapIndex) -> str:
        read = sum(index.channel_counts.values())
        parts = [self._describe(d, index) for d in index.damage]
        return (f"log {self.path} is damaged; read {read} messages"
                f" (log time {iso_ns(index.start_ns)} .. {iso_ns(index.end_ns)}): " + "; ".join(parts))

    def _describe(self, d: salvage.Damage, index: salvage.McapIndex | None = None) -> str:
        index = index or self._index
        where = f"{d.reason} at byte {d.offset} of {self.size_bytes}"
        if d.to_end_of_file:
            span = f" (a chunk of log time {iso_ns(d.start_ns)} .. {iso_ns(d.end_ns)})" if d.start_ns is not None else ""
            return f"{where}{span}: everything after that byte is lost (message count unknown)"
        if d.lost_by_channel is None:
            lost = "an unknown number of messages"
        else:
            by_topic: dict[str, int] = {}
            for cid, n in sorted(d.lost_by_channel.items()):
                ch = index.channels.get(cid)
                name = ch.topic if ch else f"channel {cid}"
                by_topic[name] = by_topic.get(name, 0) + n
            lost = f"{d.lost} messages lost (" + ", ".join(f"{k} {v}" for k, v in by_topic.items()) + ")"
        return f"{where}: {lost}, log time {iso_ns(d.start_ns)} .. {iso_ns(d.end_ns)}"

    def _on_damage(self, unit: salvage.Unit, reason: str) -> None:
        if unit.offset in self._damage:
            return
        d = salvage.Damage(unit.offset, reason, unit.start_ns, unit.end_ns,
                           salvage.message_index_counts(self._file, unit))
        self._damage[unit.offset] = d
        text = f"log {self.path}: {self._describe(d)}; skipped, the rest of the log is read"
        if self.strict:
            raise FieldevalError(text)
        warnings.warn(text, LogDamageWarning, stacklevel=4)

    @property
    def damage(self) -> list[str]:
        return [self._describe(self._damage[k]) for k in sorted(self._damage)]

    # -- queries ----------------------------------------------------------------------
    def topics(self) -> dict[str, TopicInfo]:
        if self._topics is None:
            counts = self._index.channel_counts
            if counts is None:
                counts = self._count_messages()
            out = {}
            for topic in sorted(self._topic_channels):
                cids = self._topic_channels[topic]
                names = []
                for cid in cids:
                    ch = self._index.channels[cid]
                    schema = self._index.schemas.get(ch.schema_id)
                    name = normalize_msgtype(schema.name) if schema is not None else "(no schema)"
                    if name not in names:
                        names.append(name)
                ser = "cdr" if all(self._index.channels[c].message_encoding == "cdr" for c in cids) \
                    else self._index.channels[cids[0]].message_encoding
                out[topic] = TopicInfo(topic, " | ".join(names), sum(counts.get(c, 0) for c in cids), ser)
            self._topics = out
        return self._topics

    def _count_messages(self) -> dict[int, int]:
        counts: dict[int, int] = {}
        for _, cid, _ in salvage.iter_messages(self._open_file(), self._index.units, None, None, None,
                                               self._on_damage):
            counts[cid] = counts.get(cid, 0) + 1
        return counts

    def metadata(self) -> dict[str, dict[str, str]]:
        out: dict[str, dict[str, str]] = {}
        for name, data in self._index.metadata:
            out.setdefault(name, {}).update(data)
        return out

    def _open_file(self) -> IO[bytes]:
        if self._file is None:
            raise FieldevalError(f"log {self.path} is closed")
        return self._file

    def raw_messages(self, topics=None, start_ns=None, end_ns=None):
        topics = self._check_topics(topics)
        f = self._open_file()
        cids = None if topics is None else {c for t in topics for c in self._topic_channels[t]}
        channels = self._index.channels
        for t, cid, payload in salvage.iter_messages(f, self._index.units, cids, start_ns, end_ns,
                                                     self._on_damage):
            ch = channels.get(cid)
            if ch is None:
                continue        # a message on a channel the index does not know: unusable
            yield ch.topic, t, payload

    def decode(self, topic, payload, log_time_ns):
        dec = self._decoders.get(topic)
        if dec is None:
            dec = self._decoders[topic] = self._decoder_for(topic)
        try:
            return dec(bytes(payload))
        except Exception as exc:
            raise self._decode_error(topic, log_time_ns, exc) from None

    def _decoder_for(self, topic: str):
        from mcap_ros2.decoder import DecoderFactory

        if self._factory is None:
            self._factory = DecoderFactory()
        cid = self._topic_channels[topic][0]
        ch = self._index.channels[cid]
        schema = self._index.schemas.get(ch.schema_id)
        try:
            with contextlib.redirect_stderr(io.StringIO()):   # its parser prints what it rejects
                dec = self._factory.decoder_for(ch.message_encoding, schema)
        except Exception as exc:
            raise FieldevalError(f"log {self.path}: schema {schema.name if schema else '?'} of topic "
                                 f"{topic} does not parse: {exc}") from None
        if dec is None and ch.message_encoding == "cdr" and schema is not None:
            # e.g. a ros2idl schema (mcap_ros2 reads ros2msg only): a standard or fieldeval
            # type decodes with rosbags' definition of it
            from .msgdefs import typestore

            store, name = typestore(2), normalize_msgtype(schema.name)
            if name in store.fielddefs:
                return lambda data: store.deserialize_cdr(data, name)
        if dec is None:
            enc = schema.encoding if schema else "none"
            raise FieldevalError(f"log {self.path}: topic {topic} has message encoding "
                                 f"{ch.message_encoding!r} with schema encoding {enc!r}; fieldeval "
                                 "decodes ROS 2 messages only (encoding 'cdr', schema 'ros2msg')")
        return dec

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


# --------------------------------------------------------------------------------------
# ROS 2 bag folders and ROS 1 bags (rosbags)


class RosbagsLog(Log):
    def __init__(self, path: Path, fmt: str):
        from rosbags.highlevel import AnyReader

        from .msgdefs import typestore

        self.path = path
        self.format = fmt
        self.size_bytes = (sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
                           if path.is_dir() else path.stat().st_size)
        self._ser = "ros1" if fmt == "ros1-bag" else "cdr"
        self._fallback = typestore(2)
        try:
            self._reader = AnyReader([path], default_typestore=self._fallback)
            self._reader.open()
        except Exception as exc:
            raise FieldevalError(f"log {path}: not a readable {fmt} ({_one_line(exc)})") from None
        try:
            self._index_topics()
        except Exception as exc:     # e.g. a damaged metadata.yaml with wrong value types
            self.close()
            raise FieldevalError(f"log {path}: not a readable {fmt} ({_one_line(exc)})") from None

    def _index_topics(self) -> None:
        ar = self._reader
        self._conns: dict[str, list] = {}
        for c in ar.connections:
            self._conns.setdefault(c.topic, []).append(c)
        self._topics = {}
        for topic in sorted(self._conns):
            conns = self._conns[topic]
            names = []
            for c in conns:
                if normalize_msgtype(c.msgtype) not in names:
                    names.append(normalize_msgtype(c.msgtype))
            count = sum(int(c.msgcount) for c in conns)
            self._topics[topic] = TopicInfo(topic, " | ".join(names), count, self._ser)
        count = sum(i.message_count for i in self._topics.values())
        self.start_ns = int(ar.start_time) if count else None
        self.end_ns = int(ar.end_time) - 1 if count else None   # rosbags: last time + 1

    def topics(self):
        return self._topics

    def raw_messages(self, topics=None, start_ns=None, end_ns=None):
        topics = self._check_topics(topics)
        if self._reader is None:
            raise FieldevalError(f"log {self.path} is closed")
        conns = [c for t in (topics if topics is not None else self._conns) for c in self._conns[t]]
        if not conns:
            return
        stop = None if end_ns is None else end_ns + 1
        last = None
        it = self._reader.messages(connections=conns, start=start_ns, stop=stop)
        while True:
            try:
                conn, t, raw = next(it)
            except StopIteration:
                return
            except Exception as exc:
                after = f"after log time {last} ({iso_ns(last)})" if last is not None else "at its first message"
                raise FieldevalError(f"log {self.path}: unreadable {after}: {_one_line(exc)}") from None
            last = t
            yield conn.topic, t, raw

    def decode(self, topic, payload, log_time_ns):
        msgtype = self._conns[topic][0].msgtype
        try:
            if msgtype in self._reader.typestore.fielddefs:
                return self._reader.deserialize(payload, msgtype)
            if self._ser == "cdr":      # a bag with partial embedded definitions
                return self._fallback.deserialize_cdr(payload, msgtype)
            return self._reader.deserialize(payload, msgtype)
        except Exception as exc:
            raise self._decode_error(topic, log_time_ns, exc) from None

    def close(self):
        if self._reader is not None:
            self._reader.close()
            self._reader = None


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


# --------------------------------------------------------------------------------------


def detect_format(path: str | Path) -> tuple[str, Path]:
    """("mcap" | "ros2-bag" | "ros1-bag", path to open); FieldevalError if neither."""
    p = Path(path)
    if not p.exists():
        raise FieldevalError(f"log {p}: no such file or folder")
    if p.is_dir():
        if (p / "metadata.yaml").is_file():
            return "ros2-bag", p
        raise FieldevalError(f"log {p}: not an MCAP file or ROS bag (a folder without metadata.yaml)")
    if p.name == "metadata.yaml":
        return "ros2-bag", p.parent
    with open(p, "rb") as f:
        head = f.read(16)
    if head.startswith(salvage.MAGIC):
        return "mcap", p
    if head.startswith(ROS1_MAGIC):
        if p.suffix != ".bag":
            raise FieldevalError(f"log {p}: a ROS 1 bag must be named *.bag to be read")
        return "ros1-bag", p
    if head.startswith(SQLITE_MAGIC) and p.suffix == ".db3":
        return "ros2-bag", p
    found = "an empty file" if not head else f"starts with {head[:8]!r}"
    raise FieldevalError(f"log {p}: not an MCAP file or ROS bag (no MCAP magic, no metadata.yaml, "
                         f"not a ROS 1 bag; {found})")


def open_log(path: str | Path, strict: bool = False) -> Log:
    """Open an MCAP file, a ROS 2 bag (folder, or its .db3) or a ROS 1 .bag.

    ``strict``: damaged MCAP chunks raise FieldevalError instead of being skipped with a
    LogDamageWarning."""
    fmt, p = detect_format(path)
    if fmt == "mcap":
        return McapLog(p, strict=strict)
    return RosbagsLog(p, fmt)
