"""Field access that hides the backend: mcap_ros2 gives ``bytes`` and lists, rosbags numpy
arrays and ROS 1 field names such as ``K``; the readers use these helpers to get plain data.
"""

from __future__ import annotations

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


def topic_payloads(log: Log, topic: str) -> tuple[list[int], list[bytes]]:
    """(log times, serialized payloads) of every message of ``topic``, in log order: those an
    MCAP log copied out when it opened (its signal and ground-truth topics, from the check
    of every chunk: :meth:`~fieldeval.logs.reader.Log.kept_at_open`, handed out once), else
    read in a pass over the topic alone."""
    kept = log.kept_at_open(topic)
    if kept is not None:
        return kept
    times, payloads = [], []
    for _, t, payload in log.raw_messages([topic]):
        times.append(t)
        payloads.append(bytes(payload))
    return times, payloads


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
