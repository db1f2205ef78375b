"""Report tables, figures and the metrics.json schema."""

from __future__ import annotations

import copy
import csv
import json
import math

import numpy as np
import pandas as pd
import pytest

from fieldeval.errors import FieldevalError
from fieldeval.evaluation import (
    chemical_saving,
    command_agreement,
    correct_spray,
    detection_prf,
    plant_deviations,
    spray_deviation_metrics,
    stray_bands,
)
from fieldeval.io import to_jsonable
from fieldeval.report import validate_metrics
from fieldeval.report.figures import plot_deviation_boxes, plot_volume
from fieldeval.report.tables import (
    COMPARISON_COLUMNS,
    TABLE1_COLUMNS,
    ZHOU_TABLE1,
    decimals_of,
    run_summary_rows,
    tex_escape,
    write_table,
    write_tables_json,
    zhou_table1_comparison,
    zhou_table1_rows,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------- write_table

ROWS = [
    {"name": "E1_indoor", "n": 50, "AE": 15.04, "correct_rate": 0.99056, "ci_mm": [12.25, -0.04], "ok": True},
    {"name": "100% field", "n": 7, "AE": float("nan"), "correct_rate": None, "ci_mm": [None, 3.0], "ok": False},
]
COLS = ["name", "n", "AE", "correct_rate", "ci_mm", "ok"]


def test_write_table_csv_parses_back(tmp_path):
    paths = write_table(ROWS, COLS, tmp_path, "t", caption="Spray 80% d_u (mm)")
    assert set(paths) == {"md", "tex", "csv"} and all(p.is_file() for p in paths.values())
    with open(paths["csv"], newline="") as f:
        back = list(csv.DictReader(f))
    assert list(back[0]) == ["name", "n", "AE", "correct_rate", "ci_mm_lo", "ci_mm_hi", "ok"]
    assert back[0]["name"] == "E1_indoor" and int(back[0]["n"]) == 50
    # rounded to what the measurement supports: mm to 0.1, fractions to 4 decimals; -0.04 -> 0.0, not -0.0
    assert back[0]["AE"] == "15.0" and back[0]["correct_rate"] == "0.9906"
    assert back[0]["ci_mm_lo"] == "12.2" and back[0]["ci_mm_hi"] == "0.0"
    assert back[1]["AE"] == "" and back[1]["correct_rate"] == "" and back[1]["ci_mm_lo"] == "" and back[1]["ci_mm_hi"] == "3.0"
    assert back[0]["ok"] == "true" and back[1]["ok"] == "false"
    df = pd.read_csv(paths["csv"])
    assert df["AE"].iloc[0] == 15.0 and math.isnan(df["AE"].iloc[1])


def test_write_table_markdown_and_latex(tmp_path):
    paths = write_table(ROWS, COLS, tmp_path, "t", caption="Spray 80% d_u (mm)", headers={"AE": "AE (mm)"})
    md = paths["md"].read_text()
    assert "**Spray 80% d_u (mm)**" in md
    assert "| name | n | AE (mm) | correct_rate | ci_mm | ok |" in md
    assert "|:---|---:|---:|---:|---:|:---|" in md
    assert "| E1_indoor | 50 | 15.0 | 0.9906 | [12.2, 0.0] | yes |" in md  # -0.04 -> 0.0, not -0.0
    assert "| 100% field | 7 | n/a | n/a | [n/a, 3.0] | no |" in md
    tex = paths["tex"].read_text()
    assert r"\caption{Spray 80\% d\_u (mm)}" in tex
    assert r"E1\_indoor & 50 & 15.0 & 0.9906 & [12.2, 0.0] & yes \\" in tex
    assert r"100\% field" in tex
    for rule in (r"\toprule", r"\midrule", r"\bottomrule", r"\begin{tabular}{lrrrrl}"):
        assert rule in tex
    assert tex.index(r"\toprule") < tex.index(r"\midrule") < tex.index(r"\bottomrule")


def test_write_table_is_deterministic_and_checks_rows(tmp_path):
    a = write_table(ROWS, COLS, tmp_path / "a", "t", caption="c")
    b = write_table(copy.deepcopy(ROWS), COLS, tmp_path / "b", "t", caption="c")
    for k in a:
        assert a[k].read_bytes() == b[k].read_bytes()
    assert not list(tmp_path.glob("a/.*"))  # no temporary files left behind
    with pytest.raises(FieldevalError, match="row 1 has no value for column.*AE"):
        write_table([{"AE": 1.0}, {"n": 2}], ["AE"], tmp_path, "bad", caption="c")


def test_last_bit_differences_do_not_reach_the_files(tmp_path):
    """What another CPU computes (the same figures, a few ulps apart: oneDNN's kernels moved
    chemical.saving in its 8th digit) writes the same md, tex, csv and tables.json."""
    def nudged(v, ulps=3):
        for _ in range(ulps):
            v = float(np.nextafter(v, np.inf))
        return v

    rows = [{"name": "x", "saving": 0.721030312208423, "AE": 15.0372, "rise_time_s": 0.16658990832182252,
             "flow_lpm": 0.8518350577544865, "pwm": 113.10622655666879, "ci_mm": [-8.96, 29.04]}]
    other_cpu = [{**rows[0], "saving": 0.7210302097601753, "AE": 15.0372 * (1 + 1e-12),
                  "rise_time_s": 0.16658990832182252 * (1 - 1e-12)}]
    ulps = [{k: nudged(v) if isinstance(v, float) else [nudged(x) for x in v] if isinstance(v, list) else v
             for k, v in rows[0].items()}]
    for name, variant in (("a", rows), ("b", other_cpu), ("c", ulps)):
        write_table(variant, list(rows[0]), tmp_path / name, "t", caption="c")
        write_tables_json({"t": variant}, tmp_path / name / "tables.json")
    for f in ("t.md", "t.tex", "t.csv", "tables.json"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes() == (tmp_path / "c" / f).read_bytes(), f
    assert json.loads((tmp_path / "a" / "tables.json").read_text())["t"][0]["saving"] == 0.721


def test_a_float_column_must_declare_its_precision(tmp_path):
    assert decimals_of("d_u_mm") == 1 and decimals_of("saving") == 4 and decimals_of("settling_time_s") == 3
    with pytest.raises(FieldevalError, match="'speed' holds floats but declares no precision"):
        write_table([{"speed": 1.5}], ["speed"], tmp_path, "t", caption="c")
    write_table([{"speed": 2}], ["speed"], tmp_path, "ints", caption="c")    # ints need no precision


def test_tex_escape():
    assert tex_escape("a_b 50% $x$ #1 {y} ~^\\") == \
        r"a\_b 50\% \$x\$ \#1 \{y\} \textasciitilde{}\textasciicircum{}\textbackslash{}"


# ---------------------------------------------------------------- Zhou Table 1

def _summary(values):
    from fieldeval.evaluation import deviation_summary
    return deviation_summary(values, seed=0, n_boot=100)


def _metrics_for(d_u, d_l):
    return {"spray_deviation": {"d_u_mm": _summary(d_u), "d_l_mm": _summary(d_l),
                                "pooled_mm": _summary(np.concatenate([d_u, d_l]))}}


def test_paper_values():
    assert ZHOU_TABLE1["E1"] == {"AE": 15, "ME": 18, "RMSE": 15, "ci80": [13, 17], "ci95": [12, 17]}
    assert ZHOU_TABLE1["E2"] == {"AE": 14, "ME": 28, "RMSE": 15, "ci80": [10, 19], "ci95": [0, 25]}
    assert ZHOU_TABLE1["E3"] == {"AE": 17, "ME": 35, "RMSE": 20, "ci80": [0, 28], "ci95": [-9, 29]}


def test_table1_rows_pooled_and_single_edges():
    m = {"E2": _metrics_for(np.array([10.0, -20.0]), np.array([30.0, 40.0])),
         "E1": _metrics_for(np.array([15.0, 15.0]), np.array([15.0, 15.0]))}
    pooled = zhou_table1_rows(m, "pooled")
    assert [r["experiment"] for r in pooled] == ["E2", "E1"]  # the caller's order
    r = pooled[0]
    assert list(r) == TABLE1_COLUMNS
    assert r["n"] == 4 and r["AE"] == pytest.approx(25.0) and r["ME"] == 40.0
    assert r["RMSE"] == pytest.approx(math.sqrt(750.0))
    assert (r["ci80_lo"], r["ci80_hi"]) == pytest.approx((-11.0, 37.0))
    assert (r["ci95_lo"], r["ci95_hi"]) == pytest.approx((-17.75, 39.25))
    d_u = zhou_table1_rows(m, "d_u")[0]
    assert d_u["n"] == 2 and d_u["AE"] == pytest.approx(15.0) and d_u["ME"] == 20.0
    assert zhou_table1_rows(m, "d_l")[0]["AE"] == pytest.approx(35.0)
    with pytest.raises(FieldevalError, match="which"):
        zhou_table1_rows(m, "both")
    with pytest.raises(FieldevalError, match="E9.*pooled_mm"):
        zhou_table1_rows({"E9": {"spray_deviation": {"d_u_mm": {}}}}, "pooled")
    na = zhou_table1_rows({"E4": {"spray_deviation": {"available": False, "reason": "no ground truth"}}}, "pooled")
    assert na[0]["n"] == 0 and na[0]["AE"] is None


def test_table1_comparison_against_paper(tmp_path):
    m = {"indoor": _metrics_for(np.full(5, 15.0), np.full(5, 17.0)),
         "E3": _metrics_for(np.array([-9.0, 29.0]), np.array([10.0, 20.0])),
         "other": _metrics_for(np.array([1.0]), np.array([1.0]))}
    rows = zhou_table1_comparison(m, paper_names={"indoor": "E1"})
    assert {r["experiment"] for r in rows} == {"indoor (E1)", "E3"}
    assert len(rows) == 14 and list(rows[0]) == COMPARISON_COLUMNS
    by = {(r["experiment"], r["statistic"]): r for r in rows}
    ae = by[("indoor (E1)", "AE")]
    assert ae["paper_mm"] == 15 and ae["measured_mm"] == pytest.approx(16.0)
    assert ae["difference_mm"] == pytest.approx(1.0)
    assert by[("E3", "ci95_lo")]["paper_mm"] == -9  # the minus sign lost in extraction
    assert by[("E3", "ME")]["measured_mm"] == 29.0 and by[("E3", "ME")]["difference_mm"] == pytest.approx(-6.0)
    paths = write_table(rows, COMPARISON_COLUMNS, tmp_path, "cmp", caption="Zhou Table 1: paper vs measured")
    assert "| E3 | ci95_lo | -9 |" in paths["md"].read_text()


def test_run_summary_rows_and_tables_json(tmp_path):
    m = {"E1": {"correct_spray": {"n_targets": 530, "n_correct": 525, "rate": 525 / 530, "rate_ci95": [0.978, 0.996],
                                  "full_coverage_rate": 0.97, "n_stray_sprays": 2},
                "chemical": {"saving": 0.468}, "detection": {"available": False, "reason": "no boxes"}}}
    rows = run_summary_rows(m)
    assert rows[0]["n_correct"] == 525 and rows[0]["saving"] == 0.468 and rows[0]["precision"] is None
    path = write_tables_json({"summary": rows, "t1": [{"x_mm": float("nan"), "ci_mm": (1.0, 2.0)}]}, tmp_path / "tables.json")
    back = json.loads(path.read_text())
    assert back["summary"][0]["correct_rate_ci95"] == [0.978, 0.996]
    assert back["t1"] == [{"x_mm": None, "ci_mm": [1.0, 2.0]}]
    assert path.read_text() == json.dumps(back, sort_keys=True, indent=2) + "\n"


# ---------------------------------------------------------------- figures

def _deviations(seed):
    rng = np.random.default_rng(seed)
    return {e: {"d_u": rng.normal(15, s, 50), "d_l": rng.normal(15, s, 50)} for e, s in (("E1", 1.5), ("E3", 10.0))}


def _flows(scale):
    t = np.arange(0.0, 30.0, 0.05)
    on = (np.floor(t / 1.5) % 2 == 0)
    return {"E3": pd.DataFrame({"t_s": t, "target_lpm": scale * 1.2 * on, "broadcast_lpm": np.full_like(t, 1.2)})}


@pytest.mark.parametrize("suffix", [".png", ".pdf"])
def test_figures_are_deterministic(tmp_path, suffix):
    a = plot_deviation_boxes(_deviations(1), tmp_path / f"a{suffix}")
    b = plot_deviation_boxes(_deviations(1), tmp_path / f"b{suffix}")
    c = plot_deviation_boxes(_deviations(2), tmp_path / f"c{suffix}")
    assert a.read_bytes() == b.read_bytes() != c.read_bytes()
    v1 = plot_volume(_flows(1.0), tmp_path / f"v1{suffix}")
    v2 = plot_volume(_flows(1.0), tmp_path / f"v2{suffix}")
    v3 = plot_volume(_flows(0.5), tmp_path / f"v3{suffix}")
    assert v1.read_bytes() == v2.read_bytes() != v3.read_bytes()
    magic = PNG_MAGIC if suffix == ".png" else b"%PDF-"
    for p in (a, v1):
        assert p.read_bytes().startswith(magic)
    if suffix == ".png":
        assert b"Software" not in a.read_bytes() and b"matplotlib" not in a.read_bytes()


def test_figure_input_errors(tmp_path):
    with pytest.raises(FieldevalError, match="E1 has no d_l"):
        plot_deviation_boxes({"E1": {"d_u": [1.0]}}, tmp_path / "x.png")
    with pytest.raises(FieldevalError, match="broadcast_lpm"):
        plot_volume({"E1": pd.DataFrame({"t_s": [0.0, 1.0], "target_lpm": [1.0, 1.0]})}, tmp_path / "x.png")
    with pytest.raises(FieldevalError, match="svg"):
        plot_deviation_boxes(_deviations(1), tmp_path / "x.svg")


# ---------------------------------------------------------------- metrics.json schema

def _valid_metrics():
    plants = pd.DataFrame({"plant_id": [0, 1], "row": [0, 1], "x_min_m": [-0.1, 0.1], "x_max_m": [0.0, 0.2],
                           "y_min_m": [1.0, 2.0], "y_max_m": [1.2, 2.2]})
    bands = pd.DataFrame({"nozzle": [0, 1, 2], "t_on_ns": [0, 1, 2], "t_off_ns": [1, 2, 3],
                          "y_start_m": [0.985, 2.01, 5.0], "y_end_m": [1.215, 2.23, 5.1]})
    dev = plant_deviations(plants, bands)
    dets = pd.DataFrame({"frame_index": [0], "x_min_px": [0.0], "y_min_px": [0.0], "x_max_px": [10.0],
                         "y_max_px": [10.0], "score": [0.9]})
    gts = pd.DataFrame({"frame_index": [0], "plant_id": [0], "x_min_px": [0.0], "y_min_px": [0.0], "x_max_px": [10.0],
                        "y_max_px": [10.0], "truncated": [False]})
    valves = pd.DataFrame({"nozzle": [0], "t_open_ns": [0], "t_close_ns": [10**8]})
    return to_jsonable({
        "schema": "fieldeval/metrics/1",
        "log": {"file": "sample_logs/zhou_e1.mcap", "sha256": "0" * 64, "format": "mcap"},
        "pipeline": {"name": "zhou2021", "sha256": "a" * 64},
        "spray_deviation": spray_deviation_metrics(dev, seed=0, n_boot=50),
        "correct_spray": correct_spray(dev, stray_bands(plants, bands)),
        "chemical": chemical_saving(0.532, 1.0),
        "detection": detection_prf(dets, gts),
        "command_agreement": command_agreement(valves, valves),
        "data_quality": {"messages": {"frames": 10}, "gaps": [], "frames_skipped": {}},
        "performance": {"frames_per_s": 120.5, "stage_seconds": {"detect": 0.1}},
        "control": {"ISE": 1.0},
    })


def test_valid_metrics_pass():
    m = _valid_metrics()
    validate_metrics(m)
    validate_metrics(json.loads(json.dumps(m)))
    m["detection"] = {"available": False, "reason": "log has no /ground_truth/boxes"}
    validate_metrics(m)
    # n = 0 summaries are all null
    m["spray_deviation"]["d_u_mm"] = to_jsonable(_summary([]))
    validate_metrics(m)


@pytest.mark.parametrize("mutate,where", [
    (lambda m: m["spray_deviation"]["d_u_mm"].__setitem__("AE", "15"), r"\$\.spray_deviation\.d_u_mm\.AE"),
    (lambda m: m["spray_deviation"]["pooled_mm"].__setitem__("ci80", [1.0]), r"\$\.spray_deviation\.pooled_mm\.ci80"),
    (lambda m: m["spray_deviation"].pop("pooled_mm"), r"\$\.spray_deviation: 'pooled_mm' is a required"),
    (lambda m: m["correct_spray"].__setitem__("rate", 1.5), r"\$\.correct_spray\.rate"),
    (lambda m: m["detection"].__setitem__("tp", -1), r"\$\.detection\.tp"),
    (lambda m: m.__setitem__("schema", "fieldeval/metrics/0"), r"\$\.schema"),
    (lambda m: m["log"].__setitem__("sha256", "xyz"), r"\$\.log\.sha256"),
    (lambda m: m.pop("performance"), r"\$: 'performance' is a required"),
    (lambda m: m.__setitem__("detection", {"available": False}), r"\$\.detection: 'reason' is a required"),
])
def test_invalid_metrics_name_the_json_path(mutate, where):
    m = _valid_metrics()
    mutate(m)
    with pytest.raises(FieldevalError, match=where):
        validate_metrics(m, source="run/metrics.json")
