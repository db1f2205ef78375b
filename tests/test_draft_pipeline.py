"""``fieldeval inspect LOG --draft-pipeline OUT.toml --like BASE.toml`` (issue 20): a pipeline for a
log in another dialect, bound from its message types and shapes, on the foreign log of
tests/foreign_log.py (expected bindings written here from what that builder wrote)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from foreign_log import FOREIGN_TOPICS, FOREIGN_TYPES, write_foreign_log

from fieldeval.config import load_pipeline
from fieldeval.errors import FieldevalError
from fieldeval.inspection import toml_string, write_draft_pipeline
from fieldeval.sections import Binding

ROOT = Path(__file__).resolve().parent.parent
ZHOU = ROOT / "pipelines" / "zhou2021.toml"
E1 = ROOT / "sample_logs" / "zhou2021_E1.mcap"
REAR = "/rear_camera/image/compressed"


def fieldeval(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fieldeval.cli", *args], capture_output=True, text=True,
                          cwd=cwd or ROOT)


@pytest.fixture(scope="module")
def foreign(tmp_path_factory):
    return write_foreign_log(E1, tmp_path_factory.mktemp("foreign"))


@pytest.fixture(scope="module")
def ambiguous(tmp_path_factory):
    return write_foreign_log(E1, tmp_path_factory.mktemp("ambiguous"), name="two_cameras", second_image_topic=REAR)


def comment_before(text: str, line_start: str) -> str:
    """The comment line right above the first line that starts with ``line_start``."""
    lines = text.splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith(line_start))
    assert lines[i - 1].startswith("# "), lines[i - 1]
    return lines[i - 1]


def test_draft_binds_every_role_of_the_foreign_log_with_its_reason(foreign, tmp_path):
    out = tmp_path / "draft.toml"
    proc = fieldeval("inspect", str(foreign.path), "--draft-pipeline", str(out), "--like", "zhou2021")
    assert proc.returncode == 0, proc.stderr
    assert "wrote" in proc.stdout and "not bound: pressure" in proc.stdout
    text = out.read_text()
    topics = tomllib.loads(text)["topics"]
    t, ty = FOREIGN_TOPICS, FOREIGN_TYPES
    assert topics == {
        "frames": t["frames"],
        "camera_info": t["camera_info"],
        "wheels": {"topic": t["wheels"], "type": ty["wheels"], "field": "pose.pose.position", "quantity": "position",
                   "unit": "m"},
        "valves": {"topic": t["valves"], "type": ty["valves"], "field": "data", "encoding": "per_nozzle"},
    }
    assert comment_before(text, "frames = ") == "# frames: the only sensor_msgs/msg/CompressedImage topic"
    assert comment_before(text, "camera_info = ") == "# camera_info: the only sensor_msgs/msg/CameraInfo topic"
    assert comment_before(text, "wheels = ").startswith("# wheels: the only nav_msgs/msg/Odometry topic")
    assert comment_before(text, "valves = ").startswith(
        "# valves: the only multi-array whose first message holds 4 entries, one per nozzle")
    # the pressure is a Float32 in bar: no unit in the type, so it is not bound, only proposed
    assert (f"# pressure: NOT BOUND: {t['pressure']} is a std_msgs/msg/Float32: its unit is not stated by the type, "
            "set unit") in text
    ready = f'# pressure = {{ topic = "{t["pressure"]}", type = "std_msgs/msg/Float32", field = "data", unit = "?" }}'
    assert ready in text.splitlines()
    assert "# gt_plants: NOT BOUND: no ground-truth plants in the log" in text
    # every other section as BASE has it; the pipeline named after the log
    base, draft = tomllib.loads(ZHOU.read_text()), tomllib.loads(text)
    assert {k: v for k, v in draft.items() if k not in ("topics", "pipeline")} == \
        {k: v for k, v in base.items() if k not in ("topics", "pipeline")}
    assert draft["pipeline"] == {**base["pipeline"], "name": "foreign (draft like zhou2021)"}
    assert "# Zhou's red reference line" in text and "# Zhou's h" in text          # BASE's comments kept
    cfg = load_pipeline(out)
    assert cfg.topics.wheels == Binding(role="wheels", topic=t["wheels"], type=ty["wheels"], field="pose.pose.position",
                                        quantity="position", unit="m")
    assert cfg.rig == load_pipeline(ZHOU).rig


def test_an_ambiguous_log_gets_a_comment_and_ready_lines(ambiguous, tmp_path):
    out = tmp_path / "draft.toml"
    write_draft_pipeline(ambiguous.path, out, "zhou2021")
    text = out.read_text()
    assert "frames" not in tomllib.loads(text)["topics"]
    assert (f"# frames: NOT BOUND: 2 CompressedImage topics: {FOREIGN_TOPICS['frames']}, {REAR}; choose one"
            in text.splitlines())
    for topic in (FOREIGN_TOPICS["frames"], REAR):
        assert f'# frames = "{topic}"' in text.splitlines()
    load_pipeline(out)                                   # loads as it is (frames keeps its default topic)


def test_the_native_log_binds_its_own_types(tmp_path):
    out = tmp_path / "native.toml"
    drafts = {d.role: d for d in write_draft_pipeline(E1, out, ZHOU)}
    topics = tomllib.loads(out.read_text())["topics"]
    assert topics["wheels"] == {"topic": "/wheel/joint_states", "type": "sensor_msgs/msg/JointState",
                                "field": "position", "quantity": "wheel_angle", "unit": "rad"}
    assert topics["pressure"] == {"topic": "/boom/pressure", "type": "sensor_msgs/msg/FluidPressure",
                                  "field": "fluid_pressure", "unit": "Pa"}
    assert topics["valves"] == {"topic": "/valves/command", "type": "fieldeval_msgs/msg/ValveCommand", "field": "open",
                                "encoding": "valve_command"}
    assert {r: topics[r] for r in ("gt_plants", "gt_boxes", "gt_stains", "gt_pose", "pump")} == {
        "gt_plants": "/ground_truth/plants", "gt_boxes": "/ground_truth/boxes", "gt_stains": "/ground_truth/stains",
        "gt_pose": "/ground_truth/boom_pose", "pump": "/pump/command"}
    assert "with BASE's wheel joints wheel_left_joint, wheel_right_joint" in drafts["wheels"].why
    assert drafts["pressure"].why == "the only sensor_msgs/msg/FluidPressure topic (Pa by its type)"
    assert drafts["gt_plants"].why == "its first message is fieldeval/ground_truth_plants/1 JSON"
    load_pipeline(out)


def test_a_multi_array_of_another_length_is_not_bound(foreign, tmp_path):
    base = tmp_path / "five.toml"
    base.write_text(ZHOU.read_text().replace("nozzle_x_m = [-0.375, -0.125, 0.125, 0.375]",
                                             "nozzle_x_m = [-0.5, -0.25, 0.0, 0.25, 0.5]"))
    out = tmp_path / "draft.toml"
    drafts = {d.role: d for d in write_draft_pipeline(foreign.path, out, base)}
    assert not drafts["valves"].bound
    assert f"{FOREIGN_TOPICS['valves']} holds 4 entries, BASE has 5 nozzles" in drafts["valves"].why
    assert "valves" not in tomllib.loads(out.read_text())["topics"]


def test_an_existing_file_is_replaced_only_with_force(foreign, tmp_path):
    out = tmp_path / "draft.toml"
    out.write_text("# mine\n")
    proc = fieldeval("inspect", str(foreign.path), "--draft-pipeline", str(out), "--like", "zhou2021")
    errors = [ln for ln in proc.stderr.splitlines() if "error:" in ln]
    assert proc.returncode == 2 and len(errors) == 1 and "Traceback" not in proc.stderr
    assert "the file exists; pass --force to replace it" in errors[0]
    assert out.read_text() == "# mine\n"
    proc = fieldeval("inspect", str(foreign.path), "--draft-pipeline", str(out), "--like", "zhou2021", "--force")
    assert proc.returncode == 0, proc.stderr
    load_pipeline(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["draft.toml"]          # no temporary file left
    proc = fieldeval("inspect", str(foreign.path), "--draft-pipeline", str(tmp_path / "x.toml"))
    assert proc.returncode == 2 and "--draft-pipeline needs --like BASE.toml" in proc.stderr
    with pytest.raises(FieldevalError, match=r"pipeline file nope\.toml does not exist"):
        write_draft_pipeline(foreign.path, tmp_path / "y.toml", "nope.toml")
    assert not (tmp_path / "y.toml").exists()


def test_toml_strings_escape_what_toml_requires():
    s = 'a"b\\c\x01\x7f\u00e9\U0001F600'
    assert tomllib.loads(f"k = {toml_string(s)}")["k"] == s
