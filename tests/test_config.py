"""Pipeline files: defaults, validation, and valve timing taken from a response-surface fit."""

from __future__ import annotations

from pathlib import Path

import pytest

from fieldeval.config import DEFAULTS, load_pipeline
from fieldeval.errors import FieldevalError
from fieldeval.hydraulics.valve_rsm import fit_rsm, load_trials, timing_from_fit
from fieldeval.io import write_json
from fieldeval.sim.valve_bench import simulate_valve_bench

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("name", ["zhou2021", "nasir2023"])
def test_shipped_pipelines_load(name):
    cfg = load_pipeline(ROOT / "pipelines" / f"{name}.toml")
    assert cfg.info.name == name
    assert set(DEFAULTS) <= set(cfg.to_dict())
    assert cfg.rig.n_nozzles == len(cfg.rig.nozzle_x_m)


def test_valve_timing_from_fit(tmp_path):
    log = tmp_path / "bench.mcap"
    simulate_valve_bench(log, seed=3)
    fit = fit_rsm(load_trials(log))
    write_json(tmp_path / "fit.json", fit)
    text = (ROOT / "pipelines" / "zhou2021.toml").read_text().replace("[actuate]\n", '[actuate]\nvalve_fit = "fit.json"\n')
    (tmp_path / "p.toml").write_text(text)
    cfg = load_pipeline(tmp_path / "p.toml")
    expect = timing_from_fit(fit)
    assert cfg.actuate.valve_open_s == expect["valve_open_s"]
    assert cfg.actuate.valve_close_s == expect["valve_close_s"]
    assert "valve_fit" not in cfg.actuate.to_dict()
    # the optimum's total response is Zhou's ~70 ms
    assert 0.060 < expect["valve_open_s"] + expect["valve_close_s"] < 0.080


def test_valve_fit_missing_file_names_key_and_line(tmp_path):
    text = (ROOT / "pipelines" / "zhou2021.toml").read_text().replace("[actuate]\n", '[actuate]\nvalve_fit = "none.json"\n')
    (tmp_path / "p.toml").write_text(text)
    line = text.splitlines().index('valve_fit = "none.json"') + 1
    with pytest.raises(FieldevalError, match=rf"p.toml:{line}: \[actuate\].valve_fit: .*none.json does not exist"):
        load_pipeline(tmp_path / "p.toml")
