"""Deterministic field + sensor simulator: writes the MCAP log a camera-guided spot sprayer
records (frames, encoders, boom pressure, pump and valve commands) with ground truth
(plants, per-frame boxes, boom pose, stains), per docs/conventions.md.

``simulate(scenario, out)`` regenerates a committed sample log bit for bit.
"""

import importlib

_HOME = {"simulate": "generate", "SCENARIOS": "scenarios", "Scenario": "scenarios", "get_scenario": "scenarios"}


def __getattr__(name: str):
    """The public names, imported on first use (PEP 562): building the command line stays light."""
    if name in _HOME:
        return getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["SCENARIOS", "Scenario", "get_scenario", "simulate"]
