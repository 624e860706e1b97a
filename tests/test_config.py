"""The robot config loader: the shipped file loads, and every kind of bad input names file and key."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from masq_deploy.cli import main
from masq_deploy.config import CONFIG_DIR, REST_POSES, load_robot_config
from masq_deploy.errors import ConfigError

GO2 = CONFIG_DIR / "go2.toml"


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    text = GO2.read_text()
    assert re.search(old, text, flags=re.M), old
    path = tmp_path / "go2_bad.toml"
    path.write_text(re.sub(old, new, text, count=1, flags=re.M))
    return path


def test_go2_config_loads_with_expected_figures() -> None:
    cfg = load_robot_config("go2")
    assert cfg.robot.joint_names[3] == "FL_hip_joint"
    assert cfg.rates.command_hz == 500
    assert cfg.joint_map.policy_to_sdk == [3, 4, 5, 0, 1, 2, 9, 10, 11, 6, 7, 8]
    assert cfg.joints.tau_max[2] == pytest.approx(45.43)
    assert cfg.dds.domain == 0 and cfg.dds.lowcmd_topic == "rt/lowcmd"


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        (r"^kp = 20.0", "kp = 20.0\nkq = 1.0", r"go2_bad.toml: gains.kq: expected one of the known keys"),
        (
            r"^default_pos = \[-0.1, ",
            "default_pos = [",
            r"joints.default_pos: expected a list of 12 values, got a list of length 11",
        ),
        (r"^pos_min = \[-1.0472", "pos_min = [1.2", r"joints.pos_min\[0\]: expected pos_min < pos_max"),
        (
            r"^policy_to_sdk = \[3, 4",
            "policy_to_sdk = [3, 3",
            r"joint_map.policy_to_sdk: expected a permutation of 0..11",
        ),
        (
            r"^policy_to_sdk = \[3, 4, 5, 0, 1, 2",
            "policy_to_sdk = [0, 1, 2, 3, 4, 5",
            r"joint_map.policy_to_sdk: expected \[3, 4, 5, 0, 1, 2, 9, 10, 11, 6, 7, 8\]",
        ),
        (r"^command_hz = 500", "command_hz = 5000", r"rates.command_hz: expected a value <= 2000, got int 5000"),
        (r"^command_hz = 500", "command_hz = 500\npolicy_hz = 50", r"rates.policy_hz: expected one of the known keys"),
        (r"^domain = 0", 'domain = "zero"', r"dds.domain: expected an integer, got str 'zero'"),
        (r"^\[dds\]", "[dds\n", r"go2_bad.toml: not valid TOML"),
        (r"^interface = \"eth0\"\n", "", r"dds.interface: expected this key \(it is required\)"),
        (
            r"^contact_on_n = 20.0",
            "contact_on_n = 5.0",
            r"estimator.contact_off_n: expected a value below contact_on_n",
        ),
        (r"^gravity = 9.81", "gravity = 9.81\ngravty = 1.0", r"estimator.gravty: expected one of the known keys"),
        (r"^gain = 1.0", "gain = 0.0", r"heading.gain: expected a value > 0 while heading.hold is true"),
        (r"^hold = true", "hold = 1", r"heading.hold: expected true or false, got int 1"),
        (r"^leash = 0.3", "leash = 4.0", r"heading.leash: expected a value <= 3.14"),
    ],
)
def test_bad_config_gives_one_line_naming_file_and_key(tmp_path: Path, old: str, new: str, message: str) -> None:
    path = _variant(tmp_path, old, new)
    with pytest.raises(ConfigError, match=message) as info:
        load_robot_config(path)
    assert "\n" not in str(info.value)
    assert str(path) in str(info.value)


def test_unknown_robot_lists_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"known robots: .*go2"):
        load_robot_config("go3")


def test_config_show_prints_resolved_config(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "show", "--robot", "go2"]) == 0
    out = capsys.readouterr().out
    assert "[joint_map]" in out and "policy[ 0] FL_hip_joint     -> motor[ 3] FL_hip_joint" in out


def test_cli_bad_config_is_one_line_without_traceback(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _variant(tmp_path, r"^kp = 20.0", "kp = -1.0")
    assert main(["config", "show", "--robot", str(path)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "gains.kp: expected a value > 0.0, got float -1.0" in err and "Traceback" not in err


def test_cli_unknown_flag_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["config", "show", "--bogus"])
    assert info.value.code == 2
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err


def test_cli_unknown_start_pose_is_a_usage_error_that_names_the_choices(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["evaluate", "--start-pose", "sitting"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--start-pose: invalid choice: 'sitting'" in err
    assert "lying" in err and "standing" in err


def test_rest_poses_name_the_configs_lying_and_default_poses() -> None:
    joints = load_robot_config("go2").joints
    assert joints.rest_pose("lying") == joints.lying_pos and joints.rest_pose("standing") == joints.default_pos
    assert joints.lying_pos != joints.default_pos and set(REST_POSES) == {"lying", "standing"}
    with pytest.raises(ValueError, match="pose must be one of lying, standing, got 'sitting'"):
        joints.rest_pose("sitting")
