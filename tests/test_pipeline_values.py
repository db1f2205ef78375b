"""Every number of a pipeline file checked (fieldeval issue 10, item 3): finite, positive where
it must be, in range; a valve fit refused when it cannot be a valve's timing; unreadable files
refused. Each is one FieldevalError line naming file, line and key (or file and value)."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest

from fieldeval.config import load_pipeline
from fieldeval.errors import FieldevalError
from fieldeval.hydraulics.valve_rsm import TERMS

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = (ROOT / "pipelines" / "zhou2021.toml").read_text()


def with_value(section: str, key: str, value: str, text: str = SHIPPED) -> tuple[str, int]:
    """``text`` with ``key = value`` in ``[section]`` (replaced, or added after the header)
    and the 1-based line it is on."""
    lines = text.splitlines()
    start = lines.index(f"[{section}]")
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("[")), len(lines))
    for i in range(start + 1, end):
        if re.match(rf"\s*{re.escape(key)}\s*=", lines[i]):
            lines[i] = f"{key} = {value}"
            break
    else:
        i = start + 1
        lines.insert(i, f"{key} = {value}")
    return "\n".join(lines) + "\n", i + 1


def load_error(tmp_path: Path, text: str) -> str:
    path = tmp_path / "p.toml"
    path.write_text(text)
    with pytest.raises(FieldevalError) as exc:
        load_pipeline(path)
    line = str(exc.value)
    assert "\n" not in line and line.startswith(str(path))
    return line


@pytest.mark.parametrize("section, key, value", [
    ("rig", "camera_height_m", "nan"),
    ("rig", "camera_tilt_deg", "inf"),
    ("rig", "wheel_radius_m", "+inf"),
    ("rig", "pattern_length_m", "-nan"),
    ("schedule", "margin_m", "nan"),
    ("schedule", "droplet_speed_m_s", "inf"),
    ("actuate", "nozzle_flow_lpm", "nan"),
    ("actuate", "nominal_pressure_pa", "inf"),
    ("actuate", "command_latency_s", "-inf"),
    ("evaluate", "detection_iou", "nan"),
    ("control", "relief_crack_frac", "inf"),
])
def test_non_finite_numbers_are_refused_with_file_line_key(tmp_path, section, key, value):
    text, line_no = with_value(section, key, value)
    line = load_error(tmp_path, text)
    assert f"p.toml:{line_no}: [{section}].{key}: " in line and "is not a finite number" in line


def test_non_finite_array_item(tmp_path):
    text, line_no = with_value("rig", "nozzle_x_m", "[-0.375, -0.125, nan, 0.375]")
    assert f"p.toml:{line_no}: [rig].nozzle_x_m[2]: nan is not a finite number" in load_error(tmp_path, text)


@pytest.mark.parametrize("section, key, value, message", [
    ("rig", "camera_height_m", "0.0", "less than or equal to the minimum of 0"),
    ("rig", "wheel_radius_m", "-0.3", "less than or equal to the minimum of 0"),
    ("rig", "camera_tilt_deg", "95.0", "greater than the maximum"),
    ("rig", "camera_tilt_deg", "-90.0", "less than the minimum"),
    ("rig", "camera_matrix", "[0.0, 230.0, 159.5, 119.5]", "less than or equal to the minimum of 0"),
    ("schedule", "droplet_speed_m_s", "0.0", "less than or equal to the minimum of 0"),
    ("schedule", "command_latency_s", "-0.001", "less than the minimum of 0"),
    ("schedule", "speed_window_s", "0.0", "less than or equal to the minimum of 0"),
    ("schedule", "valve_open_s", "1.5", "greater than the maximum of 1"),
    ("actuate", "nozzle_flow_lpm", "0.0", "less than or equal to the minimum of 0"),
    ("actuate", "nominal_pressure_pa", "-1.0", "less than or equal to the minimum of 0"),
    ("actuate", "flow_grid_hz", "1e7", "greater than the maximum of 10000"),
    ("actuate", "valve_close_s", "-0.5", "less than the minimum of 0"),
    ("evaluate", "bootstrap_samples", "1000000000", "greater than the maximum"),
])
def test_out_of_range_numbers_are_refused(tmp_path, section, key, value, message):
    text, line_no = with_value(section, key, value)
    line = load_error(tmp_path, text)
    assert f"p.toml:{line_no}: [{section}].{key}" in line and message in line


def _fit(y1_b0_ms: float, y2_b0_ms: float, **override) -> dict:
    """A `fieldeval valve fit --json` result whose surfaces are the constants b0 (ms)."""
    zero = {t: 0.0 for t in TERMS}
    fit = {"optimum": {"voltage_v": 12.0, "initial_pulse_ms": 15.0, "hold_duty_pct": 5.0},
           "models": {"y1_ms": {"coefficients": {**zero, "b0": y1_b0_ms}},
                      "y2_ms": {"coefficients": {**zero, "b0": y2_b0_ms}}}}
    for path, value in override.items():
        node = fit
        *head, last = path.split("__")
        for k in head:
            node = node[k]
        node[last] = value
    return fit


def _fit_pipeline(tmp_path: Path, fit_text: str | bytes, section: str = "actuate") -> tuple[Path, int]:
    fit = tmp_path / "fit.json"
    fit.write_bytes(fit_text if isinstance(fit_text, bytes) else fit_text.encode())
    text, line_no = with_value(section, "valve_fit", '"fit.json"')
    (tmp_path / "p.toml").write_text(text)
    return tmp_path / "p.toml", line_no


@pytest.mark.parametrize("section", ["schedule", "actuate"])
def test_a_sound_fit_sets_the_timing(tmp_path, section):
    path, _ = _fit_pipeline(tmp_path, json.dumps(_fit(45.0, 30.0)), section)
    cfg = load_pipeline(path).to_dict()
    assert cfg[section]["valve_open_s"] == pytest.approx(0.045, abs=1e-15)
    assert cfg[section]["valve_close_s"] == pytest.approx(0.030, abs=1e-15)


@pytest.mark.parametrize("fit, message", [
    (_fit(45.0, 30.0, models__y1_ms__coefficients__b2=float("nan")),
     "models.y1_ms.coefficients.b2 = nan, expected a finite number"),
    (_fit(45.0, 30.0, optimum__voltage_v=float("inf")), "optimum.voltage_v = inf, expected a finite number"),
    (_fit(-500.0, 30.0), "the fit gives Y1 = -0.5 s"),
    (_fit(45.0, 2500.0), "the fit gives Y2 = 2.5 s"),
    (_fit(45.0, 30.0, models__y2_ms__coefficients__b0="fast"), "b0 = 'fast', expected a finite number"),
])
def test_a_fit_that_is_no_valve_is_refused(tmp_path, fit, message):
    path, line_no = _fit_pipeline(tmp_path, json.dumps(fit))
    with pytest.raises(FieldevalError) as exc:
        load_pipeline(path)
    line = str(exc.value)
    assert "\n" not in line and f"p.toml:{line_no}: [actuate].valve_fit: " in line
    assert str(tmp_path / "fit.json") in line and message in line


def test_a_fit_missing_its_models_is_refused(tmp_path):
    path, _ = _fit_pipeline(tmp_path, json.dumps({"optimum": {}}))
    with pytest.raises(FieldevalError, match=r"fit.json is not a `fieldeval valve fit --json` result \(KeyError"):
        load_pipeline(path)


def test_fit_file_that_is_a_directory_fifo_or_not_utf8(tmp_path):
    text, line_no = with_value("actuate", "valve_fit", '"fit.json"')
    (tmp_path / "p.toml").write_text(text)
    (tmp_path / "fit.json").mkdir()
    with pytest.raises(FieldevalError, match=rf"p.toml:{line_no}: \[actuate\].valve_fit: .*fit.json is not a "
                                             "regular file"):
        load_pipeline(tmp_path / "p.toml")
    (tmp_path / "fit.json").rmdir()
    os.mkfifo(tmp_path / "fit.json")            # reading it would block for ever
    with pytest.raises(FieldevalError, match="is not a regular file"):
        load_pipeline(tmp_path / "p.toml")
    (tmp_path / "fit.json").unlink()
    (tmp_path / "fit.json").write_bytes(b'{"optimum": "\xff\xfe"}')
    with pytest.raises(FieldevalError, match=r"fit.json is not UTF-8 text \(byte 13"):
        load_pipeline(tmp_path / "p.toml")


def test_pipeline_file_not_utf8_directory_or_fifo(tmp_path):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(SHIPPED.replace("# Zhou", "# Zh\xf6u").encode("latin-1"))
    with pytest.raises(FieldevalError) as exc:
        load_pipeline(bad)
    assert "\n" not in str(exc.value) and f"pipeline file {bad} is not UTF-8 text" in str(exc.value)
    with pytest.raises(FieldevalError, match="is not a regular file"):
        load_pipeline(tmp_path)
    os.mkfifo(tmp_path / "fifo.toml")
    with pytest.raises(FieldevalError, match="is not a regular file"):
        load_pipeline(tmp_path / "fifo.toml")


def test_cli_prints_one_line_for_a_nan_height(tmp_path):
    from test_cli import fieldeval, one_line_error

    text, line_no = with_value("rig", "camera_height_m", "nan")
    (tmp_path / "p.toml").write_text(text)
    line = one_line_error(fieldeval("run", str(ROOT / "sample_logs" / "zhou2021_E2.mcap"), "--pipeline",
                                    str(tmp_path / "p.toml"), "--out", str(tmp_path / "o")))
    assert f"p.toml:{line_no}: [rig].camera_height_m: nan is not a finite number" in line
