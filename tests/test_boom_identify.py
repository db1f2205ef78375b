"""`fieldeval boom identify` on a simulated Table 4 experiment gets the simulated plant back."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from fieldeval.hydraulics.boom import BoomParams
from fieldeval.sim.table4_bench import simulate_table4_bench


def test_identify_recovers_the_simulated_boom(tmp_path):
    log = tmp_path / "t4.mcap"
    truth = simulate_table4_bench(log, seed=4)
    proc = subprocess.run([sys.executable, "-m", "fieldeval.cli", "boom", "identify", str(log),
                           "--json", str(tmp_path / "id.json")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    got = json.loads((tmp_path / "id.json").read_text())
    k_true = np.array(BoomParams().nozzle_k_lpm_per_sqrt_pa)
    k_got = np.array(got["report"]["nozzle_k_lpm_per_sqrt_pa"])
    # 1 % flow-meter noise, averaged over 0.5 s at 50 Hz, then amplified by solving Table 4's
    # five valve combinations for five nozzles
    assert k_got == pytest.approx(k_true, rel=0.02)
    for row, ref in zip(got["steady_states"], truth["steady_states"]):
        assert sum(row["states"]) == ref["open_valves"]
        assert row["pwm"] == pytest.approx(ref["pwm"], abs=1.5)
        assert row["pressure_pa"] == pytest.approx(20 * 6894.757, rel=0.01)


def test_identify_needs_the_pressure_topic(tmp_path):
    from logfactory import write_tiny_log

    log = tmp_path / "nopressure.mcap"
    write_tiny_log(log, roles=["valves", "pump", "wheels"])
    proc = subprocess.run([sys.executable, "-m", "fieldeval.cli", "boom", "identify", str(log)],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "/boom/pressure" in proc.stderr and "Traceback" not in proc.stderr
