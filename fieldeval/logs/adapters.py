"""Adapters: a role bound by :mod:`.bindings` read into the read stage's tables.

- travel ``(t_ns, s_m)``: along-track distance (m) since the first usable sample, from
  JointState wheel angles (mean of the two ``[rig].wheel_joints`` x wheel radius, as the
  odometry frame of docs/conventions.md defines it) or wheel speeds (integrated), a distance,
  a speed (integrated by the trapezoidal rule), a position (path length in x-y), or NavSatFix
  fixes (path length on the local east-north tangent plane at the first fix);
- pressure ``(t_ns, pressure_pa)``: FluidPressure, or a number in its declared unit;
- valves ``(t_ns, log_time_ns, open_0..)``: ValveCommand, an array with one 0/1 entry per
  nozzle, an integer bitmask (bit i = nozzle i), or one Bool topic per nozzle merged into one
  state table (a row per message; the other nozzles hold their last state, closed before
  their first message; messages with the same stamp give one row).

The standard types keep the batch decoding of :mod:`.signals`; other bindings decode message
by message. Samples are checked as in :mod:`.signals` (non-finite, out of range, stamps) and
counted in ``checks``; NavSatFix fixes with ``status.status < 0`` are dropped as ``no_fix``.
"""

from __future__ import annotations

import math
from array import array

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from ..sections import Rig
from . import signals
from .bindings import JOINT_STATE, VALVE_COMMAND, Bound, get_field
from .fields import as_array, each_message, stamp_ns, topic_payloads, typed_table, where_in_log
from .reader import Log

#: WGS 84 ellipsoid (NIMA TR8350.2, 3rd ed., 2000, Table 3.1): semi-major axis a (m) and flattening f.
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def geodetic_to_ecef(lat_deg, lon_deg, h_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """WGS 84 geodetic (deg, deg, m above the ellipsoid) -> ECEF (m): with the prime-vertical
    radius N = a / sqrt(1 - e^2 sin^2 phi), X = (N + h) cos phi cos lam, Y = (N + h) cos phi
    sin lam, Z = (N (1 - e^2) + h) sin phi (NIMA TR8350.2 Eq 4-14 and 4-15)."""
    phi, lam = np.radians(np.asarray(lat_deg, float)), np.radians(np.asarray(lon_deg, float))
    h = np.asarray(h_m, float)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * np.sin(phi) ** 2)
    return ((n + h) * np.cos(phi) * np.cos(lam), (n + h) * np.cos(phi) * np.sin(lam),
            (n * (1.0 - WGS84_E2) + h) * np.sin(phi))


def geodetic_to_enu(lat_deg, lon_deg, h_m, lat0_deg: float, lon0_deg: float, h0_m: float = 0.0):
    """East, north, up (m) on the local tangent plane at (lat0, lon0, h0): the ECEF offset from
    the origin rotated by R = [[-sin lam0, cos lam0, 0], [-sin phi0 cos lam0, -sin phi0 sin lam0,
    cos phi0], [cos phi0 cos lam0, cos phi0 sin lam0, sin phi0]] (the standard ECEF -> ENU
    rotation, e.g. Hofmann-Wellenhof, Lichtenegger & Wasle, GNSS, Springer 2008, Sect. 10.2.3)."""
    x, y, z = geodetic_to_ecef(lat_deg, lon_deg, h_m)
    x0, y0, z0 = geodetic_to_ecef(lat0_deg, lon0_deg, h0_m)
    dx, dy, dz = x - x0, y - y0, z - z0
    p0, l0 = math.radians(lat0_deg), math.radians(lon0_deg)
    e = -math.sin(l0) * dx + math.cos(l0) * dy
    n = -math.sin(p0) * math.cos(l0) * dx - math.sin(p0) * math.sin(l0) * dy + math.cos(p0) * dz
    u = math.cos(p0) * math.cos(l0) * dx + math.cos(p0) * math.sin(l0) * dy + math.sin(p0) * dz
    return e, n, u


def path_length(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Cumulative length (m) of the polyline through (x, y), 0 at the first point."""
    if x.size == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])


def integrate_speed(t_ns: np.ndarray, v_m_s: np.ndarray) -> np.ndarray:
    """Distance (m) since the first sample: trapezoidal rule over the samples' times."""
    if t_ns.size == 0:
        return np.zeros(0)
    dt = np.diff(t_ns).astype(np.float64) / 1e9
    return np.concatenate([[0.0], np.cumsum(0.5 * (v_m_s[1:] + v_m_s[:-1]) * dt)])


def wheel_travel(wheels: pd.DataFrame, wheel_radius_m: float) -> pd.DataFrame:
    """Odometry frame from wheel angles (t_ns, left_rad, right_rad): s = (mean angle - its
    first value) x wheel radius."""
    angle = wheels[["left_rad", "right_rad"]].to_numpy(float).mean(axis=1)
    s = (angle - angle[0]) * wheel_radius_m if len(angle) else angle
    return pd.DataFrame({"t_ns": wheels["t_ns"].to_numpy("int64"), "s_m": s})


def _samples(log: Log, bound: Bound, topic: str, extract) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sample times, log times, values (n, k)) of ``topic``, one decoded message at a time;
    ``extract(msg)`` gives a message's k values."""
    ts, lts, vals = array("q"), array("q"), []

    def row(t, msg):
        vals.append(extract(msg))
        ts.append(stamp_ns(msg.header) if bound.stamped else t)
        lts.append(t)

    each_message(log, topic, row, topic_payloads(log, topic))
    values = np.asarray(vals, dtype=np.float64).reshape(len(vals), -1) if vals else np.zeros((0, 3))
    return as_array(ts, np.int64), as_array(lts, np.int64), values


def _travel_table(t: np.ndarray, s: np.ndarray) -> pd.DataFrame:
    return typed_table({"t_ns": (t, np.int64), "s_m": (s, np.float64)})


def read_travel(log: Log, bound: Bound, rig: Rig, checks: signals.SignalChecks | None = None) -> pd.DataFrame:
    """Along-track travel ``t_ns, s_m`` of the wheels role (module doc); fewer than two
    usable samples of a non-empty topic is a FieldevalError."""
    topic, a = bound.topic, bound.adapter
    if a == "wheel_angle" and bound.msgtype == JOINT_STATE:
        wheels = signals.read_wheels(log, topic, list(rig.wheel_joints), checks=checks)
        travel = wheel_travel(wheels, rig.wheel_radius_m)
        return _travel_table(travel["t_ns"].to_numpy(), travel["s_m"].to_numpy())
    if a == "wheel_speed":
        t, lt, v = _joint_velocities(log, bound, rig)
    elif a == "fix":
        t, lt, v = _samples(log, bound, topic, lambda m: [float(get_field(m, p)) for p in bound.fields])
        if len(bound.fields) > 2:                       # status.status < 0: no fix
            no_fix = v[:, 2] < 0
            if no_fix.any() and checks is not None:
                entry = checks.setdefault(topic, {})
                entry["no_fix"] = entry.get("no_fix", 0) + int(no_fix.sum())
            t, lt, v = t[~no_fix], lt[~no_fix], v[~no_fix]
    elif a == "position":
        path = bound.fields[0]
        t, lt, v = _samples(log, bound, topic, lambda m: _point(get_field(m, path)))
    else:                                               # speed, distance
        path = bound.fields[0]
        t, lt, v = _samples(log, bound, topic, lambda m: [float(get_field(m, path))])
    bad = ~np.isfinite(v[:, :2]).all(axis=1)
    keep = signals._kept(log, topic, "travel", t, lt, [("non_finite", bad)], checks, min_keep=2)
    t, v = t[keep], v[keep]
    if a in ("speed", "wheel_speed"):
        s = integrate_speed(t, v[:, 0] * bound.factor)
    elif a == "distance":
        s = (v[:, 0] - v[0, 0]) * bound.factor if len(v) else v[:, 0]
    elif a == "position":
        s = path_length(v[:, 0] * bound.factor, v[:, 1] * bound.factor)
    else:
        e, n, _ = geodetic_to_enu(v[:, 0], v[:, 1], 0.0, *(v[0, :2] if len(v) else (0.0, 0.0)))
        s = path_length(np.asarray(e), np.asarray(n))
    return _travel_table(t, s)


def _point(p) -> list[float]:
    """x, y of a point message or a number array."""
    if hasattr(p, "x") or hasattr(p, "X"):
        return [float(getattr(p, "x", getattr(p, "X", None))), float(getattr(p, "y", getattr(p, "Y", None)))]
    return [float(p[0]), float(p[1])]


def _joint_velocities(log: Log, bound: Bound, rig: Rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """JointState: (stamps, log times, (mean velocity of the two wheel joints x radius) as (n, 1))."""
    topic = bound.topic
    left, right = rig.wheel_joints
    ts, lts, vs = array("q"), array("q"), array("d")

    def row(t, msg):
        names = list(msg.name)
        missing = [j for j in (left, right) if j not in names]
        if missing:
            raise FieldevalError(f"{where_in_log(log, topic, t)}: no joint {missing[0]!r}; joints in the message: "
                                 f"{', '.join(names) or '(none)'} ([rig].wheel_joints)")
        vel = get_field(msg, bound.fields[0])
        if len(vel) != len(names):
            raise FieldevalError(f"{where_in_log(log, topic, t)}: {len(names)} joint names but {len(vel)} velocities")
        vs.append(0.5 * (float(vel[names.index(left)]) + float(vel[names.index(right)])) * rig.wheel_radius_m)
        ts.append(stamp_ns(msg.header))
        lts.append(t)

    each_message(log, topic, row, topic_payloads(log, topic))
    return as_array(ts, np.int64), as_array(lts, np.int64), as_array(vs, np.float64).reshape(-1, 1)


def read_bound_pressure(log: Log, bound: Bound, checks: signals.SignalChecks | None = None) -> pd.DataFrame:
    """Boom pressure ``t_ns, pressure_pa`` of the pressure role: FluidPressure through the batch
    reader, any other number x its unit's factor to Pa; checked as :func:`signals.read_pressure`."""
    if bound.fields == (("fluid_pressure",),) and bound.factor == 1.0:
        return signals.read_pressure(log, bound.topic, checks=checks)
    path = bound.fields[0]
    t, lt, v = _samples(log, bound, bound.topic, lambda m: [float(get_field(m, path))])
    p = v[:, 0] * bound.factor
    lo, hi = signals.PRESSURE_RANGE_PA
    with np.errstate(invalid="ignore"):
        keep = signals._kept(log, bound.topic, "pressure", t, lt,
                             [("non_finite", ~np.isfinite(p)), ("out_of_range", (p < lo) | (p > hi))], checks)
    return typed_table({"t_ns": (t[keep], np.int64), "pressure_pa": (p[keep], np.float64)})


def read_bound_valves(log: Log, bound: Bound, n_nozzles: int,
                      checks: signals.SignalChecks | None = None) -> pd.DataFrame:
    """Valve states ``t_ns, log_time_ns, open_0..open_{N-1}`` of the valves role (module doc);
    every message must hold ``n_nozzles`` states (FieldevalError naming topic and time)."""
    if bound.adapter == "valve_command" and bound.msgtype == VALVE_COMMAND and bound.fields == (("open",),):
        return signals.read_valves(log, bound.topic, checks=checks, n_nozzles=n_nozzles)
    if bound.adapter == "per_topic":
        return _merged_valves(log, bound, n_nozzles, checks)
    topic, path = bound.topic, bound.fields[0]
    ts, lts, rows = array("q"), array("q"), []

    def row(t, msg):
        value = get_field(msg, path)
        if bound.adapter == "bitmask":
            v = int(value)
            states = [bool((v >> i) & 1) for i in range(n_nozzles)]
        else:
            states = [bool(x) for x in value]
            if len(states) != n_nozzles:
                raise FieldevalError(f"{where_in_log(log, topic, t)}: expected {n_nozzles} valve states (one per "
                                     f"nozzle of the pipeline's [rig].nozzle_x_m), got {len(states)}")
        rows.append(states)
        ts.append(stamp_ns(msg.header) if bound.stamped else t)
        lts.append(t)

    each_message(log, topic, row, topic_payloads(log, topic))
    t, lt = as_array(ts, np.int64), as_array(lts, np.int64)
    return signals._valves_table(log, topic, t, lt, np.asarray(rows, bool).reshape(len(rows), n_nozzles), checks)


def _merged_valves(log: Log, bound: Bound, n_nozzles: int, checks: signals.SignalChecks | None) -> pd.DataFrame:
    """One Bool topic per nozzle (nozzle order) merged into one state table (module doc)."""
    events = []
    path = bound.fields[0]
    for i, topic in enumerate(bound.topics):
        t, lt, v = _samples(log, bound, topic, lambda m: [float(bool(get_field(m, path)))])
        keep = signals._kept(log, topic, "valve command", t, lt, [], checks)
        events += [(int(a), int(b), i, bool(s)) for a, b, s in zip(t[keep], lt[keep], v[keep, 0])]
    events.sort()
    state = np.zeros(n_nozzles, bool)
    ts, lts, rows = [], [], []
    for t, lt, i, s in events:
        state[i] = s
        if ts and ts[-1] == t:
            lts[-1], rows[-1] = lt, state.copy()
        else:
            ts.append(t)
            lts.append(lt)
            rows.append(state.copy())
    cols = {"t_ns": (np.asarray(ts, np.int64), np.int64), "log_time_ns": (np.asarray(lts, np.int64), np.int64)}
    states = np.asarray(rows, bool).reshape(len(rows), n_nozzles)
    cols.update({f"open_{i}": (states[:, i], bool) for i in range(n_nozzles)})
    return typed_table(cols)
