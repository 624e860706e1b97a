"""Hard bounds on the robot config: no file can switch a safety check off, and a value outside its bound fails to
load with one line naming the file, the key and the bound. Also :func:`departures` from the packaged config."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import pytest

from masq_deploy.cli import main
from masq_deploy.config import (
    BOUNDS,
    CONFIG_DIR,
    GO2_POS_MAX,
    GO2_POS_MIN,
    GO2_TAU_MAX,
    GO2_VEL_MAX,
    GainsSection,
    JointsSection,
    RobotConfig,
    SafetySection,
    departures,
    load_robot_config,
)
from masq_deploy.errors import ConfigError

GO2 = CONFIG_DIR / "go2.toml"


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    text = GO2.read_text()
    assert re.search(old, text, flags=re.M), old
    path = tmp_path / "go2_unsafe.toml"
    path.write_text(re.sub(old, new, text, count=1, flags=re.M))
    return path


def _refused(tmp_path: Path, old: str, new: str) -> str:
    path = _variant(tmp_path, old, new)
    with pytest.raises(ConfigError) as info:
        load_robot_config(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{path}: "), message
    return message


# Each of these loaded, and passed `masq-deploy check`, before the bounds.
UNSAFE = [
    # A watchdog that never fires, and one that never arms.
    (r"^state_timeout_s = 0.02", "state_timeout_s = 1e9", "safety.state_timeout_s: expected a value <= 0.1, got float"),
    (r"^state_timeout_s = 0.02", "state_timeout_s = 0.25", "safety.state_timeout_s: expected a value <= 0.1"),
    (r"^state_timeout_s = 0.02", "state_timeout_s = 0.0", "safety.state_timeout_s: expected a value > 0.0"),
    # Pitch comes from arcsin: a limit at or past pi/2 never trips.
    (r"^tilt_limit = 0.8", "tilt_limit = 3.2", "safety.tilt_limit: expected a value < 1.5707963"),
    (r"^tilt_limit = 0.8", "tilt_limit = 1.5707963267948966", "safety.tilt_limit: expected a value < 1.5707963"),
    (r"^tilt_limit = 0.8", "tilt_limit = 0.0", "safety.tilt_limit: expected a value > 0.0"),
    (r"^velocity_limit_factor = 1.0", "velocity_limit_factor = 100.0",
     "safety.velocity_limit_factor: expected a value <= 1.0, got float 100.0"),
    (r"^velocity_limit_factor = 1.0", "velocity_limit_factor = 0.0",
     "safety.velocity_limit_factor: expected a value > 0"),
    (r"^operator_timeout_s = 0.5", "operator_timeout_s = 3600.0", "safety.operator_timeout_s: expected a value <= 1.0"),
    (r"^operator_timeout_s = 0.5", "operator_timeout_s = 0.0", "safety.operator_timeout_s: expected a value > 0.0"),
    (r"^max_target_step = 0.05", "max_target_step = 10.0",
     "safety.max_target_step: expected a value <= 0.0602 rad per tick (30.1 rad/s, the fastest Go2 motor, at "
     "rates.command_hz 500), got 10.0"),
    (r"^max_target_step = 0.05", "max_target_step = 0.0", "safety.max_target_step: expected a value > 0.0"),
    (r"^stand_duration_s = 2.0", "stand_duration_s = 0.0", "safety.stand_duration_s: expected a value >= 0.5"),
    (r"^sit_duration_s = 2.0", "sit_duration_s = 0.1", "safety.sit_duration_s: expected a value >= 0.5"),
    (r"^sit_duration_s = 2.0", "sit_duration_s = 600.0", "safety.sit_duration_s: expected a value <= 10.0"),
    # A DAMPING that does not damp, and gains no Go2 controller uses.
    (r"^damping_kd = 3.0", "damping_kd = 0.0", "gains.damping_kd: expected a value >= 1.0, got float 0.0"),
    (r"^damping_kd = 3.0", "damping_kd = 0.5", "gains.damping_kd: expected a value >= 1.0"),
    (r"^damping_kd = 3.0", "damping_kd = 50.0", "gains.damping_kd: expected a value <= 10.0"),
    (r"^passive_kd = 0.5", "passive_kd = -0.1", "gains.passive_kd: expected a value >= 0.0"),
    (r"^passive_kd = 0.5", "passive_kd = 20.0", "gains.passive_kd: expected a value <= 10.0"),
    (r"^kp = 20.0", "kp = 0.0", "gains.kp: expected a value > 0.0"),
    (r"^kp = 20.0", "kp = 1000.0", "gains.kp: expected a value <= 100.0"),
    (r"^kd = 0.5", "kd = 0.0", "gains.kd: expected a value > 0.0"),
    (r"^kd = 0.5", "kd = 11.0", "gains.kd: expected a value <= 10.0"),
    (r"^stand_kp = 60.0", "stand_kp = 500.0", "gains.stand_kp: expected a value <= 100.0"),
    (r"^stand_kd = 5.0", "stand_kd = 0.0", "gains.stand_kd: expected a value > 0.0"),
    # Limits past the motors and the mechanics, per joint (SDK order: FR hip, thigh, calf, ...).
    (r"^tau_max = \[23.7, 23.7, 45.43", "tau_max = [23.7, 23.7, 1000.0",
     r"joints.tau_max[2]: expected a value <= 45.43, got float 1000.0"),
    (r"^tau_max = \[23.7", "tau_max = [30.0", r"joints.tau_max[0]: expected a value <= 23.7"),
    (r"^tau_max = \[23.7", "tau_max = [0.0", r"joints.tau_max[0]: expected a value > 0.0"),
    (r"^vel_max = \[30.1, 30.1, 15.7", "vel_max = [30.1, 30.1, 20.07", r"joints.vel_max[2]: expected a value <= 15.7"),
    (r"^vel_max = \[30.1", "vel_max = [1000.0", r"joints.vel_max[0]: expected a value <= 30.1"),
    (r"^pos_min = \[-1.0472", "pos_min = [-3.0", r"joints.pos_min[0]: expected a value >= -1.0472"),
    # Rear thighs reach 4.5379 rad, front ones only 3.4907.
    (r"^pos_max = \[1.0472, 3.4907", "pos_max = [1.0472, 4.5", r"joints.pos_max[1]: expected a value <= 3.4907"),
    (r"^pos_min = \[(-\S+, ){7}-0.5236", "pos_min = [-1.0472, -1.5708, -2.7227, -1.0472, -1.5708, -2.7227, "
     "-1.0472, -1.5708", r"joints.pos_min[7]: expected a value >= -0.5236"),
]


@pytest.mark.parametrize(("old", "new", "message"), UNSAFE)
def test_a_value_outside_its_bound_does_not_load(tmp_path: Path, old: str, new: str, message: str) -> None:
    assert message in _refused(tmp_path, old, new)


@pytest.mark.parametrize(("old", "new", "message"), UNSAFE[:3] + UNSAFE[-1:])
def test_check_refuses_an_unsafe_config_in_one_line(tmp_path: Path, old: str, new: str, message: str,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", "--robot", str(_variant(tmp_path, old, new))]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err, err


@pytest.mark.parametrize(
    ("old", "new"),
    [
        (r"^state_timeout_s = 0.02", "state_timeout_s = 0.1"),
        (r"^tilt_limit = 0.8", "tilt_limit = 1.5"),
        (r"^damping_kd = 3.0", "damping_kd = 1.0"),
        (r"^passive_kd = 0.5", "passive_kd = 0.0"),
        (r"^kp = 20.0", "kp = 100.0"),
        (r"^stand_duration_s = 2.0", "stand_duration_s = 0.5"),
        (r"^max_target_step = 0.05", "max_target_step = 0.0602"),
    ],
)
def test_a_value_at_its_bound_loads(tmp_path: Path, old: str, new: str) -> None:
    load_robot_config(_variant(tmp_path, old, new))


def test_the_target_step_bound_follows_the_command_rate(tmp_path: Path) -> None:
    # 0.05 rad a tick is 25 rad/s at 500 Hz, but 50 rad/s at 1 kHz: faster than any Go2 motor.
    message = _refused(tmp_path, r"^command_hz = 500", "command_hz = 1000")
    assert "safety.max_target_step: expected a value <= 0.0301 rad per tick" in message
    assert "at rates.command_hz 1000), got 0.05" in message


def test_the_packaged_config_sits_inside_every_bound() -> None:
    robot = load_robot_config("go2")
    assert robot.safety.state_timeout_s == 0.02 and robot.safety.tilt_limit < math.pi / 2
    assert list(robot.joints.tau_max) == list(GO2_TAU_MAX) and list(robot.joints.vel_max) == list(GO2_VEL_MAX)
    assert list(robot.joints.pos_min) == list(GO2_POS_MIN) and list(robot.joints.pos_max) == list(GO2_POS_MAX)


def test_the_go2_figures_are_in_sdk_order() -> None:
    # FR, FL, RR, RL; each hip, thigh, calf. Only the thigh range differs front to rear.
    assert GO2_TAU_MAX[:3] == (23.7, 23.7, 45.43) and GO2_VEL_MAX[9:] == (30.1, 30.1, 15.70)
    assert GO2_POS_MAX[1] == GO2_POS_MAX[4] == 3.4907 and GO2_POS_MAX[7] == GO2_POS_MAX[10] == 4.5379
    assert GO2_POS_MIN[2] == -2.7227 and GO2_POS_MAX[11] == -0.83776


@pytest.mark.parametrize("section", [SafetySection, GainsSection])
def test_every_safety_and_gain_value_has_a_bound_from_the_one_table(section: type) -> None:
    prefix = {SafetySection: "safety.", GainsSection: "gains."}[section]
    for field in dataclasses.fields(section):
        bound = BOUNDS[prefix + field.name]
        assert bound.why, field.name
        assert {k: v for k, v in field.metadata.items() if k in ("min", "max", "above", "below")} == bound.meta()
        # Bounded from above and from below: none left open to 1e9.
        has_hi = bound.max is not None or bound.below is not None or field.name == "max_target_step"
        assert has_hi and (bound.min is not None or bound.above is not None), field.name
    for name in ("pos_min", "pos_max", "vel_max", "tau_max"):
        field = next(f for f in dataclasses.fields(JointsSection) if f.name == name)
        assert BOUNDS[f"joints.{name}"].meta().items() <= field.metadata.items()


def test_departures_is_empty_for_the_packaged_config() -> None:
    assert departures(load_robot_config("go2")) == []


def test_departures_names_each_changed_value_in_file_order(tmp_path: Path) -> None:
    text = GO2.read_text().replace("tilt_limit = 0.8", "tilt_limit = 0.6")
    text = text.replace("tau_max = [23.7, 23.7, 45.43", "tau_max = [23.7, 23.7, 40.0")
    text = text.replace('gaits = ["trot"]', 'gaits = ["trot", "pace"]', 1).replace("gravity = 9.81", "gravity = 9.8")
    path = tmp_path / "go2_site.toml"
    path.write_text(text)
    assert departures(load_robot_config(path)) == [
        "joints.tau_max[2] = 40.0 (packaged 45.43)",
        "safety.tilt_limit = 0.6 (packaged 0.8)",
        'heading.gaits = ["trot", "pace"] (packaged ["trot"])',
        "estimator.gravity = 9.8 (packaged 9.81)",
    ]


def test_departures_counts_a_default_the_file_leaves_out_as_no_departure(tmp_path: Path) -> None:
    # The packaged file spells out heading and estimator values that are also their defaults.
    text = GO2.read_text()
    path = tmp_path / "go2_short.toml"
    path.write_text(text[: text.index("\n[heading]\n")] + "\n")
    assert departures(load_robot_config(path)) == []


def test_departures_of_a_config_built_in_code() -> None:
    robot = load_robot_config("go2")
    changed = dataclasses.replace(robot, safety=dataclasses.replace(robot.safety, stand_duration_s=0.2))
    assert isinstance(changed, RobotConfig)
    assert departures(changed) == ["safety.stand_duration_s = 0.2 (packaged 2.0)"]


def test_config_show_lists_the_departures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _variant(tmp_path, r"^operator_timeout_s = 0.5", "operator_timeout_s = 0.3")
    assert main(["config", "show", "--robot", str(path)]) == 0
    out = capsys.readouterr().out
    assert "# departures from the packaged go2.toml: 1\n#   safety.operator_timeout_s = 0.3 (packaged 0.5)\n" in out
    assert main(["config", "show"]) == 0
    assert "# departures from the packaged go2.toml: none" in capsys.readouterr().out
