"""Pipeline files: TOML, validated against schemas/pipeline.schema.json, merged over defaults.

A pipeline file describes one experiment setup (topics, rig geometry, stage parameters).
Errors name the file, the key and its line, e.g.
``pipelines/x.toml:31: [schedule].margin_m: -1 is less than the minimum of 0``.
"""

from __future__ import annotations

import copy
import json
import re
import tomllib
from functools import lru_cache
from pathlib import Path
from typing import Any

import jsonschema

from .errors import FieldevalError
from .logs.msgdefs import schemas_dir
from .logs.roles import DEFAULT_TOPICS

#: Values used where a pipeline file is silent. Sections follow the data flow.
DEFAULTS: dict[str, dict[str, Any]] = {
    "pipeline": {"paper": "none", "seed": 0},
    "topics": dict(DEFAULT_TOPICS),
    "rig": {
        "camera_tilt_deg": 0.0,
        "camera_x_m": 0.0,
        "camera_y_m": 0.0,
        "pattern_length_m": 0.0,
        "encoder_ticks_per_rev": 1024,
        "wheel_joints": ["wheel_left_joint", "wheel_right_joint"],
    },
    "detect": {
        "detector": "exg-otsu",
        "decode_reduction": "auto",
        "detect_width_px": 320,
        "merge_distance_px": 30.0,
        "min_area_px": 40,
        "min_exg": 20.0,
        "ignore_border_px": 2,
    },
    "localize": {"camera_model": "pinhole"},
    "register": {"match_distance_m": 0.08, "min_observations": 2},
    "schedule": {
        "model": "delay_action",
        "margin_m": 0.01,
        "trigger_line_px": 0.0,
        "processing_time_s": 0.03,
        "command_latency_s": 0.005,
        "valve_open_s": 0.045,
        "valve_close_s": 0.03,
        "droplet_speed_m_s": 8.0,
        "speed_window_s": 0.2,
        "min_open_s": 0.0,
    },
    "actuate": {
        "valve_open_s": 0.045,
        "valve_close_s": 0.03,
        "command_latency_s": 0.005,
        "nozzle_flow_lpm": 0.8,
        "nominal_pressure_pa": 300000.0,
        "flow_grid_hz": 50.0,
        "droplet_speed_m_s": 8.0,
        "volume_model": "hydraulics",
    },
    "deposition": {"enabled": False, "droplets_per_step": 20},
    "control": {"enabled": True, "controllers": ["cascaded", "df_cascaded"], "volume_controller": "df_cascaded",
                "relief_nozzles": 2.0},
    "evaluate": {"detection_iou": 0.5, "bootstrap_samples": 2000, "command_tolerance_s": 0.05},
}


def pipelines_dir() -> Path:
    """The pipelines shipped with fieldeval (the repository's pipelines/, reached through the
    package's ``_pipelines`` link, which a wheel bundles)."""
    return Path(__file__).resolve().parent / "_pipelines"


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


def validate_pipeline(cfg: dict, source: str = "<pipeline>", text: str = "") -> None:
    """Raise FieldevalError for the first schema violation (deterministic order)."""
    validator = jsonschema.Draft202012Validator(_schema())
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


def load_pipeline(path: str | Path) -> dict[str, Any]:
    """Read, merge over DEFAULTS and validate a pipeline file. Adds ``_source`` (path)."""
    path = Path(path)
    if not path.is_file():
        known = ", ".join(sorted(p.name for p in pipelines_dir().glob("*.toml")))
        raise FieldevalError(f"pipeline file {path} does not exist (pipelines shipped with fieldeval: {known})")
    text = path.read_text(encoding="utf-8")
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FieldevalError(f"{path}: not valid TOML: {exc}") from None
    validate_pipeline(raw, str(path), text)
    cfg = _deep_merge(DEFAULTS, raw)
    validate_pipeline(cfg, str(path), text)
    n_nozzles = len(cfg["rig"]["nozzle_x_m"])
    if sorted(cfg["rig"]["nozzle_x_m"]) != list(cfg["rig"]["nozzle_x_m"]):
        raise FieldevalError(f"{path}:{_line_of(text, ['rig', 'nozzle_x_m'])}: [rig].nozzle_x_m must be in "
                             f"increasing lateral order (nozzle 0 leftmost); got {cfg['rig']['nozzle_x_m']}")
    if cfg["detect"]["detector"] == "cnn":
        cfg["detect"].update(_resolve_model(path, text, cfg["detect"]))
    for section in ("schedule", "actuate"):
        if "valve_fit" in cfg[section]:
            cfg[section].update(_timing_from_fit(path, text, section, cfg[section].pop("valve_fit")))
    cfg["_source"] = str(path)
    cfg["_n_nozzles"] = n_nozzles
    return cfg


def models_dir() -> Path:
    """The repository's models/ folder (the committed detector model)."""
    return Path(__file__).resolve().parent.parent / "models"


def _resolve_model(pipeline: Path, text: str, detect: dict) -> dict[str, str]:
    """``[detect].model`` of a ``cnn`` pipeline as an absolute path plus its sha256
    (``model_sha256``), so the detect stage's cache key changes whenever the model file
    does. A relative path is looked up next to the pipeline file, then under the shipped
    pipelines/ folder, then in models/."""
    from .pipeline import file_sha256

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
    return {"model": str(found.resolve()), "model_sha256": file_sha256(found)}


def _timing_from_fit(pipeline: Path, text: str, section: str, fit_file: str) -> dict[str, float]:
    """Y1 / Y2 (s) at the optimum of a ``fieldeval valve fit --json`` result (Zhou Eq 4-5);
    the file name is relative to the pipeline file. The values replace valve_open_s and
    valve_close_s, so they enter the stage cache keys like any other parameter."""
    from .hydraulics.valve_rsm import timing_from_fit

    fit_path = (pipeline.parent / fit_file) if not Path(fit_file).is_absolute() else Path(fit_file)
    where = f"{pipeline}:{_line_of(text, [section, 'valve_fit'])}: [{section}].valve_fit"
    try:
        fit = json.loads(fit_path.read_text())
        timing = timing_from_fit(fit)
    except FileNotFoundError:
        raise FieldevalError(f"{where}: {fit_path} does not exist (make it with `fieldeval valve fit LOG --json FILE`)") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise FieldevalError(f"{where}: {fit_path} is not a `fieldeval valve fit --json` result ({exc})") from None
    return {"valve_open_s": timing["valve_open_s"], "valve_close_s": timing["valve_close_s"]}


def resolve_pipeline_path(name_or_path: str) -> Path:
    """A path as given, or a bare name looked up under pipelines/ (``zhou2021`` or ``zhou2021.toml``)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    stem = p.name if p.suffix else p.name + ".toml"
    cand = pipelines_dir() / stem
    return cand if cand.is_file() else p


def stage_params(cfg: dict, sections: tuple[str, ...]) -> dict[str, Any]:
    """The parts of a resolved pipeline a stage depends on (what its cache key hashes)."""
    return {s: cfg[s] for s in sections}
