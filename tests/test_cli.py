"""The ``fieldeval`` command: bad input gets one specific line and a non-zero exit."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from logfactory import write_tiny_log

ROOT = Path(__file__).resolve().parent.parent


def fieldeval(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fieldeval.cli", *args], capture_output=True, text=True,
                          cwd=cwd or ROOT)


def one_line_error(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if "error:" in ln]
    assert len(errors) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    return errors[0]


def test_help_lists_commands():
    out = fieldeval("--help").stdout
    for cmd in ("run", "tables", "inspect", "simulate", "spray"):
        assert cmd in out


def test_run_missing_file(tmp_path):
    line = one_line_error(fieldeval("run", str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "o")))
    assert "nope.mcap" in line and "no such file" in line


def test_run_not_a_log(tmp_path):
    p = tmp_path / "notes.mcap"
    p.write_text("hello, I am a text file\n")
    line = one_line_error(fieldeval("run", str(p), "--out", str(tmp_path / "o")))
    assert "notes.mcap" in line


def test_run_missing_required_topic_names_existing_topics(tmp_path):
    log = tmp_path / "nowheels.mcap"
    write_tiny_log(log, roles=["frames", "camera_info", "pressure"])
    line = one_line_error(fieldeval("run", str(log), "--pipeline", "zhou2021", "--out", str(tmp_path / "o")))
    assert "/wheel/joint_states" in line and "wheels" in line and "/boom/pressure" in line


def test_run_without_pipeline_in_metadata(tmp_path):
    log = tmp_path / "plain.mcap"
    write_tiny_log(log, metadata=False)
    line = one_line_error(fieldeval("run", str(log), "--out", str(tmp_path / "o")))
    assert "--pipeline" in line


def test_pipeline_error_names_key_and_line(tmp_path):
    log = tmp_path / "plain.mcap"
    write_tiny_log(log)
    bad = tmp_path / "bad.toml"
    text = (ROOT / "pipelines" / "zhou2021.toml").read_text().replace("margin_m = 0.010", "margin_m = -0.5")
    bad.write_text(text)
    line_no = next(i for i, ln in enumerate(text.splitlines(), 1) if ln.startswith("margin_m"))
    line = one_line_error(fieldeval("run", str(log), "--pipeline", str(bad), "--out", str(tmp_path / "o")))
    assert f"bad.toml:{line_no}" in line and "[schedule].margin_m" in line


def test_pipeline_unknown_key(tmp_path):
    log = tmp_path / "plain.mcap"
    write_tiny_log(log)
    bad = tmp_path / "bad.toml"
    bad.write_text((ROOT / "pipelines" / "zhou2021.toml").read_text().replace("margin_m =", "margn_m ="))
    line = one_line_error(fieldeval("run", str(log), "--pipeline", str(bad), "--out", str(tmp_path / "o")))
    assert "margn_m" in line and "unknown key" in line


def test_run_writes_metrics_and_prints_summary(tmp_path):
    proc = fieldeval("run", str(ROOT / "sample_logs" / "zhou2021_E1.mcap"), "--out", str(tmp_path), "-q")
    assert proc.returncode == 0, proc.stderr
    assert "correct spray" in proc.stdout
    m = json.loads((tmp_path / "metrics.json").read_text())
    from fieldeval.report import validate_metrics

    validate_metrics(m)


@pytest.mark.parametrize("args", [["tables", "--paper", "nope"], ["simulate", "--scenario", "nope", "--out", "x.mcap"]])
def test_bad_choices_fail_cleanly(args, tmp_path):
    proc = fieldeval(*args, cwd=tmp_path)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr


# --------------------------------------------------------------------------------------
# a newcomer's first hour (issue 15): usage, examples, one-line errors, --debug


def test_misspelt_option_shows_the_subcommands_usage_and_the_option_meant(tmp_path):
    proc = fieldeval("run", str(ROOT / "sample_logs" / "zhou2021_E1.mcap"), "--ouput", str(tmp_path / "o"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("usage: fieldeval run ")
    assert "fieldeval run: error: unrecognized arguments: --ouput" in proc.stderr
    assert "did you mean --out?" in proc.stderr
    nested = fieldeval("boom", "identify", "x.mcap", "--min-hlod", "2")
    assert nested.stderr.startswith("usage: fieldeval boom identify ") and "did you mean --min-hold?" in nested.stderr


def test_every_subcommand_help_has_an_example():
    from fieldeval.cli import _walk, build_parser

    for path, parser in _walk(build_parser()):
        text = parser.format_help()
        assert "example:\n  fieldeval " in text, f"`fieldeval {' '.join(path)} --help` shows no example"
        assert "--debug" in text


def test_errors_name_the_full_command_and_debug_shows_the_traceback(tmp_path):
    log = ROOT / "sample_logs" / "zhou2021_E1.mcap"
    line = one_line_error(fieldeval("boom", "identify", str(log)))
    assert line.startswith("fieldeval boom identify: error: ") and "/boom/flow" in line
    for args in (["--debug", "boom", "identify", str(log)], ["boom", "identify", str(log), "--debug"]):
        proc = fieldeval(*args)
        assert proc.returncode != 0
        assert "Traceback" in proc.stderr and "FieldevalError" in proc.stderr


def test_a_bug_prints_one_line_pointing_at_debug(capsys):
    import argparse

    from fieldeval.cli import _run

    def broken(_args):
        return {}["no such key"]

    assert _run(argparse.Namespace(func=broken), "fieldeval demo") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith("fieldeval demo: internal error: KeyError: 'no such key' (at test_cli.py:")
    assert "--debug" in err[0]


def test_simulate_unknown_scenario_lists_every_scenario(tmp_path):
    line = one_line_error(fieldeval("simulate", "--scenario", "zhou2021_E4", "--out", str(tmp_path / "x.mcap")))
    listed = fieldeval("simulate", "--list").stdout.split("\n")
    names = [ln.split()[0] for ln in listed if ln.strip()]
    assert {"nasir2023_table4", "zhou2021_valve_bench"} <= set(names)
    for name in names:
        assert name in line
    bench = one_line_error(fieldeval("simulate", "--scenario", "nasir2023_table4", "--out", str(tmp_path / "t.mcap"),
                                     "--width", "640"))
    assert "--width" in bench and "field scenarios only" in bench


def test_tables_logs_need_a_paper(tmp_path):
    line = one_line_error(fieldeval("tables", "--logs", "a.mcap", "b.mcap", "c.mcap", "--out", str(tmp_path)))
    assert "--logs needs --paper" in line
    assert not any(tmp_path.iterdir())


def test_valve_fit_names_the_factors_on_a_bound(tmp_path):
    bench, fit_json = tmp_path / "bench.mcap", tmp_path / "fit.json"
    assert fieldeval("simulate", "--scenario", "zhou2021_valve_bench", "--out", str(bench)).returncode == 0
    proc = fieldeval("valve", "fit", str(bench), "--json", str(fit_json))
    assert proc.returncode == 0, proc.stderr
    fit = json.loads(fit_json.read_text())
    on_bound = {f for f, (lo, hi) in fit["bounds"].items() if fit["optimum"][f] in (lo, hi)}
    assert "optimum inside the tested box" not in proc.stdout
    for f in fit["bounds"]:
        assert (f"{f} = {fit['optimum'][f]:.3f} (" in proc.stdout) == (f in on_bound), proc.stdout
    if on_bound:
        assert f"{len(on_bound)} of 3 factors sit on a bound" in proc.stdout


def test_boom_identify_says_when_the_fit_is_exact_by_construction(tmp_path):
    log = tmp_path / "table4.mcap"
    assert fieldeval("simulate", "--scenario", "nasir2023_table4", "--out", str(log)).returncode == 0
    proc = fieldeval("boom", "identify", str(log))
    assert proc.returncode == 0, proc.stderr
    n_states = int(proc.stdout.split(": ", 1)[1].split()[0])
    n_nozzles = proc.stdout.split("l/min per sqrt Pa) ", 1)[1].splitlines()[0].count(",") + 1
    assert n_states == n_nozzles == 5                    # Nasir Table 4: 5 combinations, 5 nozzles
    assert "exact by construction" in proc.stdout and "R^2" not in proc.stdout


def test_outputs_honour_the_umask(tmp_path):
    proc = subprocess.run(["bash", "-c", f"umask 022 && {sys.executable} -m fieldeval.cli run "
                           f"{ROOT / 'sample_logs' / 'zhou2021_E1.mcap'} --out {tmp_path / 'o'} -q"],
                          capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    for name in ("metrics.json", "manifest.json"):
        assert (tmp_path / "o" / name).stat().st_mode & 0o777 == 0o644


def test_a_command_runs_with_fewer_gc_passes_and_leaves_the_threshold_as_it_was(monkeypatch):
    """main() raises the collector's first threshold while a command runs (a replay makes
    millions of short-lived objects) and restores it after, error or not: tests call main()."""
    import gc

    from fieldeval import cli

    seen = []
    before = gc.get_threshold()

    def command(args):
        seen.append(gc.get_threshold())
        raise cli.FieldevalError("stop here")

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    parser.set_defaults(func=command)
    assert cli.main([]) == 2
    assert seen == [(cli.GC_YOUNG_ALLOCATIONS, *before[1:])]
    assert gc.get_threshold() == before
