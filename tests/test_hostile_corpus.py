"""The hostile-input corpus (issue 10): one case per class, each run through the real CLI.

Every case runs ``fieldeval run LOG --out DIR [--pipeline P]`` (or ``inspect``) as a
subprocess with a timeout (a hang fails the case) and asserts one of two outcomes:

- refused: exit 2, exactly one ``error:`` line on stderr naming the file / topic / key,
  no traceback, nothing else but fieldeval's own one-line messages;
- replayed: exit 0, the bad samples counted in ``metrics.json`` ``data_quality``
  (``signal_checks[topic][reason]``, ``frames.skipped``, ``damage``), and the metrics equal
  to a replay of the clean part of the log (the same log without exactly the samples that
  must be dropped, written by ``tests/hostile.py``) or of the unchanged log.

Never exit 0 with numbers that differ from that truth. The inputs are made by code from
``sample_logs/zhou2021_E1.mcap`` (``tests/hostile.py``); nothing is committed as a blob.
Slow (about 50 replays): marked ``slow``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import hostile as h
import pandas as pd
import pytest
from numeric import assert_close

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
CLI = ROOT / ".venv" / "bin" / "fieldeval"
TIMEOUT_S = 240          # a replay of E1 takes ~10 s on a loaded 2-core machine; longer = a hang
FAST_TIMEOUT_S = 60      # cases that must be refused before any replay
NOT_COMPARED = {"performance", "data_quality", "log", "coverage"}   # differ by design between hostile and clean


# --------------------------------------------------------------------------------------
# running the CLI


@dataclass
class Result:
    rc: int
    stdout: str
    stderr: str
    out: Path | None = None
    seconds: float = 0.0

    @property
    def metrics(self) -> dict:
        return json.loads((self.out / "metrics.json").read_text())

    def describe(self) -> str:
        return f"exit {self.rc}\n--- stderr ---\n{self.stderr[-3000:]}\n--- stdout ---\n{self.stdout[-1000:]}"


def _command(*args) -> list[str]:
    base = [str(CLI)] if CLI.exists() else [sys.executable, "-m", "fieldeval.cli"]
    return base + [str(a) for a in args]


def fieldeval(*args, cwd: Path | None = None, timeout: float = TIMEOUT_S, wrap: bool = False) -> Result:
    """Run the CLI (``wrap``: ``args`` start with a command prefix, e.g. setpriv, put before
    the CLI); a run past ``timeout`` is a hang and fails the test."""
    out = None
    if "--out" in args:
        out = Path(args[list(args).index("--out") + 1])
        if not out.is_absolute():
            out = (cwd or ROOT) / out
    t0 = time.perf_counter()
    try:
        cmd = [str(a) for a in args[:2]] + _command(*args[2:]) if wrap else _command(*args)
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd or ROOT, timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"hang: `fieldeval {' '.join(map(str, args))}` still running after {timeout} s "
                    f"(stderr so far: {exc.stderr!r})")
    return Result(p.returncode, p.stdout, p.stderr, out, time.perf_counter() - t0)


def run(log: Path, out: Path, *extra, **kw) -> Result:
    return fieldeval("run", log, "--out", out, "--quiet", *extra, **kw)


def _lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def _foreign(lines: list[str]) -> list[str]:
    """Lines that are not fieldeval's own one-line messages (raw warnings, library noise)."""
    return [ln for ln in lines if not ln.startswith("fieldeval")]


def refused(res: Result, *names: str) -> str:
    """Exit 2 with exactly one error line that names every one of ``names``; returns it."""
    print(f"exit {res.rc}: {(_lines(res.stderr) or ['(no stderr)'])[-1]}")
    assert "Traceback" not in res.stderr, res.describe()
    assert res.rc == 2, res.describe()
    lines = _lines(res.stderr)
    errors = [ln for ln in lines if "error:" in ln]
    assert len(errors) == 1, res.describe()
    assert not _foreign(lines), res.describe()
    for name in names:
        assert name in errors[0], f"the error line does not name {name!r}: {errors[0]}"
    return errors[0]


def replayed(res: Result) -> dict:
    """Exit 0, no traceback, only fieldeval's own one-line messages; returns metrics.json."""
    print(f"exit {res.rc}: {(_lines(res.stderr) or ['(no stderr)'])[-1]}")
    assert "Traceback" not in res.stderr, res.describe()
    assert res.rc == 0, res.describe()
    assert not _foreign(_lines(res.stderr)), res.describe()
    return res.metrics


def comparable(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k not in NOT_COMPARED}


def assert_same_metrics(got: dict, truth: dict, what: str) -> None:
    """The same figures as ``truth`` (another process's replay: tests/numeric.py's tolerances)."""
    assert_close(comparable(got), comparable(truth), f"metrics of this replay and {what}")


def counted(metrics: dict, topic: str) -> int:
    """How many samples of ``topic`` the replay says it dropped or skipped."""
    dq = metrics.get("data_quality", {})
    n = sum(dq.get("signal_checks", {}).get(topic, {}).values())
    if topic == h.FRAMES:
        n = max(n, sum(dq.get("frames", {}).get("skipped", {}).values()))
    return n


def read_tables(out: Path) -> dict[str, pd.DataFrame]:
    return {p.name: pd.read_parquet(p) for p in sorted((out / "tables").glob("read.*.parquet"))
            if p.name != "read.topic_stats.parquet"}


class Replays:
    """Replays of unchanged / reference logs, each run once per module."""

    def __init__(self, root: Path):
        self.root = root
        self.done: dict[Path, Result] = {}

    def __call__(self, log: Path) -> Result:
        log = Path(log)
        if log not in self.done:
            res = run(log, self.root / f"replay-{len(self.done)}-{log.stem}")
            replayed(res)
            self.done[log] = res
        return self.done[log]


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("hostile")


@pytest.fixture(scope="module")
def base(work) -> Path:
    """The first 8 s of E1: the base log of the replay-and-compare cases."""
    return h.short_base(work / "base.mcap")


@pytest.fixture(scope="module")
def replays(work) -> Replays:
    return Replays(work / "replays")


# --------------------------------------------------------------------------------------
# timestamps and values: bad samples dropped, counted, metrics = the clean part

DROPPED = {
    "wheel stamps jump back 1 s": h.wheel_stamps_jump_back,
    "60 repeated wheel stamps": h.wheel_repeated_stamps,
    "pressure stamp far in the future": lambda s, d: h.stamp_far_in_future(s, d, h.PRESSURE),
    "valve stamp far in the future": h.valve_stamp_far_in_future,
    "NaN wheel position": h.wheel_position_nan,
    "NaN pressure": lambda s, d: h.pressure_value(s, d, float("nan")),
    "inf pressure": lambda s, d: h.pressure_value(s, d, float("inf")),
    "-inf pressure": lambda s, d: h.pressure_value(s, d, float("-inf")),
    "swapped frame stamps": h.swapped_frame_stamps,
    "wheel stamp at epoch 0": h.wheel_stamp_epoch0,
    "truncated JPEG": h.truncated_jpeg,
    "12000x9000 frame": h.oversized_frame,
    "forged 65000-px JPEG header": h.forged_jpeg_header,
}


@pytest.mark.parametrize("case", DROPPED)
def test_bad_samples_are_dropped_counted_and_the_rest_replayed(case, base, replays, tmp_path):
    made = DROPPED[case](base, tmp_path / "hostile.mcap")
    m = replayed(run(made.path, tmp_path / "out"))
    for topic, n in made.dropped.items():
        assert counted(m, topic) == n, (f"{made.note}: expected {n} samples of {topic} counted as dropped in "
                                        f"data_quality; got {json.dumps(m.get('data_quality', {}))[:1500]}")
    ref = replays(made.reference)
    assert_same_metrics(m, ref.metrics, f"a replay of the clean part ({made.note})")
    got, want = read_tables(tmp_path / "out"), read_tables(ref.out)
    assert sorted(got) == sorted(want)
    for name in want:
        pd.testing.assert_frame_equal(got[name], want[name], obj=name)


def test_larger_first_frame_does_not_change_the_other_frames(base, replays, tmp_path):
    made = h.larger_first_frame(base, tmp_path / "hostile.mcap")
    res = run(made.path, tmp_path / "out")
    replayed(res)
    det = pd.read_parquet(tmp_path / "out" / "tables" / "detect.detections.parquet")
    clean = pd.read_parquet(replays(base).out / "tables" / "detect.detections.parquet")
    rest = det[det["frame_index"] > 0].reset_index(drop=True)
    want = clean[clean["frame_index"] > 0].reset_index(drop=True)
    pd.testing.assert_frame_equal(rest, want, obj="detections of frames 1..N")


# --------------------------------------------------------------------------------------
# values that cannot be repaired: one line, exit 2

REFUSED_LOGS = {
    "CameraInfo fy = NaN": (lambda s, d: h.camera_info(s, d, fy=float("nan")), (h.CAMERA_INFO, "fy")),
    "CameraInfo fx = 0": (lambda s, d: h.camera_info(s, d, fx=0.0), (h.CAMERA_INFO, "fx")),
    "3 valve states for 4 nozzles": (lambda s, d: h.valve_state_count(s, d, 3), (h.VALVES, "3")),
    "6 valve states for 4 nozzles": (lambda s, d: h.valve_state_count(s, d, 6), (h.VALVES, "6")),
}


@pytest.mark.parametrize("case", REFUSED_LOGS)
def test_unusable_log_values_are_refused_in_one_line(case, base, tmp_path):
    make, names = REFUSED_LOGS[case]
    made = make(base, tmp_path / "hostile.mcap")
    refused(run(made.path, tmp_path / "out"), *names)
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_three_nozzle_pipeline_on_a_four_valve_log_is_refused(base, tmp_path):
    pipe = h.pipeline_with(tmp_path / "three.toml", "rig", "nozzle_x_m", "[-0.25, 0.0, 0.25]")
    refused(run(base, tmp_path / "out", "--pipeline", pipe), h.VALVES, "3", "4")


# --------------------------------------------------------------------------------------
# pipeline values: one line naming the file and the key

PIPELINE_VALUES = {
    "NaN camera height": ("rig", "camera_height_m", "nan"),
    "inf camera height": ("rig", "camera_height_m", "inf"),
    "NaN camera tilt": ("rig", "camera_tilt_deg", "nan"),
    "inf camera tilt": ("rig", "camera_tilt_deg", "inf"),
    "NaN wheel radius": ("rig", "wheel_radius_m", "nan"),
    "inf wheel radius": ("rig", "wheel_radius_m", "inf"),
    "NaN margin": ("schedule", "margin_m", "nan"),
    "1e7 Hz flow grid": ("actuate", "flow_grid_hz", "1e7"),
}


@pytest.mark.parametrize("case", PIPELINE_VALUES)
def test_bad_pipeline_value_is_refused_naming_file_and_key(case, base, tmp_path):
    section, key, value = PIPELINE_VALUES[case]
    pipe = h.pipeline_with(tmp_path / "bad.toml", section, key, value)
    refused(run(base, tmp_path / "out", "--pipeline", pipe, timeout=FAST_TIMEOUT_S), "bad.toml", key)


VALVE_FITS = {
    "valve fit with a NaN coefficient": lambda d: h.write_valve_fit(d / "fit.json", h.valve_fit(nan_coefficient="b1")),
    "valve fit giving Y1 = -0.5 s": lambda d: h.write_valve_fit(d / "fit.json", h.valve_fit(y1_ms=-500.0)),
    "directory as valve_fit": lambda d: (d / "fit.json").mkdir() or d / "fit.json",
    "FIFO as valve_fit": lambda d: h.fifo(d / "fit.json"),
}


@pytest.mark.parametrize("case", VALVE_FITS)
def test_bad_valve_fit_is_refused_naming_it(case, base, tmp_path):
    fit = VALVE_FITS[case](tmp_path)
    pipe = h.pipeline_with_valve_fit(tmp_path / "fit.toml", fit)
    refused(run(base, tmp_path / "out", "--pipeline", pipe, timeout=FAST_TIMEOUT_S), "fit.json")


def test_non_utf8_pipeline_is_refused(base, tmp_path):
    pipe = h.non_utf8_pipeline(tmp_path / "latin1.toml")
    refused(run(base, tmp_path / "out", "--pipeline", pipe, timeout=FAST_TIMEOUT_S), "latin1.toml")


def test_valid_valve_fit_is_used(base, replays, tmp_path):
    """Control case for the refusals above: a genuine fit runs (its Y1/Y2 replace the
    [actuate] valve timing, so metrics may differ from the base replay)."""
    fit = h.write_valve_fit(tmp_path / "fit.json", h.valve_fit())
    pipe = h.pipeline_with_valve_fit(tmp_path / "fit.toml", fit)
    replayed(run(base, tmp_path / "out", "--pipeline", pipe))


# --------------------------------------------------------------------------------------
# which pipeline ran


def test_missing_explicit_pipeline_is_refused(base, tmp_path):
    missing = tmp_path / "my_rig" / "zhou2021.toml"
    refused(run(base, tmp_path / "out", "--pipeline", missing, timeout=FAST_TIMEOUT_S), "my_rig/zhou2021.toml")


def test_current_folder_does_not_shadow_the_shipped_pipeline(base, replays, tmp_path):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    h.pipeline_with(cwd / "zhou2021.toml", "schedule", "margin_m", "0.05")
    res = run(base, Path("out"), cwd=cwd)
    m = replayed(res)
    assert_same_metrics(m, replays(base).metrics, "a replay with the shipped pipeline")
    manifest = json.loads((cwd / "out" / "manifest.json").read_text())
    assert Path(manifest["pipeline"]["path"]).resolve() == (h.PIPELINES / "zhou2021.toml").resolve()


@pytest.mark.parametrize("name", ["absolute", "relative with ..", "sub folder"])
def test_log_metadata_cannot_name_an_arbitrary_pipeline_path(name, base, tmp_path):
    evil = h.pipeline_with(tmp_path / "evil.toml", "schedule", "margin_m", "0.05")
    target = {"absolute": str(evil), "relative with ..": "../pipelines/zhou2021.toml",
              "sub folder": "sub/zhou2021.toml"}[name]
    made = h.metadata_pipeline(base, tmp_path / "hostile.mcap", target)
    refused(run(made.path, tmp_path / "out", timeout=FAST_TIMEOUT_S), target)


# --------------------------------------------------------------------------------------
# damaged logs


@pytest.fixture(scope="module")
def gt_lost(work) -> h.Made:
    return h.gt_topic_lost(h.E1, work / "gt_lost.mcap")


@pytest.fixture(scope="module")
def cut_log(work) -> h.Made:
    return h.cut(h.E1, work / "cut.mcap")


@pytest.mark.parametrize("case", ["whole GT topic lost in a damaged chunk", "file cut in the middle",
                                  "summary missing and chunk 0 damaged"])
def test_damaged_log_stops_by_default_and_says_how_to_go_on(case, gt_lost, cut_log, tmp_path):
    made = {"whole GT topic lost in a damaged chunk": gt_lost, "file cut in the middle": cut_log}.get(case)
    if made is None:
        made = h.remove_summary(h.E1, tmp_path / "nosummary.mcap", damage_first_chunk=True)
    refused(run(made.path, tmp_path / "out", timeout=FAST_TIMEOUT_S), made.path.name, "--salvage")
    assert not (tmp_path / "out" / "metrics.json").exists()


@pytest.mark.parametrize("case", ["whole GT topic lost in a damaged chunk", "file cut in the middle"])
def test_salvage_evaluates_what_survived_and_records_the_damage(case, gt_lost, cut_log, replays, tmp_path):
    made = gt_lost if case.startswith("whole") else cut_log
    m = replayed(run(made.path, tmp_path / "out", "--salvage"))
    damage = m["data_quality"]["damage"]
    assert damage["damaged"] is True and damage["bytes_lost"] > 0
    if made is gt_lost:       # the summary survives, so the loss per topic is known exactly
        assert damage["messages_lost"] == made.dropped
        assert damage["messages_lost_total"] == sum(made.dropped.values())
    assert_same_metrics(m, replays(made.reference).metrics, f"a replay of the part that survived ({made.note})")


def test_log_without_summary_and_footer_reads_completely(replays, tmp_path):
    made = h.remove_summary(h.E1, tmp_path / "nosummary.mcap")
    res = run(made.path, tmp_path / "out")
    m = replayed(res)
    assert "lost" not in res.stderr, res.stderr
    assert_same_metrics(m, replays(h.E1).metrics, "a replay of the intact log")


# --------------------------------------------------------------------------------------
# corrupted stage cache: discarded with a warning, recomputed, same results


def _flip_bit(p: Path) -> None:
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x10
    p.write_bytes(bytes(data))


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _cache_warnings(res: Result) -> list[str]:
    """stderr lines about the cache (not the "fieldeval run: ..." lines saying what was written)."""
    return [ln for ln in _lines(res.stderr) if "cache" in ln.lower() and not ln.startswith("fieldeval run: ")]


CACHE_DAMAGE = {
    "bit flip in a cached Parquet": ("read", "pressure.parquet", _flip_bit),
    "truncated cached Parquet": ("read", "pressure.parquet", _truncate),
    "empty _index.json": ("read", "_index.json", lambda p: p.write_text("")),
}


@pytest.mark.parametrize("case", CACHE_DAMAGE)
def test_damaged_cache_entry_is_recomputed(case, replays, tmp_path):
    clean = replays(h.E1)
    out = tmp_path / "out"
    shutil.copytree(clean.out, out)
    stage, name, damage = CACHE_DAMAGE[case]
    entries = list((out / ".fieldeval-cache" / stage).glob(f"*/{name}"))
    assert len(entries) == 1, f"expected one cache entry with {stage}/*/{name}: {entries}"
    damage(entries[0])
    res = run(h.E1, out)
    m = replayed(res)
    assert _cache_warnings(res), "no warning about the damaged cache entry:\n" + res.describe()
    assert {k: v for k, v in m.items() if k != "performance"} == \
        {k: v for k, v in clean.metrics.items() if k != "performance"}
    for table in ("read.pressure.parquet", "volume.flow.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(out / "tables" / table),
                                      pd.read_parquet(clean.out / "tables" / table), obj=table)
    second = run(h.E1, out)          # and the repaired cache serves the next run, silently
    assert comparable(replayed(second)) == comparable(m)
    assert not _cache_warnings(second), second.describe()


# --------------------------------------------------------------------------------------
# output folder


def _files(out: Path) -> set[str]:
    """A run's files in OUT, less what carries over between runs: the stage cache, and the
    registry (``runs.duckdb``, and the ``runs.duckdb.wal`` journal a run killed while writing
    its row leaves, which DuckDB replays when the registry is next opened)."""
    return {str(p.relative_to(out)) for p in out.rglob("*")
            if p.is_file() and ".fieldeval-cache" not in p.relative_to(out).parts and not p.name.startswith("runs.duckdb")}


def test_reused_out_holds_only_the_new_run(replays, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(replays(h.E1).out, out)
    made = h.without_ground_truth(h.E1, tmp_path / "nogt.mcap")
    time.sleep(1.1)                      # mtimes below tell old files from new ones
    started = time.time() - 1.0
    m = replayed(run(made.path, out))
    assert m["log"]["file"] == "nogt.mcap"
    stale = sorted(f for f in _files(out) if (out / f).stat().st_mtime < started)
    assert not stale, f"files of the earlier run left in the reused --out: {stale}"
    for name in ("tables/read.gt_plants.parquet", "tables/evaluate.plant_deviations.parquet"):
        assert not (out / name).exists(), name


def test_killed_run_leaves_old_or_new_results_and_a_later_run_works(base, replays, tmp_path):
    out = tmp_path / "out"
    old_log = h.without_ground_truth(base, tmp_path / "old.mcap").path
    old = replayed(run(old_log, out))
    old_files = _files(out)
    clean = replays(base)
    new_files = _files(clean.out)
    for frac in (0.35, 0.8, 0.95):
        p = subprocess.Popen(_command("run", base, "--out", out, "--quiet"), cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        time.sleep(frac * clean.seconds)
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        files = _files(out)
        m = json.loads((out / "metrics.json").read_text())
        if m["log"]["file"] == old_log.name:
            assert files == old_files and m == old, f"killed at {frac:.0%}: old results changed: {files ^ old_files}"
        else:
            assert files == new_files, f"killed at {frac:.0%}: a mix of runs in --out: {files ^ new_files}"
            assert_same_metrics(m, clean.metrics, "the complete new run")
    m = replayed(run(base, out))
    assert_same_metrics(m, clean.metrics, "a clean replay")
    assert _files(out) == new_files
    leftovers = sorted(p.name for p in tmp_path.iterdir() if p.name not in ("out", "old.mcap") and "lock" not in p.name)
    assert not leftovers, f"staging left behind by killed runs: {leftovers}"


def test_two_concurrent_runs_into_one_out(base, replays, tmp_path):
    out = tmp_path / "out"
    procs = [subprocess.Popen(_command("run", base, "--out", out, "--quiet"), cwd=ROOT, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for _ in range(2)]
    results = []
    for p in procs:
        try:
            so, se = p.communicate(timeout=2 * TIMEOUT_S)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            pytest.fail("hang: two concurrent runs into one --out")
        results.append(Result(p.returncode, so, se, out))
    for r in results:
        assert "Traceback" not in r.stderr, r.describe()
        if r.rc != 0:
            refused(r, str(out))
    assert any(r.rc == 0 for r in results), [r.describe() for r in results]
    assert_same_metrics(json.loads((out / "metrics.json").read_text()), replays(base).metrics, "a clean replay")
    leftovers = sorted(p.name for p in tmp_path.iterdir() if p.name != "out" and "lock" not in p.name)
    assert not leftovers, leftovers


def test_out_is_an_existing_file(base, tmp_path):
    f = tmp_path / "results.txt"
    f.write_text("not a folder\n")
    refused(run(base, f), "results.txt")
    assert f.read_text() == "not a folder\n"


def test_out_below_a_file(base, tmp_path):
    f = tmp_path / "results.txt"
    f.write_text("not a folder\n")
    refused(run(base, f / "sub"), "results.txt")


def _without_dac() -> list[str]:
    """A command prefix under which file permissions hold even for root: setpriv drops
    CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH from the bounding set (skip if that cannot be done)."""
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    probe = [setpriv, "--bounding-set=-dac_override,-dac_read_search", "true"] if setpriv else None
    if not probe or subprocess.run(probe, capture_output=True).returncode != 0:
        pytest.skip("running as root without setpriv: permissions cannot be made to fail")
    return probe[:2]


def test_out_not_writable(base, tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o555)
    prefix = _without_dac()
    res = fieldeval(*prefix, "run", base, "--out", locked / "out", "--quiet", wrap=bool(prefix))
    refused(res, "locked")


def test_full_disk(base, tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(mnt)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here to make a full disk (needs root and CAP_SYS_ADMIN)")
    try:
        res = run(base, mnt / "out")
        line = refused(res, "out")
        assert "space" in line.lower(), line
        left = sorted(str(p.relative_to(mnt)) for p in mnt.rglob("*") if "tmp" in p.name or "stag" in p.name)
        assert not left, f"half-written files left on the full disk: {left}"
        assert not (mnt / "out" / "metrics.json").exists()
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


# --------------------------------------------------------------------------------------
# OS-level inputs


def test_fifo_as_log(tmp_path):
    f = h.fifo(tmp_path / "pipe.mcap")
    refused(run(f, tmp_path / "out", timeout=FAST_TIMEOUT_S), "pipe.mcap")


def test_fifo_given_to_inspect(tmp_path):
    f = h.fifo(tmp_path / "pipe.mcap")
    refused(fieldeval("inspect", f, timeout=FAST_TIMEOUT_S), "pipe.mcap")


def test_unreadable_log(tmp_path):
    log = Path(shutil.copy(h.E1, tmp_path / "secret.mcap"))
    log.chmod(0o000)
    prefix = _without_dac()
    res = fieldeval(*prefix, "run", log, "--out", tmp_path / "out", "--quiet", wrap=bool(prefix),
                    timeout=FAST_TIMEOUT_S)
    refused(res, "secret.mcap")
