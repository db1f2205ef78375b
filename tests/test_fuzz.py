"""Property-based fuzzing (hypothesis) of the log readers, the pipeline parser and the
ground-truth parsers: whatever the input, they may raise only ``FieldevalError`` and warn
only with fieldeval's own warning classes; what they accept must be sane (finite numbers,
ordered extents).

Targets: mutated MCAP bytes (bit flips, byte overwrites, truncation, deletions, splices of
another log's bytes) through ``open_log`` + every message + every role reader; the same for
mutated ROS 2 sqlite bags and ROS 1 bags; pipeline TOML (values replaced by arbitrary TOML
literals, text mutations, raw bytes) through ``load_pipeline``; ground-truth JSON
(``validate_gt`` on arbitrary JSON values and schema-shaped objects, ``_parse_gt`` on
mutated text, ``read_gt_sidecar`` on mutated files).

CI: a few dozen examples per target, ``derandomize=True`` (the whole file < 60 s). A long
session: ``FIELDEVAL_FUZZ_EXAMPLES=N`` examples per target, random seeds; with
``FIELDEVAL_FUZZ_COLLECT=report.json`` failures are collected (not raised, so the search
goes on past the first one) and written to that file with the input count per target and,
per distinct failure (exception type and where it was raised), the smallest input seen.
The hypothesis example database is off (nothing is written into the repository).
"""

from __future__ import annotations

import atexit
import json
import math
import os
import re
import resource
import shutil
import signal
import tempfile
import traceback
import warnings
from collections import Counter
from collections.abc import Callable
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import hostile as h
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from logfactory import make_tiny_log, write_mcap, write_rosbag1, write_rosbag2

from fieldeval.config import load_pipeline
from fieldeval.errors import FieldevalError
from fieldeval.logs import ground_truth, images, roles, signals
from fieldeval.logs.reader import open_log

EXAMPLES = int(os.environ.get("FIELDEVAL_FUZZ_EXAMPLES", "0"))
COLLECT = os.environ.get("FIELDEVAL_FUZZ_COLLECT")
HANG_S = 20.0

SETTINGS = settings(
    max_examples=EXAMPLES or 30,
    derandomize=not EXAMPLES,
    database=None,
    deadline=None,
    print_blob=False,
    suppress_health_check=list(HealthCheck),
)

COUNTS: Counter[str] = Counter()
FAILURES: dict[tuple[str, str, str], dict] = {}
TMP = Path(tempfile.mkdtemp(prefix="fieldeval-fuzz-"))
atexit.register(shutil.rmtree, TMP, True)


# --------------------------------------------------------------------------------------
# the property: only fieldeval's own errors and warnings


class Hang(BaseException):
    """An example ran longer than HANG_S (raised from a SIGALRM handler)."""


@contextmanager
def _time_limit(seconds: float):
    def on_alarm(signum, frame):
        raise Hang(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _own_warning(w: warnings.WarningMessage) -> bool:
    return (w.category.__module__.startswith("fieldeval")
            or issubclass(w.category, (DeprecationWarning, PendingDeprecationWarning, ResourceWarning)))


def _where(exc: BaseException) -> str:
    """Where the exception was raised: the innermost frame, and the innermost fieldeval frame."""
    tb = traceback.extract_tb(exc.__traceback__)
    if not tb:
        return "?"
    last = tb[-1]
    here = f"{_short(last.filename)}:{last.lineno} {last.name}"
    ours = [f for f in tb if "/fieldeval/" in f.filename and "/tests/" not in f.filename]
    if ours and ours[-1] is not last:
        here += f" (from {_short(ours[-1].filename)}:{ours[-1].lineno} {ours[-1].name})"
    return here


def _short(path: str) -> str:
    for marker in ("/site-packages/", "/work/main/", "/lib/python3.11/"):
        if marker in path:
            return path.split(marker, 1)[1]
    return path


class Unsane(AssertionError):
    """The target accepted an input and returned something it must not (NaN, inf, ...)."""


def check(target: str, describe: Callable[[], str], size: int, fn: Callable[[], Any]) -> None:
    """Run ``fn``; any exception but FieldevalError, any foreign warning, a hang or an
    insane result is a failure (raised, or collected in FIELDEVAL_FUZZ_COLLECT mode)."""
    COUNTS[target] += 1
    problem: BaseException | None = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            with _time_limit(HANG_S):
                fn()
        except FieldevalError as exc:
            if "\n" in str(exc).strip():
                problem = AssertionError(f"FieldevalError of several lines: {str(exc)[:300]!r}")
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:          # noqa: BLE001 - that is the property
            problem = exc
    foreign = [w for w in caught if not _own_warning(w)]
    if problem is None and foreign:
        w = foreign[0]
        problem = AssertionError(f"foreign warning {w.category.__name__}: {w.message} "
                                 f"({_short(w.filename)}:{w.lineno})")
        where = f"{_short(w.filename)}:{w.lineno}"
    elif problem is not None:
        where = _where(problem)
    if problem is None:
        return
    if not COLLECT:
        raise AssertionError(f"{target}: {type(problem).__name__}: {str(problem)[:500]} at {where}\n"
                             f"input: {describe()}") from (problem if isinstance(problem, Exception) else None)
    key = (target, type(problem).__name__, re.sub(r":\d+ ", ": ", where) if "warning" in str(problem) else where)
    seen = FAILURES.get(key)
    if seen is None or size < seen["size"]:
        FAILURES[key] = {"target": target, "exception": type(problem).__name__,
                         "message": str(problem)[:400], "where": where, "size": size,
                         "input": describe()[:2000], "count": (seen or {}).get("count", 0) + 1}
    else:
        seen["count"] += 1


@pytest.fixture(scope="module", autouse=True)
def _report():
    """Bound the address space while fuzzing (an absurd allocation becomes a MemoryError,
    not an OOM kill), and write the collected report at the end."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    vm_kb = next(int(ln.split()[1]) for ln in Path("/proc/self/status").read_text().splitlines() if ln.startswith("VmSize:"))
    limit = vm_kb * 1024 + 6 * 2**30
    if hard == resource.RLIM_INFINITY or limit < hard:
        resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    yield
    resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
    if COLLECT:
        Path(COLLECT).write_text(json.dumps({"examples_per_target": dict(COUNTS),
                                             "total": sum(COUNTS.values()),
                                             "failures": sorted(FAILURES.values(), key=lambda f: (f["target"], f["where"]))},
                                            indent=1))


# --------------------------------------------------------------------------------------
# byte mutations


@st.composite
def mutations(draw, n: int, other: bytes, max_ops: int = 4) -> list[tuple]:
    """Edit operations on a buffer of ``n`` bytes (positions drawn inside it)."""
    ops = []
    for _ in range(draw(st.integers(1, max_ops))):
        kind = draw(st.sampled_from(["flip", "set", "truncate", "delete", "splice", "insert", "zero"]))
        at = draw(st.integers(0, max(n - 1, 0)))
        if kind == "flip":
            ops.append(("flip", at, draw(st.integers(0, 7))))
        elif kind == "set":
            ops.append(("set", at, draw(st.sampled_from([0x00, 0xFF, 0x7F, 0x80, 0x01])) if draw(st.booleans())
                        else draw(st.integers(0, 255))))
        elif kind == "truncate":
            ops.append(("truncate", at))
        elif kind == "delete":
            ops.append(("delete", at, draw(st.integers(1, 64))))
        elif kind == "splice":
            src = draw(st.integers(0, max(len(other) - 1, 0)))
            ops.append(("splice", at, src, draw(st.integers(1, 512))))
        elif kind == "insert":
            ops.append(("insert", at, draw(st.binary(min_size=1, max_size=16))))
        else:
            ops.append(("zero", at, draw(st.integers(1, 16))))
    return ops


def apply(data: bytes, ops: list[tuple], other: bytes) -> bytes:
    b = bytearray(data)
    for op in ops:
        at = min(op[1], max(len(b) - 1, 0))
        if not b:
            break
        if op[0] == "flip":
            b[at] ^= 1 << op[2]
        elif op[0] == "set":
            b[at] = op[2]
        elif op[0] == "truncate":
            del b[at:]
        elif op[0] == "delete":
            del b[at:at + op[2]]
        elif op[0] == "splice":
            b[at:at] = other[op[2]:op[2] + op[3]]
        elif op[0] == "insert":
            b[at:at] = op[2]
        elif op[0] == "zero":
            b[at:at + op[2]] = bytes(len(b[at:at + op[2]]))
    return bytes(b)


# --------------------------------------------------------------------------------------
# small logs to mutate

_TINY = make_tiny_log(6, width=32, height=24, seed=3)
_OTHER = make_tiny_log(4, width=16, height=12, seed=9, n_nozzles=3)


def _built(name: str, write: Callable[[Path], Path]) -> Path:
    p = TMP / "base" / name
    p.parent.mkdir(exist_ok=True)
    if not p.exists():
        write(p)
    return p


MCAP_BASE = _built("tiny.mcap", lambda p: write_mcap(p, _TINY, chunk_size=2048)).read_bytes()
MCAP_OTHER = _built("other.mcap", lambda p: write_mcap(p, _OTHER, chunk_size=1024)).read_bytes()
ROS1_BASE = _built("tiny.bag", lambda p: write_rosbag1(p, _TINY)).read_bytes()
_BAG2 = _built("tiny_bag2", lambda p: write_rosbag2(p, _TINY))
DB3_NAME = next(p.name for p in _BAG2.iterdir() if p.suffix == ".db3")
DB3_BASE = (_BAG2 / DB3_NAME).read_bytes()
BAG2_YAML = (_BAG2 / "metadata.yaml").read_text()

READERS = {
    "wheels": signals.read_wheels, "pressure": signals.read_pressure, "pump": signals.read_pump,
    "valves": signals.read_valves, "camera_info": signals.read_camera_info, "gt_plants": ground_truth.read_gt_plants,
    "gt_boxes": ground_truth.read_gt_boxes, "gt_pose": signals.read_gt_pose, "gt_stains": ground_truth.read_gt_stains,
}


def read_everything(path: Path) -> None:
    """What a replay does with a log: open, list, decode every message, read every role."""
    with open_log(path) as log:
        log.topics()
        log.metadata()
        log.damage_report()
        steps = [lambda: [None for _ in log.messages()], lambda: roles.topic_stats(log),
                 lambda: [None for _ in images.iter_frames(log)] if roles.resolve_roles(log)["frames"] else None]
        present = roles.resolve_roles(log)
        steps += [(lambda r=r, t=t: READERS[r](log, t)) for r, t in present.items() if t and r in READERS]
        for step in steps:
            with suppress(FieldevalError):
                step()


def _fresh(name: str) -> Path:
    d = Path(tempfile.mkdtemp(dir=TMP))
    return d / name


# --------------------------------------------------------------------------------------
# log readers


@SETTINGS
@given(st.data())
def test_mutated_mcap(data):
    ops = data.draw(mutations(len(MCAP_BASE), MCAP_OTHER, max_ops=3))
    blob = apply(MCAP_BASE, ops, MCAP_OTHER)
    path = _fresh("log.mcap")
    path.write_bytes(blob)
    try:
        check("mcap bytes", lambda: f"tiny MCAP ({len(MCAP_BASE)} B) with {ops}", len(ops), lambda: read_everything(path))
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)


@SETTINGS
@given(st.data())
def test_mutated_ros2_bag(data):
    in_yaml = data.draw(st.booleans())
    d = _fresh("bag")
    d.mkdir()
    if in_yaml:
        text = BAG2_YAML.encode()
        ops = data.draw(mutations(len(text), text, max_ops=2))
        (d / "metadata.yaml").write_bytes(apply(text, ops, text))
        (d / DB3_NAME).write_bytes(DB3_BASE)
    else:
        ops = data.draw(mutations(len(DB3_BASE), DB3_BASE, max_ops=3))
        (d / "metadata.yaml").write_text(BAG2_YAML)
        (d / DB3_NAME).write_bytes(apply(DB3_BASE, ops, DB3_BASE))
    try:
        check("ros2 sqlite bag", lambda: f"tiny ROS 2 bag, {'metadata.yaml' if in_yaml else DB3_NAME} with {ops}",
              len(ops), lambda: read_everything(d))
    finally:
        shutil.rmtree(d.parent, ignore_errors=True)


@SETTINGS
@given(st.data())
def test_mutated_ros1_bag(data):
    ops = data.draw(mutations(len(ROS1_BASE), ROS1_BASE, max_ops=3))
    path = _fresh("log.bag")
    path.write_bytes(apply(ROS1_BASE, ops, ROS1_BASE))
    try:
        check("ros1 bag", lambda: f"tiny ROS 1 bag ({len(ROS1_BASE)} B) with {ops}", len(ops),
              lambda: read_everything(path))
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)


# --------------------------------------------------------------------------------------
# pipeline files

PIPELINE_TEXT = h.pipeline_text("zhou2021.toml")
NASIR_TEXT = h.pipeline_text("nasir2023.toml")
_KEYS = [(sec, key) for sec, body in __import__("tomllib").loads(PIPELINE_TEXT).items() if isinstance(body, dict)
         for key in body] + [("actuate", "flow_grid_hz"), ("schedule", "valve_fit"), ("schedule", "min_open_s"),
                             ("detect", "model"), ("control", "controllers"), ("deposition", "enabled")]

_FLOAT_TEXT = st.one_of(
    st.sampled_from(["nan", "+nan", "-nan", "inf", "+inf", "-inf", "0.0", "-0.0", "1e308", "1e-320", "-1e9",
                     "1e7", "5e-324", "90.0", "-90.0", "89.9999"]),
    st.floats(allow_nan=False, allow_infinity=False).map(repr),
)
_INT_TEXT = st.one_of(st.integers(-2**70, 2**70).map(str), st.sampled_from(["0", "-1", "1", "0x7fffffff", "9" * 30]))
_STR_TEXT = st.one_of(st.text(max_size=12).map(json.dumps),
                      st.sampled_from(['"/dev/zero"', '"/proc/self/mem"', '"."', '"/"', '"../../etc/passwd"',
                                       '"fit.json"', '"zhou2021.toml"', '""']))
_SCALAR = st.one_of(_FLOAT_TEXT, _INT_TEXT, _STR_TEXT, st.sampled_from(["true", "false", "1979-05-27T07:32:00Z"]))
TOML_VALUE = st.recursive(_SCALAR, lambda inner: st.one_of(
    st.lists(inner, max_size=5).map(lambda xs: "[" + ", ".join(xs) + "]"),
    st.dictionaries(st.sampled_from(["a", "x_m", "enabled", "b0"]), inner, max_size=3).map(
        lambda d: "{" + ", ".join(f"{k} = {v}" for k, v in d.items()) + "}")), max_leaves=6)


def _finite_everywhere(obj: Any, who: str, path: str = "") -> None:
    if isinstance(obj, float) and not math.isfinite(obj):
        raise Unsane(f"{who} accepted a non-finite number at {path or '(top)'}: {obj}")
    if isinstance(obj, dict):
        for k, v in obj.items():
            _finite_everywhere(v, who, f"{path}.{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _finite_everywhere(v, who, f"{path}[{i}]")


def _load_and_check(path: Path) -> None:
    cfg = load_pipeline(path).to_dict()
    _finite_everywhere(cfg, "load_pipeline")
    rig = cfg["rig"]
    for key in ("camera_height_m", "wheel_radius_m"):
        if key in rig and not rig[key] > 0:
            raise Unsane(f"load_pipeline accepted [rig].{key} = {rig[key]}")
    if not -90 < rig.get("camera_tilt_deg", 0.0) < 90:
        raise Unsane(f"load_pipeline accepted [rig].camera_tilt_deg = {rig['camera_tilt_deg']}")


@SETTINGS
@given(st.lists(st.tuples(st.sampled_from(_KEYS), TOML_VALUE), min_size=1, max_size=3), st.booleans())
def test_pipeline_values(changes, nasir):
    text = NASIR_TEXT if nasir else PIPELINE_TEXT
    for (section, key), value in changes:
        if f"[{section}]" not in text:
            text += f"\n[{section}]\n"
        text = h.set_key(text, section, key, value)
    path = _fresh("pipe.toml")
    path.write_text(text, encoding="utf-8")
    try:
        check("pipeline values", lambda: f"{'nasir2023' if nasir else 'zhou2021'}.toml with "
              + "; ".join(f"[{s}].{k} = {v}" for (s, k), v in changes), sum(len(v) for _, v in changes),
              lambda: _load_and_check(path))
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)


@SETTINGS
@given(st.data())
def test_pipeline_text(data):
    raw = PIPELINE_TEXT.encode()
    if data.draw(st.booleans()):
        ops = data.draw(mutations(len(raw), raw, max_ops=3))
        blob = apply(raw, ops, raw)
        describe = f"zhou2021.toml bytes with {ops}"
    else:
        blob = data.draw(st.binary(max_size=200))
        describe = f"raw bytes {blob!r}"
    path = _fresh("pipe.toml")
    path.write_bytes(blob)
    try:
        check("pipeline text", lambda: describe, len(blob), lambda: _load_and_check(path))
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)


# --------------------------------------------------------------------------------------
# ground-truth JSON

ROLE_KEYS = {
    "gt_plants": ("plants", {"id": "int", "row": "int", "x_min_m": "num", "x_max_m": "num", "y_min_m": "num",
                             "y_max_m": "num"}),
    "gt_boxes": ("boxes", {"plant_id": "int", "x_min_px": "num", "y_min_px": "num", "x_max_px": "num",
                           "y_max_px": "num", "truncated": "bool"}),
    "gt_stains": ("stains", {"nozzle": "int", "y_start_m": "num", "y_end_m": "num"}),
}
SCHEMA_IDS = {"gt_plants": "fieldeval/ground_truth_plants/1", "gt_boxes": "fieldeval/ground_truth_boxes/1",
              "gt_stains": "fieldeval/ground_truth_stains/1"}
JSON_NUM_TEXT = st.one_of(st.floats(allow_nan=False, allow_infinity=False).map(repr),
                          st.integers(-2**64, 2**64).map(str),
                          st.sampled_from(["1e400", "-1e400", "1e-400", "-0", "NaN", "Infinity", "-Infinity", "0e0"]))
JSON_ANY_TEXT = st.recursive(
    st.one_of(JSON_NUM_TEXT, st.text(max_size=8).map(json.dumps), st.sampled_from(["true", "false", "null"])),
    lambda inner: st.one_of(st.lists(inner, max_size=4).map(lambda xs: "[" + ",".join(xs) + "]"),
                            st.dictionaries(st.text(max_size=6), inner, max_size=4).map(
                                lambda d: "{" + ",".join(f"{json.dumps(k)}:{v}" for k, v in d.items()) + "}")),
    max_leaves=8)


@st.composite
def gt_text(draw) -> tuple[str, str]:
    """(role, JSON text): a schema-shaped ground-truth document whose values are drawn from
    any JSON number text (1e400, huge integers, ...), sometimes of the wrong kind."""
    role = draw(st.sampled_from(sorted(ROLE_KEYS)))
    key, fields = ROLE_KEYS[role]
    items = []
    for _ in range(draw(st.integers(0, 3))):
        parts = []
        for name, kind in fields.items():
            if draw(st.integers(0, 9)) == 0:
                continue                                   # a missing field now and then
            if draw(st.integers(0, 9)) == 0:
                value = draw(JSON_ANY_TEXT)                # a wrong kind now and then
            elif kind == "bool":
                value = draw(st.sampled_from(["true", "false"]))
            elif kind == "int" and draw(st.booleans()):
                value = str(draw(st.integers(0, 7)))           # mostly valid ids, so the numbers get checked
            else:
                value = draw(JSON_NUM_TEXT)
            parts.append(f'"{name}": {value}')
        items.append("{" + ", ".join(parts) + "}")
    extra = f', "frame_stamp_ns": {draw(JSON_NUM_TEXT)}' if role == "gt_boxes" else ""
    schema = SCHEMA_IDS[role] if draw(st.integers(0, 9)) else draw(st.sampled_from(list(SCHEMA_IDS.values())))
    return role, f'{{"schema": "{schema}"{extra}, "{key}": [{", ".join(items)}]}}'


def _sane_gt(obj: Any, role: str) -> None:
    """What a ground-truth parser accepted: finite numbers, extents in order."""
    _finite_everywhere(obj, "the ground-truth parser")
    key, _ = ROLE_KEYS[role]
    pairs = {"gt_plants": [("x_min_m", "x_max_m"), ("y_min_m", "y_max_m")],
             "gt_boxes": [("x_min_px", "x_max_px"), ("y_min_px", "y_max_px")],
             "gt_stains": [("y_start_m", "y_end_m")]}[role]
    for i, item in enumerate(obj[key]):
        for lo, hi in pairs:
            if not item[lo] <= item[hi]:
                raise Unsane(f"accepted {key}[{i}]: {lo} = {item[lo]}, {hi} = {item[hi]}")


def _finite_tables(role: str, table) -> None:
    import numpy as np

    for col in table.columns:
        v = table[col].to_numpy()
        if v.dtype.kind == "f" and not np.isfinite(v).all():
            raise Unsane(f"read_gt_sidecar returned a {role} table with non-finite {col}: {v.tolist()[:5]}")


@SETTINGS
@given(gt_text())
@example(("gt_stains", '{"schema": "fieldeval/ground_truth_stains/1", '
                       '"stains": [{"nozzle": 1, "y_start_m": -1e400, "y_end_m": 1e400}]}'))   # found by the long session
def test_gt_parse_text(role_text):
    role, text = role_text
    check("gt _parse_gt", lambda: f"{role}: {text}", len(text),
          lambda: _sane_gt(ground_truth.parse_gt(text, role, "fuzz"), role))


@SETTINGS
@given(st.sampled_from(sorted(ROLE_KEYS)), JSON_ANY_TEXT)
def test_gt_validate_any_json(role, text):
    obj = json.loads(text, parse_constant=lambda c: None)
    if isinstance(obj, dict) and obj:
        obj.setdefault("schema", SCHEMA_IDS[role])
    check("gt validate_gt", lambda: f"{role}: {text}", len(text), lambda: _sane_gt(ground_truth.validate_gt(obj, role, "fuzz"), role))


@SETTINGS
@given(gt_text(), st.sampled_from([".json", ".jsonl", ".txt"]), st.data())
def test_gt_sidecar_file(role_text, suffix, data):
    role, text = role_text
    raw = (text if suffix != ".jsonl" else text + "\n" + text).encode()
    how = data.draw(st.sampled_from(["as is", "mutated", "array", "latin-1", "deep"]))
    if how == "mutated":
        ops = data.draw(mutations(len(raw), raw, max_ops=2))
        raw = apply(raw, ops, raw)
    elif how == "array":
        raw = b"[" + raw.replace(b"\n", b",") + b"]"
    elif how == "latin-1":
        raw = raw.replace(b"fuzz", b"\xe9") + b" \xe9"
    elif how == "deep":
        depth = data.draw(st.integers(100, 100_000))
        raw = b"[" * depth + b"]" * depth
    path = _fresh("truth" + suffix)
    path.write_bytes(raw)

    def target():
        role_found, table = ground_truth.read_gt_sidecar(path)
        _finite_tables(role_found, table)

    try:
        check("gt read_gt_sidecar", lambda: f"{suffix} file ({how}) {raw[:300]!r}", len(raw), target)
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)
