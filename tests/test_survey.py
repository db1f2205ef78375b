"""Ground truth from a field survey (issue 20): CSV / JSON files of surveyed plants and measured
stains, the ``[survey]`` pipeline section and ``fieldeval run --truth FILE``."""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from foreign_log import write_foreign_log

from fieldeval.config import load_pipeline
from fieldeval.errors import FieldevalError
from fieldeval.logs.survey import read_survey

ROOT = Path(__file__).resolve().parent.parent
ZHOU = ROOT / "pipelines" / "zhou2021.toml"
E1 = ROOT / "sample_logs" / "zhou2021_E1.mcap"
NOZZLES = (-0.375, -0.125, 0.125, 0.375)


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def fieldeval(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fieldeval.cli", *args], capture_output=True, text=True,
                          cwd=cwd or ROOT)


# ----------------------------------------------------------------------------- CSV reading


def test_plants_csv_in_the_field_frame_rows_from_the_nearest_nozzle(tmp_path):
    # centres: -0.25 (halfway between nozzles 0 and 1: the first, 0), 0.0 (-> 1, halfway: first), 0.36 -> 3,
    # -0.9 (outside the boom) -> 0; the last plant has its row surveyed
    p = write(tmp_path / "plants.csv", "\ufeffplant_id,x_min_m,x_max_m,y_min_m,y_max_m,row\n"
              "7,-0.30,-0.20,1.5,1.75,\n"
              "\n"
              "2,-0.05,0.05,0.25,0.5,\n"
              "3,0.31,0.41,2.0,2.125,\n"
              "4,-1.0,-0.8,3.0,3.5,\n"
              "5,0.0,0.25,4.0,4.5,1\n")
    t = read_survey(p, "gt_plants", NOZZLES)
    assert list(t.columns) == ["plant_id", "row", "x_min_m", "x_max_m", "y_min_m", "y_max_m"]
    assert t["plant_id"].tolist() == [2, 3, 4, 5, 7]                    # sorted by id
    assert t["row"].tolist() == [1, 3, 0, 1, 0]
    assert t["row"].dtype == np.int64 and t["x_min_m"].dtype == np.float64
    assert t.loc[t.plant_id == 7, ["x_min_m", "x_max_m", "y_min_m", "y_max_m"]].values.tolist() == [[-0.30, -0.20, 1.5, 1.75]]


def test_survey_origin_moves_the_survey_into_the_field_frame(tmp_path):
    # the team's origin: the nozzle line at the first travel sample stood at y = 10 m, the boom centre at x = 0.5 m
    p = write(tmp_path / "plants.csv", "plant_id,y_min_m,y_max_m,x_min_m,x_max_m\n0,11.25,11.5,0.75,1.0\n")
    t = read_survey(p, "gt_plants", NOZZLES, boom_start_y_m=10.0, boom_x_m=0.5)
    assert t[["x_min_m", "x_max_m", "y_min_m", "y_max_m"]].values.tolist() == [[0.25, 0.5, 1.25, 1.5]]
    assert t["row"].tolist() == [3]                   # centre 0.375 in the boom frame: the rightmost nozzle
    s = write(tmp_path / "stains.csv", "nozzle,y_start_m,y_end_m\n3,11.0,11.75\n0,10.5,10.625\n")
    st = read_survey(s, "gt_stains", NOZZLES, boom_start_y_m=10.0, boom_x_m=0.5)
    assert st.values.tolist() == [[0, 0.5, 0.625], [3, 1.0, 1.75]]       # sorted by nozzle, y_start
    assert st.dtypes.tolist() == [np.int64, np.float64, np.float64]


def test_an_empty_survey_is_an_empty_table(tmp_path):
    t = read_survey(write(tmp_path / "p.csv", "plant_id,x_min_m,x_max_m,y_min_m,y_max_m\n"), "gt_plants", NOZZLES)
    assert len(t) == 0 and t["row"].dtype == np.int64


@pytest.mark.parametrize("text, where", [
    ("plant_id,x_min_m,x_max_m,y_min_m\n0,0,1,0\n", r"p\.csv:1: no column y_max_m"),
    ("plant_id,x_min_m,x_max_m,y_min_m,y_max_m\n0,0,0.1,0,0.1\n1,0,abc,0,0.1\n",
     r"p\.csv:3: column x_max_m: 'abc' is not a number"),
    ("plant_id,x_min_m,x_max_m,y_min_m,y_max_m\n0,0,0.1,nan,0.1\n", r"p\.csv:2: column y_min_m: 'nan' is not a finite"),
    ("plant_id,x_min_m,x_max_m,y_min_m,y_max_m\n0,0,0.1,0,inf\n", r"p\.csv:2: column y_max_m: 'inf' is not a finite"),
    ("plant_id,x_min_m,x_max_m,y_min_m,y_max_m\n0,0.2,0.1,0,0.1\n", r"p\.csv:2: column x_min_m: 0.2 is larger than x_max_m"),
    ("plant_id,x_min_m,x_max_m,y_min_m,y_max_m\n0.5,0,0.1,0,0.1\n", r"p\.csv:2: column plant_id: '0.5' is not a whole"),
    ("plant_id,x_min_m,x_max_m,y_min_m,y_max_m\n3,0,0.1,0,0.1\n3,0,0.1,1,1.1\n", r"p\.csv:3: column plant_id: plant 3 appears twice"),
    ("plant_id,x_min_m,x_max_m,y_min_m,y_max_m,row\n3,0,0.1,0,0.1,4\n", r"p\.csv:2: column row: 4 is not a row"),
    ("plant_id,x_min_m,x_max_m,y_min_m,y_max_m\n3,0,0.1,0\n", r"p\.csv:2: 4 fields; the header has 5"),
    ("plant_id,x_min_m,x_max_m,y_min_m,y_max_m,colour\n", r"p\.csv:1: unknown column 'colour'"),
    ("", r"p\.csv: empty"),
])
def test_bad_plants_csv_is_one_line_naming_file_line_and_column(tmp_path, text, where):
    p = write(tmp_path / "p.csv", text)
    with pytest.raises(FieldevalError, match=r"survey plants file .*" + where) as e:
        read_survey(p, "gt_plants", NOZZLES)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("text, where", [
    ("nozzle,y_start_m\n0,1\n", r"s\.csv:1: no column y_end_m"),
    ("nozzle,y_start_m,y_end_m\n0,1,2\n4,1,2\n", r"s\.csv:3: column nozzle: 4 is not a nozzle of the pipeline .*has 4: 0\.\.3"),
    ("nozzle,y_start_m,y_end_m\n-1,1,2\n", r"s\.csv:2: column nozzle: -1 is not a nozzle"),
    ("nozzle,y_start_m,y_end_m\n1,2.5,2.0\n", r"s\.csv:2: column y_start_m: 2.5 is larger than y_end_m = 2.0"),
    ("nozzle,y_start_m,y_end_m\n1,,2.0\n", r"s\.csv:2: column y_start_m: '' is not a number"),
])
def test_bad_stains_csv_is_one_line_naming_file_line_and_column(tmp_path, text, where):
    p = write(tmp_path / "s.csv", text)
    with pytest.raises(FieldevalError, match=r"survey stains file .*" + where):
        read_survey(p, "gt_stains", NOZZLES)


def test_json_sidecars_are_read_for_the_same_keys(tmp_path):
    plants = {"schema": "fieldeval/ground_truth_plants/1",
              "plants": [{"id": 1, "row": 2, "x_min_m": 0.0, "x_max_m": 0.25, "y_min_m": 2.5, "y_max_m": 3.0}]}
    stains = {"schema": "fieldeval/ground_truth_stains/1", "stains": [{"nozzle": 2, "y_start_m": 2.25, "y_end_m": 3.25}]}
    pj = write(tmp_path / "plants.json", json.dumps(plants))
    sj = write(tmp_path / "stains.json", json.dumps(stains))
    t = read_survey(pj, "gt_plants", NOZZLES, boom_start_y_m=2.0)
    assert t.values.tolist() == [[1, 2, 0.0, 0.25, 0.5, 1.0]]
    assert read_survey(sj, "gt_stains", NOZZLES, boom_start_y_m=2.0).values.tolist() == [[2, 0.25, 1.25]]
    with pytest.raises(FieldevalError, match=r"survey plants file .*stains\.json: holds stains ground truth; expected plants"):
        read_survey(sj, "gt_plants", NOZZLES)


# ----------------------------------------------------------------------------- [survey] in a pipeline


def _pipeline_with_survey(tmp_path: Path, survey: str) -> Path:
    return write(tmp_path / "p.toml", ZHOU.read_text() + "\n[survey]\n" + survey)


def test_survey_section_paths_are_relative_to_the_pipeline_and_carry_their_sha256(tmp_path):
    (tmp_path / "field").mkdir()
    plants = write(tmp_path / "field" / "plants.csv", "plant_id,x_min_m,x_max_m,y_min_m,y_max_m\n0,0,0.1,1,1.1\n")
    cfg = load_pipeline(_pipeline_with_survey(tmp_path, 'plants = "field/plants.csv"\nboom_start_y_m = 2.5\n'))
    assert cfg.survey.plants == str(plants.resolve())
    assert cfg.survey.plants_sha256 == hashlib.sha256(plants.read_bytes()).hexdigest()
    assert cfg.survey.stains is None and cfg.survey.stains_sha256 is None
    assert (cfg.survey.boom_start_y_m, cfg.survey.boom_x_m) == (2.5, 0.0)
    assert cfg.to_dict()["survey"]["plants_sha256"] == cfg.survey.plants_sha256     # what manifest.json records
    plain = load_pipeline(ZHOU)
    assert (plain.survey.plants, plain.survey.boom_start_y_m) == (None, 0.0)


def test_survey_section_errors_name_file_line_and_key(tmp_path):
    with pytest.raises(FieldevalError, match=r"p\.toml:\d+: \[survey\]\.plants: survey file .*nope\.csv: no such file"):
        load_pipeline(_pipeline_with_survey(tmp_path, 'plants = "nope.csv"\n'))
    with pytest.raises(FieldevalError, match=r"\[survey\]\.plants_sha256: unknown key"):
        load_pipeline(_pipeline_with_survey(tmp_path, 'plants_sha256 = "ab"\n'))
    with pytest.raises(FieldevalError, match=r"\[survey\]\.boom_x_m: 'left' is not of type 'number'"):
        load_pipeline(_pipeline_with_survey(tmp_path, 'boom_x_m = "left"\n'))


# ----------------------------------------------------------------------------- fieldeval run --survey-*


def _metrics(run_dir: Path) -> dict:
    m = json.loads((run_dir / "metrics.json").read_text())
    m.pop("performance")
    m.pop("pipeline")
    return m


def test_run_with_the_survey_as_csv_equals_the_run_with_truth_in_the_log(tmp_path):
    """The native log's own ground truth, handed over as CSV files (rows left to the nearest
    nozzle, and a survey origin 12.5 m / 0.25 m away): every metric equal to the run that
    reads the truth from the log; the survey wins over the log's topics with one warning each;
    the read stage's cache key follows the files' content."""
    f = write_foreign_log(E1, tmp_path / "survey", survey_origin_m=(0.25, 12.5))
    toml = _pipeline_with_survey(tmp_path, "boom_start_y_m = 12.5\nboom_x_m = 0.25\n")
    native = fieldeval("run", str(E1), "--pipeline", str(toml), "--out", str(tmp_path / "native"), "-q")
    assert native.returncode == 0, native.stderr
    rel = [str(p.relative_to(tmp_path)) for p in (f.plants_csv, f.stains_csv)]  # relative to the current folder
    proc = fieldeval("run", str(E1), "--pipeline", str(toml), "--out", str(tmp_path / "surveyed"), "-q",
                     "--truth", rel[1], "--truth", rel[0], cwd=tmp_path)   # kinds from the headers
    assert proc.returncode == 0, proc.stderr
    warned = [ln for ln in proc.stderr.splitlines() if "warning" in ln]
    assert len(warned) == 2 and all(re.search(r"the survey file .* is used; the log's ground truth on /ground_truth/", w)
                                    for w in warned), proc.stderr
    a, b = _metrics(tmp_path / "native"), _metrics(tmp_path / "surveyed")
    # shifting by 12.5 m and back rounds in the last bit of a coordinate (1e-15 m): the
    # deviations agree to 1e-9 mm, the counts exactly
    assert a["coverage"] == b["coverage"] and a["correct_spray"] == b["correct_spray"]
    for key in ("d_u_mm", "d_l_mm", "pooled_mm"):
        for stat in ("n", "AE", "ME", "RMSE", "mean", "sd"):
            assert b["spray_deviation"][key][stat] == pytest.approx(a["spray_deviation"][key][stat], abs=1e-9)
    assert b["chemical"] == a["chemical"] and b["command_agreement"] == a["command_agreement"]
    got = pd.read_parquet(tmp_path / "surveyed" / "tables" / "read.gt_plants.parquet")
    pd.testing.assert_frame_equal(got[["plant_id", "row"]], f.plants[["plant_id", "row"]])
    np.testing.assert_allclose(got[["x_min_m", "x_max_m", "y_min_m", "y_max_m"]].to_numpy(),
                               f.plants[["x_min_m", "x_max_m", "y_min_m", "y_max_m"]].to_numpy(), rtol=0, atol=1e-12)
    manifest = json.loads((tmp_path / "surveyed" / "manifest.json").read_text())
    survey = manifest["pipeline"]["resolved"]["survey"]
    assert survey["plants"] == str(f.plants_csv.resolve())
    assert survey["stains_sha256"] == hashlib.sha256(f.stains_csv.read_bytes()).hexdigest()
    assert manifest["pipeline"]["overrides"] == {"survey.plants": str(f.plants_csv.resolve()),
                                                 "survey.stains": str(f.stains_csv.resolve())}

    # one plant fewer in the survey: the read stage re-runs (its key follows the file's sha256)
    lines = f.plants_csv.read_text().splitlines()
    f.plants_csv.write_text("\n".join(lines[:-1]) + "\n")
    again = fieldeval("run", str(E1), "--pipeline", str(toml), "--out", str(tmp_path / "surveyed"), "-q",
                      "--truth", rel[1], "--truth", rel[0], cwd=tmp_path)   # kinds from the headers
    assert again.returncode == 0, again.stderr
    manifest2 = json.loads((tmp_path / "surveyed" / "manifest.json").read_text())
    assert manifest2["stage_keys"]["read"] != manifest["stage_keys"]["read"]
    assert _metrics(tmp_path / "surveyed")["coverage"]["n_targets"] == a["coverage"]["n_targets"] - 1


def test_run_truth_refuses_bad_input_in_one_line(tmp_path):
    proc = fieldeval("run", str(E1), "--out", str(tmp_path / "o"), "--truth", str(tmp_path / "none.csv"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert re.search(r"error: --truth file .*none\.csv: no such file", proc.stderr), proc.stderr
    odd = write(tmp_path / "odd.csv", "id,x,y\n1,2,3\n")
    proc = fieldeval("run", str(E1), "--out", str(tmp_path / "o"), "--truth", str(odd))
    assert proc.returncode == 2 and re.search(r"odd\.csv: header 'id,x,y' is neither a plants survey", proc.stderr)
    bad = write(tmp_path / "bad.csv", "nozzle,y_start_m,y_end_m\n9,0,1\n")
    proc = fieldeval("run", str(E1), "--out", str(tmp_path / "o"), "--truth", str(bad), "--truth", str(bad))
    assert proc.returncode == 2 and "are both stains surveys" in proc.stderr
    proc = fieldeval("run", str(E1), "--out", str(tmp_path / "o"), "--truth", str(bad), "-q")
    errors = [ln for ln in proc.stderr.splitlines() if "error:" in ln]
    assert proc.returncode == 2 and len(errors) == 1, proc.stderr
    assert re.search(r"survey stains file .*bad\.csv:2: column nozzle: 9 is not a nozzle", errors[0])
    proc = fieldeval("run", str(E1), str(E1.with_name("zhou2021_E2.mcap")), "--out", str(tmp_path / "o"), "--truth", str(bad))
    assert proc.returncode == 2 and "--truth takes one log" in proc.stderr


def test_spreadsheet_exports_read_the_same(tmp_path):
    """CRLF line ends, quoted cells, spaces around the header names, an exported integral float id."""
    p = tmp_path / "p.csv"
    p.write_bytes(b'plant_id, x_min_m ,x_max_m,y_min_m,y_max_m\r\n"1.0","-0.1",0.1,"2.5",2.75\r\n')
    t = read_survey(p, "gt_plants", NOZZLES)
    assert t.values.tolist() == [[1, 1, -0.1, 0.1, 2.5, 2.75]]
