"""Transactional output folders: a run's results replace the previous ones in one step.

``fieldeval run LOG --out OUT`` writes ``metrics.json``, ``manifest.json`` and ``tables/``
into a private staging folder next to OUT (same parent, so same filesystem), then swaps it
with OUT. Everything of the earlier run that this run did not write is gone afterwards; the
stage cache (``OUT/.fieldeval-cache``, or a ``--cache`` folder inside OUT) moves into the new
folder. Names used in OUT's parent, all hidden: ``.OUT.fieldeval-lock`` (the lock file, removed by its holder),
``.OUT.fieldeval-new-<pid>-<hex>`` (staging) and ``.OUT.fieldeval-old-<pid>-<hex>``.

Concurrency: one run at a time writes OUT. The writer holds ``fcntl.flock`` on the lock file
from the clean-up of stale folders to the end of the swap; a second run *waits* for it
(printing "waiting for another fieldeval run writing OUT" after a second) and then replaces
OUT with its own complete results. The kernel drops the lock when its holder dies, SIGKILL
included. The stage cache itself is safe to share between concurrent runs.

The swap, and what a SIGKILL at each point leaves:

1. staging is written (files fsynced). Killed: OUT holds the old complete results; the
   staging folder is deleted by the next run.
2. the cache folder is renamed from OUT into staging. Killed right after: OUT holds the old
   complete results without its cache; the next run renames the cache back before deleting
   the staging folder.
3. ``renameat2(RENAME_EXCHANGE)`` swaps staging and OUT atomically: OUT is the new complete
   folder (with the cache), the staging name holds the old results. Killed after: the next
   run deletes the old results.
4. the old results are deleted, the parent is fsynced.

Where the filesystem cannot exchange two names (not Linux, or EINVAL from the filesystem),
step 3 is two renames, OUT -> ``-old-`` then staging -> OUT; killed between them, OUT is
briefly absent and the next run renames the old results back (step 2's recovery then
restores the cache). OUT must not be a mount point (it could not be renamed), and a folder
that does not hold fieldeval results is never replaced. Every OS-level failure (OUT is a
file or lies below one, a read-only or full filesystem, no permission) is one
``FieldevalError`` line; the staging folder is removed and the old results stay.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import os
import re
import shutil
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

from .errors import FieldevalError
from .io import unique_name, write_new_file

CACHE_NAME = ".fieldeval-cache"
RESULT_NAMES = ("metrics.json", "manifest.json", CACHE_NAME)  # any of these: a fieldeval folder
WAIT_MESSAGE_AFTER_S = 1.0
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100
_held = threading.local()


def _target(out_dir: str | Path) -> Path:
    """OUT as an absolute path with a symlinked OUT resolved (the swap replaces a folder)."""
    return Path(os.path.realpath(os.path.abspath(out_dir)))


def _why(exc: OSError) -> str:
    where = f": {exc.filename}" if exc.filename else ""
    return f"{exc.strerror or exc}{where}"


def _lock_path(out: Path) -> Path:
    return out.parent / f".{out.name}.fieldeval-lock"


def _ours(out: Path, kind: str) -> re.Pattern[str]:
    return re.compile(rf"\.{re.escape(out.name)}\.fieldeval-{kind}-\d+-[0-9a-f]+")


def check_output_folder(out_dir: str | Path, keep: Iterable[str | Path] = ()) -> Path:
    """Fail early, with one line, when OUT cannot take results: it is a file, lies below a
    file, is a mount point, holds something other than fieldeval results, or its parent is
    not writable. Creates nothing. Returns OUT as an absolute path."""
    out = _target(out_dir)
    if out.exists() and not out.is_dir():
        raise FieldevalError(f"output folder {out} is an existing file, not a folder; pass another --out")
    ancestor = out.parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise FieldevalError(f"output folder {out} lies below {ancestor}, which is a file, not a folder; "
                             "pass another --out")
    if out.is_dir() and os.path.ismount(out):
        raise FieldevalError(f"output folder {out} is a mount point, which cannot be replaced as a whole; "
                             f"pass a folder inside it, e.g. --out {out / 'run'}")
    _check_replaceable(out, _keep_names(out, keep))
    try:
        write_new_file(ancestor / unique_name(f".{out.name}.fieldeval-probe"), b"").unlink()
    except OSError as exc:
        raise FieldevalError(f"output folder {out}: cannot write in {ancestor} ({exc.strerror or exc}); "
                             "pass an --out on a writable filesystem") from None
    return out


def output_cache_folder(out_dir: str | Path, cache_dir: str | Path | None) -> Path:
    """Check OUT (:func:`check_output_folder`), undo what a killed run left next to it (so its
    cache is back in OUT before the replay uses it), and return the stage cache folder:
    ``cache_dir`` or ``OUT/.fieldeval-cache``."""
    cache = Path(cache_dir) if cache_dir else Path(out_dir) / CACHE_NAME
    out = check_output_folder(out_dir, keep=[cache])
    if out.parent.is_dir() and any(_ours(out, "new").fullmatch(n) or _ours(out, "old").fullmatch(n)
                                   for n in os.listdir(out.parent)):
        try:   # a killed run's cache may lie in its staging folder: back into OUT before the replay
            with output_lock(out):
                _recover(out)
        except OSError as exc:
            raise FieldevalError(f"output folder {out}: cannot clean up after an earlier run ({_why(exc)})") from None
    return cache


def _check_replaceable(out: Path, keep: list[str]) -> None:
    if not out.is_dir():
        return
    held = sorted(os.listdir(out))
    if held and not set(held) & {*RESULT_NAMES, *keep}:
        shown = ", ".join(held[:5]) + (", ..." if len(held) > 5 else "")
        raise FieldevalError(f"output folder {out} exists and holds no fieldeval results ({shown}); "
                             "fieldeval replaces its output folder as a whole, so pass a new or empty --out")


@contextlib.contextmanager
def output_lock(out_dir: str | Path) -> Iterator[None]:
    """Hold the lock on OUT's results (``flock`` on ``.OUT.fieldeval-lock`` in its parent);
    waits for another holder, saying so after a second. Re-entrant within a thread."""
    out = _target(out_dir)
    held: set[str] = _held.__dict__.setdefault("paths", set())
    if str(out) in held:
        yield
        return
    lock = _lock_path(out)
    lock.parent.mkdir(parents=True, exist_ok=True)
    fd = _open_locked(lock, out)
    try:
        held.add(str(out))
        try:
            yield
        finally:
            held.discard(str(out))
    finally:
        with contextlib.suppress(OSError):   # removed while held: a waiter on it re-opens (_open_locked)
            os.unlink(lock)
        os.close(fd)  # releases the lock


def _open_locked(lock: Path, out: Path) -> int:
    """A descriptor holding ``flock`` on the file that is ``lock`` now: a holder removes the
    file before it releases, so a lock won on a removed file is given up and taken again."""
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        try:
            _acquire(fd, out)
            st = os.fstat(fd)
            try:
                now = os.stat(lock)
            except FileNotFoundError:
                now = None
        except BaseException:
            os.close(fd)
            raise
        if now is not None and (now.st_dev, now.st_ino) == (st.st_dev, st.st_ino):
            return fd
        os.close(fd)


def _acquire(fd: int, out: Path) -> None:
    deadline = time.monotonic() + WAIT_MESSAGE_AFTER_S
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            if time.monotonic() >= deadline:
                break
            time.sleep(0.05)
    print(f"fieldeval: waiting for another fieldeval run writing {out}", file=sys.stderr, flush=True)
    fcntl.flock(fd, fcntl.LOCK_EX)


def _recover(out: Path) -> None:
    """Under the lock: undo what killed runs left in OUT's parent (see the module docstring)."""
    names = sorted(os.listdir(out.parent))
    for name in filter(_ours(out, "old").fullmatch, names):
        old = out.parent / name
        if not out.exists():
            os.rename(old, out)  # killed between the two renames of the fallback swap
        else:
            shutil.rmtree(old)
    for name in filter(_ours(out, "new").fullmatch, names):
        staged = out.parent / name
        for child in (CACHE_NAME, *_kept_elsewhere(staged)):
            if (staged / child).is_dir() and out.is_dir() and not (out / child).exists():
                os.rename(staged / child, out / child)
        shutil.rmtree(staged)


def _kept_elsewhere(staged: Path) -> list[str]:
    """Other top-level folders of a staging folder that are stage caches (``--cache OUT/x``)."""
    return sorted(p.name for p in staged.iterdir() if p.is_dir() and p.name != CACHE_NAME
                  and p.name != "tables" and any(p.glob("*/*/_index.json")))


def _keep_names(out: Path, keep: Iterable[str | Path]) -> list[str]:
    """OUT's children that survive the swap: the default cache and any cache folder inside OUT."""
    names = {CACHE_NAME}
    for path in keep:
        rel = os.path.relpath(_target(path), out)
        if rel != "." and not rel.startswith(".."):
            names.add(Path(rel).parts[0])
    return sorted(names)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two names (Linux ``renameat2``); False where that is not supported."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _remove_tree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)


def _swap(staged: Path, out: Path, keep: list[str]) -> None:
    """Put ``staged`` in OUT's place (steps 2-4 of the module docstring)."""
    if not out.exists():
        os.rename(staged, out)
        _fsync_dir(out.parent)
        return
    moved = []
    try:
        for name in keep:
            if (out / name).exists():
                os.rename(out / name, staged / name)
                moved.append(name)
        if _exchange(staged, out):
            old = staged
        else:
            old = out.parent / unique_name(f".{out.name}.fieldeval-old")
            os.rename(out, old)
            try:
                os.rename(staged, out)
            except BaseException:
                os.rename(old, out)
                raise
    except BaseException:
        for name in moved:  # the swap did not happen: the cache goes back where it was
            if (staged / name).exists() and not (out / name).exists():
                os.rename(staged / name, out / name)
        raise
    with contextlib.suppress(OSError):  # the swap is done; durability is best effort from here
        _fsync_dir(out.parent)
    _remove_tree(old)


@contextlib.contextmanager
def replace_folder(out_dir: str | Path, *, keep: Iterable[str | Path] = ()) -> Iterator[Path]:
    """Yield an empty staging folder; when the block ends without error, it replaces OUT in
    one step, with OUT's cache folder (and any path of ``keep`` inside OUT) carried over. On
    an error nothing of the new results remains and OUT is as before; an ``OSError``
    becomes one ``FieldevalError`` line."""
    out = _target(out_dir)
    keep = list(keep)
    try:
        with output_lock(out):
            _recover(out)
            check_output_folder(out, keep)
            staged = out.parent / unique_name(f".{out.name}.fieldeval-new")
            os.mkdir(staged)  # umask mode; it becomes OUT
            try:
                yield staged
                for folder in sorted(p for p in staged.rglob("*") if p.is_dir()):
                    _fsync_dir(folder)
                _fsync_dir(staged)
                _swap(staged, out, _keep_names(out, keep))
            except BaseException:
                if staged.exists() and staged != out:
                    _remove_tree(staged)
                raise
    except OSError as exc:
        raise FieldevalError(f"output folder {out}: cannot write the results ({_why(exc)}); "
                             "the previous results, if any, are unchanged") from None
