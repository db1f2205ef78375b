"""Typed contracts between the stages (issue 14): the typed pipeline, the sections a stage
may read, the tables it declares, and the overrides of a sweep."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from fieldeval.config import DEFAULTS, load_pipeline
from fieldeval.errors import FieldevalError
from fieldeval.pipeline import run_stages
from fieldeval.sections import Pipeline, Schedule, UndeclaredSection
from fieldeval.stages import STAGES
from fieldeval.stages.graph import Record, StageContractError, Table, stage

ROOT = Path(__file__).resolve().parent.parent
ZHOU = ROOT / "pipelines" / "zhou2021.toml"


def _merged(path: Path) -> dict:
    """The file merged over DEFAULTS section by section, computed here independently."""
    raw = tomllib.loads(path.read_text())
    return {sec: {**DEFAULTS.get(sec, {}), **raw.get(sec, {})} for sec in set(DEFAULTS) | set(raw)}


@pytest.mark.parametrize("name", ["zhou2021", "nasir2023"])
def test_typed_pipeline_round_trips_the_file(name):
    path = ROOT / "pipelines" / f"{name}.toml"
    cfg = load_pipeline(path)
    want = _merged(path)
    if name == "nasir2023":   # the loader resolves the model file and adds its sha256
        got = cfg.to_dict()
        assert Path(got["detect"].pop("model")).name == Path(want["detect"].pop("model")).name
        assert len(got["detect"].pop("model_sha256")) == 64
        assert got == want
    else:
        assert cfg.to_dict() == want
    assert cfg.rig.n_nozzles == len(want["rig"]["nozzle_x_m"])
    assert isinstance(cfg.rig.nozzle_x_m, tuple)                      # frozen all the way down
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.schedule.margin_m = 1.0  # type: ignore[misc]


def test_a_stage_sees_only_the_sections_it_declares():
    cfg = load_pipeline(ZHOU)
    view = cfg.only(("rig", "schedule"))
    assert view.schedule.margin_m == cfg.schedule.margin_m and view.rig == cfg.rig
    with pytest.raises(UndeclaredSection, match=r"\[actuate\] is not declared .* declares rig, schedule"):
        _ = view.actuate.valve_open_s
    with pytest.raises(UndeclaredSection, match=r"\[pipeline\]"):
        _ = view.info.seed


def test_the_runner_refuses_a_stage_reading_an_undeclared_section(tmp_path):
    @stage(version=1, sections=("rig",))
    def sneaky(cfg):
        return {"x": {"h": cfg.schedule.margin_m}}

    with pytest.raises(UndeclaredSection, match=r"\[schedule\]"):
        run_stages([sneaky], log=None, log_key="k", cfg=load_pipeline(ZHOU), cache_dir=None)


def test_every_shipped_stage_declares_its_outputs():
    for s in STAGES:
        assert s.outputs, f"stage {s.name} declares no outputs"
        assert all(isinstance(o, (Table, Record)) for o in s.outputs.values())


def test_table_declaration_catches_wrong_columns_and_dtypes():
    t = Table({"t_ns": "int64", "s_m": "float64"})
    ok = pd.DataFrame({"t_ns": np.array([1, 2], np.int64), "s_m": [0.0, 0.1]})
    assert t.problem(ok) is None
    assert t.problem(ok.iloc[:0]) is None
    assert "columns" in t.problem(ok[["s_m", "t_ns"]])                       # order matters
    assert "s_m: int64 (declared float64)" in t.problem(ok.assign(s_m=[0, 1]))
    assert t.problem(pd.DataFrame({"t_ns": [], "s_m": []}).astype(object)) is None   # empty: names only
    v = Table({"t_ns": "int64"}, prefix="open_", prefix_dtype="bool")
    assert v.problem(pd.DataFrame({"t_ns": [1], "open_0": [True], "open_1": [False]})) is None
    assert "open_1: int64" in v.problem(pd.DataFrame({"t_ns": [1], "open_0": [True], "open_1": [3]}))
    assert "columns" in v.problem(pd.DataFrame({"t_ns": [1], "close_0": [True]}))


def test_the_runner_refuses_outputs_that_break_the_declaration():
    @stage(version=1, outputs={"t": Table({"a": "int64"}), "r": Record(), "o": Table({"b": "float64"},
                                                                                    optional=True)})
    def leaky():
        return {"t": pd.DataFrame({"a": [1.5]}), "extra": {}}

    with pytest.raises(StageContractError, match=r"missing \['r'\].*undeclared \['extra'\].*t: dtypes a: float64"):
        run_stages([leaky], log=None, log_key="k", cfg=load_pipeline(ZHOU), cache_dir=None)


def test_overrides_set_keys_and_are_checked(tmp_path):
    cfg = load_pipeline(ZHOU, {"schedule.margin_m": 0.02, "detect.detector": "exg-improved"})
    assert cfg.schedule.margin_m == 0.02 and cfg.detect.detector == "exg-improved"
    assert cfg.overrides == (("detect.detector", "exg-improved"), ("schedule.margin_m", 0.02))
    assert load_pipeline(ZHOU).schedule == dataclasses.replace(cfg.schedule, margin_m=0.01)
    with pytest.raises(FieldevalError, match=r"with --set schedule.margn_m: \[schedule\]\.margn_m: unknown key"):
        load_pipeline(ZHOU, {"schedule.margn_m": 0.02})
    with pytest.raises(FieldevalError, match=r"\[schedule\]\.margin_m: -1 is less than the minimum"):
        load_pipeline(ZHOU, {"schedule.margin_m": -1})
    with pytest.raises(FieldevalError, match="expected SECTION.KEY"):
        load_pipeline(ZHOU, {"margin_m": 0.02})


def test_sections_carry_the_defaults_of_a_silent_file():
    assert Schedule() == Pipeline.from_dict({"pipeline": {"name": "x"}, "rig": {}}).schedule
    assert Schedule().to_dict() == DEFAULTS["schedule"]
