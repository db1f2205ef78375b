"""ROS 2 bag folders and ROS 1 bags through ``rosbags.highlevel.AnyReader``, as a :class:`~.reader.Log`.

fieldeval's typestore (``msgdefs.py``) adds the custom ``fieldeval_msgs/msg/ValveCommand``.
rosbags cannot skip damage, so the whole bag is read once when it opens and a damaged bag
raises, naming the last log time read. A rosbags reader keeps one file position, so every
thread that reads gets its own reader.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

from ..errors import FieldevalError
from .damage import iso_ns
from .reader import Log, TopicInfo, _one_line, normalize_msgtype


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
        self._owner = threading.get_ident()
        self._others: dict[int, Any] = {}       # thread -> its own AnyReader (_reader_here)
        self._lock = threading.Lock()
        try:
            self._reader = AnyReader([path], default_typestore=self._fallback)
            self._reader.open()
        except Exception as exc:
            raise FieldevalError(f"log {path}: not a readable {fmt} ({_one_line(exc)}); if it is damaged: "
                                 "fieldeval's --salvage reads damaged MCAP files only") from None
        try:
            self._index_topics()
        except Exception as exc:     # e.g. a damaged metadata.yaml with wrong value types
            self.close()
            raise FieldevalError(f"log {path}: not a readable {fmt} ({_one_line(exc)})") from None
        try:
            self._verify()
        except BaseException:
            self.close()
            raise

    def _verify(self) -> None:
        """Read every message once (not decoded), up front: rosbags cannot skip damage, so a
        bag that fails part-way stops here, before any stage runs, naming the last log time
        read; its index's message counts must match what is there."""
        counts: dict[str, int] = {}
        try:
            for topic, _, _ in self.raw_messages():
                counts[topic] = counts.get(topic, 0) + 1
        except FieldevalError as exc:
            raise FieldevalError(f"{self.path.name}: damaged log: {self.format} {exc}; fieldeval's --salvage reads "
                                 "damaged MCAP files only (convert the readable part of the bag to MCAP)") from None
        bad = [t for t, info in self._topics.items() if counts.get(t, 0) != info.message_count]
        if bad:
            t = bad[0]
            raise FieldevalError(f"{self.path.name}: damaged log: {self.format} {self.path}: topic {t} holds "
                                 f"{counts.get(t, 0)} messages, its index says {self._topics[t].message_count}; "
                                 "fieldeval's --salvage reads damaged MCAP files only")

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

    def _reader_here(self):
        """The AnyReader of the calling thread: a rosbags reader keeps one file position, so
        each other thread that reads (stages side by side, ``-j N``) opens its own once; the
        connections are matched to it by topic and id."""
        if self._reader is None:
            raise FieldevalError(f"log {self.path} is closed")
        me = threading.get_ident()
        if me == self._owner:
            return self._reader
        with self._lock:
            if me not in self._others:
                from rosbags.highlevel import AnyReader

                try:
                    other = AnyReader([self.path], default_typestore=self._fallback)
                    other.open()
                except Exception as exc:      # the bag changed since it was checked at open
                    raise FieldevalError(f"log {self.path}: no longer readable as a {self.format} "
                                         f"({_one_line(exc)}); did it change while it was read?") from None
                self._others[me] = other
            return self._others[me]

    def raw_messages(self, topics=None, start_ns=None, end_ns=None):
        topics = self._check_topics(topics)
        reader = self._reader_here()
        wanted = {(c.topic, c.id) for t in (topics if topics is not None else self._conns) for c in self._conns[t]}
        conns = [c for c in reader.connections if (c.topic, c.id) in wanted]
        if not conns:
            return
        stop = None if end_ns is None else end_ns + 1
        last = None
        it = reader.messages(connections=conns, start=start_ns, stop=stop)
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

    def field_definitions(self, topic: str) -> dict[str, Any]:
        from .msgdefs import typestore

        own = self._reader.typestore.fielddefs if self._reader is not None else {}   # the bag's own definitions
        return {**typestore(1 if self.format == "ros1-bag" else 2).fielddefs, **own}

    def close(self):
        with self._lock:
            readers, self._others = [self._reader, *self._others.values()], {}
            self._reader = None
        for r in readers:
            if r is not None:
                r.close()
