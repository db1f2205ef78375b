"""Ground truth from a field survey: CSV files (or the JSON sidecars of docs/conventions.md)
of the surveyed plants and of the measured stains, for the ``[survey]`` pipeline section.

Plants CSV: ``plant_id,x_min_m,x_max_m,y_min_m,y_max_m[,row]``; stains CSV:
``nozzle,y_start_m,y_end_m``; one header line, comma separated, columns in any order, blank
lines skipped. Coordinates are in the survey's field frame; the survey origin
(``boom_start_y_m``: field y of the nozzle line at the first travel sample, ``boom_x_m``:
field x of the boom centre) is subtracted, so that the tables come back in the field frame of
docs/conventions.md (b(t0) = 0, boom centre at x = 0). A plant without a ``row`` gets the
index of the nozzle nearest its centre. Every problem is one FieldevalError line naming the
file, the line and the column.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from ..inputs import read_input_text
from .ground_truth import read_gt_sidecar

#: role -> (what the file is called in messages, required columns, optional columns, integer columns)
CSV_COLUMNS: dict[str, tuple[str, tuple[str, ...], tuple[str, ...], tuple[str, ...]]] = {
    "gt_plants": ("survey plants file", ("plant_id", "x_min_m", "x_max_m", "y_min_m", "y_max_m"), ("row",),
                  ("plant_id", "row")),
    "gt_stains": ("survey stains file", ("nozzle", "y_start_m", "y_end_m"), (), ("nozzle",)),
}
#: (lower, upper) column pairs that must be ordered.
ORDERED = {"gt_plants": (("x_min_m", "x_max_m"), ("y_min_m", "y_max_m")), "gt_stains": (("y_start_m", "y_end_m"),)}
JSON_SUFFIXES = (".json", ".jsonl")


def survey_kind(path: str | Path) -> str:
    """``"plants"`` or ``"stains"``: what a survey file holds, from its header (CSV: a
    ``plant_id`` or a ``nozzle`` column) or its objects' ``schema`` (JSON); FieldevalError
    naming the file otherwise."""
    p = Path(path)
    if p.suffix.lower() in JSON_SUFFIXES:
        role, _ = read_gt_sidecar(p)
        if role not in CSV_COLUMNS:
            raise FieldevalError(f"survey file {p}: holds {role.removeprefix('gt_')} ground truth; a survey gives "
                                 "plants or stains")
        return role.removeprefix("gt_")
    text = read_input_text(p, "survey file", encoding="utf-8-sig")
    first = next((ln for ln in text.splitlines() if ln.strip()), "")
    header = {c.strip() for c in next(csv.reader([first]), [])}
    kinds = [role.removeprefix("gt_") for role, (_, required, _, _) in CSV_COLUMNS.items() if required[0] in header]
    if len(kinds) != 1:
        raise FieldevalError(f"survey file {p}: header {first.strip()[:120]!r} is neither a plants survey "
                             f"({','.join(CSV_COLUMNS['gt_plants'][1])}[,row]) nor a stains survey "
                             f"({','.join(CSV_COLUMNS['gt_stains'][1])})")
    return kinds[0]


def nearest_nozzle(x_m: np.ndarray, nozzle_x_m: Sequence[float]) -> np.ndarray:
    """Index of the nozzle nearest to each lateral position (docs/conventions.md: a plant's row)."""
    nz = np.asarray(nozzle_x_m, float)
    return np.abs(np.asarray(x_m, float)[:, None] - nz[None, :]).argmin(axis=1).astype(np.int64)


def read_survey(path: str | Path, role: str, nozzle_x_m: Sequence[float], boom_start_y_m: float = 0.0,
                boom_x_m: float = 0.0) -> pd.DataFrame:
    """The ``gt_plants`` or ``gt_stains`` table of a survey file in the field frame of
    docs/conventions.md (the read stage's columns). ``.json`` / ``.jsonl``: a ground-truth
    sidecar (:func:`~fieldeval.logs.ground_truth.read_gt_sidecar`) of that kind; anything else
    is read as CSV."""
    if role not in CSV_COLUMNS:
        raise ValueError(f"survey role {role!r}: expected gt_plants or gt_stains")
    p = Path(path)
    what = CSV_COLUMNS[role][0]
    if p.suffix.lower() in JSON_SUFFIXES:
        got, table = read_gt_sidecar(p)
        if got != role:
            raise FieldevalError(f"{what} {p}: holds {got.removeprefix('gt_')} ground truth; expected "
                                 f"{role.removeprefix('gt_')}")
        table = table.copy()
    else:
        table = _read_csv(p, role, len(nozzle_x_m))
    n = len(nozzle_x_m)
    for col in ("y_min_m", "y_max_m", "y_start_m", "y_end_m"):
        if col in table:
            table[col] = table[col].to_numpy(np.float64) - float(boom_start_y_m)
    for col in ("x_min_m", "x_max_m"):
        if col in table:
            table[col] = table[col].to_numpy(np.float64) - float(boom_x_m)
    if role == "gt_plants":
        missing = table["row"].to_numpy(np.int64) < 0
        if missing.any():
            centre = (table["x_min_m"].to_numpy() + table["x_max_m"].to_numpy()) / 2
            table.loc[missing, "row"] = nearest_nozzle(centre[missing], nozzle_x_m)
        bad = table[(table["row"] < 0) | (table["row"] >= n)]
        if len(bad):
            raise FieldevalError(f"{what} {p}: plant {int(bad['plant_id'].iloc[0])} has row {int(bad['row'].iloc[0])}; "
                                 f"the pipeline's [rig].nozzle_x_m has {n} nozzles (rows 0..{n - 1})")
        return table.sort_values("plant_id", kind="stable").reset_index(drop=True)
    bad = table[(table["nozzle"] < 0) | (table["nozzle"] >= n)]
    if len(bad):
        raise FieldevalError(f"{what} {p}: nozzle {int(bad['nozzle'].iloc[0])} is not a nozzle of the pipeline "
                             f"([rig].nozzle_x_m has {n}: 0..{n - 1})")
    return table.sort_values(["nozzle", "y_start_m"], kind="stable").reset_index(drop=True)


def _number(text: str, integer: bool, where: str) -> float | int:
    value = text.strip()
    try:
        x = float(value)
    except ValueError:
        raise FieldevalError(f"{where}: {value!r} is not a {'whole ' if integer else ''}number") from None
    if not math.isfinite(x):
        raise FieldevalError(f"{where}: {value!r} is not a finite number")
    if integer:
        if not x.is_integer():
            raise FieldevalError(f"{where}: {value!r} is not a whole number")
        return int(x)
    return x


def _read_csv(path: Path, role: str, n_nozzles: int) -> pd.DataFrame:
    what, required, optional, integers = CSV_COLUMNS[role]
    text = read_input_text(path, what, encoding="utf-8-sig")   # a spreadsheet's byte-order mark is no column
    reader = csv.reader(io.StringIO(text, newline=""))
    header: list[str] | None = None
    rows: list[tuple[int, list[str]]] = []
    try:
        for fields in reader:
            if not any(f.strip() for f in fields):
                continue
            if header is None:
                header = [f.strip() for f in fields]
                header_line = reader.line_num
            else:
                rows.append((reader.line_num, fields))
    except csv.Error as exc:
        raise FieldevalError(f"{what} {path}:{reader.line_num}: not CSV ({exc})") from None
    expected = ",".join(required + tuple(f"[{c}]" for c in optional))
    if header is None:
        raise FieldevalError(f"{what} {path}: empty; expected a header line {expected}")
    missing = [c for c in required if c not in header]
    if missing:
        raise FieldevalError(f"{what} {path}:{header_line}: no column {missing[0]} "
                             f"(header {','.join(header)}; expected {expected})")
    unknown = [c for c in header if c not in required + optional]
    if unknown:
        raise FieldevalError(f"{what} {path}:{header_line}: unknown column {unknown[0]!r} (expected {expected})")
    twice = [c for c in header if header.count(c) > 1]
    if twice:
        raise FieldevalError(f"{what} {path}:{header_line}: column {twice[0]} appears twice")
    cols = required + tuple(c for c in optional if c in header)
    values: dict[str, list] = {c: [] for c in cols}
    seen: set[int] = set()
    for line, fields in rows:
        if len(fields) != len(header):
            raise FieldevalError(f"{what} {path}:{line}: {len(fields)} fields; the header has {len(header)} "
                                 f"({','.join(header)})")
        record = dict(zip(header, fields))
        for c in cols:
            where = f"{what} {path}:{line}: column {c}"
            if c == "row" and not record[c].strip():
                values[c].append(-1)             # no row surveyed: the nearest nozzle's
                continue
            values[c].append(_number(record[c], c in integers, where))
        for lo, hi in ORDERED[role]:
            if values[lo][-1] > values[hi][-1]:
                raise FieldevalError(f"{what} {path}:{line}: column {lo}: {values[lo][-1]} is larger than "
                                     f"{hi} = {values[hi][-1]}")
        if role == "gt_stains" and not 0 <= values["nozzle"][-1] < n_nozzles:
            raise FieldevalError(f"{what} {path}:{line}: column nozzle: {values['nozzle'][-1]} is not a nozzle of "
                                 f"the pipeline ([rig].nozzle_x_m has {n_nozzles}: 0..{n_nozzles - 1})")
        if role == "gt_plants":
            row = values["row"][-1] if "row" in values else -1
            if row != -1 and not 0 <= row < n_nozzles:
                raise FieldevalError(f"{what} {path}:{line}: column row: {row} is not a row of the pipeline "
                                     f"([rig].nozzle_x_m has {n_nozzles} nozzles: rows 0..{n_nozzles - 1})")
            if values["plant_id"][-1] in seen:
                raise FieldevalError(f"{what} {path}:{line}: column plant_id: plant {values['plant_id'][-1]} "
                                     "appears twice")
            seen.add(values["plant_id"][-1])
    if role == "gt_stains":
        return pd.DataFrame({"nozzle": np.asarray(values["nozzle"], np.int64),
                             "y_start_m": np.asarray(values["y_start_m"], np.float64),
                             "y_end_m": np.asarray(values["y_end_m"], np.float64)})
    n = len(values["plant_id"])
    return pd.DataFrame({"plant_id": np.asarray(values["plant_id"], np.int64),
                         "row": np.asarray(values.get("row", [-1] * n), np.int64),
                         **{c: np.asarray(values[c], np.float64) for c in ("x_min_m", "x_max_m", "y_min_m", "y_max_m")}})
