"""The control stage's per-switch events: a table (``control.events``), not a list in
metrics.json (issue 22 item 2; docs/metrics.md "Pressure control").

The recorded pressure is built by hand at 200 Hz over 0..4 s: exactly P_ref, except 1 psi
above it between the valve changes at 2 s and 3 s. Each stretch between changes is constant,
so the zero-phase filter (run per stretch) leaves it constant and every index follows by
hand: over [2 s, 3 s) e = -1 psi for 0.995 s (the last sample before the next change), so
ISE = IAE = 0.995 psi^2 s / psi s, ITSE = ITAE = 0.995^2 / 2, and 1 psi is outside the
+-2 % band (0.87 psi at 300 kPa), so it never recovers (NaN).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from fieldeval.config import load_pipeline
from fieldeval.stages.control import EVENT_COLUMNS, control
from fieldeval.units import NS, PA_PER_PSI

ROOT = Path(__file__).resolve().parent.parent
T0 = 1_700_000_000 * NS
DT_NS = 5_000_000                     # 200 Hz
#: (time s, open nozzles): the state at 2.5 s repeats the one before (no change, no event)
STATES = [(0.0, {0}), (1.0, {0, 1}), (2.0, {1, 3}), (2.5, {1, 3}), (3.0, set())]
#: what each change is, by hand: (t s, n_open_before, n_open_after, opened, closed)
CHANGES = [(1.0, 1, 2, "1", ""), (2.0, 2, 2, "3", "0"), (3.0, 2, 0, "", "1,3")]
#: filter round-off on a constant stretch (a few ulps of 3e5 Pa, over a 1 psi deviation)
REL = 1e-9


@pytest.fixture(scope="module")
def stage_out():
    cfg = load_pipeline(ROOT / "pipelines" / "zhou2021.toml")
    n = cfg.rig.n_nozzles
    assert n >= 4
    p_ref = float(cfg.control.p_ref_pa or cfg.actuate.nominal_pressure_pa)
    t = T0 + np.arange(801, dtype=np.int64) * DT_NS                    # 0 .. 4 s inclusive
    p = np.full(t.size, p_ref)
    p[400:600] += PA_PER_PSI                                            # [2 s, 3 s)
    valves = pd.DataFrame({"t_ns": [T0 + round(s * NS) for s, _ in STATES]})
    valves["log_time_ns"] = valves["t_ns"]
    for i in range(n):
        valves[f"open_{i}"] = [i in on for _, on in STATES]
    read = {"pressure": pd.DataFrame({"t_ns": t, "pressure_pa": p}), "valves": valves}
    out = control.func(read=read, cfg=cfg)
    control.check_outputs(out)                                          # the declared columns and dtypes
    return out, p_ref


def _keys(obj) -> set[str]:
    if isinstance(obj, dict):
        return set(obj) | {k for v in obj.values() for k in _keys(v)}
    if isinstance(obj, list):
        return {k for v in obj for k in _keys(v)}
    return set()


def test_metrics_hold_counts_and_no_event_list(stage_out):
    out, _ = stage_out
    m = out["metrics"]
    assert "events" not in _keys(m)
    ev = out["events"]
    assert m["recorded"]["n_events"] == len(CHANGES)
    for name in ("cascaded", "df_cascaded"):
        assert m["resimulated"][name]["n_events"] == int((ev["trace"] == name).sum()) == len(CHANGES)
    # the record stays small whatever the number of switches: no list longer than the nozzles
    text = json.dumps(m, default=float)
    assert len(text) < 4000, len(text)


def test_table_rows_are_the_written_changes(stage_out):
    ev = stage_out[0]["events"]
    assert list(ev.columns) == list(EVENT_COLUMNS)
    assert list(ev["trace"]) == ["recorded"] * 3 + ["cascaded"] * 3 + ["df_cascaded"] * 3
    for name, g in ev.groupby("trace", sort=False):
        got = list(zip((g["t_ns"] - T0) / NS, g["n_open_before"], g["n_open_after"], g["opened"], g["closed"]))
        assert got == CHANGES, name


def test_recorded_indices_by_hand(stage_out):
    ev, p_ref = stage_out[0]["events"], stage_out[1]
    rec = ev[ev["trace"] == "recorded"].reset_index(drop=True)
    # durations: to the last sample before the next change; the last one to the trace's last sample
    np.testing.assert_allclose(rec["duration_s"], [0.995, 0.995, 1.0], rtol=0, atol=1e-12)
    flat, high = rec.iloc[[0, 2]], rec.iloc[1]
    for col in ("ISE", "IAE", "ITSE", "ITAE", "peak_deviation_psi", "peak_time_s", "recovery_time_s"):
        np.testing.assert_allclose(flat[col], 0.0, rtol=0, atol=1e-9, err_msg=col)   # at P_ref: nothing
    d = 0.995
    assert high["ISE"] == pytest.approx(d, rel=REL) and high["IAE"] == pytest.approx(d, rel=REL)
    assert high["ITSE"] == pytest.approx(d * d / 2, rel=REL) and high["ITAE"] == pytest.approx(d * d / 2, rel=REL)
    assert high["peak_deviation_psi"] == pytest.approx(1.0, rel=REL)               # above P_ref: positive
    assert high["peak_deviation_pct"] == pytest.approx(100 * PA_PER_PSI / p_ref, rel=REL)
    assert high["peak_time_s"] == 0.0
    assert math.isnan(high["recovery_time_s"])                                      # metrics.json's null


def test_disabled_control_has_no_table():
    cfg = load_pipeline(ROOT / "pipelines" / "zhou2021.toml", {"control.enabled": False})
    out = control.func(read={}, cfg=cfg)
    assert set(out) == {"metrics"} and out["metrics"]["available"] is False
