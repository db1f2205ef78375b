"""Tiny hand-made tables and pipeline sections for the stage-helper tests (imported by
``conftest.py`` and by property tests, whose ``@given`` arguments cannot be fixtures)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from fieldeval.sections import Schedule

NS = 1_000_000_000


def zhou_schedule(**changes) -> Schedule:
    """Zhou et al. 2021 schedule parameters as in ``pipelines/zhou2021.toml`` (min_open_s: 0)."""
    values = dict(model="delay_action", margin_m=0.010, trigger_line_frac=0.5, processing_time_s=0.030,
                  command_latency_s=0.005, valve_open_s=0.045, valve_close_s=0.030,
                  droplet_speed_m_s=8.0, speed_window_s=0.20, min_open_s=0.0)
    return Schedule(**{**values, **changes})


def constant_speed_odometry(v_m_s: float, duration_s: float, step_s: float) -> pd.DataFrame:
    """Encoder track at a constant speed: samples every ``step_s`` from 0 to ``duration_s``."""
    k = np.arange(int(round(duration_s / step_s)) + 1)
    return pd.DataFrame({"t_ns": np.round(k * step_s * NS).astype("int64"), "s_m": k * step_s * v_m_s})


def plants_table(trigger_s: list[float], s_near_m: list[float], s_far_m: list[float],
                 speed_m_s: float = 0.5) -> pd.DataFrame:
    """Registered plants with only the columns the schedule helpers read."""
    n = len(trigger_s)
    return pd.DataFrame({"trigger_stamp_ns": np.round(np.asarray(trigger_s) * NS).astype("int64"),
                         "trigger_speed_m_s": np.full(n, speed_m_s),
                         "s_near_m": np.asarray(s_near_m, float), "s_far_m": np.asarray(s_far_m, float)})


def ground_detections(rows: list[tuple[int, float, float, float, float]]) -> pd.DataFrame:
    """Ground detections from ``(frame_index, x_min_m, x_max_m, s_near_m, s_far_m)`` rows."""
    return pd.DataFrame(rows, columns=["frame_index", "x_min_m", "x_max_m", "s_near_m", "s_far_m"])
