"""Shared fixtures for the stage-helper unit tests: tiny hand-made tables and parameters.

The numbers are chosen so that every expected value in the tests can be worked out by hand
(a constant 0.5 m/s encoder track, 10 cm plants, Zhou's schedule parameters from
``pipelines/zhou2021.toml``). The builders live in ``stage_tables.py``.
"""

from __future__ import annotations

import pandas as pd
import pytest

from fieldeval.sections import Schedule

from .stage_tables import constant_speed_odometry, ground_detections, plants_table, zhou_schedule


@pytest.fixture(name="zhou_schedule")
def zhou_schedule_fixture() -> Schedule:
    """Zhou et al. 2021 schedule parameters (``pipelines/zhou2021.toml``, min_open_s = 0)."""
    return zhou_schedule()


@pytest.fixture
def odometry_0p5() -> pd.DataFrame:
    """Encoder track at a constant 0.5 m/s: one sample every 0.1 s for 3 s, s = 0.05 k m."""
    return constant_speed_odometry(0.5, 3.0, 0.1)


@pytest.fixture
def make_plants():
    """Factory: ``make_plants(trigger_s, s_near_m, s_far_m, speed_m_s=0.5)`` -> plants table."""
    return plants_table


@pytest.fixture
def make_detections():
    """Factory: ``make_detections([(frame, x_min, x_max, s_near, s_far), ...])`` -> ground detections."""
    return ground_detections
