"""Comparing results as numbers, with a stated tolerance, where a comparison crosses a
process, a format or a machine.

Byte-identical results are a property of the code on one machine and one process (the same
log twice, a cache load): tests of that compare bytes. Across processes and machines the
floats may differ in their last bits: oneDNN picks the CNN's convolution kernels by CPU and
thread count, libm and numpy's SIMD loops by CPU. Measured: the tobacco log's
``chemical.saving`` is 0.721030312 on this machine's AVX2 kernels and 0.721030210 with
``ONEDNN_MAX_CPU_ISA=SSE41``, 1.4e-7 relative, because a box corner moving in its last bit
moves a command time by nanoseconds. Hence:

- :data:`REL`: floats agree to 1e-6 relative (a margin of 7x over the largest difference
  measured across ISAs), or :data:`ABS` absolute near zero;
- integer nanosecond times (``*_ns``) to :data:`NS` (1 us, against the 1 ms resolution of
  every timing figure the tool reports);
- counts, strings, booleans, keys and shapes exactly: a last-bit difference that changes a
  count is a real difference.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

REL = 1e-6
ABS = 1e-9
NS = 1_000


def _close(a: float, b: float, rel: float, abs_: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return a == b or abs(a - b) <= max(rel * max(abs(a), abs(b)), abs_)


def differences(a: Any, b: Any, path: str = "", rel: float = REL, abs_: float = ABS, ns: int = NS) -> list[str]:
    """Where two JSON-like documents differ beyond the tolerances (module doc), as
    ``"path: a != b"`` lines; empty when they agree."""
    out: list[str] = []
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return [f"{path}: keys {sorted(set(a) ^ set(b))} in one only"]
        for k in sorted(a):
            out += differences(a[k], b[k], f"{path}.{k}" if path else str(k), rel, abs_, ns)
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: {len(a)} items != {len(b)}"]
        for i, (x, y) in enumerate(zip(a, b)):
            out += differences(x, y, f"{path}[{i}]", rel, abs_, ns)
        return out
    if isinstance(a, bool) or isinstance(b, bool) or not all(isinstance(v, (int, float)) for v in (a, b)):
        return [] if a == b else [f"{path}: {a!r} != {b!r}"]
    if isinstance(a, int) and isinstance(b, int):
        ok = abs(a - b) <= ns if re.sub(r"(\[\d+\])+$", "", path).endswith("_ns") else a == b
    else:
        ok = _close(float(a), float(b), rel, abs_)
    return [] if ok else [f"{path}: {a!r} != {b!r}"]


def assert_close(a: Any, b: Any, what: str = "", **tol) -> None:
    """Two JSON-like documents agree within the tolerances (module doc)."""
    diff = differences(a, b, **tol)
    assert not diff, f"{what} differ in {len(diff)} place(s): " + "; ".join(diff[:5])


def metrics_of(run_dir: Path) -> dict:
    """metrics.json of a run folder less its wall-clock ``performance`` section."""
    m = json.loads((Path(run_dir) / "metrics.json").read_text())
    m.pop("performance", None)
    return m


def table_differences(a: pd.DataFrame, b: pd.DataFrame, name: str, rel: float = REL, ns: int = NS) -> list[str]:
    """Where two stage tables differ: columns, dtypes and row counts exactly; float columns
    within ``rel``, ``*_ns`` integer columns within ``ns``, every other column exactly."""
    if list(a.columns) != list(b.columns) or len(a) != len(b):
        return [f"{name}: columns {list(a.columns)} x {len(a)} rows != {list(b.columns)} x {len(b)}"]
    out = []
    for c in a.columns:
        x, y = a[c], b[c]
        if x.dtype != y.dtype:
            out.append(f"{name}.{c}: dtype {x.dtype} != {y.dtype}")
        elif pd.api.types.is_float_dtype(x):
            xa, ya = x.to_numpy(np.float64), y.to_numpy(np.float64)
            bad = ~(np.isclose(xa, ya, rtol=rel, atol=ABS) | (np.isnan(xa) & np.isnan(ya)))
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                out.append(f"{name}.{c}: {int(bad.sum())} rows differ, first row {i}: {xa[i]!r} != {ya[i]!r}")
        elif c.endswith("_ns") and pd.api.types.is_integer_dtype(x):
            xa, ya = x.to_numpy(np.int64), y.to_numpy(np.int64)
            bad = np.abs(xa - ya) > ns
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                out.append(f"{name}.{c}: {int(bad.sum())} rows differ by more than {ns} ns, first row {i}")
        elif not x.equals(y):
            out.append(f"{name}.{c}: values differ")
    return out


def assert_runs_agree(a: Path, b: Path, *, ignore: tuple[str, ...] = (), **tol) -> None:
    """Two run folders hold the same results within the tolerances (module doc): metrics.json
    less ``performance`` (and the top-level keys ``ignore``), and every stage table."""
    ma, mb = metrics_of(a), metrics_of(b)
    for k in ignore:
        ma.pop(k, None)
        mb.pop(k, None)
    assert_close(ma, mb, f"metrics.json of {a} and {b}", **tol)
    ta = sorted(p.name for p in (Path(a) / "tables").glob("*.parquet"))
    tb = sorted(p.name for p in (Path(b) / "tables").glob("*.parquet"))
    assert ta == tb, f"stage tables of {a} and {b} differ: {sorted(set(ta) ^ set(tb))}"
    diff = []
    for name in ta:
        diff += table_differences(pd.read_parquet(Path(a) / "tables" / name), pd.read_parquet(Path(b) / "tables" / name),
                                  name, **{k: v for k, v in tol.items() if k in ("rel", "ns")})
    assert not diff, f"stage tables of {a} and {b}: " + "; ".join(diff[:5])


_NUMBER = re.compile(r"-?\d+(?:\.(\d+))?(?:[eE][-+]?\d+)?")


def same_bytes(a: Path, b: Path) -> bool:
    """Every table file and metrics.json (less its wall-clock ``performance``) of two runs
    byte for byte (json.dumps of the parsed document: the file's own key order and numbers)."""
    def content(run_dir):
        m = json.loads((run_dir / "metrics.json").read_text())
        m.pop("performance")
        tables = {p.name: p.read_bytes() for p in sorted((run_dir / "tables").glob("*.parquet"))}
        return json.dumps(m), tables
    return content(a) == content(b)


def text_differences(a: str, b: str) -> list[str]:
    """Where two report texts (md, tex, csv, json) differ: the text between numbers exactly,
    each number within one unit of its last written decimal (a figure that sits on a
    rounding edge may round either way on another CPU; docs/metrics.md, "Precision of the
    reports")."""
    na, nb = list(_NUMBER.finditer(a)), list(_NUMBER.finditer(b))
    if _NUMBER.sub("#", a) != _NUMBER.sub("#", b) or len(na) != len(nb):
        la, lb = a.splitlines(), b.splitlines()
        first = next((i for i, (x, y) in enumerate(zip(la, lb)) if _NUMBER.sub("#", x) != _NUMBER.sub("#", y)),
                     min(len(la), len(lb)))
        return [f"the text differs at line {first + 1}: {la[first] if first < len(la) else '(end)'!r} != "
                f"{lb[first] if first < len(lb) else '(end)'!r}"]
    out = []
    for x, y in zip(na, nb):
        if x.group(0) == y.group(0):
            continue
        decimals = max(len(x.group(1) or ""), len(y.group(1) or ""))
        if abs(float(x.group(0)) - float(y.group(0))) > 1.000001 * 10.0 ** -decimals:
            line = a.count("\n", 0, x.start()) + 1
            out.append(f"line {line}: {x.group(0)} != {y.group(0)}")
    return out


def assert_same_report_files(fresh: Path, committed: Path, names: list[str]) -> None:
    """The report files ``names`` of two folders agree as text with numbers (:func:`text_differences`)."""
    problems = []
    for n in names:
        diff = text_differences((committed / n).read_text(), (fresh / n).read_text())
        problems += [f"{n}: {d}" for d in diff[:3]]
    assert not problems, f"{committed} is stale (run `fieldeval tables`): " + "; ".join(problems[:6])


#: A regenerated sample log's frames: the renderer's floats are quantized to 8 bits and then
#: JPEG-coded, so a last-bit difference can move a pixel that sits on a rounding edge by a
#: level, and the JPEG block around it a little: at most this share of pixels may differ,
#: none by more than :data:`PIXEL_LEVELS`.
PIXEL_SHARE = 1e-3
PIXEL_LEVELS = 8


def _plain(v: Any) -> Any:
    slots = getattr(type(v), "__slots__", None)
    if slots:
        return {k: _plain(getattr(v, k)) for k in slots}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def _image_differences(a: bytes, b: bytes, where: str) -> list[str]:
    import cv2

    x, y = (cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_UNCHANGED) for d in (a, b))
    if x is None or y is None or x.shape != y.shape:
        return [f"{where}: frames do not decode to the same shape"]
    d = np.abs(x.astype(np.int16) - y.astype(np.int16))
    share = float(np.count_nonzero(d)) / d.size
    if share > PIXEL_SHARE or int(d.max()) > PIXEL_LEVELS:
        return [f"{where}: {share:.2%} of pixels differ, by up to {int(d.max())} levels"]
    return []


def log_differences(a: Path, b: Path) -> list[str]:
    """Where two MCAP logs differ as data: metadata, topics and types exactly, each topic's
    messages in order with log times and stamps within :data:`NS`, numbers within
    :data:`REL`, JSON strings as JSON, JPEG frames by their decoded pixels."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    def content(path: Path):
        with open(path, "rb") as f:
            r = make_reader(f, decoder_factories=[DecoderFactory()])
            meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
            msgs: dict[str, list] = {}
            for schema, channel, message, decoded in r.iter_decoded_messages():
                msgs.setdefault(f"{channel.topic} ({schema.name})", []).append((message.log_time, decoded))
        return meta, msgs

    (ma, a_msgs), (mb, b_msgs) = content(a), content(b)
    out = differences(ma, mb, "metadata")
    if sorted(a_msgs) != sorted(b_msgs):
        return out + [f"topics differ: {sorted(set(a_msgs) ^ set(b_msgs))}"]
    for topic in sorted(a_msgs):
        xs, ys = a_msgs[topic], b_msgs[topic]
        if len(xs) != len(ys):
            out.append(f"{topic}: {len(xs)} messages != {len(ys)}")
            continue
        for k, ((tx, x), (ty, y)) in enumerate(zip(xs, ys)):
            where = f"{topic} message {k}"
            if abs(tx - ty) > NS:
                out.append(f"{where}: log time {tx} != {ty}")
            px, py = _plain(x), _plain(y)
            if "CompressedImage" in topic:
                out += _image_differences(bytes(px.pop("data")), bytes(py.pop("data")), where)
            elif set(px) == {"data"} and isinstance(px["data"], str) and px["data"][:1] in "{[":
                px, py = json.loads(px["data"]), json.loads(py["data"])
            out += [d for d in differences(px, py, where) if not _within_a_stamp(d)]
            if len(out) > 20:
                return out
    return out


def _within_a_stamp(line: str) -> bool:
    """A header stamp's nanoseconds that differ by at most :data:`NS` (``...nanosec: 5 != 6``)."""
    m = re.match(r".*\.nanosec: (\d+) != (\d+)$", line)
    return bool(m) and abs(int(m.group(1)) - int(m.group(2))) <= NS
