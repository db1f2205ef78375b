"""Transactional output folders (fieldeval/outputs.py): a run replaces OUT as a whole, killed
runs leave the old or the new complete results, concurrent runs wait, OS errors are one line.

Crash claims are checked with real ``fieldeval`` processes that SIGKILL themselves at a point
chosen by the test (a child Python process that wraps one internal function)."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from fieldeval import io as fieldeval_io
from fieldeval.errors import FieldevalError
from fieldeval.outputs import output_lock
from fieldeval.run import run_log

ROOT = Path(__file__).resolve().parent.parent
E1 = ROOT / "sample_logs" / "zhou2021_E1.mcap"
CACHE = ".fieldeval-cache"
CACHES = (CACHE, "mycache")   # stage caches inside OUT, left out of result comparisons


def fieldeval(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fieldeval.cli", *args], capture_output=True, text=True,
                          cwd=ROOT, **kw)


def one_line_error(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 1, proc.stderr
    return errors[0]


def raw_files(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` except the stage cache, by relative path."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.relative_to(folder).parts[0] not in CACHES}


def results(folder: Path) -> dict:
    """What a run's results say: table bytes, metrics without ``performance``, manifest
    without the command line; and the exact set of files (less the run registry that
    ``fieldeval run`` keeps in OUT: its rows carry the time a run started)."""
    files = raw_files(folder)
    files.pop("runs.duckdb", None)
    metrics = json.loads(files.pop("metrics.json"))
    metrics.pop("performance")
    manifest = json.loads(files.pop("manifest.json"))
    manifest.pop("command")
    return {"files": sorted(files), "tables": files, "metrics": metrics, "manifest": manifest}


def leftovers(parent: Path) -> list[str]:
    """Names in OUT's parent that a finished run must not leave (staging, old results, .tmp)."""
    return sorted(p.name for p in parent.rglob("*") if ".fieldeval-new-" in p.name
                  or ".fieldeval-old-" in p.name or p.name.endswith(".tmp") or ".tmp-" in p.name)


def without_ground_truth(src: Path, dst: Path) -> Path:
    """A copy of an MCAP log without its /ground_truth/* topics (schemas, channels, metadata kept)."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start(reader.get_header().profile, reader.get_header().library)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages():
            if channel.topic.startswith("/ground_truth/"):
                continue
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                          schemas[schema.id], channel.metadata)
            w.add_message(channels[channel.id], message.log_time, message.data, message.publish_time, message.sequence)
        for md in reader.iter_metadata():
            w.add_metadata(md.name, md.metadata)
        w.finish()
    return dst


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``ref``: E1 with its own pipeline. ``old``: E1 with fewer bootstrap samples (other
    metrics), holding a cache with the entries of both pipelines, so later runs are warm."""
    d = tmp_path_factory.mktemp("outputs")
    run_log(E1, d / "ref")
    variant = d / "variant.toml"
    text = (ROOT / "pipelines" / "zhou2021.toml").read_text()
    assert "bootstrap_samples = 2000" in text
    variant.write_text(text.replace("bootstrap_samples = 2000", "bootstrap_samples = 500"))
    run_log(E1, d / "old", pipeline=str(variant), cache_dir=d / "ref" / CACHE)
    shutil.copytree(d / "ref" / CACHE, d / "old" / CACHE)
    assert results(d / "old") != results(d / "ref")
    return d


def fresh_out(runs: Path, tmp_path: Path) -> tuple[Path, dict[str, bytes]]:
    out = tmp_path / "parent" / "out"
    shutil.copytree(runs / "old", out)
    return out, raw_files(out)


def test_rerun_replaces_everything_but_keeps_the_cache(runs, tmp_path):
    """A log without ground truth into a folder that held a full run: afterwards OUT holds
    exactly what the second run wrote (no gt or evaluate tables of the first) and its cache."""
    out, _ = fresh_out(runs, tmp_path)
    (out / "tables" / "stale.extra.parquet").write_bytes(b"not from this run")
    (out / "notes.txt").write_text("left by hand")
    nogt = without_ground_truth(E1, tmp_path / "e1_nogt.mcap")
    run_log(nogt, out)
    run_log(nogt, tmp_path / "alone")
    assert results(out) == results(tmp_path / "alone")
    assert not any("gt_" in f for f in results(out)["files"])
    assert "tables/evaluate.plant_deviations.parquet" in results(runs / "ref")["files"]
    assert "tables/evaluate.plant_deviations.parquet" not in results(out)["files"]
    assert (out / CACHE / "read").is_dir()
    m = run_log(E1, out).metrics   # the kept cache still serves the first log
    assert all(m["performance"]["stages_from_cache"].values())
    assert results(out) == results(runs / "ref")
    assert leftovers(out.parent) == []


def test_cache_given_inside_out_survives(runs, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(runs / "ref" / CACHE, out / "mycache")
    run_log(E1, out, cache_dir=out / "mycache")
    m = run_log(E1, out, cache_dir=out / "mycache").metrics
    assert all(m["performance"]["stages_from_cache"].values())
    assert results(out) == results(runs / "ref")
    assert sorted(os.listdir(out)) == ["manifest.json", "metrics.json", "mycache", "tables"]


def test_files_honour_the_umask(runs, tmp_path):
    old = os.umask(0o027)
    try:
        run_log(E1, tmp_path / "out", cache_dir=runs / "ref" / CACHE)
    finally:
        os.umask(old)
    out = tmp_path / "out"
    for p in [out / "metrics.json", out / "manifest.json", *(out / "tables").iterdir()]:
        assert (p.stat().st_mode & 0o777) == 0o640, p
    assert (out.stat().st_mode & 0o777) == 0o750
    assert ((out / "tables").stat().st_mode & 0o777) == 0o750
    proc = fieldeval("run", str(E1), "--out", str(tmp_path / "cli"), "--cache", str(runs / "ref" / CACHE), "-q",
                     preexec_fn=lambda: os.umask(0o022))
    assert proc.returncode == 0, proc.stderr
    for p in [tmp_path / "cli" / "metrics.json", tmp_path / "cli" / "manifest.json"]:
        assert (p.stat().st_mode & 0o777) == 0o644, p


# ---- OS-level problems with --out: one line, exit 2, nothing left behind ---------------------

def test_out_is_an_existing_file(tmp_path):
    (tmp_path / "f").write_text("x")
    line = one_line_error(fieldeval("run", str(E1), "--out", str(tmp_path / "f")))
    assert "is an existing file" in line and str(tmp_path / "f") in line
    assert (tmp_path / "f").read_text() == "x"


def test_out_below_a_file(tmp_path):
    (tmp_path / "f").write_text("x")
    line = one_line_error(fieldeval("run", str(E1), "--out", str(tmp_path / "f" / "sub" / "out")))
    assert "lies below" in line and "which is a file" in line


def test_out_holding_something_else_is_not_replaced(tmp_path):
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "thesis.tex").write_text("precious")
    line = one_line_error(fieldeval("run", str(E1), "--out", str(tmp_path / "home")))
    assert "holds no fieldeval results" in line and "thesis.tex" in line
    assert sorted(os.listdir(tmp_path / "home")) == ["thesis.tex"]


def test_out_not_writable():
    """/sys refuses new entries even to root (EPERM); a chmod'ed folder would not stop root."""
    if os.access("/sys", os.W_OK) and os.geteuid() != 0:
        pytest.skip("cannot find a location this user may not write")
    try:
        os.mkdir("/sys/fieldeval-probe")
    except OSError:
        pass
    else:
        os.rmdir("/sys/fieldeval-probe")
        pytest.skip("/sys accepts new folders here")
    line = one_line_error(fieldeval("run", str(E1), "--out", "/sys/fieldeval-out"))
    assert "cannot write in /sys" in line


def _unshare_run(script: str) -> subprocess.CompletedProcess:
    return subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, cwd=ROOT)


def _can_mount(tmp_path: Path) -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = tmp_path / "mnt-probe"
    probe.mkdir()
    return _unshare_run(f"mount -t tmpfs -o size=64k tmpfs {probe}").returncode == 0


def test_out_on_a_read_only_mount(runs, tmp_path):
    if not _can_mount(tmp_path):
        pytest.skip("no private mount namespace here (unshare -m / mount not permitted)")
    ro = tmp_path / "ro"
    ro.mkdir()
    cmd = (f"mount -t tmpfs -o ro tmpfs {ro} && {sys.executable} -m fieldeval.cli run {E1} --out {ro}/out "
           f"--cache {runs / 'ref' / CACHE} -q")
    line = one_line_error(_unshare_run(cmd))
    assert "Read-only file system" in line and f"{ro}/out" in line


def test_full_disk_real_tmpfs(runs, tmp_path):
    """A real ENOSPC: OUT on a 1.5 MB tmpfs holding the old results and a file filling the
    rest. The cache cannot grow (one warning), the results cannot be staged (one error
    line); the old results are byte-identical afterwards and nothing else is left."""
    if not _can_mount(tmp_path):
        pytest.skip("no private mount namespace here (unshare -m / mount not permitted)")
    mnt = tmp_path / "small"
    mnt.mkdir()
    snapshot = tmp_path / "snapshot.json"
    check = (f"import json,sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import test_outputs as t; "
             f"from pathlib import Path; p = Path({str(mnt)!r}); "
             f"print(json.dumps({{'files': {{k: v.hex() for k, v in t.raw_files(p / 'out').items()}}, "
             f"'left': t.leftovers(p), 'names': sorted(x.name for x in p.iterdir())}}))")
    old = runs / "old"
    cmd = (f"mount -t tmpfs -o size=1500k tmpfs {mnt} && mkdir {mnt}/out "
           f"&& cp -r {old}/tables {old}/metrics.json {old}/manifest.json {mnt}/out/ "
           f"&& (dd if=/dev/zero of={mnt}/filler bs=4k 2>/dev/null; true) "
           f"&& {sys.executable} -c \"$CHECK\" > {tmp_path}/before.json "
           f"&& {sys.executable} -m fieldeval.cli run {E1} --out {mnt}/out -q; rc=$?; "
           f"{sys.executable} -c \"$CHECK\" > {snapshot}; exit $rc")
    proc = subprocess.run(["unshare", "-m", "sh", "-c", cmd], capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, "CHECK": check})
    line = one_line_error(proc)
    assert "No space left on device" in line
    assert "cache folder" in proc.stderr and "running without the cache" in proc.stderr
    before = json.loads((tmp_path / "before.json").read_text())
    after = json.loads(snapshot.read_text())
    assert after["files"] == before["files"] and len(after["files"]) == len(raw_files(runs / "old"))
    assert after["left"] == []
    assert set(after["names"]) <= {"out", "filler", ".out.fieldeval-lock"}


def test_full_disk_monkeypatched(runs, tmp_path, monkeypatch, capfd):
    """ENOSPC from the one low-level writer (fieldeval.io._write_all), for any filesystem."""
    out, before = fresh_out(runs, tmp_path)
    shutil.rmtree(out / CACHE)

    def full(fd, data):   # empty files still fit (as on a real full disk); data does not
        if data:
            os.write(fd, bytes(data[: len(data) // 2]))   # half written, then the disk is full
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(fieldeval_io, "_write_all", full)
    with pytest.raises(FieldevalError, match="No space left on device") as exc:
        run_log(E1, out)
    assert "\n" not in str(exc.value) and str(out) in str(exc.value)
    assert raw_files(out) == before
    assert leftovers(out.parent) == []
    assert [p for p in (out / CACHE).rglob("*") if p.is_file()] == []   # no half cache entry either
    err = capfd.readouterr().err
    assert err.count("cannot be used") == 1 and "running without the cache" in err
    monkeypatch.undo()
    run_log(E1, out)
    assert results(out) == results(runs / "ref")


# ---- concurrency ---------------------------------------------------------------------------

def test_two_runs_into_the_same_out(runs, tmp_path):
    out = tmp_path / "out"
    procs = [subprocess.Popen([sys.executable, "-m", "fieldeval.cli", "run", str(E1), "--out", str(out), "-q"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        assert "Traceback" not in err
    assert results(out) == results(runs / "ref")
    assert leftovers(tmp_path) == []


def test_second_run_waits_for_the_lock(runs, tmp_path):
    out, before = fresh_out(runs, tmp_path)
    with output_lock(out):
        p = subprocess.Popen([sys.executable, "-m", "fieldeval.cli", "run", str(E1), "--out", str(out), "-q"],
                             cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        seen = ""
        deadline = time.monotonic() + 120
        while "waiting for another fieldeval run" not in seen and time.monotonic() < deadline:
            line = p.stderr.readline()
            if not line:
                break
            seen += line
        assert f"fieldeval: waiting for another fieldeval run writing {out}" in seen, seen
        time.sleep(0.5)
        assert p.poll() is None and raw_files(out) == before   # still waiting, OUT untouched
    p.communicate(timeout=120)
    assert p.returncode == 0
    assert results(out) == results(runs / "ref")


# ---- SIGKILL at chosen points --------------------------------------------------------------

CHILD = r"""
import os, signal, sys
point, log, out = sys.argv[1:4]
import fieldeval.outputs as outputs
import fieldeval.pipeline as pipeline
import fieldeval.run as run

def die(*_a, **_k):
    os.kill(os.getpid(), signal.SIGKILL)

def on_call(module, name, n):
    real, count = getattr(module, name), [0]
    def wrapped(*a, **k):
        count[0] += 1
        if count[0] == n:
            die()
        return real(*a, **k)
    setattr(module, name, wrapped)

if point == "tables":                    # 4th of 25 tables staged
    on_call(run, "atomic_write_bytes", 4)
elif point == "metrics":                 # everything staged but metrics.json
    on_call(run, "write_json", 2)
elif point == "before_exchange":         # cache already moved into the staging folder
    outputs._exchange = die
elif point == "after_exchange":          # swapped, old results not yet deleted
    outputs._remove_tree = die
elif point == "fallback_between_renames":  # no RENAME_EXCHANGE: OUT -> old done, staging -> OUT not
    outputs._exchange = lambda a, b: False
    real_rename = os.rename
    def rename(src, dst):
        real_rename(src, dst)
        if ".fieldeval-old-" in os.fspath(dst):
            die()
    os.rename = rename
elif point == "cache_save":              # 3rd file of a cache entry being written
    on_call(pipeline, "write_new_file", 3)
run.run_log(log, out)
"""


@pytest.mark.parametrize("point,left", [("tables", "old"), ("metrics", "old"), ("before_exchange", "old"),
                                        ("after_exchange", "new"), ("fallback_between_renames", "absent"),
                                        ("cache_save", "old")])
def test_sigkill_leaves_old_or_new_results_and_a_later_run_works(runs, tmp_path, point, left):
    out, before = fresh_out(runs, tmp_path)
    if point == "cache_save":   # make evaluate cold, so that its entry is being written
        shutil.rmtree(out / CACHE / "evaluate")
    proc = subprocess.run([sys.executable, "-c", CHILD, point, str(E1), str(out)], cwd=ROOT,
                          capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    if left == "old":
        assert raw_files(out) == before
    elif left == "new":
        assert results(out) == results(runs / "ref")
    else:   # the documented window of the fallback swap: OUT absent, old results beside it
        assert not out.exists()
        olds = [p for p in out.parent.iterdir() if ".out.fieldeval-old-" in p.name]
        assert len(olds) == 1 and raw_files(olds[0]) == before
    m = run_log(E1, out).metrics
    assert results(out) == results(runs / "ref")
    assert leftovers(out.parent) == []
    assert sorted(os.listdir(out.parent)) == ["out"]   # no lock file outlives the run
    if point != "cache_save":   # the cache came through every kill (moved back where needed)
        assert all(m["performance"]["stages_from_cache"].values()), m["performance"]["stages_from_cache"]
    assert all(run_log(E1, out).metrics["performance"]["stages_from_cache"].values())
