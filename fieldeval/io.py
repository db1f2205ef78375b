"""Atomic, deterministic output files: JSON, text and Parquet.

Every writer goes through a temporary file in the target folder (a unique name, so that
concurrent writers never collide), ``fsync`` and ``os.replace``, so a crash never leaves a
half-written output and nothing already written is lost. Files are created with mode
``0o666`` filtered by the process umask (0644 under the usual umask 022), like any other
program's files; a failed write removes its temporary file before the error propagates.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import secrets
from pathlib import Path
from typing import Any

import numpy as np


def _write_all(fd: int, data: bytes) -> None:
    """Write every byte of ``data`` to ``fd`` (the one place file contents hit the OS)."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def write_new_file(path: str | Path, data: bytes, *, fsync: bool = False) -> Path:
    """Create ``path`` (it must not exist) holding ``data``; mode 0o666 & ~umask. On any
    failure the partly written file is removed and the error re-raised."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666)
    try:
        try:
            _write_all(fd, data)
            if fsync:
                os.fsync(fd)
        finally:
            os.close(fd)
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return path


def unique_name(stem: str) -> str:
    """``stem`` + ``-<pid>-<random hex>``: a name no other process or call will pick."""
    return f"{stem}-{os.getpid()}-{secrets.token_hex(6)}"


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(unique_name(f".{path.name}") + ".tmp")
    try:
        write_new_file(tmp, data, fsync=True)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def to_jsonable(obj: Any) -> Any:
    """numpy scalars/arrays -> Python; NaN/inf -> None (JSON has no NaN); tuples -> lists.
    Dicts and lists that need no change come back as they are (not copied): a document
    that is JSON-able already costs no second copy of itself."""
    t = type(obj)
    if t is float:                                   # the common leaves first: this walks whole documents
        return obj if math.isfinite(obj) else None
    if t is str or t is int or t is bool or obj is None:
        return obj
    if isinstance(obj, dict):
        new = {str(k): to_jsonable(v) for k, v in obj.items()}
        same = t is dict and all(type(k) is str for k in obj) and all(
            a is b for a, b in zip(obj.values(), new.values()))
        return obj if same else new
    if isinstance(obj, (list, tuple)):
        items = [to_jsonable(v) for v in obj]
        return obj if t is list and all(a is b for a, b in zip(obj, items)) else items
    if isinstance(obj, np.ndarray):
        return [to_jsonable(v) for v in obj.tolist()]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    return obj


def dumps_json(obj: Any) -> str:
    """Canonical JSON: sorted keys, two-space indent, repr floats, trailing newline."""
    return json_bytes(obj).decode("utf-8")


def json_bytes(obj: Any, *, batch: int = 8192) -> bytes:
    """Canonical JSON (:func:`dumps_json`) as UTF-8, joined in batches: the encoder's many
    small pieces (an indented encoder yields one per token) are never all alive at once, so
    a large document (a long log's metrics) costs its own size in memory, not ten times that."""
    pieces: list[str] = []
    out = bytearray()
    for piece in json.JSONEncoder(sort_keys=True, indent=2, allow_nan=False).iterencode(to_jsonable(obj)):
        pieces.append(piece)
        if len(pieces) >= batch:
            out += "".join(pieces).encode("utf-8")
            pieces.clear()
    pieces.append("\n")
    out += "".join(pieces).encode("utf-8")
    return bytes(out)


def compact_json_bytes(obj: Any) -> bytes:
    """The same document as :func:`json_bytes` without whitespace, from the C encoder (an
    indented document goes through json's Python encoder): for machine-read files such as
    the stage cache; loads to equal values."""
    return json.dumps(to_jsonable(obj), sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def write_json(path: str | Path, obj: Any) -> Path:
    return atomic_write_bytes(path, json_bytes(obj))


def parquet_bytes(df) -> bytes:
    """A DataFrame as Parquet bytes (zstd, no index), byte-identical for identical frames."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    return sink.getvalue().to_pybytes()


def write_parquet(path: str | Path, df) -> Path:
    """A DataFrame as Parquet (zstd, no index), byte-identical for identical frames."""
    return atomic_write_bytes(path, parquet_bytes(df))


def file_sha256(path: Path) -> str:
    """sha256 of a file, or of a folder's files (relative names and contents, sorted)."""
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for p in files:
        if path.is_dir():
            h.update(str(p.relative_to(path)).encode() + b"\0")
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()
