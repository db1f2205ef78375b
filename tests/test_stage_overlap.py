"""Stages side by side (``fieldeval run LOG -j N``, issue 22 item 3): ``run_stages`` with
``threads > 1`` runs every stage whose inputs are done at the same time, never one before
its inputs, with the outputs, cache entries and errors of a one-thread run; the pressure
evaluation (stage ``control``) needs only the read stage, so it runs beside detection, and
the volume through the hydraulics (stage ``volume``) is the part that waits for the schedule.

The graphs here are fake stages (named like the real ones where the real graph's shape is
what is tested) that record when they start and end; the last tests replay a sample log."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from fieldeval.config import load_pipeline
from fieldeval.errors import FieldevalError
from fieldeval.frames import workers
from fieldeval.hydraulics import replay
from fieldeval.io import json_bytes
from fieldeval.pipeline import _encode, run_stages
from fieldeval.run import run_log
from fieldeval.stages import STAGES
from fieldeval.stages.control import boom_params, events_table
from fieldeval.stages.graph import Stage, stage
from fieldeval.stages.volume import intervals_to_states
from fieldeval.units import NS

ROOT = Path(__file__).resolve().parent.parent
E1 = ROOT / "sample_logs" / "zhou2021_E1.mcap"
CFG = load_pipeline(ROOT / "pipelines" / "zhou2021.toml")
#: generous: a loaded 2-core machine may hold a thread back for a while
PATIENCE_S = 30.0


@stage(version=1)
def _template() -> dict:
    return {}


class Trace:
    """What the fake stages did: (start, end) per stage, in perf_counter seconds."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.spans: dict[str, list[float]] = {}

    def node(self, name: str, *inputs: str, body=None) -> Stage:
        """A stage ``name`` needing ``inputs``; it runs ``body()`` (if any) and returns a table
        of its name and the sum of its inputs' values, so the outputs show what it saw."""
        def func(**upstream) -> dict:
            with self.lock:
                self.spans[name] = [time.perf_counter(), float("nan")]
            try:
                if body is not None:
                    body()
            finally:
                with self.lock:
                    self.spans[name][1] = time.perf_counter()
            value = 1 + sum(int(u["t"]["value"].iloc[0]) for u in upstream.values())
            return {"t": pd.DataFrame({"stage": [name], "value": [value]}), "seen": {"inputs": sorted(upstream)}}
        return dataclasses.replace(_template, name=name, inputs=tuple(inputs), func=func)


def run(stages: list[Stage], threads: int, **kw):
    return run_stages(stages, log=None, log_key="k", cfg=CFG, cache_dir=kw.pop("cache_dir", None),
                      threads=threads, **kw)


def encoded(result) -> dict:
    return {name: _encode(out) for name, out in result.outputs.items()}


def test_ready_stages_run_at_the_same_time():
    """b and c need only a: each waits for the other at a barrier, which only two stages
    running at once can pass; one thread cannot."""
    def graph(barrier: threading.Barrier) -> list[Stage]:
        tr = Trace()
        meet = lambda: barrier.wait()  # noqa: E731
        return [tr.node("a"), tr.node("b", "a", body=meet), tr.node("c", "a", body=meet), tr.node("d", "b", "c")]

    two = run(graph(threading.Barrier(2, timeout=PATIENCE_S)), threads=2)
    assert two.outputs["d"]["t"]["value"].iloc[0] == 1 + 2 + 2
    with pytest.raises(threading.BrokenBarrierError):
        run(graph(threading.Barrier(2, timeout=0.2)), threads=1)


GRAPH = [("camera",), ("read",), ("detect", "camera"), ("localize", "detect", "read", "camera"), ("register", "localize"),
         ("schedule", "register", "localize"), ("actuate", "schedule", "read", "localize"),
         ("footprint", "actuate", "read", "localize"), ("control", "read"), ("volume", "schedule"),
         ("deposition", "footprint", "read", "localize"),
         ("evaluate", "read", "detect", "localize", "register", "schedule", "actuate", "footprint", "deposition"),
         ("summary", "evaluate", "control", "volume")]


def test_the_shipped_graph_is_the_one_tested_here():
    assert [(s.name, *s.inputs) for s in STAGES] == GRAPH


@pytest.mark.parametrize("threads", [2, 3])
def test_no_stage_starts_before_its_inputs_end_and_outputs_are_those_of_one_thread(threads):
    """The shipped graph's shape with fake stages of uneven length: every stage starts after
    all its inputs ended, read and control overlap detect, and the outputs are one thread's,
    byte for byte."""
    def graph(tr: Trace, wait: bool) -> list[Stage]:
        detect_began, control_ran = threading.Event(), threading.Event()

        def detect() -> None:
            detect_began.set()
            if wait:
                control_ran.wait(PATIENCE_S)
        body = {"read": lambda: detect_began.wait(PATIENCE_S) if wait else None, "detect": detect,
                "control": control_ran.set, "actuate": lambda: time.sleep(0.02)}
        return [tr.node(name, *inputs, body=body.get(name)) for name, *inputs in GRAPH]

    one, tr = run(graph(Trace(), False), threads=1), Trace()
    many = run(graph(tr, True), threads=threads)
    assert set(tr.spans) == {name for name, *_ in GRAPH}
    for name, *inputs in GRAPH:
        for dep in inputs:
            assert tr.spans[name][0] >= tr.spans[dep][1], f"{name} started before {dep} ended"
    assert tr.spans["control"][0] < tr.spans["detect"][1]            # beside detection, not after it
    assert tr.spans["read"][1] > tr.spans["detect"][0]               # detect needs only the camera stage
    assert encoded(many) == encoded(one) and list(many.outputs) == list(one.outputs)
    assert many.keys == one.keys and list(many.seconds) == list(one.seconds)


def test_first_failure_wins_no_stage_starts_after_it_and_running_ones_finish():
    """b fails at once while c runs; f is ready too but both threads are busy, and d and e
    wait for b and c: none of them starts. c ends, and fails itself later: b's error is raised,
    the one a single thread raises."""
    def graph(tr: Trace, c_fails: bool) -> list[Stage]:
        def b():
            raise FieldevalError("stage b: the input is broken")

        def c():
            time.sleep(0.3)
            if c_fails:
                raise RuntimeError("c, later")
        return [tr.node("a"), tr.node("b", "a", body=b), tr.node("c", "a", body=c), tr.node("f", "a"),
                tr.node("d", "c"), tr.node("e", "b")]

    tr = Trace()
    with pytest.raises(FieldevalError, match=r"^stage b: the input is broken$"):
        run(graph(tr, True), threads=2)
    assert set(tr.spans) == {"a", "b", "c"} and not np.isnan(tr.spans["c"][1])  # c ran to its end
    one = Trace()
    with pytest.raises(FieldevalError, match=r"^stage b: the input is broken$"):
        run(graph(one, True), threads=1)
    assert set(one.spans) == {"a", "b"}


def test_stages_see_the_frame_workers_setting_of_the_run():
    seen = {}

    def look(name):
        def body():
            seen[name] = workers._WORKERS.get()
        return body
    tr = Trace()
    with workers.frame_workers(3):
        run([tr.node("a"), tr.node("b", "a", body=look("b")), tr.node("c", "a", body=look("c"))], threads=2)
    assert seen == {"b": 3, "c": 3}


def test_progress_lines_come_one_at_a_time_and_once_per_state():
    busy, lines = threading.Lock(), []

    def progress(name, state):
        assert busy.acquire(blocking=False), "two progress calls at once"
        try:
            time.sleep(0.01)                           # long enough for another thread to collide
            lines.append((name, state.split(" ")[0]))
        finally:
            busy.release()
    tr = Trace()
    run([tr.node("a"), tr.node("b", "a"), tr.node("c", "a"), tr.node("d", "a")], threads=3, progress=progress)
    assert sorted(lines) == sorted((n, s) for n in "abcd" for s in ("running", "done"))
    assert all(lines.index((n, "running")) < lines.index((n, "done")) for n in "abcd")


def test_a_second_run_loads_every_stage_from_the_cache(tmp_path):
    def graph() -> list[Stage]:
        tr = Trace()
        return [tr.node(name, *inputs) for name, *inputs in GRAPH]

    cold = run(graph(), threads=2, cache_dir=tmp_path)
    warm = run(graph(), threads=2, cache_dir=tmp_path)
    assert not any(cold.cached.values()) and all(warm.cached.values())
    assert encoded(warm) == encoded(cold) and warm.keys == cold.keys == run(graph(), threads=1).keys


# ---- the control / volume split on a sample log ---------------------------------------------

@pytest.fixture(scope="module")
def e1_two_jobs(tmp_path_factory):
    return run_log(E1, tmp_path_factory.mktemp("overlap") / "e1", frame_workers=2)


def test_control_section_is_one_computation_of_both_parts(e1_two_jobs):
    """metrics.json's control section and the tables control.events and volume.flow, as the
    control stage made them in one go before the split (hydraulics calls on the run's own tables)."""
    run = e1_two_jobs
    cfg, read = run.pipeline, {n: run.table(f"read.{n}") for n in ("pressure", "valves")}
    c, act, intervals = cfg.control, cfg.actuate, run.table("schedule.intervals")
    p_ref, params, seed = float(c.p_ref_pa or act.nominal_pressure_pa), boom_params(cfg), int(cfg.info.seed)
    want = replay.control_metrics(read["pressure"], read["valves"], p_ref, params, controllers=tuple(c.controllers),
                                  seed=seed)
    events = events_table(want)
    t_end_ns = int(intervals["t_close_ns"].max()) + round((act.command_latency_s + act.valve_close_s) * NS)
    volume = replay.sprayed_volume_l(intervals_to_states(intervals, cfg.rig.n_nozzles), p_ref, params,
                                     controller=c.volume_controller, t_end_ns=t_end_ns, seed=seed)
    flow = volume.pop("flow")
    want["replayed_volume"] = {**volume, "controller": c.volume_controller}
    assert len(intervals) and want["recorded"]["available"] and want["resimulated"]["available"]
    assert json.loads((run.out_dir / "metrics.json").read_bytes())["control"] == json.loads(json_bytes(want))
    pd.testing.assert_frame_equal(run.table("control.events"), events)
    pd.testing.assert_frame_equal(run.table("volume.flow"), flow)
    assert run.metrics["chemical"]["model"] == f"hydraulics ({c.volume_controller})"


def test_an_error_is_the_same_line_with_two_jobs(tmp_path):
    """A pipeline the detect stage refuses (here, in the frame workers with -j 2, while the
    control stage runs beside it): the same FieldevalError line, and no output folder."""
    bad = {"localize.camera_model": "pixel_per_mm"}
    errors = []
    for jobs in (1, 2):
        with pytest.raises(FieldevalError) as exc:
            run_log(E1, tmp_path / f"j{jobs}", overrides=bad, frame_workers=jobs)
        errors.append(str(exc.value))
        assert not (tmp_path / f"j{jobs}" / "metrics.json").exists()
    assert errors[0] == errors[1] == "[localize].camera_model = 'pixel_per_mm' needs [localize].pixels_per_mm"
