"""Ground truth (docs/conventions.md, "Ground-truth JSON"): the ``gt_plants``, ``gt_boxes`` and
``gt_stains`` roles of a log, or a sidecar file, parsed and validated against
``schemas/ground_truth_*.schema.json`` (fastjsonschema to check, jsonschema to word the error)
and the orderings a schema cannot express.
"""

from __future__ import annotations

import json
import math
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from ..inputs import read_input_text
from ..resources import schemas_dir
from .cdr import cdr_string
from .fields import each_message, topic_payloads, typed_table, where_in_log
from .reader import Log
from .roles import DEFAULT_TOPICS, checked_topic

GT_SCHEMAS = {
    "gt_plants": ("fieldeval/ground_truth_plants/1", "ground_truth_plants.schema.json"),
    "gt_boxes": ("fieldeval/ground_truth_boxes/1", "ground_truth_boxes.schema.json"),
    "gt_stains": ("fieldeval/ground_truth_stains/1", "ground_truth_stains.schema.json"),
}


@cache
def _validator(role: str):
    from jsonschema import Draft202012Validator

    schema = json.loads((schemas_dir() / GT_SCHEMAS[role][1]).read_text())
    return Draft202012Validator(schema)


@cache
def _fast_check(role: str):
    """The same schema compiled to Python by fastjsonschema (tens of times faster than
    jsonschema, which matters for one boxes message per frame); jsonschema only runs to
    word the error when this one rejects an object."""
    import fastjsonschema

    return fastjsonschema.compile(json.loads((schemas_dir() / GT_SCHEMAS[role][1]).read_text()))


def validate_gt(obj: Any, role: str, where: str) -> dict:
    """Check a parsed ground-truth object against its schema and the orderings a schema
    cannot express; FieldevalError naming ``where`` and the JSON path."""
    import fastjsonschema
    from jsonschema.exceptions import best_match

    try:
        _fast_check(role)(obj)
        err = None
    except fastjsonschema.JsonSchemaException:
        err = best_match(_validator(role).iter_errors(obj))
    if err is not None:
        raise FieldevalError(f"{where}: ground truth does not match {GT_SCHEMAS[role][1]} at "
                             f"{err.json_path}: {err.message}")
    pairs = {"gt_plants": ("plants", [("x_min_m", "x_max_m"), ("y_min_m", "y_max_m")]),
             "gt_boxes": ("boxes", [("x_min_px", "x_max_px"), ("y_min_px", "y_max_px")]),
             "gt_stains": ("stains", [("y_start_m", "y_end_m")])}[role]
    key, checks = pairs
    for i, item in enumerate(obj[key]):
        for lo, hi in checks:
            if item[lo] > item[hi]:
                raise FieldevalError(f"{where}: ground truth at $.{key}[{i}]: {lo} = {item[lo]} "
                                     f"is larger than {hi} = {item[hi]}")
    if role == "gt_plants":
        seen: set[int] = set()
        for i, item in enumerate(obj["plants"]):
            if item["id"] in seen:
                raise FieldevalError(f"{where}: ground truth at $.plants[{i}].id: plant id "
                                     f"{item['id']} appears twice")
            seen.add(item["id"])
    return obj


def _no_constant(name: str):
    raise json.JSONDecodeError(f"{name} is not a JSON number", name, 0)


def _finite_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):   # 1e400: valid JSON, but no length
        raise json.JSONDecodeError(f"{text} is not a finite number", text, 0)
    return v


def _loads(text: str) -> Any:
    """json.loads that rejects NaN, Infinity and numbers beyond float range (not a length),
    and nesting too deep to parse (a JSONDecodeError, not a RecursionError)."""
    try:
        return json.loads(text, parse_constant=_no_constant, parse_float=_finite_float)
    except RecursionError:
        raise json.JSONDecodeError("nested too deeply", "", 0) from None


def _json_error(exc: json.JSONDecodeError) -> str:
    if exc.doc in ("NaN", "Infinity", "-Infinity", "") or exc.msg.endswith("is not a finite number"):
        return exc.msg
    return f"{exc.msg} at line {exc.lineno} column {exc.colno}"


def parse_gt(text: str, role: str, where: str) -> dict:
    try:
        obj = _loads(text)
    except json.JSONDecodeError as exc:
        raise FieldevalError(f"{where}: ground truth is not JSON ({_json_error(exc)})") from None
    return validate_gt(obj, role, where)


def _gt_texts(log: Log, topic: str, payloads: tuple[list[int], list]) -> list[tuple[int, str]] | None:
    """(log time, text) of every String message of ``topic``, parsed straight from plain CDR
    (:func:`cdr.cdr_string`); None where a message is not plain CDR, or where the log's decoder
    reads the first message differently (a String schema that is not the standard one)."""
    times, raw = payloads
    if not raw or log.topics()[topic].serialization != "cdr":
        return None
    texts = [cdr_string(p) for p in raw]
    if None in texts:
        return None
    try:
        if getattr(log.decode(topic, raw[0], times[0]), "data", None) != texts[0]:
            return None
    except FieldevalError:
        return None
    return list(zip(times, texts))


def _gt_objects(log: Log, topic: str | None, role: str) -> list[tuple[int, dict]]:
    """The parsed, validated objects of a ground-truth topic, in log order. Plain-CDR texts
    are parsed as one JSON array (one parser call); where that fails, or does not give one
    object per message, message by message, so that an error names its message."""
    topic = checked_topic(log, topic, role)
    payloads = topic_payloads(log, topic)
    texts = _gt_texts(log, topic, payloads)
    out: list[tuple[int, dict]] = []
    if texts is None:
        each_message(log, topic, lambda t, msg: out.append((t, parse_gt(msg.data, role, where_in_log(log, topic, t)))),
                     payloads)
        return out
    objs = None
    if len(texts) > 1:
        try:
            objs = _loads("[" + ",".join(text for _, text in texts) + "]")
        except json.JSONDecodeError:
            objs = None
        if objs is not None and (len(objs) != len(texts) or not all(isinstance(o, dict) for o in objs)):
            objs = None
    for k, (t, text) in enumerate(texts):
        where = where_in_log(log, topic, t)
        try:
            out.append((t, parse_gt(text, role, where) if objs is None else validate_gt(objs[k], role, where)))
        except FieldevalError:
            raise
        except (AttributeError, TypeError, ValueError, IndexError, KeyError, OverflowError) as exc:
            raise FieldevalError(f"{where}: unusable {log.topics()[topic].msgtype} message "
                                 f"({type(exc).__name__}: {exc})") from None
    return out


def _plants_table(objs: list[dict]) -> pd.DataFrame:
    plants = [p for o in objs for p in o["plants"]]
    return typed_table({"plant_id": ([p["id"] for p in plants], np.int64),
                   "row": ([p["row"] for p in plants], np.int64),
                   **{k: ([p[k] for p in plants], np.float64)
                      for k in ("x_min_m", "x_max_m", "y_min_m", "y_max_m")}}, sort_by="plant_id")


def _boxes_table(objs: list[dict]) -> pd.DataFrame:
    rows = [(o["frame_stamp_ns"], b) for o in objs for b in o["boxes"]]
    return typed_table({"frame_stamp_ns": ([s for s, _ in rows], np.int64),
                   "plant_id": ([b["plant_id"] for _, b in rows], np.int64),
                   **{k: ([b[k] for _, b in rows], np.float64)
                      for k in ("x_min_px", "y_min_px", "x_max_px", "y_max_px")},
                   "truncated": ([b["truncated"] for _, b in rows], bool)}, sort_by="frame_stamp_ns")


def _stains_table(objs: list[dict]) -> pd.DataFrame:
    stains = [s for o in objs for s in o["stains"]]
    df = typed_table({"nozzle": ([s["nozzle"] for s in stains], np.int64),
                 "y_start_m": ([s["y_start_m"] for s in stains], np.float64),
                 "y_end_m": ([s["y_end_m"] for s in stains], np.float64)}, sort_by=None)
    return df.sort_values(["nozzle", "y_start_m"], kind="stable").reset_index(drop=True)


def read_gt_plants(log: Log, topic: str | None = None) -> pd.DataFrame:
    """Target plants: plant_id, row, x_min_m, x_max_m, y_min_m, y_max_m (field frame),
    sorted by plant_id. From the first message; a later message must repeat it exactly."""
    first = None
    for t, obj in _gt_objects(log, topic, "gt_plants"):
        if first is None:
            first = obj
        elif obj["plants"] != first["plants"]:
            raise FieldevalError(f"{where_in_log(log, topic or DEFAULT_TOPICS['gt_plants'], t)}: a second "
                                 "plants message that differs from the first")
    return _plants_table([first] if first else [])


def read_gt_boxes(log: Log, topic: str | None = None) -> pd.DataFrame:
    """Image boxes of the target plants, one row per box: frame_stamp_ns, plant_id,
    x_min_px, y_min_px, x_max_px, y_max_px, truncated; sorted by frame_stamp_ns."""
    return _boxes_table([obj for _, obj in _gt_objects(log, topic, "gt_boxes")])


def read_gt_stains(log: Log, topic: str | None = None) -> pd.DataFrame:
    """Sprayed bands: nozzle, y_start_m, y_end_m (field frame), from the last message,
    sorted by (nozzle, y_start_m)."""
    last = None
    for _, obj in _gt_objects(log, topic, "gt_stains"):
        last = obj
    return _stains_table([last] if last else [])


def read_gt_sidecar(path: str | Path) -> tuple[str, pd.DataFrame]:
    """Ground truth from a sidecar file: (role, table), the role ("gt_plants", "gt_boxes",
    "gt_stains") taken from the objects' "schema" key. The file holds one object, a JSON
    array of objects, or JSON Lines (one object per line, suffix .jsonl)."""
    p = Path(path)
    if not p.exists():
        raise FieldevalError(f"ground-truth file {p}: no such file")
    text = read_input_text(p, "ground-truth file")
    if p.suffix == ".jsonl":
        items = [(f"{p} line {i + 1}", line) for i, line in enumerate(text.splitlines()) if line.strip()]
        raw = []
        for where, line in items:
            try:
                raw.append((where, _loads(line)))
            except json.JSONDecodeError as exc:
                raise FieldevalError(f"{where}: ground truth is not JSON ({_json_error(exc)})") from None
    else:
        try:
            doc = _loads(text)
        except json.JSONDecodeError as exc:
            raise FieldevalError(f"ground-truth file {p}: not JSON ({_json_error(exc)})") from None
        raw = ([(f"ground-truth file {p} item {i}", o) for i, o in enumerate(doc)]
               if isinstance(doc, list) else [(f"ground-truth file {p}", doc)])
    if not raw:
        raise FieldevalError(f"ground-truth file {p}: no ground-truth object in it")
    by_id = {ident: role for role, (ident, _) in GT_SCHEMAS.items()}
    roles = set()
    objs = []
    for where, obj in raw:
        ident = obj.get("schema") if isinstance(obj, dict) else None
        if ident not in by_id:
            raise FieldevalError(f"{where}: ground truth at $.schema: {ident!r} is not one of "
                                 f"{', '.join(sorted(by_id))}")
        roles.add(by_id[ident])
        objs.append(validate_gt(obj, by_id[ident], where))
    if len(roles) > 1:
        raise FieldevalError(f"ground-truth file {p} mixes {', '.join(sorted(roles))}; one kind per file")
    role = roles.pop()
    table = {"gt_plants": _plants_table, "gt_boxes": _boxes_table, "gt_stains": _stains_table}[role](objs)
    return role, table
