"""Boom hydraulics simulation speed (issue 4: >= 1000x real time at a 1 kHz step).

Measures, on one core, the best of ``--repeat`` runs of:
  * the simulation loop alone (``simulate``): open loop, and closed loop with the cascaded
    controller at 100 Hz (default) and 1 kHz, with and without the feed-forward;
  * a full ``replay.resimulate`` (valve openings, controller set-up incl. Ziegler-Nichols tuning);
  * the paper tables (``table4_rows``, ``table6_rows``, ``table7_rows``) from cold;
  * the valve bench: writing the pulse log, reading it back, fitting Eq 4.

  * the fixed cost of the compiled kernels in a fresh process (``kernels.py``): importing
    numba, compiling the two kernels (empty numba cache), loading them from the cache; and the
    loop's speed on the numba and on the pure-Python path.

Usage: python benchmarks/bench_hydraulics.py [--seconds 10] [--repeat 5]
Target: x real time >= 1000 for the simulation at dt = 1 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: Run in a fresh interpreter: the first-call costs of the kernels, then the loop speed.
_FRESH = r"""
import json, os, time
t0 = time.perf_counter()
import numpy as np
from fieldeval.hydraulics import kernels
from fieldeval.hydraulics.boom import BoomParams
from fieldeval.hydraulics.control import make_controller
from fieldeval.hydraulics.indices import lowpass_segments
from fieldeval.hydraulics.simulate import simulate
from fieldeval.units import PA_PER_PSI
p = BoomParams(); cfg = make_controller("df_cascaded", p, 20 * PA_PER_PSI)
n = 200_000
a, nn = np.full((n, 5), 0.6), np.full(n, 3)
out = {}
def timed(key, fn, per=None):
    t = time.perf_counter()
    fn()
    out[key] = (time.perf_counter() - t) / per * 1e9 if per else time.perf_counter() - t
timed("import_numba_s", kernels.use_numba)
timed("boom_first_call_s", lambda: simulate(a[:10], p, 0.001, controller=cfg, n_open=nn[:10]))
x = np.random.default_rng(0).normal(size=n)
timed("filter_first_call_s", lambda: lowpass_segments(x[:100], [0, 50, 100], 1000.0, 10.0, order=1))
timed("boom_ns_per_step", lambda: simulate(a, p, 0.001, controller=cfg, n_open=nn), n)
timed("filter_ns_per_sample", lambda: lowpass_segments(x, list(range(0, n + 1, 500)), 1000.0, 10.0, order=1), n)
print(json.dumps(out))
"""


def one_core() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})


def best_of(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def fresh(env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", _FRESH], env={**os.environ, **env}, capture_output=True,
                         text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def kernel_costs() -> None:
    """First-call and per-step costs of the kernels in fresh processes (module doc)."""
    with tempfile.TemporaryDirectory() as cache:
        runs = {"numba, empty cache (compiles)": {"FIELDEVAL_NUMBA": "1", "NUMBA_CACHE_DIR": cache},
                "numba, cached": {"FIELDEVAL_NUMBA": "1", "NUMBA_CACHE_DIR": cache},
                "pure Python (FIELDEVAL_NO_NUMBA=1)": {"FIELDEVAL_NO_NUMBA": "1"}}
        print("kernels in a fresh process (import numba / first boom call / first filter call; "
              "boom loop ns/step incl. numpy set-up, 200k steps; segment filter ns/sample):")
        for label, env in runs.items():
            r = fresh(env)
            print(f"  {label:<36s} {r['import_numba_s']:6.3f} s {r['boom_first_call_s']:6.3f} s "
                  f"{r['filter_first_call_s']:6.3f} s  {r['boom_ns_per_step']:7.0f} ns/step "
                  f"{r['filter_ns_per_sample']:6.0f} ns/sample")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated time per run")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--kernels-only", action="store_true", help="only the kernels' fresh-process costs")
    args = ap.parse_args()
    one_core()
    kernel_costs()
    if args.kernels_only:
        return

    import numpy as np
    import pandas as pd

    from fieldeval.hydraulics import experiments
    from fieldeval.hydraulics.boom import BoomParams, open_count, valve_opening
    from fieldeval.hydraulics.control import make_controller
    from fieldeval.hydraulics.replay import resimulate
    from fieldeval.hydraulics.simulate import simulate
    from fieldeval.units import PA_PER_PSI

    p = BoomParams()
    p_ref = 20 * PA_PER_PSI
    dt = 0.001
    n = int(round(args.seconds / dt))
    t = np.arange(n, dtype=np.int64) * 1_000_000
    # a valve pattern switching every 0.5 s
    times = np.arange(0.0, args.seconds, 0.5)
    rng = np.random.default_rng(0)
    states = rng.random((times.size, 5)) < 0.6
    valves = pd.DataFrame({"t_ns": (times * 1e9).astype(np.int64), **{f"open_{i}": states[:, i] for i in range(5)}})
    a, nn = valve_opening(t, valves, p), open_count(t, valves)

    print(f"hydraulics simulation, {args.seconds:g} s simulated at dt = {dt * 1000:g} ms ({n} steps), "
          f"best of {args.repeat}")
    cases = [("open loop (pwm sequence)", dict(pwm=np.full(n, 200.0)))]
    for name, rate in (("cascaded", 100.0), ("df_cascaded", 100.0), ("cascaded", 1000.0), ("df_cascaded", 1000.0)):
        cases.append((f"closed loop {name}, controller {rate:g} Hz",
                      dict(controller=make_controller(name, p, p_ref, rate_hz=rate), n_open=nn)))
    for label, kw in cases:
        s = best_of(lambda kw=kw: simulate(a, p, dt, **kw), args.repeat)
        print(f"  {label:<44s} {s * 1e3:8.2f} ms  {args.seconds / s:8.0f} x real time  {s / n * 1e9:6.0f} ns/step")
    s = best_of(lambda: resimulate(valves, "df_cascaded", p_ref, p, t_end_ns=n * 1_000_000), args.repeat)
    print(f"  {'resimulate (openings, tuning, DataFrame)':<44s} {s * 1e3:8.2f} ms  {args.seconds / s:8.0f} x real time")

    t0 = time.perf_counter()
    experiments.table4_rows()
    t4 = time.perf_counter() - t0
    t0 = time.perf_counter()
    experiments.table6_rows()
    experiments.table7_rows()
    t67 = time.perf_counter() - t0
    print(f"paper tables from cold: table4 {t4:.3f} s, table6 + table7 {t67:.3f} s")

    from fieldeval.hydraulics.valve_rsm import fit_rsm, trials_from_log
    from fieldeval.sim.valve_bench import simulate_valve_bench

    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "bench.mcap"
        t0 = time.perf_counter()
        truth = simulate_valve_bench(log, seed=0)
        tw = time.perf_counter() - t0
        t0 = time.perf_counter()
        trials = trials_from_log(log)
        tr = time.perf_counter() - t0
        t0 = time.perf_counter()
        fit = fit_rsm(trials)
        tf = time.perf_counter() - t0
        print(f"valve bench: {len(truth)} pulses, {log.stat().st_size / 1e6:.2f} MB; write {tw:.3f} s, "
              f"read + extract {tr:.3f} s, fit {tf * 1e3:.1f} ms; R^2 {fit['r2']:.4f}, "
              f"optimum Y = {fit['optimum']['y_ms']:.2f} ms")


if __name__ == "__main__":
    main()
