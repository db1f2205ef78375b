"""Deterministic field + sensor simulator: writes the MCAP log a camera-guided spot sprayer
records (frames, encoders, boom pressure, pump and valve commands) with ground truth
(plants, per-frame boxes, boom pose, stains), per docs/conventions.md.

``simulate(scenario, out)`` regenerates a committed sample log bit for bit.
"""

from .generate import simulate
from .scenarios import SCENARIOS, Scenario, get_scenario

__all__ = ["SCENARIOS", "Scenario", "get_scenario", "simulate"]
