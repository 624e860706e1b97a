"""Heading hold: the reference, its bounds, and the yaw loop it closes around a real policy in lockstep."""

from __future__ import annotations

import math

import numpy as np
import pytest

from masq_deploy.config import HeadingSection, load_robot_config
from masq_deploy.drivers.mujoco_sim.physics import quat_to_rpy
from masq_deploy.runtime.heading import HeadingHold, gaits_unknown, observes_yaw_command, wrap_angle

DT = 0.02


def test_the_reference_starts_at_the_measured_heading_and_advances_at_the_commanded_rate() -> None:
    hold = HeadingHold(HeadingSection(gain=1.0, max_correction=0.3, leash=0.3), DT)
    assert hold.update(1.0, 0.0) == 0.0 and hold.reference == pytest.approx(1.0)
    # The robot stays put while 0.5 rad/s is commanded: the error grows by 0.01 rad a step.
    for k in range(1, 11):
        wz = hold.update(1.0, 0.5)
        assert wz == pytest.approx(0.5 + 1.0 * (k - 1) * 0.5 * DT)
    # The robot turns as commanded: the error holds.
    yaw = 1.0
    for _ in range(20):
        before = hold.correction
        yaw += 0.5 * DT
        hold.update(yaw, 0.5)
        assert hold.correction == pytest.approx(before, abs=1e-12)


def test_the_correction_and_the_reference_are_bounded() -> None:
    cfg = HeadingSection(gain=2.0, max_correction=0.3, leash=0.25)
    hold = HeadingHold(cfg, DT)
    hold.update(0.0, 0.0)
    # A push turns the robot 1 rad: the correction saturates, and the reference is pulled to within the leash.
    assert hold.update(-1.0, 0.0) == pytest.approx(0.3)
    assert hold.reference == pytest.approx(-1.0 + 0.25)
    # Back within the leash the correction is proportional.
    assert hold.update(-0.85, 0.0) == pytest.approx(2.0 * 0.1)
    # A turn the robot cannot follow never winds up more than the leash of correction.
    for _ in range(500):
        hold.update(-0.85, 1.0)
    assert hold.reference - (-0.85) == pytest.approx(0.25 + 1.0 * DT)
    assert hold.correction == pytest.approx(0.3)


def test_the_error_is_taken_the_short_way_round_across_pi() -> None:
    hold = HeadingHold(HeadingSection(gain=1.0, max_correction=0.3, leash=0.3), DT)
    hold.update(math.pi - 0.05, 0.0)
    # The IMU's yaw wraps to -pi + 0.05: 0.1 rad past the reference, not 2 pi - 0.1 short of it.
    assert hold.update(-math.pi + 0.05, 0.0) == pytest.approx(-0.1)
    assert wrap_angle(3 * math.pi) == pytest.approx(-math.pi)


def test_off_or_without_a_finite_yaw_the_command_goes_through() -> None:
    off = HeadingHold(HeadingSection(hold=False, gain=1.0), DT)
    off.update(0.0, 0.0)
    assert off.update(0.5, 0.2) == 0.2 and off.reference is None
    on = HeadingHold(HeadingSection(), DT)
    on.update(0.0, 0.0)
    assert on.update(float("nan"), -0.4) == -0.4 and on.correction == 0.0
    # The reference survives the bad reading, and reset() forgets it.
    assert on.update(0.1, 0.0) == pytest.approx(-0.1)
    on.reset()
    assert on.update(0.1, 0.0) == 0.0


def test_outside_its_gaits_the_hold_rests_and_starts_afresh_on_the_way_back() -> None:
    hold = HeadingHold(HeadingSection(gaits=["trot"]), DT)
    hold.update(0.0, 0.0, "trot")
    assert hold.update(0.2, 0.0, "trot") == pytest.approx(-0.2)
    # A bound does not follow a yaw command: the operator's goes through and the reference is dropped.
    assert hold.update(0.5, 0.1, "bound") == 0.1 and hold.reference is None and hold.correction == 0.0
    # Back in trot the heading it has now is the one held.
    assert hold.update(0.9, 0.0, "trot") == 0.0 and hold.reference == pytest.approx(0.9)


def _yaw_after_a_spin(hold: bool) -> tuple[float, float]:
    """Trot at 0.3 m/s in the deployed loop on the lockstep fake robot; 2 s in, a 12 N m yaw couple acts for
    0.2 s. Returns the heading change (rad) just after the couple and 5 s later."""
    from masq_deploy.evaluation.rig import LockstepRig, quiet_supervisor
    from masq_deploy.runtime.onnx_policy import OnnxPolicy
    from masq_deploy.runtime.session import DEFAULT_POLICY

    robot = load_robot_config("go2").with_heading_hold(hold)
    rig = LockstepRig(robot, OnnxPolicy.load(DEFAULT_POLICY))
    yaws = []
    with quiet_supervisor():
        rig.start_policy("trot", (0.3, 0.0, 0.0))
        t0 = rig.sim.time
        for k in range(round(7.0 / rig.period)):
            if k == round(2.0 / rig.period):
                rig.sim.push((0.0, 20.0, 0.0), 0.2, point_body=(0.3, 0.0, 0.0))
                rig.sim.push((0.0, -20.0, 0.0), 0.2, point_body=(-0.3, 0.0, 0.0))
            rig.tick()
            yaws.append(quat_to_rpy(rig.sim.ground_truth().base_quat)[2])
        assert not rig.fallen(), f"fell (hold {hold})"
        rig.close()
    yaw = np.unwrap(np.array(yaws))
    assert rig.sim.time - t0 > 6.9
    return float(yaw[round(2.3 / rig.period)] - yaw[0]), float(yaw[-1] - yaw[0])


def test_heading_hold_turns_the_robot_back_after_a_spin() -> None:
    spun_on, end_on = _yaw_after_a_spin(True)
    spun_off, end_off = _yaw_after_a_spin(False)
    # The couple turns the robot about as far either way ...
    assert spun_on > 0.15 and spun_off > 0.15
    # ... without the hold it walks on in the new direction; with it, it turns back.
    assert abs(end_off) > 0.8 * spun_off
    assert abs(end_on) < 0.1 and abs(end_on) < 0.3 * abs(end_off)


def test_a_hold_gait_the_policy_lacks_is_named_in_a_warning() -> None:
    table = ["bound", "pace", "pronk", "trot"]
    assert gaits_unknown(HeadingSection(), table) is None
    warning = gaits_unknown(HeadingSection(gaits=["trott", "pace"]), table)
    assert warning is not None and "'trott'" in warning and "'pace'" not in warning
    assert "(bound, pace, pronk, trot)" in warning and "never acts in it" in warning
    assert "never acts in them" in gaits_unknown(HeadingSection(gaits=["a", "b"]), table)
    # Off, the hold acts in no gait: nothing to warn about.
    assert gaits_unknown(HeadingSection(hold=False, gaits=["trott"]), table) is None


def test_the_hold_reaches_a_policy_only_through_an_observed_yaw_command() -> None:
    import dataclasses

    from masq_deploy.contract import load_policy_spec
    from masq_deploy.runtime.session import DEFAULT_POLICY

    spec = load_policy_spec(DEFAULT_POLICY.parent / "reference_spec.toml")
    assert observes_yaw_command(spec)
    blind = dataclasses.replace(spec, observation=[t for t in spec.observation if t.term != "commands"])
    assert not observes_yaw_command(blind)
    names = [n if n != "ang_vel_yaw" else "heading" for n in spec.commands.names]
    assert not observes_yaw_command(dataclasses.replace(spec, commands=dataclasses.replace(spec.commands,
                                                                                           names=names)))


def test_the_control_loop_warns_at_start_of_a_hold_gait_the_policy_lacks(example_policy_path, tmp_path,
                                                                         caplog: pytest.LogCaptureFixture) -> None:
    from masq_deploy.config import CONFIG_DIR
    from masq_deploy.runtime.loop import ControlLoop
    from masq_deploy.runtime.onnx_policy import OnnxPolicy

    policy = OnnxPolicy.load(example_policy_path)

    def start(robot) -> list[str]:
        # The loop is built as a run builds it; the warning comes before the first tick.
        caplog.clear()
        with caplog.at_level("WARNING", logger="masq_deploy.runtime.loop"):
            ControlLoop(None, robot, None, None, policy=policy)
        return [r.getMessage() for r in caplog.records if "heading hold" in r.getMessage()]

    assert start(load_robot_config("go2")) == []
    typo = tmp_path / "go2_typo.toml"
    typo.write_text((CONFIG_DIR / "go2.toml").read_text().replace('gaits = ["trot"]', 'gaits = ["trott"]'))
    (warning,) = start(load_robot_config(str(typo)))
    assert "'trott' not in the policy's gait table" in warning
