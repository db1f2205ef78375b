"""The stage cache verifies every entry on load (sha256 recorded at write time): a damaged
entry is recomputed with one warning line, an unusable cache folder never stops a run, and
concurrent writers of one entry do not collide."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from fieldeval.pipeline import _encode, _load, _save
from fieldeval.run import run_log

ROOT = Path(__file__).resolve().parent.parent
E1 = ROOT / "sample_logs" / "zhou2021_E1.mcap"
CACHE = ".fieldeval-cache"


def tables(run_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((run_dir / "tables").glob("*.parquet"))}


def deterministic(run_dir: Path) -> dict:
    m = json.loads((run_dir / "metrics.json").read_text())
    m.pop("performance")
    return m


@pytest.fixture(scope="module")
def ref(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("cache_ref")
    run_log(E1, d / "ref")
    return d / "ref"


def entry(cache: Path, stage: str) -> Path:
    (folder,) = [p for p in (cache / stage).iterdir() if p.is_dir()]
    return folder


def flip_bit(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x10
    path.write_bytes(bytes(data))


def rehash(folder: Path, name: str) -> None:
    """Make the index agree with a file again (so only the decoder can notice the damage)."""
    index = json.loads((folder / "_index.json").read_text())
    index["outputs"][name]["sha256"] = hashlib.sha256((folder / index["outputs"][name]["file"]).read_bytes()).hexdigest()
    (folder / "_index.json").write_text(json.dumps(index))


DAMAGE = {
    "flipped bit": (lambda f: flip_bit(f / "pressure.parquet", len((f / "pressure.parquet").read_bytes()) // 2),
                    "pressure.parquet does not match its recorded sha256"),
    "truncated parquet": (lambda f: (f / "pressure.parquet").write_bytes((f / "pressure.parquet").read_bytes()[:1000]),
                          "pressure.parquet does not match its recorded sha256 (1000 bytes"),
    "empty index": (lambda f: (f / "_index.json").write_bytes(b""), "_index.json is empty"),
    "garbled index": (lambda f: (f / "_index.json").write_bytes(b'{"schema": "fieldeval/cache-en\x00'),
                      "_index.json is not valid JSON"),
    "old-style index": (lambda f: (f / "_index.json").write_text('{"pressure": "parquet"}'),
                        "_index.json is not a fieldeval/cache-entry/1 index"),
    "missing file": (lambda f: (f / "travel.parquet").unlink(), "travel.parquet is missing"),
    "parquet that fails to load": (lambda f: ((f / "pump.parquet").write_bytes(b"PAR1 not really PAR1"),
                                              rehash(f, "pump")), "an output fails to load"),
    "file replaced by a folder": (lambda f: ((f / "valves.parquet").unlink(), (f / "valves.parquet").mkdir()),
                                  "valves.parquet cannot be read"),
}


@pytest.mark.parametrize("kind", list(DAMAGE))
def test_damaged_entry_is_recomputed_with_one_warning(ref, tmp_path, capfd, kind):
    damage, why = DAMAGE[kind]
    cache = tmp_path / "cache"
    shutil.copytree(ref / CACHE, cache)
    folder = entry(cache, "read")
    damage(folder)
    capfd.readouterr()
    m = run_log(E1, tmp_path / "out", cache_dir=cache).metrics
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("fieldeval:")]
    assert len(lines) == 1 and lines[0].startswith(f"fieldeval: cache entry read/{folder.name} is damaged ("), err
    assert why in lines[0] and lines[0].endswith("; recomputing")
    assert "Traceback" not in err
    cached = m["performance"]["stages_from_cache"]
    assert cached.pop("read") is False and all(cached.values())
    assert tables(tmp_path / "out") == tables(ref)
    assert deterministic(tmp_path / "out") == deterministic(ref)
    assert _load(folder, "read", folder.name) is not None   # replaced by a good entry
    assert all(run_log(E1, tmp_path / "out", cache_dir=cache).metrics["performance"]["stages_from_cache"].values())


def test_flipped_bit_then_changed_control_section(ref, tmp_path, capfd):
    """The user's report: a flipped bit in the cached pressure, then only [control] changed.
    Control must run on the true pressure: same numbers as a cold run with that pipeline."""
    pipe = tmp_path / "zhou_relief.toml"
    text = (ROOT / "pipelines" / "zhou2021.toml").read_text()
    assert "relief_crack_frac = 1.25" in text
    pipe.write_text(text.replace("relief_crack_frac = 1.25", "relief_crack_frac = 1.3"))
    cache = tmp_path / "cache"
    shutil.copytree(ref / CACHE, cache)
    f = entry(cache, "read") / "pressure.parquet"
    flip_bit(f, len(f.read_bytes()) // 3)
    m = run_log(E1, tmp_path / "warm", pipeline=str(pipe), cache_dir=cache).metrics
    assert m["performance"]["stages_from_cache"]["read"] is False
    assert m["performance"]["stages_from_cache"]["control"] is False
    assert "is damaged" in capfd.readouterr().err
    run_log(E1, tmp_path / "cold", pipeline=str(pipe))
    assert deterministic(tmp_path / "warm") == deterministic(tmp_path / "cold")
    assert tables(tmp_path / "warm") == tables(tmp_path / "cold")
    truth = pd.read_parquet(ref / "tables" / "read.pressure.parquet")
    assert pd.read_parquet(tmp_path / "warm" / "tables" / "read.pressure.parquet").equals(truth)


@pytest.mark.parametrize("where", ["cache is a file", "cache below a file", "stage folder is a file", "/sys"])
def test_unusable_cache_folder_warns_once_and_runs_without(ref, tmp_path, capfd, where):
    (tmp_path / "f").write_text("x")
    cache = {"cache is a file": tmp_path / "f", "cache below a file": tmp_path / "f" / "c",
             "stage folder is a file": tmp_path / "c", "/sys": Path("/sys/fieldeval-cache")}[where]
    if where == "stage folder is a file":
        cache.mkdir()
        (cache / "read").write_text("x")
    if where == "/sys" and os.access("/sys", os.W_OK) and os.geteuid() != 0:
        pytest.skip("/sys is writable for this user")
    capfd.readouterr()
    m = run_log(E1, tmp_path / "out", cache_dir=cache).metrics
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("fieldeval:")]
    assert len(lines) == 1 and "running without the cache" in lines[0] and str(cache) in lines[0], err
    assert not any(m["performance"]["stages_from_cache"].values())
    assert tables(tmp_path / "out") == tables(ref)
    assert deterministic(tmp_path / "out") == deterministic(ref)
    assert (tmp_path / "f").read_text() == "x"


def test_run_without_any_cache_gives_the_same_bytes(ref, tmp_path):
    """Without a cache, later stages still see the stored (decoded) values: identical results."""
    from fieldeval.config import load_pipeline
    from fieldeval.logs.reader import open_log
    from fieldeval.pipeline import (
        file_sha256,
        run_stages,  # the library entry point, cache_dir=None
    )
    from fieldeval.stages import STAGES

    with open_log(E1) as log:
        res = run_stages(STAGES, log=log, log_key=file_sha256(E1), cfg=load_pipeline(ROOT / "pipelines" / "zhou2021.toml"),
                         cache_dir=None)
    for stage, outs in res.outputs.items():
        for name, value in outs.items():
            if isinstance(value, pd.DataFrame):
                assert value.equals(pd.read_parquet(ref / "tables" / f"{stage}.{name}.parquet")), (stage, name)


# ---- concurrent writers of one entry -------------------------------------------------------

def _writer(folder: str, barrier, rounds: int) -> None:
    outputs = {"t": pd.DataFrame({"x_m": [float(i) for i in range(2000)]}), "meta": {"n": 2000}}
    enc = _encode(outputs)
    for r in range(rounds):
        barrier.wait()
        _save(enc, Path(folder) / f"k{r}", "s", f"k{r}")


def test_concurrent_writers_of_one_entry(tmp_path):
    ctx = multiprocessing.get_context("fork")
    barrier = ctx.Barrier(4)
    procs = [ctx.Process(target=_writer, args=(str(tmp_path / "s"), barrier, 20)) for _ in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0, 0, 0]
    names = sorted(os.listdir(tmp_path / "s"))
    assert names == sorted(f"k{r}" for r in range(20))   # no temporary folder left
    for r in range(20):
        got = _load(tmp_path / "s" / f"k{r}", "s", f"k{r}")
        assert got["meta"] == {"n": 2000} and len(got["t"]) == 2000


def test_existing_good_entry_is_kept_and_damaged_one_replaced(tmp_path):
    enc = _encode({"t": pd.DataFrame({"a": [1, 2, 3]})})
    folder = tmp_path / "s" / "k"
    _save(enc, folder, "s", "k")
    inode = folder.stat().st_ino
    _save(enc, folder, "s", "k")
    assert folder.stat().st_ino == inode       # verified, kept
    (folder / "t.parquet").write_bytes(b"junk")
    _save(enc, folder, "s", "k")
    assert folder.stat().st_ino != inode       # damaged, replaced
    assert _load(folder, "s", "k")["t"]["a"].tolist() == [1, 2, 3]
    assert sorted(os.listdir(tmp_path / "s")) == ["k"]


def test_temporary_folders_of_dead_writers_are_removed(tmp_path):
    import socket

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    stale = tmp_path / "s" / f"k.tmp-{socket.gethostname()}-{dead}-abcdef"
    stale.mkdir(parents=True)
    (stale / "half.parquet").write_bytes(b"PAR1")
    mine = tmp_path / "s" / f"k.tmp-{socket.gethostname()}-{os.getpid()}-123456"   # a live writer's
    mine.mkdir()
    _save(_encode({"m": {"a": 1}}), tmp_path / "s" / "k", "s", "k")
    assert sorted(os.listdir(tmp_path / "s")) == sorted(["k", mine.name])
