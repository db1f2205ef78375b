"""Where the project's folders are: pipelines/, schemas/, models/ and sample_logs/.

schemas/ and pipelines/ live at the top of the repository; the package reaches them through
the symlinks ``fieldeval/_schemas`` and ``fieldeval/_pipelines``, which a wheel bundles
(pyproject.toml). models/ and sample_logs/ exist only in a source checkout.
"""

from __future__ import annotations

from pathlib import Path

from .errors import FieldevalError

#: The fieldeval package folder.
PACKAGE_DIR = Path(__file__).resolve().parent
#: The repository (source checkout) that holds the package.
REPOSITORY_DIR = PACKAGE_DIR.parent


def pipelines_dir() -> Path:
    """The pipelines shipped with fieldeval (the repository's pipelines/, through the
    package's ``_pipelines`` link)."""
    return PACKAGE_DIR / "_pipelines"


def schemas_dir() -> Path:
    """The schemas/ folder (installed inside the package as ``_schemas`` in a wheel, next to
    the package in a source checkout)."""
    for cand in (PACKAGE_DIR / "_schemas", REPOSITORY_DIR / "schemas"):
        if cand.is_dir():
            return cand
    raise FileNotFoundError("fieldeval's schemas/ folder was not found next to the package")


def models_dir() -> Path:
    """The repository's models/ folder (the committed detector model)."""
    return REPOSITORY_DIR / "models"


def sample_logs_dir() -> Path:
    """The repository's sample_logs/ folder (the committed simulated logs)."""
    return REPOSITORY_DIR / "sample_logs"


# --------------------------------------------------------------------------------------
# which pipeline file runs: a path given by the user must exist; a bare name given by the
# user that is no existing path, and a name in a log's metadata (always), are looked up
# under the shipped pipelines/ only, never in the current folder.


def _toml_name(name: str) -> str:
    return name if name.endswith(".toml") else name + ".toml"


def _has_separator(name: str) -> bool:
    return "/" in name or "\\" in name


def resolve_pipeline_path(name_or_path: str) -> Path:
    """The pipeline file the user named (``--pipeline``), as an absolute path.

    An existing file is used as given. Otherwise a bare name (no path separator:
    ``zhou2021`` or ``zhou2021.toml``) is the shipped ``pipelines/`` file of that name. A
    path that does not exist is a FieldevalError, never a fallback to a shipped file; it
    suggests the shipped file of the same name where there is one.
    """
    given = Path(name_or_path)
    if given.is_file():
        return given.resolve()
    if given.exists():
        raise FieldevalError(f"pipeline {name_or_path!r}: {given} is not a regular file")
    if name_or_path and not _has_separator(name_or_path) and name_or_path not in (".", ".."):
        cand = pipelines_dir() / _toml_name(name_or_path)
        if cand.is_file():
            return cand.resolve()
    known = ", ".join(sorted(p.name for p in pipelines_dir().glob("*.toml")))
    hint = ""
    if given.name and (pipelines_dir() / _toml_name(given.name)).is_file():
        hint = f"; the shipped one of that name is pipelines/{_toml_name(given.name)}"
    raise FieldevalError(f"pipeline file {name_or_path} does not exist{hint} (pipelines shipped with "
                         f"fieldeval: {known})")


def shipped_pipeline(name: str, where: str) -> Path:
    """The shipped ``pipelines/`` file a log's metadata names (absolute path): a bare file
    name only (docs/conventions.md), looked up nowhere else; ``where`` starts the error line."""
    if (not name or _has_separator(name) or name in (".", "..") or Path(name).is_absolute()
            or ".." in Path(name).parts):
        raise FieldevalError(f"{where}: the log's metadata names pipeline {name!r}; a log may name only a "
                             "file under pipelines/ by its bare name (e.g. zhou2021.toml); pass --pipeline FILE")
    cand = pipelines_dir() / _toml_name(name)
    if not cand.is_file():
        known = ", ".join(sorted(p.name for p in pipelines_dir().glob("*.toml")))
        raise FieldevalError(f"{where}: the log names pipeline {name!r}, which is not under pipelines/ "
                             f"(shipped: {known}); pass --pipeline FILE")
    return cand.resolve()

