"""Pipeline files: TOML, validated against schemas/pipeline.schema.json, merged over defaults.

A pipeline file describes one experiment setup (topics, rig geometry, stage parameters).
Errors name the file, the key and its line, e.g.
``pipelines/x.toml:31: [schedule].margin_m: -1 is less than the minimum of 0``. Every
number must be finite (TOML allows ``nan`` and ``inf``; a pipeline may not use them).

Which file runs is decided by :func:`fieldeval.resources.resolve_pipeline_path` and
:func:`fieldeval.resources.shipped_pipeline` (re-exported here).
"""

from __future__ import annotations

import copy
import json
import math
import re
import tomllib
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any

import jsonschema

from .errors import FieldevalError
from .inputs import require_regular_file
from .resources import (  # noqa: F401 - the two resolvers are re-exported
    models_dir,
    pipelines_dir,
    resolve_pipeline_path,
    schemas_dir,
    shipped_pipeline,
)
from .sections import Pipeline, defaults

#: Values used where a pipeline file is silent (the defaults of :mod:`fieldeval.sections`).
DEFAULTS: dict[str, dict[str, Any]] = defaults()


@lru_cache(maxsize=1)
def _schema() -> dict:
    return json.loads((schemas_dir() / "pipeline.schema.json").read_text())


def _deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _line_of(text: str, path: list) -> int | None:
    """Best-effort line number of a key path like ['schedule', 'margin_m'] in TOML text."""
    lines = text.splitlines()
    start, section = 0, None
    if path and isinstance(path[0], str):
        header = re.compile(r"^\s*\[\s*" + re.escape(path[0]) + r"\s*\]\s*(#.*)?$")
        for i, line in enumerate(lines):
            if header.match(line):
                start, section = i, i + 1
                break
    if len(path) >= 2 and isinstance(path[1], str):
        key = re.compile(r"^\s*" + re.escape(path[1]) + r"\s*=")
        for i in range(start, len(lines)):
            if i > start and lines[i].lstrip().startswith("[") and section is not None:
                break
            if key.match(lines[i]):
                return i + 1
    return section


def _where(path: list) -> str:
    if not path:
        return "(top level)"
    head = f"[{path[0]}]"
    rest = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path[1:])
    return head + rest


def _first_non_finite(obj: Any, path: list) -> tuple[list, float] | None:
    """Key path and value of the first nan / inf number in ``obj`` (file order), or None."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return path, obj
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for key, value in items:
        found = _first_non_finite(value, path + [key])
        if found:
            return found
    return None


def validate_pipeline(cfg: dict, source: str = "<pipeline>", text: str = "") -> None:
    """Raise FieldevalError for the first non-finite number, else the first schema
    violation (deterministic order)."""
    bad = _first_non_finite(cfg, [])
    if bad:
        path, value = bad
        line = _line_of(text, path) if text else None
        loc = f"{source}:{line}" if line else source
        raise FieldevalError(f"{loc}: {_where(path)}: {value} is not a finite number "
                             "(TOML nan / inf are not allowed in a pipeline file)")
    _check(cfg, _schema(), source, text)


def _check(cfg: dict, schema: dict, source: str, text: str) -> None:
    """FieldevalError naming file, line and key for the first violation of ``schema``."""
    validator = jsonschema.Draft202012Validator(schema)
    errors = sorted(validator.iter_errors(cfg), key=lambda e: (list(map(str, e.absolute_path)), e.message))
    if not errors:
        return
    err = errors[0]
    path = list(err.absolute_path)
    if err.validator == "additionalProperties":
        extra = sorted(set(err.instance) - set(err.schema.get("properties", {})))
        path = path + extra[:1]
        allowed = ", ".join(sorted(err.schema.get("properties", {})))
        message = f"unknown key (allowed here: {allowed})"
    else:
        message = err.message
    line = _line_of(text, path) if text else None
    loc = f"{source}:{line}" if line else source
    raise FieldevalError(f"{loc}: {_where(path)}: {message}")


def load_pipeline(path: str | Path, overrides: Mapping[str, Any] | None = None) -> Pipeline:
    """Read a pipeline file, apply ``overrides`` (``{"schedule.margin_m": 0.02}``: the
    ``--set SECTION.KEY=VALUE`` of a sweep), merge over DEFAULTS, validate, and return it
    typed (:class:`~fieldeval.sections.Pipeline`). The one reader of pipeline files."""
    path = Path(path)
    if not path.is_file():
        known = ", ".join(sorted(p.name for p in pipelines_dir().glob("*.toml")))
        what = "is not a regular file" if path.exists() else "does not exist"
        raise FieldevalError(f"pipeline file {path} {what} (pipelines shipped with fieldeval: {known})")
    text = _read_text(path, f"pipeline file {path}")
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FieldevalError(f"{path}: not valid TOML: {exc}") from None
    validate_pipeline(raw, str(path), text)
    set_items = tuple(sorted((overrides or {}).items()))
    if set_items:
        raw = apply_overrides(raw, set_items)
        validate_pipeline(raw, f"{path} with --set {', '.join(k for k, _ in set_items)}")
    cfg = _deep_merge(DEFAULTS, raw)
    validate_pipeline(cfg, str(path), text)
    if sorted(cfg["rig"]["nozzle_x_m"]) != list(cfg["rig"]["nozzle_x_m"]):
        raise FieldevalError(f"{path}:{_line_of(text, ['rig', 'nozzle_x_m'])}: [rig].nozzle_x_m must be in "
                             f"increasing lateral order (nozzle 0 leftmost); got {cfg['rig']['nozzle_x_m']}")
    if cfg["detect"]["detector"] == "cnn":
        cfg["detect"].update(_resolve_model(path, text, cfg["detect"]))
    for section in ("schedule", "actuate"):
        if "valve_fit" in cfg[section]:
            cfg[section].update(_timing_from_fit(path, text, section, cfg[section].pop("valve_fit")))
    for key in ("plants", "stains"):
        if cfg["survey"].get(key):
            cfg["survey"].update(_resolve_survey_file(path, text, key, cfg["survey"][key]))
    return Pipeline.from_dict(cfg, source=str(path), overrides=set_items)


def apply_overrides(raw: dict[str, Any], items: tuple[tuple[str, Any], ...]) -> dict[str, Any]:
    """``raw`` with each ``SECTION.KEY`` of ``items`` set (a copy); unknown sections and
    keys are caught by the schema check that follows."""
    out = copy.deepcopy(raw)
    for dotted, value in items:
        section, dot, key = dotted.partition(".")
        if not (section and dot and key) or "." in key:
            raise FieldevalError(f"--set {dotted}: expected SECTION.KEY (e.g. schedule.margin_m)")
        if not isinstance(out.setdefault(section, {}), dict):
            raise FieldevalError(f"--set {dotted}: [{section}] is not a section")
        out[section][key] = value
    return out


def load_topics(path: str | Path) -> dict[str, Any]:
    """Role -> topic (or binding table, as the file spells it) from the ``[topics]`` table of a
    pipeline file, or of a file that holds only ``[topics]`` (a topic map for ``fieldeval
    inspect``), checked against the same schema as a whole pipeline's; roles it does not name
    keep the defaults."""
    path = require_regular_file(path, "pipeline file")
    text = _read_text(path, f"pipeline file {path}")
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FieldevalError(f"{path}: not valid TOML: {exc}") from None
    doc = {"topics": raw.get("topics", {})}
    _check(doc, {"type": "object", "properties": {"topics": _schema()["properties"]["topics"]}}, str(path), text)
    return {**DEFAULTS["topics"], **doc["topics"]}


#: A pipeline or valve-fit file larger than this is not one (and is not read whole).
MAX_TEXT_BYTES = 10 * 1024 * 1024


def _read_text(path: Path, what: str) -> str:
    """The UTF-8 text of a regular file; FieldevalError (one line) when it cannot be."""
    try:
        size = path.stat().st_size
        if size > MAX_TEXT_BYTES:
            raise FieldevalError(f"{what} is {size} bytes; expected a text file of at most {MAX_TEXT_BYTES} bytes")
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FieldevalError(f"{what} is not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    except OSError as exc:
        raise FieldevalError(f"{what} cannot be read ({exc.strerror or type(exc).__name__})") from None


def _resolve_model(pipeline: Path, text: str, detect: dict) -> dict[str, str]:
    """``[detect].model`` of a ``cnn`` pipeline as an absolute path plus its sha256
    (``model_sha256``), so the detect stage's cache key changes whenever the model file
    does. A relative path is looked up next to the pipeline file, then under the shipped
    pipelines/ folder, then in models/."""
    from .io import file_sha256

    where = f"{pipeline}:{_line_of(text, ['detect', 'model']) or _line_of(text, ['detect'])}: [detect].model"
    name = detect.get("model")
    if not name:
        raise FieldevalError(f"{where}: detector = 'cnn' needs model = \"FILE\" (a model made by "
                             "`fieldeval detector train`, or an ONNX / TorchScript export)")
    given = Path(name)
    tries = [given] if given.is_absolute() else [pipeline.parent / given, pipelines_dir() / given,
                                                 models_dir() / given.name]
    found = next((t for t in tries if t.is_file()), None)
    if found is None:
        raise FieldevalError(f"{where}: model file {name!r} not found (looked at {', '.join(map(str, tries))})")
    try:
        sha = file_sha256(found)
    except OSError as exc:
        raise FieldevalError(f"{where}: model file {found} cannot be read "
                             f"({exc.strerror or type(exc).__name__})") from None
    return {"model": str(found.resolve()), "model_sha256": sha}


def _resolve_survey_file(pipeline: Path, text: str, key: str, name: str) -> dict[str, str]:
    """``[survey].plants`` / ``.stains`` as an absolute path plus its sha256 (``plants_sha256``),
    so the read stage's cache key changes with the file's content; a relative path is relative
    to the pipeline file (``fieldeval run --truth`` passes absolute ones)."""
    from .io import file_sha256

    where = f"{pipeline}:{_line_of(text, ['survey', key]) or _line_of(text, ['survey']) or ''}".rstrip(":")
    where = f"{where}: [survey].{key}"
    given = Path(name)
    found = given if given.is_absolute() else pipeline.parent / given
    try:
        require_regular_file(found, f"{where}: survey file")
        sha = file_sha256(found)
    except FieldevalError as exc:
        raise FieldevalError(str(exc) if str(exc).startswith(where) else f"{where}: {exc}") from None
    except OSError as exc:
        raise FieldevalError(f"{where}: survey file {found} cannot be read ({exc.strerror or type(exc).__name__})") from None
    return {key: str(found.resolve()), f"{key}_sha256": sha}


def _timing_from_fit(pipeline: Path, text: str, section: str, fit_file: str) -> dict[str, float]:
    """Y1 / Y2 (s) at the optimum of a ``fieldeval valve fit --json`` result (Zhou Eq 4-5);
    the file name is relative to the pipeline file. The values replace valve_open_s and
    valve_close_s, so they enter the stage cache keys like any other parameter."""
    from .hydraulics.valve_rsm import timing_from_fit

    fit_path = (pipeline.parent / fit_file) if not Path(fit_file).is_absolute() else Path(fit_file)
    where = f"{pipeline}:{_line_of(text, [section, 'valve_fit'])}: [{section}].valve_fit"
    if not fit_path.exists():
        raise FieldevalError(f"{where}: {fit_path} does not exist (make it with `fieldeval valve fit LOG --json FILE`)")
    if not fit_path.is_file():
        raise FieldevalError(f"{where}: {fit_path} is not a regular file "
                             "(expected a `fieldeval valve fit --json` result)")
    fit_text = _read_text(fit_path, f"{where}: {fit_path}")
    try:
        fit = json.loads(fit_text)
    except ValueError as exc:
        raise FieldevalError(f"{where}: {fit_path} is not a `fieldeval valve fit --json` result ({exc})") from None
    try:
        timing = timing_from_fit(fit, source=str(fit_path))
    except FieldevalError as exc:
        raise FieldevalError(f"{where}: {exc}") from None
    except (ValueError, KeyError, TypeError, IndexError, AttributeError) as exc:
        raise FieldevalError(f"{where}: {fit_path} is not a `fieldeval valve fit --json` result "
                             f"({type(exc).__name__}: {exc})") from None
    return {"valve_open_s": timing["valve_open_s"], "valve_close_s": timing["valve_close_s"]}
