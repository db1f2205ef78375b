"""The helper process of ``fieldeval run LOG -j N`` (fieldeval.helper_process): a call runs
there only within the block (and the stage threads that copy its context), a helper that died
leaves the call to this process, and the boom's step loop gives the same result there, bit for
bit (the run's outputs with it: tests/test_frame_workers.py)."""

from __future__ import annotations

import contextvars
import os
import signal
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pandas as pd

from fieldeval import helper_process as hp
from fieldeval.hydraulics import boom, kernels, replay, simulate
from fieldeval.units import PA_PER_PSI


def test_a_call_runs_in_the_helper_only_within_the_block():
    here = os.getpid()
    assert hp.call(os.getpid) == here
    with hp.helper_process(False):
        assert hp.call(os.getpid) == here
    with hp.helper_process(True):
        there = hp.call(os.getpid)
        assert there != here
        assert hp.call(os.getpid) == there                                 # one helper, started once
        with ThreadPoolExecutor(max_workers=1) as pool:                    # as a stage's thread runs
            assert pool.submit(contextvars.copy_context().run, hp.call, os.getpid).result() == there
    assert hp.call(os.getpid) == here
    try:
        os.kill(there, 0)
        alive = True
    except ProcessLookupError:
        alive = False
    assert not alive                                                       # stopped on leaving


def test_a_helper_that_died_leaves_the_call_to_this_process():
    with hp.helper_process(True):
        there = hp.call(os.getpid)
        os.kill(there, signal.SIGKILL)
        time.sleep(0.2)
        assert hp.call(os.getpid) == os.getpid()
        assert hp.call(divmod, 7, 2) == (3, 1)


def valve_table(seconds: float, n_nozzles: int) -> pd.DataFrame:
    """A valve command every 0.4 s, random states (seeded), over ``seconds``."""
    t = np.arange(0.0, seconds, 0.4)
    states = np.random.default_rng(7).random((t.size, n_nozzles)) < 0.5
    return pd.DataFrame({"t_ns": (t * 1e9).astype(np.int64), **{f"open_{i}": states[:, i] for i in range(n_nozzles)}})


def test_the_boom_loop_in_the_helper_gives_the_same_bits(monkeypatch):
    monkeypatch.setenv(kernels.NO_NUMBA_ENV, "1")                          # the Python loop, whatever is compiled
    params = boom.BoomParams()
    valves = valve_table(1.5 * simulate.HELPER_MIN_STEPS / 1000, params.n_nozzles)   # steps above the threshold
    here = replay.resimulate(valves, "df_cascaded", 20 * PA_PER_PSI, params, seed=3)
    with hp.helper_process(True):
        there = replay.resimulate(valves, "df_cascaded", 20 * PA_PER_PSI, params, seed=3)
        assert hp._HELPER.get().pool is not None                           # it went to the helper
    assert len(here) > simulate.HELPER_MIN_STEPS
    pd.testing.assert_frame_equal(here, there, check_exact=True)
