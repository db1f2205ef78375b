"""Several logs: worker processes give what the in-process executor gives (numbers within
tests/numeric.py's tolerances: another process may pick other oneDNN kernels)."""

from __future__ import annotations

from pathlib import Path

from numeric import assert_runs_agree

from fieldeval.executors import Task, output_dirs, run_logs, run_tasks
from fieldeval.run import RunFailure, RunOutcome

SAMPLES = Path(__file__).resolve().parent.parent / "sample_logs"


def test_dask_equals_in_process_and_isolates_failures(tmp_path, tmp_path_factory):
    logs = [SAMPLES / "zhou2021_E2.mcap", tmp_path / "missing.mcap", SAMPLES / "zhou2021_E1.mcap"]
    seen = []
    cache = tmp_path_factory.getbasetemp() / "shared-stage-cache"  # warm when other test files ran first
    serial = run_logs(logs, tmp_path / "serial", cache_dir=cache)
    parallel = run_logs(logs, tmp_path / "dask", jobs=2, on_done=lambda log, res: seen.append(log.name))
    assert sorted(seen) == sorted(p.name for p in logs)
    assert isinstance(serial[1], RunFailure) and isinstance(parallel[1], RunFailure)
    assert "missing.mcap" in serial[1].error and serial[1].error == parallel[1].error
    for s, p in zip(serial, parallel):
        if isinstance(s, RunOutcome):
            assert not any(p.metrics["performance"]["stages_from_cache"].values())  # computed on the workers
            assert_runs_agree(s.out_dir, p.out_dir)


def test_run_tasks_keeps_task_order(tmp_path):
    missing = [Task(str(tmp_path / f"m{i}.mcap"), str(tmp_path / f"o{i}")) for i in range(3)]
    order = []
    results = run_tasks(missing, on_done=lambda i, r: order.append(i))
    assert order == [0, 1, 2] and [r.log_path.name for r in results] == ["m0.mcap", "m1.mcap", "m2.mcap"]
    assert output_dirs([Path("a/x.mcap")], tmp_path) == [tmp_path]
