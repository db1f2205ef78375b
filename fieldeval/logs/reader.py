"""One reader over ROS 2 MCAP files, ROS 2 bag folders and ROS 1 bags.

``open_log(path)`` returns a :class:`Log` (a context manager). Opening checks the whole
log once: every MCAP chunk is loaded (decompression, CRC), every bag message read. A
damaged log then raises one :class:`FieldevalError` line (what is lost, what survives, how
to go on) unless ``salvage=True``: MCAP files are indexed (``mcap_index.py``) and read
chunk by chunk (``salvage.py``), so a damaged chunk or a cut-off file loses only the
messages it holds, with one :class:`LogDamageWarning`, and ``log.damage_report()`` says
exactly what was lost (``damage.py``). Bags go through ``rosbags.highlevel.AnyReader`` (``bags.py``)
with fieldeval's typestore (for the custom ``fieldeval_msgs/msg/ValveCommand``); rosbags
cannot skip damage, so a damaged bag raises, naming the last log time read.

Decoded messages are the backends' own objects (mcap_ros2: ``bytes``/lists; rosbags: numpy
arrays, ROS 1 headers with ``seq``); ``roles.py`` turns them into plain tables.
Time windows are inclusive at both ends: ``messages(start_ns=log.start_ns, end_ns=log.end_ns)``
is every message.
"""

from __future__ import annotations

import contextlib
import copy
import io
import os
import stat
import warnings
from array import array
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from ..errors import FieldevalError
from .damage import damage_report_of, describe_damage, empty_damage_report, iso_ns, short_reason, stop_message
from .mcap_index import MAGIC, Damage, McapIndex, Unit, UnitError, index_by_scan, index_from_summary
from .salvage import iter_messages, message_index_counts, verify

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

    def damage_report(self) -> dict[str, Any]:
        """What damage cost, JSON-ready (see :func:`damage_report_of`); all zeros for a
        healthy log. Bags that are damaged do not open, so theirs is always healthy."""
        return empty_damage_report(self.size_bytes)

    def raw_messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                     end_ns: int | None = None) -> Iterator[tuple[str, int, Any]]:
        """(topic, log_time_ns, serialized payload) in log-time order, without decoding: the
        fast path (payloads are buffers: memoryview or bytes; serialization per
        ``topics()[t].serialization``)."""
        raise NotImplementedError

    def decode(self, topic: str, payload: Any, log_time_ns: int) -> Any:
        """Decode one payload of ``topic``; FieldevalError naming topic and log time."""
        raise NotImplementedError

    def field_definitions(self, topic: str) -> Mapping[str, Any]:
        """rosbags' field definitions of ``topic``'s type and the types it uses, as the log defines
        them (MCAP schema, bag connection record) over the standard ROS types."""
        raise NotImplementedError

    def log_times(self, topics: Iterable[str]) -> dict[str, np.ndarray]:
        """Sorted log times (int64 ns) of every message of each of ``topics``, payloads not read."""
        topics = self._check_topics(topics) or []
        times: dict[str, array] = {t: array("q") for t in topics}
        for topic, t, _ in self.raw_messages(topics):
            times[topic].append(t)
        return {t: np.sort(np.frombuffer(times[t], np.int64)) if len(times[t]) else np.zeros(0, np.int64)
                for t in topics}

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[tuple[str, int, Any]]:
        """(topic, log_time_ns, decoded message) in log-time order; bounds inclusive."""
        for topic, t, payload in self.raw_messages(topics, start_ns, end_ns):
            yield topic, t, self.decode(topic, payload, t)

    def close(self) -> None:
        pass

    def __enter__(self) -> Log:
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

    def __init__(self, path: Path, salvage: bool = False):
        self.path = path
        self.salvage = salvage
        self.size_bytes = path.stat().st_size
        self._file: IO[bytes] = _open_for_reading(path)
        self._damage: dict[int, Damage] = {}
        self._decoders: dict[str, Any] = {}       # topic -> decode function
        self._factory = None
        try:
            index = self._index_and_verify()
            self._index = index
            self._topic_channels: dict[str, list[int]] = {}
            for cid in sorted(index.channels):
                self._topic_channels.setdefault(index.channels[cid].topic, []).append(cid)
            self._report = damage_report_of(index, self.size_bytes)
            if self._report["damaged"] and not salvage:
                raise FieldevalError(stop_message(self.path, self._report,
                                                  [short_reason(d) for d in index.damage]))
        except BaseException:
            self._file.close()
            raise
        self.start_ns, self.end_ns = index.start_ns, index.end_ns
        for d in index.damage:
            self._damage[d.offset] = d
        self._topics: dict[str, TopicInfo] | None = None
        if self._report["damaged"]:
            warnings.warn(f"log {self.path} is damaged; evaluating what survives (--salvage): "
                          + "; ".join(self._report["reasons"]), LogDamageWarning, stacklevel=3)

    # -- indexing ---------------------------------------------------------------------
    def _index_and_verify(self) -> McapIndex:
        """Index from the summary, else by a scan of record headers; then load every chunk
        once (CRC, counts, times), so that all damage is known before anything is read."""
        try:
            index = index_from_summary(self._file, self.size_bytes)
            if index is None:
                index = index_by_scan(self._file, self.size_bytes)
            verify(self._file, index, self.size_bytes)
        except UnitError as exc:
            raise FieldevalError(f"log {self.path}: not a readable MCAP file ({exc})") from None
        except OSError as exc:
            raise FieldevalError(f"log {self.path}: cannot be read ({exc.strerror or exc})") from None
        return index

    def damage_report(self) -> dict[str, Any]:
        return copy.deepcopy(self._report)

    def _describe(self, d: Damage) -> str:
        return describe_damage(d, self._index, self.size_bytes)

    def _on_damage(self, unit: Unit, reason: str) -> None:
        """A chunk that verified at open but fails now (the file changed under us)."""
        if unit.offset in self._damage:
            return
        d = Damage(unit.offset, reason, unit.start_ns, unit.end_ns, message_index_counts(self._file, unit),
                   False, unit.length)
        self._damage[unit.offset] = d
        text = f"log {self.path}: {self._describe(d)}; the file changed while it was read"
        if not self.salvage:
            raise FieldevalError(text)
        warnings.warn(text, LogDamageWarning, stacklevel=4)

    @property
    def damage(self) -> list[str]:
        at_open = {d.offset for d in self._index.damage}
        later = [self._describe(self._damage[k]) for k in sorted(self._damage) if k not in at_open]
        return self._report["reasons"] + later + [n for n in self._report["notes"] if n.startswith("channel records")]

    # -- queries ----------------------------------------------------------------------
    def topics(self) -> dict[str, TopicInfo]:
        """Topics with the messages that can be read; a topic whose every message was lost
        to damage is left out (``damage_report()["topics_lost"]`` names it)."""
        if self._topics is None:
            counts = self._index.channel_counts
            lost = set(self._report["topics_lost"])
            out = {}
            for topic in sorted(self._topic_channels):
                if topic in lost:
                    continue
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

    def metadata(self) -> dict[str, dict[str, str]]:
        out: dict[str, dict[str, str]] = {}
        for name, data in self._index.metadata:
            out.setdefault(name, {}).update(data)
        return out

    def _open_file(self) -> IO[bytes]:
        if self._file is None:
            raise FieldevalError(f"log {self.path} is closed")
        return self._file

    def log_times(self, topics):
        """From the log times that the check at open recorded per chunk (no chunk is read again)."""
        topics = self._check_topics(topics) or []
        self._open_file()
        out = {}
        for topic in topics:
            cids = self._topic_channels[topic]
            parts = [np.frombuffer(u.log_times[c], np.int64) for u in self._index.units
                     for c in cids if u.log_times and c in u.log_times]
            out[topic] = np.sort(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
        return out

    def raw_messages(self, topics=None, start_ns=None, end_ns=None):
        topics = self._check_topics(topics)
        f = self._open_file()
        cids = None if topics is None else {c for t in topics for c in self._topic_channels[t]}
        channels = self._index.channels
        for t, cid, payload in iter_messages(f, self._index.units, cids, start_ns, end_ns, self._on_damage):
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

    def field_definitions(self, topic: str) -> Mapping[str, Any]:
        from .msgdefs import schema_field_definitions

        schema = self._index.schemas.get(self._index.channels[self._topic_channels[topic][0]].schema_id)
        return schema_field_definitions(schema, f"log {self.path}: topic {topic}")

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


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


# --------------------------------------------------------------------------------------


def _open_for_reading(path: Path) -> IO[bytes]:
    try:
        return open(path, "rb")
    except OSError as exc:
        raise FieldevalError(f"log {path}: cannot be read ({_os_reason(exc)})") from None


def _os_reason(exc: OSError) -> str:
    return "permission denied" if isinstance(exc, PermissionError) else (exc.strerror or type(exc).__name__)


def detect_format(path: str | Path) -> tuple[str, Path]:
    """("mcap" | "ros2-bag" | "ros1-bag", path to open); FieldevalError if neither. Only
    regular files (and folders of them) are opened: a FIFO, socket or device is refused
    before anything blocks on it."""
    from ..inputs import file_kind, require_folder

    p = Path(path)
    try:
        mode = os.stat(p).st_mode
    except FileNotFoundError:
        raise FieldevalError(f"log {p}: no such file or folder") from None
    except OSError as exc:
        raise FieldevalError(f"log {p}: cannot be read ({_os_reason(exc)})") from None
    if stat.S_ISDIR(mode):
        if (p / "metadata.yaml").is_file():
            return "ros2-bag", require_folder(p, "log")
        raise FieldevalError(f"log {p}: not an MCAP file or ROS bag (a folder without metadata.yaml)")
    if not stat.S_ISREG(mode):
        raise FieldevalError(f"log {p}: is {file_kind(mode)}, not a regular file; fieldeval reads logs "
                             "only from regular files (copy it to a file first)")
    if p.name == "metadata.yaml":
        return "ros2-bag", require_folder(p.parent, "log")
    with _open_for_reading(p) as f:
        try:
            head = f.read(16)
        except OSError as exc:
            raise FieldevalError(f"log {p}: cannot be read ({_os_reason(exc)})") from None
    if head.startswith(MAGIC):
        return "mcap", p
    if head.startswith(ROS1_MAGIC):
        if p.suffix != ".bag":
            raise FieldevalError(f"log {p}: a ROS 1 bag must be named *.bag to be read")
        return "ros1-bag", p
    if head.startswith(SQLITE_MAGIC) and p.suffix == ".db3":
        require_folder(p.parent, "log")
        return "ros2-bag", p
    found = "an empty file" if not head else f"starts with {head[:8]!r}"
    raise FieldevalError(f"log {p}: not an MCAP file or ROS bag (no MCAP magic, no metadata.yaml, "
                         f"not a ROS 1 bag; {found})")


def open_log(path: str | Path, salvage: bool = False) -> Log:
    """Open an MCAP file, a ROS 2 bag (folder, or its .db3) or a ROS 1 .bag.

    Every chunk is checked when the log opens (one pass over the file), so damage is known
    before anything is read: a damaged log raises one FieldevalError line saying what is
    lost and what survives, unless ``salvage`` is true (MCAP only), which reads what
    survives with one :class:`LogDamageWarning`; :meth:`Log.damage_report` says what was
    lost. A damaged bag always raises."""
    fmt, p = detect_format(path)
    if fmt == "mcap":
        return McapLog(p, salvage=salvage)
    from .bags import RosbagsLog

    return RosbagsLog(p, fmt)
