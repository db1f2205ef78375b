"""Zhou et al. 2021 Eq 4-5: pulse extraction, Box-Behnken design, response-surface fit, optimum."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pandas as pd
import pytest

from fieldeval.cli import main
from fieldeval.errors import FieldevalError
from fieldeval.hydraulics.valve_rsm import (
    CSV_COLUMNS,
    FACTORS,
    TERMS,
    ZHOU_EQ5,
    box_behnken,
    extract_pulses,
    fit_rsm,
    load_trials,
    minimize_in_box,
    predict,
    read_bench_log,
    timing_from_fit,
    trials_from_log,
)
from fieldeval.logs.writer import McapLogWriter, header
from fieldeval.sim.valve_bench import closing_time_s, simulate_valve_bench


def eq5_trials(noise_ms: float = 0.0, seed: int = 0) -> pd.DataFrame:
    """Box-Behnken trials whose total response is Zhou's printed Eq 5; Y1 : Y2 split 3 : 1."""
    d = box_behnken()
    y = predict(ZHOU_EQ5, d[list(FACTORS)].to_numpy()) + np.random.default_rng(seed).normal(0, noise_ms, len(d))
    return d.assign(y1_ms=0.75 * y, y2_ms=0.25 * y)


def test_eq5_hand_value_at_paper_optimum():
    # 93.068 - 6.573*12 + 0.090*15 + 4.287*5 + 0.287*144 + 0.007*180 - 0.086*60 - 0.002*225
    # - 0.003*75 - 0.077*25 = 71.805 (the paper prints 69.9 ms; its rounded coefficients give 71.8)
    assert predict(ZHOU_EQ5, [[12.0, 15.0, 5.0]])[0] == pytest.approx(71.805, abs=1e-9)


def test_box_behnken_structure():
    d = box_behnken(center_points=3)
    assert len(d) == 15
    for f, (lo, hi) in {"voltage_v": (10, 14), "initial_pulse_ms": (15, 60), "hold_duty_pct": (5, 25)}.items():
        assert sorted(set(d[f])) == [lo, (lo + hi) / 2, hi]
    x = d.to_numpy()
    lo, hi = x.min(axis=0), x.max(axis=0)
    coded = np.round((x - (lo + hi) / 2) / ((hi - lo) / 2)).astype(int)
    # every pair of factors takes all four corners with the third factor at its centre
    for i, j in itertools.combinations(range(3), 2):
        k = 3 - i - j
        corners = {(a, b) for a, b, c in zip(coded[:, i], coded[:, j], coded[:, k]) if c == 0 and a and b}
        assert corners == {(-1, -1), (-1, 1), (1, -1), (1, 1)}
    assert int(np.sum(np.all(coded == 0, axis=1))) == 3
    assert len(box_behnken(center_points=1, replicates=3)) == 37


def test_fit_recovers_eq5_and_the_papers_optimum():
    fit = fit_rsm(eq5_trials())
    for k in TERMS:
        assert fit["coefficients"][k] == pytest.approx(ZHOU_EQ5[k], abs=1e-8)
    assert fit["r2"] == pytest.approx(1.0, abs=1e-12)
    o = fit["optimum"]
    # the brief's check: 12 V, 15 ms, 5 %, Y = 71.8 ms
    assert round(o["voltage_v"], 1) == 12.0 and o["initial_pulse_ms"] == 15.0 and o["hold_duty_pct"] == 5.0
    assert round(o["y_ms"], 1) == 71.8
    # analytic: dY/dX1 = 0 at X2 = 15, X3 = 5 -> X1 = (6.573 - 0.007*15 + 0.086*5) / (2*0.287)
    x1 = (6.573 - 0.007 * 15 + 0.086 * 5) / (2 * 0.287)
    assert o["voltage_v"] == pytest.approx(x1, abs=1e-9)
    assert o["y_ms"] == pytest.approx(predict(ZHOU_EQ5, [[x1, 15, 5]])[0], abs=1e-9)
    assert o["y1_ms"] == pytest.approx(0.75 * o["y_ms"], abs=1e-8)
    # brute force over a fine grid never beats it
    axes = (np.linspace(10, 14, 81), np.linspace(15, 60, 91), np.linspace(5, 25, 81))
    g = np.stack(np.meshgrid(*axes), -1).reshape(-1, 3)
    assert predict(ZHOU_EQ5, g).min() >= o["y_ms"] - 1e-9


def test_minimize_in_box_against_brute_force_on_random_quadratics():
    rng = np.random.default_rng(7)
    g = np.stack(np.meshgrid(*[np.linspace(0, 1, 41)] * 3), -1).reshape(-1, 3)
    for _ in range(30):
        c = dict(zip(TERMS, rng.normal(0, 1, len(TERMS))))
        x, y = minimize_in_box(c, [0, 0, 0], [1, 1, 1])
        assert np.all(x >= 0) and np.all(x <= 1)
        assert y == pytest.approx(float(predict(c, x[None])[0]))
        assert y <= predict(c, g).min() + 1e-12


def test_noisy_fit_quality_and_timing_from_fit():
    fit = fit_rsm(eq5_trials(noise_ms=1.0, seed=3))
    assert 0.95 < fit["r2"] < 1.0
    assert fit["r2_adj"] < fit["r2"]
    t = timing_from_fit(fit)
    assert t["valve_open_s"] == pytest.approx(fit["optimum"]["y1_ms"] / 1000)
    t2 = timing_from_fit(fit, voltage_v=14.0, initial_pulse_ms=60.0, hold_duty_pct=25.0)
    y1 = predict(fit["models"]["y1_ms"]["coefficients"], [[14.0, 60.0, 25.0]])[0]
    assert t2["valve_open_s"] == pytest.approx(y1 / 1000)


def test_design_errors_are_specific(tmp_path):
    d = eq5_trials()
    with pytest.raises(FieldevalError, match="missing columns.*y2_ms"):
        fit_rsm(d.drop(columns=["y2_ms"]))
    # a 2-level full factorial: too few levels for the squared terms
    fact = pd.DataFrame([[v, p, h] for v in (10, 14) for p in (15, 60) for h in (5, 25)], columns=list(FACTORS))
    fact = fact.assign(y1_ms=50.0, y2_ms=20.0)
    with pytest.raises(FieldevalError, match="voltage_v has 2 distinct level"):
        fit_rsm(fact)
    # three levels per factor but one factor at a time: interactions undetermined
    ofat = pd.DataFrame([[v, 37.5, 15] for v in (10, 12, 14)] + [[12, p, 15] for p in (15, 60)] +
                        [[12, 37.5, h] for h in (5, 25)] + [[12, 37.5, 15]] * 5, columns=list(FACTORS))
    with pytest.raises(FieldevalError, match="determine only .* of the 10 terms"):
        fit_rsm(ofat.assign(y1_ms=50.0, y2_ms=20.0))
    rnd = pd.DataFrame(np.random.default_rng(1).uniform([10, 15, 5], [14, 60, 25], (10, 3)), columns=list(FACTORS))
    with pytest.raises(FieldevalError, match="10 trials for 10 coefficients leave no residual degree of freedom"):
        fit_rsm(rnd.assign(y1_ms=50.0, y2_ms=20.0))
    p = tmp_path / "bad.csv"
    d.drop(columns=["hold_duty_pct"]).to_csv(p, index=False)
    with pytest.raises(FieldevalError, match=r"bad\.csv: missing columns \['hold_duty_pct'\]"):
        load_trials(p)
    d2 = d.astype({"y1_ms": object})
    d2.loc[3, "y1_ms"] = "n/a"
    with pytest.raises(FieldevalError, match="row 4 has missing or non-numeric y1_ms"):
        fit_rsm(d2)


def _ramp_trace(t1_ms, t3_ms, rise=(10.0, 30.0), fall=(5.0, 25.0), p_open=100_000.0, end_ms=None):
    """Piecewise-linear pressure at 1 kHz: ramps from 0 to p_open over [t1+rise0, t1+rise1] and back
    over [t3+fall0, t3+fall1]."""
    end_ms = end_ms or t3_ms + 100.0
    t = np.arange(0.0, end_ms, 1.0)
    up = np.clip((t - t1_ms - rise[0]) / (rise[1] - rise[0]), 0, 1)
    down = np.clip((t - t3_ms - fall[0]) / (fall[1] - fall[0]), 0, 1)
    return t, p_open * up * (1 - down)


def test_extract_pulses_hand_computed_crossings():
    t, p = _ramp_trace(100.0, 250.0)
    cmd = pd.DataFrame({"t_ns": [100_000_000, 250_000_000], "open": [True, False]})
    pr = pd.DataFrame({"t_ns": (t * 1e6).astype(np.int64), "pressure_pa": p})
    r = extract_pulses(cmd, pr)
    assert len(r) == 1 and bool(r["valid"].iloc[0])
    # 90 % of the 20 ms ramp starting 10 ms after t1: 10 + 18 = 28 ms; 10 % of the fall: 5 + 18 = 23 ms
    assert r["y1_ms"].iloc[0] == pytest.approx(28.0, abs=1e-9)
    assert r["y2_ms"].iloc[0] == pytest.approx(23.0, abs=1e-9)
    # absolute thresholds P_a = 50 kPa, P_b = 75 kPa: 10 + 10 = 20 ms and 5 + 5 = 10 ms
    r2 = extract_pulses(cmd, pr, p_a_pa=50_000.0, p_b_pa=75_000.0)
    assert r2["y1_ms"].iloc[0] == pytest.approx(20.0, abs=1e-9)
    assert r2["y2_ms"].iloc[0] == pytest.approx(10.0, abs=1e-9)
    flat = pr.assign(pressure_pa=0.0)
    assert not bool(extract_pulses(cmd, flat)["valid"].iloc[0])


def test_bench_log_round_trip_and_fit(tmp_path):
    log = tmp_path / "bench.mcap"
    truth = simulate_valve_bench(log, seed=5, pulses_per_trial=1, rate_hz=1000.0)
    assert len(truth) == 15
    # the simulated closing time follows the coil release model, the total Eq 5 (plus noise)
    assert truth["y2_ms"].iloc[0] == pytest.approx(closing_time_s(truth["voltage_v"].iloc[0],
                                                                   truth["hold_duty_pct"].iloc[0]) * 1000, abs=2.0)
    trials = trials_from_log(log)
    m = trials.set_index("trial").sort_index()
    tr = truth.set_index("trial").sort_index()
    assert np.max(np.abs(m["y1_ms"] - tr["y1_ms"])) < 0.5
    assert np.max(np.abs(m["y2_ms"] - tr["y2_ms"])) < 0.5
    assert np.allclose(m[list(FACTORS)].to_numpy(), tr[list(FACTORS)].to_numpy())
    fit = fit_rsm(trials)
    assert fit["r2"] > 0.95
    o = fit["optimum"]
    # Eq 5 is nearly flat in X2 (Y(12, 60, 5) - Y(12, 15, 5) = 0.4 ms), so with 1 ms trial noise
    # the fitted optimum may sit at either X2 end; under the true surface it must be near-optimal
    assert abs(o["voltage_v"] - 12.0) < 0.6 and o["hold_duty_pct"] == 5.0
    assert abs(o["y_ms"] - 71.8) < 2.0
    x = [[o[f] for f in FACTORS]]
    assert predict(ZHOU_EQ5, x)[0] - 71.8 < 1.0
    # determinism: the same seed writes the same bytes
    log2 = tmp_path / "bench2.mcap"
    simulate_valve_bench(log2, seed=5, pulses_per_trial=1, rate_hz=1000.0)
    assert log.read_bytes() == log2.read_bytes()


def test_log_without_pressure_or_too_slow(tmp_path):
    log = tmp_path / "nopressure.mcap"
    t0 = 1_700_000_000_000_000_000
    with McapLogWriter(log) as w:
        w.write("/valve_bench/trial", "std_msgs/msg/String",
                {"data": json.dumps({"trial": 0, "voltage_v": 12, "initial_pulse_ms": 15, "hold_duty_pct": 5})}, t0)
        for k, st in enumerate([True, False]):
            tk = t0 + k * 10**8
            w.write("/valves/command", "fieldeval_msgs/msg/ValveCommand", {"header": header(tk), "open": [st]}, tk)
    with pytest.raises(FieldevalError, match="no messages on the pressure topic /boom/pressure"):
        read_bench_log(log)
    slow = tmp_path / "slow.mcap"
    with McapLogWriter(slow) as w:
        w.write("/valve_bench/trial", "std_msgs/msg/String",
                {"data": json.dumps({"trial": 0, "voltage_v": 12, "initial_pulse_ms": 15, "hold_duty_pct": 5})}, t0)
        w.write("/valves/command", "fieldeval_msgs/msg/ValveCommand", {"header": header(t0), "open": [True]}, t0)
        for k in range(50):
            tk = t0 + k * 2_000_000                                      # 500 Hz
            w.write("/boom/pressure", "sensor_msgs/msg/FluidPressure",
                    {"header": header(tk), "fluid_pressure": 1.0, "variance": 0.0}, tk)
    with pytest.raises(FieldevalError, match="sampled at 500 Hz.*>= 1000 Hz"):
        read_bench_log(slow)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(FieldevalError, match="junk.mcap: cannot read as MCAP"):
        read_bench_log(junk)
    with pytest.raises(FieldevalError, match="expected a .csv"):
        load_trials(tmp_path / "trials.txt")


def test_cli_fit_csv_json_and_errors(tmp_path, capsys):
    csv = tmp_path / "trials.csv"
    eq5_trials()[list(CSV_COLUMNS)].to_csv(csv, index=False)
    out = tmp_path / "fit.json"
    assert main(["valve", "fit", str(csv), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "R^2 = 1.0000" in text and "voltage_v = 12.017" in text
    j = json.loads(out.read_text())
    assert set(j["coefficients"]) == set(TERMS)
    assert j["r2"] == pytest.approx(1.0)
    assert set(j["optimum"]) >= {"voltage_v", "initial_pulse_ms", "hold_duty_pct", "y_ms"}
    assert round(j["optimum"]["y_ms"], 1) == 71.8
    bad = tmp_path / "bad.csv"
    eq5_trials().drop(columns=["y1_ms"]).to_csv(bad, index=False)
    assert main(["valve", "fit", str(bad)]) == 2
    assert "missing columns ['y1_ms']" in capsys.readouterr().err


def test_cli_simulate_bench_then_fit(tmp_path, capsys):
    log = tmp_path / "b.mcap"
    assert main(["valve", "simulate-bench", "--out", str(log), "--seed", "1", "--pulses-per-trial", "1",
                 "--rate-hz", "1000"]) == 0
    assert main(["valve", "fit", str(log)]) == 0
    text = capsys.readouterr().out
    assert "15 trials" in text and "smallest Y over the tested box" in text
    m = float(text.split("  Y = ")[1].split(" ms")[0])
    assert math.isfinite(m) and abs(m - 71.8) < 2.5
