"""An existing dask.distributed cluster (a real ``dask scheduler`` and ``dask worker``
started here, no dashboard): results equal to in-process (numbers within tests/numeric.py's
tolerances: the worker is another process), failures per log."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from numeric import assert_runs_agree

from fieldeval.executors import run_logs
from fieldeval.run import RunFailure, RunOutcome
from fieldeval.runs.sweep import run_sweep

REPO = Path(__file__).resolve().parent.parent
SAMPLES = REPO / "sample_logs"
DASK = Path(sys.executable).with_name("dask")
LOGS = ["zhou2021_E1.mcap", "zhou2021_E2.mcap"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM to the process group this test started (the worker's nanny and its worker), then SIGKILL."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=15)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """The address of a scheduler with one single-threaded worker, stopped afterwards."""
    from dask.distributed import Client

    if not DASK.exists():
        pytest.fail(f"{DASK} not found: dask.distributed is a declared dependency")
    tmp = tmp_path_factory.mktemp("cluster")
    address = f"tcp://127.0.0.1:{_free_port()}"
    procs = []
    port = address.rsplit(":", 1)[1]
    commands = {"scheduler": [str(DASK), "scheduler", "--host", "127.0.0.1", "--port", port, "--no-dashboard",
                              "--no-jupyter"],
                "worker": [str(DASK), "worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
                           "--local-directory", str(tmp / "worker")]}
    try:
        for name, cmd in commands.items():
            with open(tmp / f"{name}.log", "w") as log:  # the child keeps its own descriptor
                procs.append(subprocess.Popen(cmd, cwd=tmp, start_new_session=True, stdout=log,
                                              stderr=subprocess.STDOUT))
        deadline = time.monotonic() + 90
        while True:
            try:
                with Client(address, timeout="5s") as client:
                    client.wait_for_workers(1, timeout=60)
                break
            except (OSError, TimeoutError):
                if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                    pytest.fail("the dask cluster did not start: " + (tmp / "scheduler.log").read_text()[-2000:]
                                + (tmp / "worker.log").read_text()[-2000:])
                time.sleep(0.5)
        yield address
    finally:
        for p in reversed(procs):
            _stop(p)


@pytest.fixture(scope="module")
def in_process(tmp_path_factory):
    cache = tmp_path_factory.getbasetemp() / "shared-stage-cache"
    return run_logs([SAMPLES / n for n in LOGS], tmp_path_factory.mktemp("serial"), cache_dir=cache)


def test_existing_cluster_equals_in_process(cluster, in_process, tmp_path):
    logs = [SAMPLES / LOGS[0], tmp_path / "missing.mcap", SAMPLES / LOGS[1]]
    seen = []
    results = run_logs(logs, tmp_path / "cluster", scheduler=cluster, on_done=lambda log, res: seen.append(log.name))
    assert sorted(seen) == sorted(p.name for p in logs)
    assert isinstance(results[1], RunFailure) and "missing.mcap" in results[1].error
    assert len(results[1].error.splitlines()) == 1
    for ref, got in zip(in_process, [results[0], results[2]]):
        assert isinstance(got, RunOutcome), getattr(got, "error", None)
        assert not any(got.metrics["performance"]["stages_from_cache"].values())  # computed on the worker
        assert_runs_agree(ref.out_dir, got.out_dir)


def test_sweep_on_existing_cluster(cluster, tmp_path, tmp_path_factory):
    cache = tmp_path_factory.getbasetemp() / "shared-stage-cache"
    rows = run_sweep(SAMPLES / LOGS[0], ["evaluate.detection_iou=0.5,0.4"], tmp_path / "s", scheduler=cluster,
                     cache_dir=cache if cache.is_dir() else None, plots=False)
    assert [r["error"] for r in rows] == [None, None]
    m = [json.loads((tmp_path / "s" / r["run_dir"] / "metrics.json").read_text()) for r in rows]
    assert [x["detection"]["iou_threshold"] for x in m] == [0.5, 0.4]
    assert m[1]["performance"]["stages_from_cache"]["detect"] is True


def test_unreachable_scheduler_is_one_line(tmp_path, monkeypatch):
    from fieldeval import executors
    from fieldeval.errors import FieldevalError

    monkeypatch.setattr(executors, "CONNECT_TIMEOUT", "2s")
    with pytest.raises(FieldevalError, match="cannot connect to a Dask scheduler"):
        run_logs([SAMPLES / LOGS[0], SAMPLES / LOGS[1]], tmp_path, scheduler=f"tcp://127.0.0.1:{_free_port()}")
