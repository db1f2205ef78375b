"""``fieldeval compare``: differences, gates and bootstrap intervals on real runs of E1."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from fieldeval.cli import main
from fieldeval.errors import FieldevalError
from fieldeval.run import run_log
from fieldeval.runs.compare import (
    STATISTICS,
    Run,
    bootstrap_difference,
    deviation_intervals,
    load_run,
    numeric_metrics,
    own_band_deviations,
    parse_gate,
)
from fieldeval.runs.registry import record_run

REPO = Path(__file__).resolve().parent.parent
E1 = REPO / "sample_logs" / "zhou2021_E1.mcap"
MARGIN = 0.02  # the pipeline's own margin is 0.01 m: each band edge moves out by 10 mm


@pytest.fixture(scope="session")
def runs(tmp_path_factory):
    """(A, B): E1 as shipped, and E1 with schedule.margin_m = 0.02 (one shared stage cache)."""
    cache = tmp_path_factory.getbasetemp() / "shared-stage-cache"
    root = tmp_path_factory.mktemp("compare")
    a = run_log(E1, root / "a", cache_dir=cache)
    b = run_log(E1, root / "b", cache_dir=cache, overrides={"schedule.margin_m": MARGIN})
    return a, b


def _table(out: str) -> dict[str, list[str]]:
    """metric -> [A, B, B - A, ci] cells of the printed table."""
    lines = out.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("metric "))
    rows = {}
    for ln in lines[start + 1:]:
        if ln.startswith("gate "):
            break
        name, rest = ln.split(None, 1)
        cells = rest.split(None, 3)
        rows[name] = cells
    return rows


def test_prints_every_metric_and_hand_computed_differences(runs, capsys):
    a, b = runs
    assert main(["compare", str(a.out_dir), str(b.out_dir)]) == 0
    out = capsys.readouterr().out
    rows = _table(out)
    ma, mb = a.metrics, b.metrics
    expected = {k for k, v in numeric_metrics(ma).items()} | set(numeric_metrics(mb))
    assert set(rows) == expected and "performance.total_seconds" not in rows
    for name, sa, sb in [("spray_deviation.d_u_mm.AE", ma["spray_deviation"]["d_u_mm"]["AE"],
                          mb["spray_deviation"]["d_u_mm"]["AE"]),
                         ("chemical.saving", ma["chemical"]["saving"], mb["chemical"]["saving"]),
                         ("correct_spray.n_correct", ma["correct_spray"]["n_correct"],
                          mb["correct_spray"]["n_correct"])]:
        cells = rows[name]
        assert float(cells[0]) == pytest.approx(sa, rel=1e-5) and float(cells[1]) == pytest.approx(sb, rel=1e-5)
        assert float(cells[2]) == pytest.approx(sb - sa, rel=1e-5, abs=1e-9)
    assert "paired" in out and "unpaired" not in out
    # a wider margin moves each own-band edge out by the same 10 mm: d_u and d_l grow by ~10 mm
    d_u = float(rows["spray_deviation.d_u_mm.AE"][2])
    assert 8.0 < d_u < 12.0
    lo, hi = (float(x) for x in rows["spray_deviation.d_u_mm.AE"][3].strip("[]").split(","))
    assert lo <= d_u <= hi


def test_gates_trip_and_exit_codes(runs, capsys):
    a, b = runs
    d = b.metrics["spray_deviation"]["pooled_mm"]["RMSE"] - a.metrics["spray_deviation"]["pooled_mm"]["RMSE"]
    args = ["compare", str(a.out_dir), str(b.out_dir), "--metrics", "chemical.saving"]
    assert main(args + ["--fail-if", f"spray_deviation.pooled_mm.RMSE>+{d + 0.5:.3f}"]) == 0
    assert "gate ok: spray_deviation.pooled_mm.RMSE" in capsys.readouterr().out
    assert main(args + ["--fail-if", f"spray_deviation.pooled_mm.RMSE>+{d - 0.5:.3f}"]) == 1
    assert "gate TRIPPED" in capsys.readouterr().out
    # the reverse comparison: B - A is now -d
    rev = ["compare", str(b.out_dir), str(a.out_dir), "--metrics", "x"]
    assert main(rev + ["--fail-if", f"spray_deviation.pooled_mm.RMSE<-{d - 0.5:.3f}"]) == 1
    assert main(rev + ["--fail-if", f"spray_deviation.pooled_mm.RMSE<-{d + 0.5:.3f}"]) == 0
    rate = b.metrics["correct_spray"]["rate"]
    assert main(args + ["--fail-if", f"B:correct_spray.rate<{rate + 0.001}"]) == 1
    assert main(args + ["--fail-if", f"B:correct_spray.rate<{rate - 0.001}"]) == 0
    assert main(args + ["--fail-if", "correct_spray.rate<-0.01", "--fail-if", "chemical.saving<-0.5"]) == 0
    capsys.readouterr()


def test_bad_gates_are_one_line_exit_2(runs, capsys):
    a, b = runs
    base = ["compare", str(a.out_dir), str(b.out_dir), "--fail-if"]
    assert main(base + ["spray_deviation.pooled.RMSE>+1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no numeric metric 'spray_deviation.pooled.RMSE'" in err[0]
    assert "spray_deviation.pooled_mm.RMSE" in err[0]  # a close name
    assert main(base + ["correct_spray.rate<0.95"]) == 2
    assert "needs its sign" in capsys.readouterr().err
    assert main(base + ["correct_spray.rate ~ 1"]) == 2
    assert "expected METRIC OP SIGNED_NUMBER" in capsys.readouterr().err
    assert main(["compare", str(a.out_dir), "no/such/run"]) == 2
    assert "neither a run folder nor a run id" in capsys.readouterr().err


def test_parse_gate():
    g = parse_gate("spray_deviation.d_u_mm.RMSE>+1")
    assert (g.metric, g.op, g.threshold, g.absolute) == ("spray_deviation.d_u_mm.RMSE", ">", 1.0, False)
    assert g.check(10.0, 11.5)[0] and not g.check(10.0, 11.0)[0]
    g = parse_gate(" correct_spray.rate <= -0.01 ")
    assert g.check(1.0, 0.99)[0] and not g.check(1.0, 0.995)[0]
    g = parse_gate("B:detection.f1<0.9")
    assert g.absolute and g.check(0.0, 0.85)[0] and not g.check(0.0, 0.95)[0]
    with pytest.raises(FieldevalError):
        parse_gate("detection.f1<0.9")


def test_point_estimates_match_metrics_json(runs):
    """The bootstrap population (evaluated own-band plants) is the one of metrics.json."""
    for run in runs:
        plants = own_band_deviations(run.out_dir)
        dev = run.metrics["spray_deviation"]
        for group, cols in [("d_u_mm", ["d_u_mm"]), ("d_l_mm", ["d_l_mm"]), ("pooled_mm", ["d_u_mm", "d_l_mm"])]:
            x = plants[cols].to_numpy(float).ravel()
            assert np.mean(np.abs(x)) == pytest.approx(dev[group]["AE"], rel=1e-12)
            assert math.sqrt(np.mean(x * x)) == pytest.approx(dev[group]["RMSE"], rel=1e-12)


def _difference(fn):
    """statistic(B) - statistic(A) of two 1-D samples, for scipy.stats.bootstrap."""
    return lambda u, v: fn(v[None, :])[0] - fn(u[None, :])[0]


def _pooled_difference(fn):
    """The pooled statistic of (B's d_u, B's d_l) minus that of A's, for scipy.stats.bootstrap."""
    return lambda ua, la, ub, lb: fn(np.r_[ub, lb][None])[0] - fn(np.r_[ua, la][None])[0]


def _close(ours, theirs, width_frac=0.15):
    width = theirs[1] - theirs[0]
    assert abs(ours[0] - theirs[0]) <= width_frac * width + 1e-9, (ours, theirs)
    assert abs(ours[1] - theirs[1]) <= width_frac * width + 1e-9, (ours, theirs)


def test_paired_interval_agrees_with_scipy(runs):
    a, b = runs
    pa, pb = own_band_deviations(a.out_dir), own_band_deviations(b.out_dir)
    assert pa["plant_id"].tolist() == pb["plant_id"].tolist()
    cis, how = deviation_intervals(Run("a", a.out_dir, a.metrics), Run("b", b.out_dir, b.metrics))
    assert how == "paired"
    for col in ("d_u_mm", "d_l_mm"):
        xa, xb = pa[col].to_numpy(float), pb[col].to_numpy(float)
        for name, fn in STATISTICS.items():
            ref = stats.bootstrap((xa, xb), _difference(fn), paired=True,
                                  vectorized=False, n_resamples=2000, method="percentile",
                                  rng=np.random.default_rng(1)).confidence_interval
            _close(cis[f"spray_deviation.{col}.{name}"], (ref.low, ref.high))
    # pooled: both deviations of a drawn plant move together; scipy pairs the four columns
    ua, la, ub, lb = (p[c].to_numpy(float) for p in (pa, pb) for c in ("d_u_mm", "d_l_mm"))
    for name, fn in STATISTICS.items():
        ref = stats.bootstrap((ua, la, ub, lb), _pooled_difference(fn), paired=True, vectorized=False,
                              n_resamples=2000, method="percentile", rng=np.random.default_rng(2)).confidence_interval
        _close(cis[f"spray_deviation.pooled_mm.{name}"], (ref.low, ref.high))


def test_unpaired_interval_agrees_with_scipy_and_covers():
    rng = np.random.default_rng(7)
    a, b = rng.normal(10.0, 3.0, 40), rng.normal(12.0, 4.0, 60)
    for fn in STATISTICS.values():
        ours = bootstrap_difference(a[:, None], b[:, None], fn, paired=False, seed=3)
        ref = stats.bootstrap((a, b), _difference(fn), paired=False,
                              vectorized=False, n_resamples=2000, method="percentile",
                              rng=np.random.default_rng(4)).confidence_interval
        _close(ours, (ref.low, ref.high))
    # coverage of the true AE difference (E|x| = mu for these all-positive normals): near 95 %
    hits = 0
    for rep in range(200):
        xa, xb = rng.normal(10.0, 2.0, (30, 1)), rng.normal(11.0, 2.0, (30, 1))
        lo, hi = bootstrap_difference(xa, xb, STATISTICS["AE"], paired=False, samples=1000, seed=rep)
        hits += lo <= 1.0 <= hi
    assert 0.88 <= hits / 200 <= 0.99


def test_unpaired_when_logs_differ_and_registry_ids(runs, tmp_path, capsys):
    a, b = runs
    other = tmp_path / "other"
    shutil.copytree(b.out_dir, other)
    m = json.loads((other / "metrics.json").read_text())
    m["log"]["sha256"] = "0" * 64  # as if another log: plants are then drawn independently
    (other / "metrics.json").write_text(json.dumps(m))
    _, how = deviation_intervals(Run("a", a.out_dir, a.metrics), Run("o", other, m))
    assert how == "unpaired"
    reg = tmp_path / "runs.duckdb"
    ia, ib = record_run(a.out_dir, reg), record_run(b.out_dir, reg)
    assert main(["compare", ia[:8], ib, "--registry", str(reg), "--metrics", "chemical.*"]) == 0
    by_id = _table(capsys.readouterr().out)
    assert main(["compare", str(a.out_dir), str(b.out_dir), "--metrics", "chemical.*"]) == 0
    assert _table(capsys.readouterr().out) == by_id and "chemical.saving" in by_id


# --- fieldeval report over the same runs ---------------------------------------------------

def _csv_rows(path: Path) -> list[dict]:
    import csv

    with open(path) as f:
        return list(csv.DictReader(f))


def test_report_one_run_per_row_equals_metrics_json(runs, tmp_path, capsys):
    a, b = runs
    assert main(["report", str(a.out_dir), str(b.out_dir), "--out", str(tmp_path / "rep")]) == 0
    assert "wrote" in capsys.readouterr().out
    rows = _csv_rows(tmp_path / "rep" / "table1.csv")
    assert [r["experiment"] for r in rows] == ["a", "b"]
    for r, run in zip(rows, runs):
        p = run.metrics["spray_deviation"]["pooled_mm"]
        # the tables keep 0.1 mm and 4 decimals of a fraction (docs/metrics.md, "Precision of the reports")
        assert float(r["AE"]) == pytest.approx(p["AE"], abs=0.05) and float(r["ME"]) == pytest.approx(p["ME"], abs=0.05)
        assert float(r["ci95_hi"]) == pytest.approx(p["ci95"][1], abs=0.05) and int(r["n"]) == p["n"]
    summary = _csv_rows(tmp_path / "rep" / "summary.csv")
    assert float(summary[1]["saving"]) == pytest.approx(b.metrics["chemical"]["saving"], abs=5e-5)
    for name in ("table1.md", "table1.tex", "table1_d_u.csv", "summary.md", "tables.json",
                 "fig15_deviation_boxes.png", "deviation_ecdf.png", "track_00.png", "track_01.png"):
        assert (tmp_path / "rep" / name).is_file(), name


def test_report_groups_are_pooled_not_averaged(runs, tmp_path):
    from fieldeval.runs.report import write_report

    a, b = runs
    write_report([str(a.out_dir), str(b.out_dir)], tmp_path / "rep", group_by="log.file")
    (row,) = _csv_rows(tmp_path / "rep" / "table1.csv")
    assert row["experiment"] == "zhou2021_E1.mcap"
    x = np.concatenate([own_band_deviations(r.out_dir)[c].to_numpy(float) for r in runs for c in ("d_u_mm", "d_l_mm")])
    assert int(row["n"]) == x.size == 224
    assert float(row["AE"]) == pytest.approx(np.mean(np.abs(x)), abs=0.05)      # tables keep 0.1 mm
    assert float(row["RMSE"]) == pytest.approx(math.sqrt(np.mean(x * x)), abs=0.05)
    assert float(row["ME"]) == pytest.approx(np.max(np.abs(x)), abs=0.05)
    (s,) = _csv_rows(tmp_path / "rep" / "summary.csv")
    ca, cb = a.metrics["correct_spray"], b.metrics["correct_spray"]
    pooled_rate = (ca["n_correct"] + cb["n_correct"]) / (ca["n_targets"] + cb["n_targets"])
    assert float(s["correct_rate"]) == pytest.approx(pooled_rate)
    ha, hb = a.metrics["chemical"], b.metrics["chemical"]
    pooled_saving = 1 - (ha["target_l"] + hb["target_l"]) / (ha["broadcast_l"] + hb["broadcast_l"])
    assert float(s["saving"]) == pytest.approx(pooled_saving, abs=5e-5)     # and 4 decimals of a fraction
    from fieldeval.runs.report import pooled_metrics

    full = pooled_metrics([load_run(str(r.out_dir), None) for r in runs])["chemical"]["saving"]   # before rounding
    mean_of_savings = (ha["saving"] + hb["saving"]) / 2
    assert full == pytest.approx(pooled_saving, rel=1e-12)
    assert abs(pooled_saving - mean_of_savings) > 1e-6  # the two readings differ: the test can tell them apart


def test_report_bad_group_by_is_one_line(runs, tmp_path, capsys):
    a, _ = runs
    assert main(["report", str(a.out_dir), "--out", str(tmp_path / "r"), "--group-by", "log.fil"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "log.file" in err[0]
