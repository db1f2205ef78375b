"""Deposition of a run's spray events: how much of each landed on its plant (Zhou et al. 2021, Eq 20-22).

The computation behind the optional ``deposition`` stage (fieldeval/stages/deposition.py).

For every spray event the nozzle is taken to pass over a procedural cabbage scaled to the
registered plant's extent (field frame): laterally at the plant's centre, along track from
``y_start_m`` to ``y_end_m`` (the event's sprayed band), releasing ``droplets_per_step``
droplets every ``step_s`` for the event's duration ``t_off_ns - t_on_ns``, with the boom's
``speed_m_s`` added to the droplets' velocity. The result is the event's deposition rate xi
(Eq 20) and c_v (Eq 21-22). An event with no plant (``plant_id`` missing or negative) deposits
nothing on a plant: xi = 0, c_v undefined.

Seeding: an event draws from ``default_rng([seed, nozzle, t_on_ns])`` and its plant's shape from
``[seed, plant_id]``, so results do not depend on the order or the other rows of the tables.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from .canopy import PAPER_SPACING_M, prepare_cloud, procedural_cabbage, scale_to_extent
from .droplets import SourceParams
from .flight import FlightParams, fly
from .hits import CloudIndex, build_index
from .metrics import DEFAULT_POINTS_PER_AREA, deposition_cv, deposition_rate
from .sweep import release

EVENT_COLUMNS = ("nozzle", "plant_id", "t_on_ns", "t_off_ns", "y_start_m", "y_end_m")
PLANT_COLUMNS = ("plant_id", "x_min_m", "x_max_m", "y_min_m", "y_max_m")
#: top-view bounding-box area of the default procedural cabbage (45,235 points), m^2
_REF_BBOX_AREA_M2 = 0.0167


def _require(df: pd.DataFrame, cols: tuple[str, ...], what: str) -> None:
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise FieldevalError(f"{what} table lacks column(s) {', '.join(missing)}; expected {', '.join(cols)}")


def plant_index(row, seed: int, spacing_m: float = PAPER_SPACING_M) -> CloudIndex:
    """A procedural cabbage mapped onto one plant's extent, downsampled to ``spacing_m``."""
    x0, x1, y0, y1 = (float(row[c]) for c in ("x_min_m", "x_max_m", "y_min_m", "y_max_m"))
    if not all(math.isfinite(v) for v in (x0, x1, y0, y1)) or x1 <= x0 or y1 <= y0:
        raise FieldevalError(
            f"plant {row['plant_id']}: extent must be finite with x_max > x_min and y_max > y_min, "
            f"got x [{x0}, {x1}] m, y [{y0}, {y1}] m"
        )
    n_dense = int(np.clip(45_235 * (x1 - x0) * (y1 - y0) / _REF_BBOX_AREA_M2, 5_000, 600_000))
    dense = procedural_cabbage([int(seed), int(row["plant_id"])], n_points=n_dense)
    cloud = prepare_cloud(scale_to_extent(dense, x0, x1, y0, y1), spacing_m)
    return build_index(cloud, spacing_m=spacing_m)


def _plant_id(v) -> int | None:
    if v is None or (isinstance(v, float) and math.isnan(v)) or pd.isna(v):
        return None
    if float(v) != int(v):
        raise FieldevalError(f"plant_id must be an integer, got {v!r}")
    return None if int(v) < 0 else int(v)


def _check_settings(nozzle_height_m: float, speed_m_s: float, droplets_per_step: int, seed: int,
                    step_s: float) -> None:
    if not (math.isfinite(nozzle_height_m) and nozzle_height_m > 0):
        raise FieldevalError(f"nozzle height must be > 0 m, got {nozzle_height_m}")
    if not (math.isfinite(speed_m_s) and speed_m_s >= 0):
        raise FieldevalError(f"boom speed must be >= 0 m/s, got {speed_m_s}")
    if int(droplets_per_step) != droplets_per_step or droplets_per_step < 1:
        raise FieldevalError(f"droplets per step must be a positive integer, got {droplets_per_step}")
    if int(seed) != seed or seed < 0:
        raise FieldevalError(f"seed must be a non-negative integer, got {seed}")
    if not step_s > 0:
        raise FieldevalError(f"spray step must be > 0 s, got {step_s}")


def deposition_for_events(
    events: pd.DataFrame,
    plants: pd.DataFrame,
    *,
    nozzle_height_m: float,
    speed_m_s: float,
    droplets_per_step: int,
    seed: int,
    step_s: float = 0.01,
    spacing_m: float = PAPER_SPACING_M,
    points_per_area: int = DEFAULT_POINTS_PER_AREA,
    source: SourceParams = SourceParams(),
    flight: FlightParams = FlightParams(),
) -> dict:
    """Simulated deposition per spray event; ``{"n_events", "mean_deposition_rate", "mean_cv", "per_event"}``.

    ``mean_deposition_rate`` averages all events (no-plant events count as 0), ``mean_cv``
    the events where c_v is defined; both None when there is nothing to average.
    """
    _require(events, EVENT_COLUMNS, "spray events")
    _require(plants, PLANT_COLUMNS, "plants")
    _check_settings(nozzle_height_m, speed_m_s, droplets_per_step, seed, step_s)
    ids = [_plant_id(v) for v in plants["plant_id"]]
    if any(i is None for i in ids) or len(set(ids)) != len(ids):
        raise FieldevalError("plants table: plant_id must be unique non-negative integers")
    plant_rows = {i: row for i, (_, row) in zip(ids, plants.iterrows())}
    indices: dict[int, CloudIndex] = {}
    per_event = []
    for k, (_, ev) in enumerate(events.iterrows()):
        t_on, t_off = int(ev["t_on_ns"]), int(ev["t_off_ns"])
        nozzle = int(ev["nozzle"])
        y0, y1 = float(ev["y_start_m"]), float(ev["y_end_m"])
        if t_on < 0 or t_off < t_on or nozzle < 0:
            raise FieldevalError(
                f"spray event {k} (nozzle {nozzle}): need t_on_ns >= 0, t_off_ns >= t_on_ns, nozzle >= 0"
            )
        if not (math.isfinite(y0) and math.isfinite(y1)):
            raise FieldevalError(
                f"spray event {k} (nozzle {nozzle}, t_on_ns {t_on}): y_start_m / y_end_m not finite"
            )
        pid = _plant_id(ev["plant_id"])
        steps = max(1, int(round((t_off - t_on) * 1e-9 / step_s)))
        record = {
            "nozzle": nozzle, "plant_id": pid, "t_on_ns": t_on, "t_off_ns": t_off,
            "steps": steps, "droplets": steps * int(droplets_per_step),
        }  # fmt: skip
        if pid is None:
            record.update(deposition_rate=0.0, cv=None)
            per_event.append(record)
            continue
        if pid not in plant_rows:
            raise FieldevalError(
                f"spray event {k} (nozzle {nozzle}, t_on_ns {t_on}): plant_id {pid} not in the plants table"
            )
        if pid not in indices:
            indices[pid] = plant_index(plant_rows[pid], seed, spacing_m)
        index = indices[pid]
        prow = plant_rows[pid]
        x_c = 0.5 * (float(prow["x_min_m"]) + float(prow["x_max_m"]))
        frac = (np.arange(steps) + 0.5) / steps
        nozzles = np.stack(
            [np.full(steps, x_c), y0 + (y1 - y0) * frac, np.full(steps, nozzle_height_m)], axis=1
        )
        rng = np.random.default_rng([int(seed), nozzle, t_on])
        pos, vel, diam = release(nozzles, int(droplets_per_step), rng, source, speed_m_s)
        lnd = fly(pos, vel, diam, index, flight)
        cv = deposition_cv(lnd.point_index, lnd.mass_kg, len(index.points_m), points_per_area)
        record.update(
            deposition_rate=deposition_rate(lnd.mass_kg, lnd.on_plant),
            cv=cv if math.isfinite(cv) else None,
        )
        per_event.append(record)
    xis = [r["deposition_rate"] for r in per_event if r["deposition_rate"] is not None]
    cvs = [r["cv"] for r in per_event if r["cv"] is not None]
    return {
        "n_events": len(per_event),
        "mean_deposition_rate": float(np.mean(xis)) if xis else None,
        "mean_cv": float(np.mean(cvs)) if cvs else None,
        "per_event": per_event,
    }
