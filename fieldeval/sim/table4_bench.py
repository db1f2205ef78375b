"""Simulated Table 4 experiment (Nasir et al. 2023): the boom held at 20 psi under the
cascaded controller (Eq 10) with each of Table 4's valve combinations in turn, written as an
MCAP log for ``fieldeval boom identify``.

Topics: ``/valves/command`` (ValveCommand, on each change), ``/boom/pressure`` (FluidPressure,
200 Hz sensor), ``/pump/command`` (Float32 PWM, 50 Hz) and ``/boom/flow`` (Float32, l/min,
a 50 Hz flow meter with 1 % noise: the conventions have no standard flow type).
The plant is fieldeval.hydraulics' calibrated boom, so identifying it back from this log
must reproduce the model's parameters (a closed-loop check of the identification).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import __version__
from ..hydraulics import boom, control
from ..hydraulics.identify import NASIR_TABLE4
from ..hydraulics.simulate import simulate
from ..logs.writer import McapLogWriter, header
from ..units import PA_PER_PSI

T0_NS = 1_700_000_000_000_000_000
TOPIC_FLOW = "/boom/flow"
BENCH_SCENARIO = "nasir2023_table4"
BENCH_DESCRIPTION = ("Nasir Table 4: the boom at 20 psi under the cascaded controller with each Table 4 "
                     "valve combination for 4 s; pressure, pump PWM, valves and a flow meter")
P_REF_PA = 20.0 * PA_PER_PSI


def simulate_table4_bench(out: str | Path, seed: int = 0, hold_s: float = 4.0) -> dict:
    """Write the log; return the model's own steady states (the answer key)."""
    params = boom.BoomParams()
    dt = 0.001
    states = [tuple(bool(v) for v in r["states"]) for r in NASIR_TABLE4]
    n_hold = int(round(hold_s / dt))
    opening = np.repeat(np.array(states, float), n_hold, axis=0)
    n_open = opening.sum(axis=1).astype(np.int64)
    ctrl = control.make_controller("cascaded", params, P_REF_PA)
    sim = simulate(opening, params, dt, controller=ctrl, n_open=n_open, initial="steady", seed=seed)
    rng = np.random.default_rng(seed + 1)
    t_ns = T0_NS + sim["t_ns"]
    flow = sim["flow_lpm"].sum(axis=1)
    with McapLogWriter(out) as w:
        w.add_metadata("fieldeval", {"scenario": BENCH_SCENARIO, "seed": str(seed), "fieldeval_version": __version__})
        for k, st in enumerate(states):
            t = int(t_ns[k * n_hold])
            w.write("/valves/command", "fieldeval_msgs/msg/ValveCommand", {"header": header(t), "open": list(st)}, t)
        for i in range(0, len(t_ns), 5):
            t = int(t_ns[i])
            w.write("/boom/pressure", "sensor_msgs/msg/FluidPressure",
                    {"header": header(t), "fluid_pressure": float(sim["pressure_meas_pa"][i]),
                     "variance": float(params.sensor_noise_pa) ** 2}, t)
            if i % 20 == 0:
                w.write("/pump/command", "std_msgs/msg/Float32", {"data": float(sim["pwm"][i])}, t)
            if i % 20 == 0:
                w.write(TOPIC_FLOW, "std_msgs/msg/Float32", {"data": float(flow[i] * (1 + 0.01 * rng.normal()))}, t)
    tail = slice(n_hold // 2, None)
    hold = [slice(k * n_hold, (k + 1) * n_hold) for k in range(len(states))]
    return {"steady_states": [{"open_valves": int(sum(st)), "pwm": float(np.mean(sim["pwm"][hold[k]][tail])),
                               "flow_lpm": float(np.mean(flow[hold[k]][tail]))}
                              for k, st in enumerate(states)]}
