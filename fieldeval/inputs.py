"""Input paths checked before they are opened: one clear line instead of a hang or a traceback.

``open()`` on a FIFO blocks until a writer appears, on a socket it fails with ENXIO, and on
a character device it may read forever; an unreadable file raises ``PermissionError``
from deep inside a library. Every path fieldeval reads goes through these helpers first:

    from fieldeval.inputs import open_regular_file, require_regular_file
    path = require_regular_file(args.pipeline, "pipeline file")
    with open_regular_file(path, "pipeline file") as f: ...
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path
from typing import IO

from .errors import FieldevalError

_KINDS = [(stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device")]


def file_kind(mode: int) -> str:
    """'a regular file', 'a folder', 'a FIFO (named pipe)', ... for an ``st_mode``."""
    if stat.S_ISREG(mode):
        return "a regular file"
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def _stat(path: Path, what: str) -> os.stat_result:
    try:
        return os.stat(path)                 # follows symlinks: a link to a FIFO is a FIFO
    except FileNotFoundError:
        raise FieldevalError(f"{what} {path}: no such file or folder") from None
    except OSError as exc:
        raise FieldevalError(f"{what} {path}: {_reason(exc)}") from None


def _reason(exc: OSError) -> str:
    if exc.errno in (errno.EACCES, errno.EPERM):
        return "cannot be read (permission denied)"
    return f"cannot be read ({exc.strerror or type(exc).__name__})"


def require_regular_file(path: str | Path, what: str) -> Path:
    """``path`` if it is a regular file (after symlinks); else FieldevalError naming
    ``what`` (e.g. "log", "pipeline file", "valve_fit file"), the path and what it is."""
    p = Path(path)
    mode = _stat(p, what).st_mode
    if not stat.S_ISREG(mode):
        raise FieldevalError(f"{what} {p}: is {file_kind(mode)}, not a regular file; "
                             "fieldeval reads only regular files")
    return p


def require_folder(path: str | Path, what: str) -> Path:
    """``path`` if it is a folder whose entries (recursively) are folders or regular files:
    a FIFO inside a bag folder would block whatever reads it."""
    p = Path(path)
    mode = _stat(p, what).st_mode
    if not stat.S_ISDIR(mode):
        raise FieldevalError(f"{what} {p}: is {file_kind(mode)}, not a folder")
    try:
        entries = sorted(p.rglob("*"))
    except OSError as exc:
        raise FieldevalError(f"{what} {p}: {_reason(exc)}") from None
    for entry in entries:
        m = _stat(entry, f"{what} {p}: entry").st_mode
        if not (stat.S_ISREG(m) or stat.S_ISDIR(m)):
            raise FieldevalError(f"{what} {p}: {entry.relative_to(p)} is {file_kind(m)}, not a regular file; "
                                 "fieldeval reads only regular files")
    return p


def open_regular_file(path: str | Path, what: str, mode: str = "rb", **kwargs) -> IO:
    """``open(path, mode)`` of a checked regular file; OSError (permission denied, ...)
    becomes one FieldevalError line. Read modes only."""
    if any(c in mode for c in "wax+"):
        raise ValueError("open_regular_file opens inputs for reading only")
    p = require_regular_file(path, what)
    try:
        return open(p, mode, **kwargs)
    except OSError as exc:
        raise FieldevalError(f"{what} {p}: {_reason(exc)}") from None


def read_input_bytes(path: str | Path, what: str) -> bytes:
    """All bytes of a checked regular file (one FieldevalError line on any OS error)."""
    with open_regular_file(path, what) as f:
        try:
            return f.read()
        except OSError as exc:
            raise FieldevalError(f"{what} {path}: {_reason(exc)}") from None


def read_input_text(path: str | Path, what: str, encoding: str = "utf-8") -> str:
    """Text of a checked regular file; a file that is not valid ``encoding`` is one line."""
    data = read_input_bytes(path, what)
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as exc:
        raise FieldevalError(f"{what} {path}: not {encoding} text (byte {exc.start})") from None
