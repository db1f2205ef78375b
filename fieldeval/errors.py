"""One exception type for every error a user can cause; the CLI prints it as one line.
Warnings print as one line too (:func:`one_line_warnings`)."""

from __future__ import annotations

import contextlib
import sys
import warnings
from collections.abc import Iterator


class FieldevalError(Exception):
    """Bad input or an unmet precondition. The message says which file, topic, time or key,
    and what was expected; the CLI prints it without a traceback and exits non-zero."""


def format_warning(message, category=None, filename=None, lineno=None, line=None) -> str:
    """A warning as one line, ``fieldeval: warning: ...``: no source file, line or code."""
    text = " ".join(str(message).split())
    return f"fieldeval: warning: {text}\n"


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    stream = file if file is not None else sys.stderr
    with contextlib.suppress(OSError, ValueError):   # stderr gone (closed pipe): nothing to tell
        stream.write(format_warning(message, category, filename, lineno, line))


@contextlib.contextmanager
def one_line_warnings() -> Iterator[None]:
    """Inside the block, warnings print as one line each (:func:`format_warning`); the
    previous handler comes back afterwards."""
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        yield
