"""Readers of the numeric roles (camera_info, wheels, pressure, pump, valves, gt_pose) and
their signal checks: ``pandas.DataFrame`` in log order with strictly increasing sample times
(``header.stamp`` when the type has a header, else the log time).

Signal checks (docs/architecture.md, "Trust at the edges"): the readers drop samples that cannot be a
measurement and count them per topic and reason in an optional ``checks`` dict
(``{topic: {reason: count}}``): a non-finite or implausible value (``non_finite``,
``out_of_range``), a stamp far outside the log's span (``stamp_outside_log``: more than
:data:`STAMP_TOLERANCE_S` before its first or after its last log time), and stamps that do
not increase in log order. For the last, the longest strictly increasing run of stamps is
kept (the earliest one on ties), so a single stamp that jumps ahead loses only itself and
after a jump back the samples earlier than the last kept stamp go (``stamp_went_back``,
``stamp_repeated``, ``stamp_jumped_ahead``). Where dropping cannot save the signal (no
sample left, fewer than two wheel samples) the reader stops with one line naming the log,
topic, time and what was expected.
"""

from __future__ import annotations

import math
from array import array
from typing import Any

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from . import cdr
from .fields import as_array, each_message, first_field, read_ahead, stamp_ns, topic_payloads, typed_table, where_in_log
from .reader import Log, iso_ns
from .roles import checked_topic

#: A sample stamp further than this outside [first log time, last log time] is not a
#: sample time of this log (epoch 0, a clock a year ahead): the sample is dropped.
STAMP_TOLERANCE_S = 10.0
#: Plausible boom pressure (Pa, gauge): down to a full vacuum, up to 10 MPa.
PRESSURE_RANGE_PA = (-101_325.0, 10.0e6)
#: Pump command on Nasir's 0..255 PWM scale (docs/conventions.md).
PWM_RANGE = (0.0, 255.0)

#: ``{topic: {reason: count}}`` of dropped samples.
SignalChecks = dict[str, dict[str, int]]

#: Reason codes of :func:`stamp_reasons` (0 = sample kept).
REASONS = ("", "non_finite", "out_of_range", "stamp_outside_log", "stamp_went_back", "stamp_repeated",
           "stamp_jumped_ahead")
_CODE = {r: i for i, r in enumerate(REASONS)}


def stamp_span_ns(log: Log) -> tuple[int, int]:
    """The stamps a sample of ``log`` may carry: its log-time span widened by
    :data:`STAMP_TOLERANCE_S` on both sides."""
    tol = round(STAMP_TOLERANCE_S * 1e9)
    if log.start_ns is None or log.end_ns is None:
        return 0, -1
    return int(log.start_ns) - tol, int(log.end_ns) + tol


def increasing_run(t: np.ndarray) -> np.ndarray:
    """Mask of the longest strictly increasing subsequence of ``t`` (in array order); of
    several, the one with the earliest samples (lexicographically smallest indices), so a
    jump back drops the samples after it, not the ones before. O(n log n)."""
    n = int(t.size)
    keep = np.ones(n, bool)
    if n < 2 or bool(np.all(np.diff(t) > 0)):
        return keep
    from bisect import bisect_left

    vals = t.tolist()
    longest = [0] * n            # longest strictly increasing run starting at i
    tails: list[int] = []        # tails[k]: -(largest first value of a run of length k + 1)
    for i in range(n - 1, -1, -1):
        y = -vals[i]
        k = bisect_left(tails, y)
        if k == len(tails):
            tails.append(y)
        else:
            tails[k] = y
        longest[i] = k + 1
    need, last = len(tails), None
    keep[:] = False
    for i in range(n):
        if need and longest[i] == need and (last is None or vals[i] > last):
            keep[i] = True
            last = vals[i]
            need -= 1
    return keep


def stamp_reasons(log: Log, t_ns: np.ndarray, value_checks: list[tuple[str, np.ndarray]]) -> np.ndarray:
    """Per sample (log order) the code in :data:`REASONS` of why it is dropped, 0 if kept:
    first the value checks (``(reason, bad mask)``, in order), then the stamp outside the
    log's span, then stamps that do not increase (:func:`increasing_run` of the rest)."""
    n = int(t_ns.size)
    code = np.zeros(n, np.int8)
    for reason, bad in value_checks:
        code[(code == 0) & np.asarray(bad, bool)] = _CODE[reason]
    lo, hi = stamp_span_ns(log)
    code[(code == 0) & ((t_ns < lo) | (t_ns > hi))] = _CODE["stamp_outside_log"]
    rest = np.flatnonzero(code == 0)
    t = t_ns[rest]
    run = increasing_run(t)
    if run.all():
        return code
    kept_t = t[run]
    pos = np.cumsum(run) - 1                       # index in kept_t of the last kept at or before
    for j in np.flatnonzero(~run):
        prev = kept_t[pos[j]] if pos[j] >= 0 else None
        nxt = kept_t[pos[j] + 1] if pos[j] + 1 < kept_t.size else None
        if t[j] == prev or t[j] == nxt:
            reason = "stamp_repeated"
        elif prev is not None and t[j] < prev:
            reason = "stamp_went_back"
        else:
            reason = "stamp_jumped_ahead"
        code[rest[j]] = _CODE[reason]
    return code


def count_reasons(checks: SignalChecks | None, topic: str, code: np.ndarray) -> None:
    """Add the dropped samples of ``code`` (:func:`stamp_reasons`) to ``checks[topic]``."""
    if checks is None:
        return
    for c, n in zip(*np.unique(code[code > 0], return_counts=True)):
        entry = checks.setdefault(topic, {})
        entry[REASONS[c]] = entry.get(REASONS[c], 0) + int(n)


def _kept(log: Log, topic: str, what: str, t_ns: np.ndarray, log_time_ns: np.ndarray,
          value_checks: list[tuple[str, np.ndarray]], checks: SignalChecks | None,
          min_keep: int = 1) -> np.ndarray:
    """Mask of the usable samples of one signal (see :func:`stamp_reasons`), counted into
    ``checks``; FieldevalError when dropping leaves fewer than ``min_keep``."""
    code = stamp_reasons(log, t_ns, value_checks)
    count_reasons(checks, topic, code)
    keep = code == 0
    n_keep = int(keep.sum())
    if n_keep < min_keep and n_keep < code.size:
        first = int(np.flatnonzero(~keep)[0])
        codes, counts = np.unique(code[~keep], return_counts=True)
        reasons = ", ".join(f"{int(n)} {REASONS[c].replace('_', ' ')}" for c, n in zip(codes, counts))
        lo, hi = stamp_span_ns(log)
        hint = ""
        if codes.tolist() == [_CODE["stamp_outside_log"]]:
            hint = ("; the stamps come from another clock than the recorder's (simulation time?), "
                    f"e.g. {int(t_ns[first])} ns ({iso_ns(int(t_ns[first]))})")
        raise FieldevalError(
            f"{where_in_log(log, topic, int(log_time_ns[first]))}: only {n_keep} of {code.size} {what} samples "
            f"usable, need at least {min_keep} with finite, plausible values and stamps that increase and lie "
            f"within {iso_ns(lo)} .. {iso_ns(hi)} (the log's span +- {STAMP_TOLERANCE_S:g} s); dropped: "
            f"{reasons}, the first one at this log time{hint}")
    return keep


def _same_value(a, b) -> bool:
    a, b = float(a), float(b)
    return a == b or (a != a and b != b)


def _agrees(msg, out: dict[str, np.ndarray], structure: dict[str, Any], k: int) -> bool:
    """Whether the log's own decoder read message ``k`` as the batch did (same stamp, values,
    strings and sequence lengths): the log's schema is the standard layout."""
    for name, col in out.items():
        if name == "stamp_ns":
            ok = stamp_ns(msg.header) == int(col[k])
        else:
            v = msg
            for part in name.split("."):
                v = getattr(v, part)
            if col.ndim == 1:
                ok = _same_value(v, col[k])
            elif col.dtype == np.uint8:
                ok = [bool(x) for x in v] == (col[k] != 0).tolist()
            else:
                ok = len(v) == col.shape[1] and all(_same_value(x, y) for x, y in zip(v, col[k].tolist()))
        if not ok:
            return False
    for name, want in structure.items():
        got = msg.header.frame_id if name == "frame_id" else getattr(msg, name)
        if (list(got) if isinstance(want, list) else got) != want:
            return False
    return True


def _batch(log: Log, topic: str, spec, payloads: tuple[list[int], list]) -> tuple[dict, dict] | None:
    """The messages of ``topic`` decoded in one batch (:func:`cdr.decode_fixed`), or None
    where that does not apply (the caller decodes message by message): not plain CDR, layouts
    that differ between messages, or a log schema under which the log's own decoder reads the
    first or the last message differently."""
    times, raw = payloads
    if not raw or log.topics()[topic].serialization != "cdr":
        return None
    got = cdr.decode_fixed(raw, spec)
    if got is None:
        return None
    for k in sorted({0, len(raw) - 1}):
        try:
            if not _agrees(log.decode(topic, raw[k], times[k]), *got, k):
                return None
        except Exception:
            return None
    return got


def _intrinsics_problem(info: dict[str, Any]) -> str | None:
    """What is wrong with CameraInfo intrinsics, or None: fx, fy > 0, cx, cy and the
    distortion coefficients finite, width and height > 0."""
    for key in ("fx", "fy"):
        if not (math.isfinite(info[key]) and info[key] > 0):
            return f"{key} = {info[key]}, expected a finite focal length > 0 px"
    for key in ("cx", "cy"):
        if not math.isfinite(info[key]):
            return f"{key} = {info[key]}, expected a finite principal point (px)"
    for key in ("width", "height"):
        if info[key] <= 0:
            return f"{key} = {info[key]}, expected an image size > 0 px"
    if not all(math.isfinite(v) for v in info["distortion_coeffs"]):
        return f"distortion coefficients {info['distortion_coeffs']} are not all finite"
    return None


def read_camera_info(log: Log, topic: str | None = None) -> dict[str, Any]:
    """Intrinsics from the first CameraInfo message: width, height, fx, fy, cx, cy (px),
    distortion_model, distortion_coeffs, frame_id, stamp_ns. Intrinsics that cannot be a
    camera (fx <= 0, a NaN, an empty image) are a FieldevalError naming topic and time."""
    topic = checked_topic(log, topic, "camera_info")
    ahead = read_ahead(log, topic)                     # already read with the other signals, or
    first = ((t, log.decode(topic, p, t)) for t, p in zip(*ahead)) if ahead else \
        ((t, msg) for _, t, msg in log.messages([topic]))      # read up to the first message only
    for t, msg in first:
        try:
            k = np.asarray(first_field(msg, "k", "K"), dtype=np.float64)
            d = np.asarray(first_field(msg, "d", "D"), dtype=np.float64)
            if k.shape != (9,):
                raise ValueError(f"k has {k.size} entries, expected 9")
            info = {"width": int(msg.width), "height": int(msg.height),
                    "fx": float(k[0]), "fy": float(k[4]), "cx": float(k[2]), "cy": float(k[5]),
                    "distortion_model": str(msg.distortion_model),
                    "distortion_coeffs": [float(v) for v in d],
                    "frame_id": str(msg.header.frame_id), "stamp_ns": stamp_ns(msg.header)}
        except Exception as exc:
            raise FieldevalError(f"{where_in_log(log, topic, t)}: unusable CameraInfo: {exc}") from None
        problem = _intrinsics_problem(info)
        if problem:
            raise FieldevalError(f"{where_in_log(log, topic, t)}: unusable CameraInfo: {problem}")
        return info
    raise FieldevalError(f"log {log.path}: topic {topic} (role 'camera_info') has no messages")


def read_wheels(log: Log, topic: str | None = None,
                joints: list[str] | tuple[str, str] = ("wheel_left_joint", "wheel_right_joint"),
                checks: SignalChecks | None = None) -> pd.DataFrame:
    """Wheel angles: t_ns (header stamp), left_rad, right_rad, selected by joint name.
    Samples with a non-finite angle or an unusable stamp are dropped (module doc); fewer
    than two left of a non-empty topic is a FieldevalError."""
    topic = checked_topic(log, topic, "wheels")
    if len(joints) != 2:
        raise FieldevalError(f"wheel joints must be [left, right], got {list(joints)}")
    left, right = joints
    payloads = topic_payloads(log, topic)
    got = _batch(log, topic, cdr.JOINT_STATE, payloads)
    names = got[1]["name"] if got else []
    if got and left in names and right in names and got[0]["position"].shape[1] == len(names):
        pos = got[0]["position"]
        t, lt = got[0]["stamp_ns"], np.asarray(payloads[0], np.int64)
        lv, rv = pos[:, names.index(left)].copy(), pos[:, names.index(right)].copy()
        return _wheels_table(log, topic, t, lt, lv, rv, checks)
    ts, lts, ls, rs = array("q"), array("q"), array("d"), array("d")
    cache: list = [None, 0, 0]          # joint names of the last message, left, right index

    def row(t, msg):
        names = tuple(msg.name)
        if cache[0] != names:
            missing = [j for j in (left, right) if j not in names]
            if missing:
                raise FieldevalError(f"{where_in_log(log, topic, t)}: no joint {missing[0]!r}; joints in "
                                     f"the message: {', '.join(names) or '(none)'}")
            cache[:] = [names, names.index(left), names.index(right)]
        pos = msg.position
        if len(pos) != len(names):
            raise FieldevalError(f"{where_in_log(log, topic, t)}: {len(names)} joint names but "
                                 f"{len(pos)} positions")
        ts.append(stamp_ns(msg.header))
        lts.append(t)
        ls.append(float(pos[cache[1]]))
        rs.append(float(pos[cache[2]]))

    each_message(log, topic, row, payloads)
    t, lt, lv, rv = as_array(ts, np.int64), as_array(lts, np.int64), as_array(ls, np.float64), as_array(rs, np.float64)
    return _wheels_table(log, topic, t, lt, lv, rv, checks)


def _wheels_table(log: Log, topic: str, t, lt, lv, rv, checks: SignalChecks | None) -> pd.DataFrame:
    keep = _kept(log, topic, "wheel", t, lt, [("non_finite", ~(np.isfinite(lv) & np.isfinite(rv)))],
                 checks, min_keep=2)
    return typed_table({"t_ns": (t[keep], np.int64), "left_rad": (lv[keep], np.float64),
                   "right_rad": (rv[keep], np.float64)})


def read_pressure(log: Log, topic: str | None = None, checks: SignalChecks | None = None) -> pd.DataFrame:
    """Boom pressure: t_ns (header stamp), pressure_pa. Samples that are not finite, outside
    :data:`PRESSURE_RANGE_PA` or with an unusable stamp are dropped (module doc)."""
    topic = checked_topic(log, topic, "pressure")
    payloads = topic_payloads(log, topic)
    got = _batch(log, topic, cdr.FLUID_PRESSURE, payloads)
    if got:
        t, lt, p = got[0]["stamp_ns"], np.asarray(payloads[0], np.int64), got[0]["fluid_pressure"]
    else:
        ts, lts, ps = array("q"), array("q"), array("d")

        def row(t, msg):
            ps.append(float(msg.fluid_pressure))
            ts.append(stamp_ns(msg.header))
            lts.append(t)

        each_message(log, topic, row, payloads)
        t, lt, p = as_array(ts, np.int64), as_array(lts, np.int64), as_array(ps, np.float64)
    lo, hi = PRESSURE_RANGE_PA
    with np.errstate(invalid="ignore"):
        keep = _kept(log, topic, "pressure", t, lt,
                     [("non_finite", ~np.isfinite(p)), ("out_of_range", (p < lo) | (p > hi))], checks)
    return typed_table({"t_ns": (t[keep], np.int64), "pressure_pa": (p[keep], np.float64)})


def read_pump(log: Log, topic: str | None = None, checks: SignalChecks | None = None) -> pd.DataFrame:
    """Pump command: t_ns (log time; std_msgs has no header), pwm (Nasir's 0..255 scale).
    Values that are not finite or outside :data:`PWM_RANGE`, and repeated log times, are
    dropped (module doc)."""
    topic = checked_topic(log, topic, "pump")
    payloads = topic_payloads(log, topic)
    spec = cdr.FLOAT64 if log.topics()[topic].msgtype == "std_msgs/msg/Float64" else cdr.FLOAT32
    got = _batch(log, topic, spec, payloads)
    if got:
        t, v = np.asarray(payloads[0], np.int64), got[0]["data"].astype(np.float64)
    else:
        ts, vs = array("q"), array("d")

        def row(t, msg):
            vs.append(float(msg.data))
            ts.append(t)

        each_message(log, topic, row, payloads)
        t, v = as_array(ts, np.int64), as_array(vs, np.float64)
    lo, hi = PWM_RANGE
    with np.errstate(invalid="ignore"):
        keep = _kept(log, topic, "pump", t, t,
                     [("non_finite", ~np.isfinite(v)), ("out_of_range", (v < lo) | (v > hi))], checks)
    return typed_table({"t_ns": (t[keep], np.int64), "pwm": (v[keep], np.float64)})


def read_valves(log: Log, topic: str | None = None, checks: SignalChecks | None = None,
                n_nozzles: int | None = None) -> pd.DataFrame:
    """Valve commands: t_ns (header stamp = issue time), log_time_ns, open_0..open_{N-1}.
    Every message must carry the same number of states, ``n_nozzles`` when given (the
    pipeline's nozzle count): else a FieldevalError. Commands with an unusable stamp are
    dropped (module doc)."""
    topic = checked_topic(log, topic, "valves")
    payloads = topic_payloads(log, topic)
    got = _batch(log, topic, cdr.VALVE_COMMAND, payloads)
    if got and (n_nozzles is None or got[0]["open"].shape[1] == n_nozzles):
        t, lt = got[0]["stamp_ns"], np.asarray(payloads[0], np.int64)
        return _valves_table(log, topic, t, lt, got[0]["open"] != 0, checks)
    ts, lts, rows = array("q"), array("q"), []

    def row(t, msg):
        states = [bool(v) for v in msg.open]
        if n_nozzles is not None and len(states) != n_nozzles:
            raise FieldevalError(f"{where_in_log(log, topic, t)}: expected {n_nozzles} valve states (one per "
                                 f"nozzle of the pipeline's [rig].nozzle_x_m), got {len(states)}")
        if rows and len(states) != len(rows[0]):
            raise FieldevalError(f"{where_in_log(log, topic, t)}: {len(states)} valve states, earlier "
                                 f"messages had {len(rows[0])}")
        ts.append(stamp_ns(msg.header))
        lts.append(t)
        rows.append(states)

    each_message(log, topic, row, payloads)
    n_states = len(rows[0]) if rows else (n_nozzles or 0)
    t, lt = as_array(ts, np.int64), as_array(lts, np.int64)
    return _valves_table(log, topic, t, lt, np.asarray(rows, dtype=bool).reshape(len(rows), n_states), checks)


def _valves_table(log: Log, topic: str, t, lt, states: np.ndarray, checks: SignalChecks | None) -> pd.DataFrame:
    keep = _kept(log, topic, "valve command", t, lt, [], checks)
    opened = states[keep]
    n_states = states.shape[1]
    cols = {"t_ns": (t[keep], np.int64), "log_time_ns": (lt[keep], np.int64)}
    cols.update({f"open_{i}": (opened[:, i], bool) for i in range(n_states)})
    return typed_table(cols)


def read_gt_pose(log: Log, topic: str | None = None, checks: SignalChecks | None = None) -> pd.DataFrame:
    """True boom pose: t_ns (header stamp), x_m (lateral offset), y_m (= b(t)), z_m (nozzle
    height). Samples with a non-finite coordinate or an unusable stamp are dropped."""
    topic = checked_topic(log, topic, "gt_pose")
    payloads = topic_payloads(log, topic)
    got = _batch(log, topic, cdr.POSE_STAMPED, payloads)
    if got:
        t, lt = got[0]["stamp_ns"], np.asarray(payloads[0], np.int64)
        x, y, z = (got[0][f"pose.position.{c}"] for c in "xyz")
    else:
        ts, lts, xs, ys, zs = array("q"), array("q"), array("d"), array("d"), array("d")

        def row(t, msg):
            p = msg.pose.position
            x, y, z = float(p.x), float(p.y), float(p.z)
            ts.append(stamp_ns(msg.header))
            lts.append(t)
            xs.append(x)
            ys.append(y)
            zs.append(z)

        each_message(log, topic, row, payloads)
        t, lt = as_array(ts, np.int64), as_array(lts, np.int64)
        x, y, z = as_array(xs, np.float64), as_array(ys, np.float64), as_array(zs, np.float64)
    keep = _kept(log, topic, "pose", t, lt,
                 [("non_finite", ~(np.isfinite(x) & np.isfinite(y) & np.isfinite(z)))], checks)
    return typed_table({"t_ns": (t[keep], np.int64), "x_m": (x[keep], np.float64), "y_m": (y[keep], np.float64),
                   "z_m": (z[keep], np.float64)})
