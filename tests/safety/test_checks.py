from __future__ import annotations

from pathlib import Path

import pytest

from masq_deploy.config import load_robot_config
from masq_deploy.contract import ActionSection, PolicyContract, PolicySection, load_policy_spec
from masq_deploy.errors import SafetyError
from masq_deploy.safety.checks import check_contract

REPO_ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("dt", [0.02, 0.004, 0.002])
def test_a_policy_period_of_whole_command_ticks_is_accepted(dt: float) -> None:
    check_contract(PolicyContract(policy=PolicySection(dt=dt)), load_robot_config("go2"))


@pytest.mark.parametrize("dt", [0.0025, 0.021, 0.001])
def test_a_policy_period_off_the_command_ticks_is_refused_in_one_line(dt: float) -> None:
    # 1.25 and 10.5 ticks at 500 Hz, and half a tick (the loop could only step it once per tick)
    with pytest.raises(SafetyError, match=rf"^startup check: policy dt {dt} s is not a whole number of 500 Hz"):
        check_contract(PolicyContract(policy=PolicySection(dt=dt)), load_robot_config("go2"))


def _contract(**action: object) -> PolicyContract:
    return PolicyContract(action=ActionSection(**action))


def _with_range(name: str, lo: float, hi: float) -> PolicyContract:
    c = PolicyContract()
    i = c.commands.names.index(name)
    c.commands.min[i], c.commands.max[i] = lo, hi
    c.commands.defaults[i] = min(max(c.commands.defaults[i], lo), hi)
    return c


def test_the_bundled_and_example_contracts_fit_the_robots_bounds() -> None:
    robot = load_robot_config("go2")
    for spec in (REPO_ROOT / "examples" / "masq_example" / "spec.toml", REPO_ROOT / "examples" / "ppo_baseline" /
                 "spec.toml", REPO_ROOT / "masq_deploy" / "assets" / "policies" / "reference_spec.toml"):
        check_contract(load_policy_spec(spec), robot)


@pytest.mark.parametrize(
    ("contract", "message"),
    [
        (_contract(kp=150.0), r"policy action.kp 150: FL_hip_joint 150 is outside \(0, 100\] N m/rad "
                              r"\(the bound on gains.kp\)$"),
        (_contract(kp=[40.0, 40.0, 0.0]), r"policy action.kp \[40, 40, 0\]: FL_calf_joint 0 is outside \(0, 100\]"),
        (_contract(kd=[1.0, 12.0, 1.0]),
         r"policy action.kd \[1, 12, 1\]: FL_thigh_joint 12 is outside \(0, 10\] N m s/rad"),
        (_contract(kd=0.0), r"policy action.kd 0: FL_hip_joint 0 is outside \(0, 10\]"),
        (_contract(kp=float("nan")), r"policy action.kp nan: FL_hip_joint nan is outside"),
        (_contract(scale=2.0), r"policy action.scale 2: FL_hip_joint 2 is outside \(0, 0.5\] rad per unit action"),
        (_contract(scale=0.0), r"policy action.scale 0: FL_hip_joint 0 is outside \(0, 0.5\]"),
        (_with_range("lin_vel_x", -1.0, 5.0), r"policy commands lin_vel_x range -1..5 is outside \[-2, 2\] m/s "
                                               r"\(the bound on commands.lin_vel_x\)$"),
        (_with_range("lin_vel_y", -3.0, 0.5), r"policy commands lin_vel_y range -3..0.5 is outside \[-1, 1\] m/s"),
        (_with_range("ang_vel_yaw", -4.0, 4.0), r"policy commands ang_vel_yaw range -4..4 is outside \[-2, 2\] rad/s"),
        (_with_range("body_pitch", -0.4, 0.9), r"policy commands body_pitch range -0.4..0.9 rad reaches "
                                                r"safety.tilt_limit 0.8 rad"),
        (_with_range("body_roll", -0.8, 0.0), r"policy commands body_roll range -0.8..0 rad reaches safety.tilt_limit"),
    ],
)
def test_contract_gains_scale_and_command_ranges_are_held_to_the_robots_bounds(contract: PolicyContract,
                                                                                message: str) -> None:
    with pytest.raises(SafetyError, match=r"^startup check: " + message) as info:
        check_contract(contract, load_robot_config("go2"))
    assert "\n" not in str(info.value)


def test_contract_gains_at_the_bounds_are_accepted() -> None:
    robot = load_robot_config("go2")
    check_contract(_contract(kp=100.0, kd=10.0, scale=0.5), robot)
    check_contract(_with_range("lin_vel_x", -2.0, 2.0), robot)
    check_contract(_with_range("body_pitch", -0.79, 0.79), robot)
