"""Write ROS 2 MCAP logs (CDR messages, zstd chunks, chunk CRCs on) from plain dicts.

Used by the simulator and by tests that build small logs by hand. Message dicts use the
ROS field names; byte arrays as ``bytes``, number arrays as lists (mcap-ros2 rejects numpy).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mcap.writer import CompressionType
from mcap_ros2.writer import Writer as Ros2Writer

from .msgdefs import msgdef_text


def stamp(t_ns: int) -> dict[str, int]:
    """builtin_interfaces/Time from integer nanoseconds."""
    return {"sec": int(t_ns // 1_000_000_000), "nanosec": int(t_ns % 1_000_000_000)}


def header(t_ns: int, frame_id: str = "") -> dict[str, Any]:
    return {"stamp": stamp(t_ns), "frame_id": frame_id}


class McapLogWriter:
    """Context manager: ``with McapLogWriter(path) as w: w.write(topic, msgtype, msg, t_ns)``.

    A topic is bound to the type it is first written with; writing another type to it raises.
    """

    def __init__(self, path: str | Path, chunk_size: int = 256 * 1024):
        self.path = Path(path)
        self._file = open(self.path, "wb")  # noqa: SIM115 - the writer owns it until close()
        self._writer = Ros2Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._schemas: dict[str, Any] = {}
        self._topic_types: dict[str, str] = {}

    def write(self, topic: str, msgtype: str, msg: Any, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        bound = self._topic_types.setdefault(topic, msgtype)
        if bound != msgtype:
            raise ValueError(f"topic {topic} already carries {bound}, cannot write {msgtype}")
        schema = self._schemas.get(msgtype)
        if schema is None:
            schema = self._schemas[msgtype] = self._writer.register_msgdef(msgtype, msgdef_text(msgtype))
        self._writer.write_message(topic, schema, msg, log_time=int(log_time_ns),
                                   publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """An MCAP metadata record (string keys and values)."""
        self._writer._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def close(self) -> None:
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> McapLogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
