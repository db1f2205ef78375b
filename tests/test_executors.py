"""Several logs: the Dask executor gives exactly what the in-process one gives."""

from __future__ import annotations

import json
from pathlib import Path

from fieldeval.run import run_logs

SAMPLES = Path(__file__).resolve().parent.parent / "sample_logs"


def test_dask_equals_in_process_and_isolates_failures(tmp_path):
    logs = [SAMPLES / "zhou2021_E2.mcap", tmp_path / "missing.mcap", SAMPLES / "zhou2021_E3.mcap"]
    seen = []
    serial = run_logs(logs, tmp_path / "serial")
    parallel = run_logs(logs, tmp_path / "dask", jobs=2, on_done=lambda log, res: seen.append(log.name))
    assert sorted(seen) == sorted(p.name for p in logs)
    assert "missing.mcap" in serial[1]["error"] and "missing.mcap" in parallel[1]["error"]
    for s, p in zip(serial, parallel):
        if "metrics" in s:
            a, b = dict(s["metrics"]), dict(p["metrics"])
            a.pop("performance"), b.pop("performance")
            assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    for name in ("zhou2021_E2", "zhou2021_E3"):
        for f in sorted((tmp_path / "serial" / name / "tables").glob("*.parquet")):
            assert f.read_bytes() == (tmp_path / "dask" / name / "tables" / f.name).read_bytes(), f.name
