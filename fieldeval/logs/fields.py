"""Field access that hides the backend: mcap_ros2 gives ``bytes`` and lists, rosbags numpy
arrays and ROS 1 field names such as ``K``; the readers use these helpers to get plain data.
"""

from __future__ import annotations

import weakref
from array import array
from typing import Any

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from .reader import Log, iso_ns


def stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def as_bytes(x) -> bytes:
    if isinstance(x, np.ndarray):
        return x.astype(np.uint8, copy=False).tobytes()
    return bytes(x)


def first_field(msg, *names):
    """The first of ``names`` the message has (ROS 2 lower-case, ROS 1 upper-case)."""
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise AttributeError(f"message has none of the fields {names}")


#: Per open MCAP log: the payloads read ahead by :func:`topic_payloads`, handed out once each.
_READ_AHEAD: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _read_ahead_topics(log: Log, topic: str) -> list[str]:
    """``topic`` and the log's other signal and ground-truth topics (the role defaults but
    frames, with the types their roles read): what the read stage takes, in one pass."""
    from .roles import DEFAULT_TOPICS, ROLE_TYPES

    known = log.topics()
    out = [topic]
    for role, t in DEFAULT_TOPICS.items():
        if role != "frames" and t != topic and t in known and known[t].msgtype in ROLE_TYPES[role]:
            out.append(t)
    return out


def topic_payloads(log: Log, topic: str) -> tuple[list[int], list[bytes]]:
    """(log times, serialized payloads) of every message of ``topic``, in log order. For an
    MCAP log the first call reads the payloads of all its signal and ground-truth topics in
    one pass over the chunks (each pass decompresses every chunk that holds any of them, the
    frames' chunks too), copies them out (a few bytes each) and hands each topic out once;
    other calls read their topic alone."""
    ahead = _READ_AHEAD.get(log)
    if ahead is not None and topic in ahead:
        return ahead.pop(topic)
    if ahead is None and getattr(log, "format", None) == "mcap":
        wanted = _read_ahead_topics(log, topic)
        got: dict[str, tuple[list[int], list[bytes]]] = {t: ([], []) for t in wanted}
        for name, t, payload in log.raw_messages(wanted):
            times, payloads = got[name]
            times.append(t)
            payloads.append(bytes(payload))
        _READ_AHEAD[log] = got
        return got.pop(topic)
    times, payloads = [], []
    for _, t, payload in log.raw_messages([topic]):
        times.append(t)
        payloads.append(bytes(payload))
    return times, payloads


def read_ahead(log: Log, topic: str) -> tuple[list[int], list[bytes]] | None:
    """The payloads of ``topic`` that :func:`topic_payloads` read ahead and did not hand out
    yet (handed out now), else None; reads nothing."""
    ahead = _READ_AHEAD.get(log)
    return ahead.pop(topic) if ahead is not None and topic in ahead else None


def each_message(log: Log, topic: str, fn, payloads: tuple[list[int], list] | None = None) -> None:
    """``fn(log_time_ns, message)`` for every message of ``topic`` (``payloads``: its (log
    times, payloads) from :func:`topic_payloads`, read here when None). A message without the
    fields its type should have (e.g. a damaged schema in the log) is a FieldevalError
    naming topic and log time, not an AttributeError."""
    msgtype = log.topics()[topic].msgtype
    times, raw = topic_payloads(log, topic) if payloads is None else payloads
    for t, payload in zip(times, raw):
        msg = log.decode(topic, payload, t)
        try:
            fn(t, msg)
        except FieldevalError:
            raise
        except (AttributeError, TypeError, ValueError, IndexError, KeyError, OverflowError) as exc:
            raise FieldevalError(f"{where_in_log(log, topic, t)}: unusable {msgtype} message "
                                 f"({type(exc).__name__}: {exc})") from None


def where_in_log(log: Log, topic: str, t: int) -> str:
    return f"log {log.path} topic {topic} at log time {t} ({iso_ns(t)})"


def typed_table(columns: dict[str, tuple[Any, str]], sort_by: str | None = "t_ns") -> pd.DataFrame:
    df = pd.DataFrame({k: np.asarray(v, dtype=d) for k, (v, d) in columns.items()})
    if sort_by is not None and len(df):
        df = df.sort_values(sort_by, kind="stable").reset_index(drop=True)
    return df


def as_array(a: array, dtype) -> np.ndarray:
    return np.asarray(a, dtype=dtype) if len(a) else np.zeros(0, dtype)
