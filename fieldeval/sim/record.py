"""Writing the simulated log: message dicts for each topic and an atomic, time-ordered MCAP.

Messages come as ``(log_time_ns, tie, topic, msgtype, msg)`` from several generators already
sorted by log time; ``write_log`` merges them (ties broken by ``tie``, so the order is
deterministic) and writes ``out.tmp`` before renaming it to ``out``.
"""

from __future__ import annotations

import heapq
import json
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

from fieldeval.logs.writer import McapLogWriter, header

Record = tuple[int, int, str, str, dict]

T0_NS = 1_700_000_000 * 1_000_000_000


def dumps(obj) -> str:
    """Compact, deterministic JSON for ground-truth strings."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def string_msg(obj) -> dict:
    return {"data": dumps(obj)}


def compressed_image(stamp_ns: int, jpeg: bytes) -> dict:
    return {"header": header(stamp_ns, "camera"), "format": "jpeg", "data": jpeg}


def camera_info(stamp_ns: int, width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> dict:
    return {"header": header(stamp_ns, "camera"), "height": int(height), "width": int(width),
            "distortion_model": "plumb_bob", "d": [0.0] * 5,
            "k": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
            "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "p": [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}


def joint_state(stamp_ns: int, names: tuple[str, str], positions_rad: tuple[float, float]) -> dict:
    return {"header": header(stamp_ns, ""), "name": list(names), "position": [float(p) for p in positions_rad],
            "velocity": [], "effort": []}


def fluid_pressure(stamp_ns: int, pressure_pa: float, variance_pa2: float) -> dict:
    return {"header": header(stamp_ns, "boom"), "fluid_pressure": float(pressure_pa), "variance": float(variance_pa2)}


def float32(value: float) -> dict:
    return {"data": float(value)}


def valve_command(stamp_ns: int, states: tuple[bool, ...]) -> dict:
    return {"header": header(stamp_ns, "boom"), "open": [bool(s) for s in states]}


def boom_pose(stamp_ns: int, x_m: float, y_m: float, z_m: float) -> dict:
    return {"header": header(stamp_ns, "field"),
            "pose": {"position": {"x": float(x_m), "y": float(y_m), "z": float(z_m)},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}


def write_log(out: str | Path, streams: Iterable[Iterator[Record]], metadata: dict[str, str],
              chunk_size: int = 256 * 1024) -> tuple[int, int]:
    """Merge the time-ordered streams into ``out`` atomically; returns (messages, bytes)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    n = 0
    try:
        with McapLogWriter(tmp, chunk_size=chunk_size) as w:
            w.add_metadata("fieldeval", metadata)
            last = None
            for log_ns, _tie, topic, msgtype, msg in heapq.merge(*streams, key=lambda r: (r[0], r[1])):
                if last is not None and log_ns < last:
                    raise AssertionError(f"log time went backwards on {topic}")
                last = log_ns
                w.write(topic, msgtype, msg, log_ns)
                n += 1
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return n, out.stat().st_size
