"""Velocity hold: the expected command, the bounded correction, and the loop it closes around a real policy."""

from __future__ import annotations

import dataclasses
import math

import pytest

from masq_deploy.config import VelocitySection, load_robot_config
from masq_deploy.errors import ConfigError
from masq_deploy.runtime.velocity_hold import VelocityHold

DT = 0.02
ON = VelocitySection(hold=True, gain=1.0, max_correction=0.2, lag_s=1.0)


def test_a_steady_shortfall_is_integrated_and_a_start_winds_nothing_up() -> None:
    hold = VelocityHold(ON, DT)
    # The robot follows the command exactly as expected (the lagged command): no correction at all.
    expected = 0.0
    for _ in range(100):
        expected += DT / ON.lag_s * (0.5 - expected)
        hold.update(0.5, 0.0, (expected, 0.0))
        assert hold.correction == pytest.approx([0.0, 0.0], abs=1e-12)
    # Then it walks 0.1 m/s short of its (now settled) command: the correction grows by gain * 0.1 m/s a second.
    hold = VelocityHold(ON, DT)
    hold.expected = [0.5, 0.0]
    for k in range(1, 51):
        vx, vy = hold.update(0.5, 0.0, (0.4, 0.0))
        assert vx == pytest.approx(0.5 + 0.1 * k * DT) and vy == 0.0
    # Walking faster than asked takes the correction back down.
    for _ in range(50):
        hold.update(0.5, 0.0, (0.6, 0.0))
    assert hold.correction[0] == pytest.approx(0.0, abs=1e-9)


def test_the_correction_is_bounded_and_does_not_wind_past_the_policys_range() -> None:
    fast = dataclasses.replace(ON, max_speed=2.0)
    hold = VelocityHold(fast, DT, low=(-0.5, -0.3), high=(1.0, 0.3))
    for _ in range(2000):
        vx, vy = hold.update(0.5, 0.0, (0.0, -0.5))
    assert hold.correction == pytest.approx([0.2, 0.2]) and (vx, vy) == pytest.approx((0.7, 0.2))
    # At the top of the range the command is clipped anyway: a shortfall there adds nothing ...
    hold = VelocityHold(fast, DT, low=(-0.5, -0.3), high=(1.0, 0.3))
    hold.expected = [1.0, 0.0]
    for _ in range(500):
        hold.update(1.0, 0.0, (0.7, 0.0))
    assert hold.correction[0] == 0.0
    # ... while running past the command there still takes it down.
    for _ in range(10):
        hold.update(1.0, 0.0, (1.2, 0.0))
    assert hold.correction[0] < 0.0


def test_the_leak_lets_an_unneeded_correction_fade() -> None:
    hold = VelocityHold(dataclasses.replace(ON, leak=0.5), DT)
    hold.correction = [0.2, -0.2]
    hold.expected = [0.3, 0.0]
    for _ in range(100):  # 2 s walking exactly as expected
        hold.update(0.3, 0.0, (0.3, 0.0))
    assert hold.correction == pytest.approx([0.2 * math.exp(-1.0), -0.2 * math.exp(-1.0)])


def test_off_outside_its_gaits_or_without_a_finite_estimate_the_command_goes_through() -> None:
    off = VelocityHold(dataclasses.replace(ON, hold=False), DT)
    assert off.update(0.5, 0.1, (0.0, 0.0), "trot") == (0.5, 0.1) and off.correction == [0.0, 0.0]
    hold = VelocityHold(ON, DT)
    for _ in range(100):
        hold.update(0.5, 0.0, (0.0, 0.0), "trot")
    held = list(hold.correction)
    assert held[0] > 0.0
    # A NaN estimate skips the step: the operator's command plus the correction as it was.
    assert hold.update(0.5, 0.0, (math.nan, 0.0), "trot") == (0.5 + held[0], held[1])
    assert hold.correction == held
    # Another gait: the command unchanged, and the hold forgets.
    assert hold.update(0.3, 0.0, (0.0, 0.0), "bound") == (0.3, 0.0)
    assert hold.correction == [0.0, 0.0] and hold.expected == [0.0, 0.0]


def test_above_its_top_speed_the_command_goes_through_and_the_hold_forgets() -> None:
    assert ON.max_speed == 0.8 == load_robot_config("go2").velocity.max_speed
    hold = VelocityHold(ON, DT)
    hold.expected = [0.5, 0.3]
    for _ in range(50):
        hold.update(0.5, 0.3, (0.4, 0.2), "trot")
    assert hold.correction[0] > 0.0 and hold.correction[1] > 0.0
    # 0.8 m/s planar speed still holds; just past it, on either axis or both, nothing is added and nothing kept.
    assert hold.update(0.8, 0.0, (0.4, 0.0), "trot")[0] > 0.8
    for vx, vy in ((1.0, 0.0), (-0.81, 0.0), (0.6, 0.6)):
        assert hold.update(vx, vy, (0.0, 0.0), "trot") == (vx, vy)
        assert hold.correction == [0.0, 0.0] and hold.expected == [0.0, 0.0]
    # Back at walking speed it starts from nothing, the command lagged from zero.
    assert hold.update(0.5, 0.0, (0.0, 0.0), "trot")[0] == pytest.approx(0.5 + ON.gain * DT * 0.5 * DT / ON.lag_s)


def test_the_config_bounds_the_hold() -> None:
    with pytest.raises(ConfigError, match="gain: expected a value > 0 while velocity.hold is true"):
        VelocitySection(hold=True, gain=0.0)
    robot = load_robot_config("go2")
    assert robot.velocity.hold is False and robot.velocity.gaits == ["trot"]


def _heavy_weak(hold: bool, scenario: str) -> float:
    """The bundled policy on the held-out heavy, weak, rear-heavy robot in lockstep; the scenario's first row."""
    from masq_deploy.evaluation.dynamics_ranges import HELD_OUT
    from masq_deploy.evaluation.lockstep import run_lockstep_scenario
    from masq_deploy.evaluation.randomization import RigDraw
    from masq_deploy.evaluation.scenarios import SCENARIOS, score_scenario
    from masq_deploy.runtime.onnx_policy import OnnxPolicy
    from masq_deploy.runtime.session import DEFAULT_POLICY

    base = load_robot_config("go2")
    robot = dataclasses.replace(base, velocity=dataclasses.replace(base.velocity, hold=hold))
    sc = next(s for s in SCENARIOS if s.name == scenario)
    trace, _, _ = run_lockstep_scenario(OnnxPolicy.load(DEFAULT_POLICY), sc, robot=robot,
                                        draw=RigDraw(dynamics=HELD_OUT["heavy_weak"]))
    assert trace is not None
    rows = score_scenario(trace, sc)
    assert not any(r.metric in ("min_height", "max_tilt") and not r.passed for r in rows), rows
    return rows[0].value


def test_velocity_hold_keeps_a_rear_heavy_robot_in_place_and_walks_it_up_to_speed() -> None:
    # At a zero command the bundled policy walks off backward on this robot; held, it stays within the bound.
    off, on = _heavy_weak(False, "zero"), _heavy_weak(True, "zero")
    assert off > 0.4 and on < 0.2 and on < 0.5 * off
    # Trotting 0.5 m/s it falls short of 4 m in 10 s; held, it covers them.
    off, on = _heavy_weak(False, "trot_0.5"), _heavy_weak(True, "trot_0.5")
    assert off < 4.0 <= on


def test_the_flags_turn_it_either_way_and_refuse_anything_else(capsys) -> None:
    from masq_deploy.cli import EXIT_USAGE, main
    from masq_deploy.evaluation.gauntlet import _robot, build_cases

    cases = build_cases("p.onnx", ["trot_0.5"], robots=1, velocity_hold=True)
    assert all(_robot(c).velocity.hold for c in cases)
    assert not any(_robot(c).velocity.hold for c in build_cases("p.onnx", ["trot_0.5"], robots=1))
    for verb in ("evaluate", "dry-run"):
        with pytest.raises(SystemExit) as stop:
            main([verb, "--velocity-hold", "maybe"])
        assert stop.value.code == EXIT_USAGE
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--velocity-hold" in err and "expected on or off, got 'maybe'" in err, err


def test_a_halt_is_a_plain_zero_whatever_the_hold_had_built_up() -> None:
    from masq_deploy.evaluation.dynamics_ranges import HELD_OUT
    from masq_deploy.evaluation.rig import LockstepRig, quiet_supervisor
    from masq_deploy.runtime.onnx_policy import OnnxPolicy
    from masq_deploy.runtime.session import DEFAULT_POLICY

    robot = load_robot_config("go2").with_velocity_hold(True)
    rig = LockstepRig(robot, OnnxPolicy.load(DEFAULT_POLICY), dynamics=HELD_OUT["heavy_weak"])
    with quiet_supervisor():
        rig.start_policy("trot", (0.5, 0.0, 0.0))
        for _ in range(round(3.0 / rig.period)):
            rig.tick()
        # The weak robot walks short of 0.5 m/s: the policy sees more than the operator asked.
        assert rig.loop.velocity_hold.correction[0] > 0.05 and rig.loop.commands.velocity()[0] > 0.55
        rig.loop.soft_stop("test")
        for _ in range(rig.loop.decimation + 1):
            rig.tick()
        assert rig.loop.commands.velocity()[:2] == (0.0, 0.0) and rig.loop.velocity_hold.correction == [0.0, 0.0]
        rig.close()
