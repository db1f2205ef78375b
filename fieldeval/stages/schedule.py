"""schedule: valve open/close command times per nozzle, from the registered plants.

Two timing models, both expressed with the physics of docs/conventions.md (a command issued
at t reaches the ground as spray at t + t_e + Y1 + h/v_d):

* ``delay_action`` (Zhou et al. 2021, Eq 6-7). At the decision frame (captured at t_c) the
  plant's near edge is y_n ahead of the nozzle and its far edge y_f. The spray must start
  landing when the nozzle is ``margin`` before the near edge and stop ``margin`` after the
  far edge, so the open command goes out at
  ``t_c + (y_n - margin)/v - Y1 - h/v_d - t_e`` (never before ``t_c + t_p``, the frame's
  processing time) and the close command at ``t_c + (y_f + margin)/v - Y2 - h/v_d - t_e``.
  Relative to the end of processing this is Eq 6's delay T_d; the open time is Eq 7's
  T_a = (L + 2 margin)/v + Y1 - Y2. The extracted Eq 6-7 print ``l x r_p`` and ``L / r_p``
  for pixel-to-mm conversions, add ``t_p`` with the wrong sign and drop the division by v
  in Eq 7; the physics above is what they describe.
* ``distance_trigger`` (Nasir et al. 2023, Eq 6-7). The nozzle of the plant's row opens when
  the encoder distance from the nozzle to the plant centre falls to L/2 (the near edge
  reaches the nozzle) and stays open T = L/v (Eq 7), with no latency compensation.

Overlapping commands on one nozzle are merged into one open interval.

Edges of the log (docs/architecture.md, "Trust at the edges"): a decision whose speed is unknown (NaN
from :func:`~fieldeval.stages.localize.speed_at`) or below ``MIN_TIMING_SPEED_M_S`` cannot be
timed and is skipped, counted in ``summary``, never scheduled at a floor speed. Commands are
kept inside the span in which the boom pose is known: one that would open only after the
spray could still land inside it is dropped, one that would close later is closed early
enough for its last droplets to land inside it; both are counted.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..sections import Pipeline, Schedule
from ..units import NS
from .graph import Output, Record, Table, stage
from .localize import distance_at, speed_at

#: Below this encoder speed (m/s) a delay (Zhou Eq 6) is no timing: the vehicle stands still.
MIN_TIMING_SPEED_M_S = 0.01


def delay_action_times(plants: pd.DataFrame, odo: pd.DataFrame, p: Schedule,
                       nozzle_height_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Open and close command times (ns) of Zhou's delay/action model (Eq 6-7, see module
    doc), and the speed (m/s) they rest on: the encoder speed at the decision frame."""
    t_c = plants["trigger_stamp_ns"].to_numpy(np.float64)
    v = plants["trigger_speed_m_s"].to_numpy(float)
    s_boom = distance_at(odo, t_c)
    y_near = plants["s_near_m"].to_numpy() - s_boom
    y_far = plants["s_far_m"].to_numpy() - s_boom
    flight = nozzle_height_m / p.droplet_speed_m_s
    with np.errstate(divide="ignore", invalid="ignore"):   # v = 0 or NaN: skipped by the caller
        t_open = t_c + ((y_near - p.margin_m) / v - p.valve_open_s - flight - p.command_latency_s) * NS
        t_close = t_c + ((y_far + p.margin_m) / v - p.valve_close_s - flight - p.command_latency_s) * NS
    t_open = np.maximum(t_open, t_c + p.processing_time_s * NS)
    t_close = np.maximum(t_close, t_open + p.min_open_s * NS)
    return t_open, t_close, v


def distance_trigger_times(plants: pd.DataFrame, odo: pd.DataFrame,
                           p: Schedule) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nasir Eq 6-7: open at the first encoder sample (after processing) with d <= L/2, open
    for L/v; also returns v (m/s), the encoder speed at the open command."""
    t_enc = odo["t_ns"].to_numpy(np.float64)
    s_enc = odo["s_m"].to_numpy()
    t_ready = plants["trigger_stamp_ns"].to_numpy(np.float64) + p.processing_time_s * NS
    s_near = plants["s_near_m"].to_numpy()
    length = plants["s_far_m"].to_numpy() - s_near
    # first encoder sample with s >= s_near (s is non-decreasing up to noise: use the running max)
    s_run = np.maximum.accumulate(s_enc)
    i_dist = np.searchsorted(s_run, s_near, side="left")
    i_ready = np.searchsorted(t_enc, t_ready, side="left")
    i = np.minimum(np.maximum(i_dist, i_ready), len(t_enc) - 1)
    t_open = t_enc[i]
    v = speed_at(odo, t_open, p.speed_window_s)
    with np.errstate(divide="ignore", invalid="ignore"):   # v = 0 or NaN: skipped by the caller
        t_close = t_open + np.maximum(length / v, p.min_open_s) * NS
    return t_open, t_close, v


def merge_intervals(cmds: pd.DataFrame) -> pd.DataFrame:
    """Union of overlapping open intervals per nozzle: ``nozzle, t_open_ns, t_close_ns, n_plants``."""
    rows = []
    for nozzle, g in cmds.sort_values(["nozzle", "t_open_ns"]).groupby("nozzle", sort=True):
        cur = None
        for o, c in zip(g["t_open_ns"], g["t_close_ns"]):
            if cur and o <= cur[1]:
                cur[1] = max(cur[1], c)
                cur[2] += 1
            else:
                if cur:
                    rows.append((nozzle, *cur))
                cur = [o, c, 1]
        if cur:
            rows.append((nozzle, *cur))
    return pd.DataFrame(rows, columns=["nozzle", "t_open_ns", "t_close_ns", "n_plants"]).astype("int64")


def clip_to_span(t_open: np.ndarray, t_close: np.ndarray, span: dict, land_after_close_s: float):
    """Keep commands inside the pose span: ``(t_open, t_close, keep, clipped)``. A command
    that opens at or after the last moment its spray could land in the span is dropped
    (``keep`` False); one whose spray would land after the span closes that much earlier."""
    last_close = span["end_ns"] - land_after_close_s * NS
    keep = (t_open < last_close) & (t_close > span["start_ns"])
    clipped = keep & (t_close > last_close)
    return np.maximum(t_open, span["start_ns"]), np.minimum(t_close, last_close), keep, clipped


#: What the stage returns (checked by the runner: fieldeval.stages.graph.Table).
OUTPUTS: dict[str, Output] = {
    "commands": Table({"plant_key": "int64", "nozzle": "int64", "t_open_ns": "int64", "t_close_ns": "int64",
                       "late": "bool", "clipped_to_span": "bool"}),
    "intervals": Table({"nozzle": "int64", "t_open_ns": "int64", "t_close_ns": "int64", "n_plants": "int64"}),
    "summary": Record(),
}


@stage(version=2, sections=("rig", "schedule"), outputs=OUTPUTS)
def schedule(register: dict, localize: dict, cfg: Pipeline) -> dict:
    """Commands per plant (``commands``), the merged valve intervals (``intervals``) and the
    count of decisions skipped, dropped or clipped at the edges (``summary``)."""
    plants = register["plants"]
    p = cfg.schedule
    odo = localize["odometry"]
    if len(plants) == 0:
        t_open = t_close = v = np.zeros(0)
    elif p.model == "delay_action":
        t_open, t_close, v = delay_action_times(plants, odo, p, cfg.rig.nozzle_height_m)
    else:
        t_open, t_close, v = distance_trigger_times(plants, odo, p)
    t_ready = plants["trigger_stamp_ns"].to_numpy(np.float64) + p.processing_time_s * NS if len(plants) else t_open
    timed = np.isfinite(v) & (v >= MIN_TIMING_SPEED_M_S) & np.isfinite(t_open) & np.isfinite(t_close)
    land_s = p.command_latency_s + p.valve_close_s + cfg.rig.nozzle_height_m / p.droplet_speed_m_s
    t_open_c, t_close_c, in_span, clipped = clip_to_span(np.where(timed, t_open, 0.0), np.where(timed, t_close, 0.0),
                                                         localize["span"], land_s)
    keep = timed & in_span
    commands = pd.DataFrame({
        "plant_key": plants["plant_key"].to_numpy("int64")[keep],
        "nozzle": plants["nozzle"].to_numpy("int64")[keep],
        "t_open_ns": np.round(t_open_c[keep]).astype("int64"),
        "t_close_ns": np.round(t_close_c[keep]).astype("int64"),
        "late": (t_open <= t_ready + 0.5)[keep],  # clamped to the end of processing: the spray starts late
        "clipped_to_span": clipped[keep],
    })
    summary = {"n_plants": int(len(plants)), "n_commands": int(keep.sum()),
               "n_skipped_unknown_speed": int((~timed).sum()),
               "n_dropped_outside_span": int((timed & ~in_span).sum()),
               "n_clipped_to_span": int((keep & clipped).sum())}
    return {"commands": commands, "intervals": merge_intervals(commands[["nozzle", "t_open_ns", "t_close_ns"]]),
            "summary": summary}
