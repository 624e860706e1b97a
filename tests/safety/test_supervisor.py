"""The supervisor state machine and its per-tick limits, driven tick by tick with synthetic states."""

from __future__ import annotations

import math

import numpy as np
import pytest

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.base import RobotState
from masq_deploy.safety import Mode, Supervisor
from masq_deploy.safety.limits import roll_pitch

ROBOT = load_robot_config("go2")
# Each test runs on the compiled limits and on the Python ones (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("limits_code")
DT = 0.002


def _state(q: np.ndarray | None = None) -> RobotState:
    s = RobotState()
    s.q[:] = ROBOT.joints.lying_pos if q is None else q
    return s


class Rig:
    """A supervisor and a fake clock; the measured joints follow the command exactly."""

    def __init__(self) -> None:
        self.events = []
        self.sup = Supervisor(ROBOT, on_event=self.events.append)
        self.t = 0.0
        self.state = _state()

    def tick(self, n: int = 1, **kw):
        cmd = None
        for _ in range(n):
            self.t += DT
            cmd = self.sup.tick(
                self.t,
                self.state,
                state_age=kw.get("state_age", 0.001),
                q_policy=kw.get("q_policy"),
                policy_ok=kw.get("policy_ok", True),
            )
            if cmd.kp.any():
                self.state.q[:] = cmd.q
        return cmd

    def stand(self) -> None:
        self.sup.request("stand")
        self.tick(int(ROBOT.safety.stand_duration_s / DT) + 5)


def test_starts_passive_with_zero_stiffness() -> None:
    rig = Rig()
    cmd = rig.tick()
    assert rig.sup.mode is Mode.PASSIVE and not cmd.kp.any() and np.allclose(cmd.kd, ROBOT.gains.passive_kd)


def test_stand_interpolates_from_measured_pose_to_default() -> None:
    rig = Rig()
    rig.sup.request("stand")
    first = rig.tick().q.copy()
    assert np.allclose(first, ROBOT.joints.lying_pos, atol=1e-3)  # starts where the robot is
    rig.tick(int(ROBOT.safety.stand_duration_s / DT) + 5)
    assert np.allclose(rig.state.q, ROBOT.joints.default_pos)
    assert rig.sup.mode is Mode.STAND
    moves = [(e.transition.frm, e.transition.to) for e in rig.events if e.kind == "transition"]
    assert moves == [(Mode.PASSIVE, Mode.STAND)]


def test_stand_from_joints_resting_past_the_clamp_starts_inside_it_without_clamping() -> None:
    # The Go2 lying on its calves' stops: the calves 0.03 rad past the clamp (pos_min + margin), inside the limit.
    lo = np.array(ROBOT.joints.pos_min) + ROBOT.safety.joint_margin
    q = np.array(ROBOT.joints.lying_pos)
    calves = [2, 5, 8, 11]
    q[calves] = lo[calves] - 0.03
    rig = Rig()
    rig.state = _state(q)
    rig.sup.request("stand")
    first = rig.tick().q.copy()
    np.testing.assert_allclose(first[calves], lo[calves], atol=1e-3)
    rig.tick(int(ROBOT.safety.stand_duration_s / DT) + 5)
    assert np.allclose(rig.state.q, ROBOT.joints.default_pos)
    assert "joint_limit" not in rig.sup.counts and "rate_limit" not in rig.sup.counts


def test_policy_only_after_stand_and_resets_the_policy_epoch() -> None:
    rig = Rig()
    rig.sup.request("policy")
    rig.tick()
    assert rig.sup.mode is Mode.PASSIVE and rig.sup.counts["refused"] == 1
    rig.sup.request("stand")
    rig.tick(10)
    rig.sup.request("policy")
    rig.tick()
    assert rig.sup.mode is Mode.STAND and rig.sup.counts["refused"] == 2  # stand not finished yet
    rig.tick(int(ROBOT.safety.stand_duration_s / DT))
    rig.sup.request("policy")
    q = np.array(ROBOT.joints.default_pos)
    cmd = rig.tick(q_policy=q)
    assert rig.sup.mode is Mode.POLICY and rig.sup.policy_epoch == 1
    assert np.allclose(cmd.kp, ROBOT.gains.kp) and np.allclose(cmd.q, q)
    rig.sup.request("stand")  # POLICY -> STAND is always available
    rig.tick()
    assert rig.sup.mode is Mode.STAND


def test_sit_goes_down_then_passive() -> None:
    rig = Rig()
    rig.stand()
    rig.sup.request("sit")
    rig.tick(int(ROBOT.safety.sit_duration_s / DT) + 5)
    assert rig.sup.mode is Mode.PASSIVE
    assert np.allclose(rig.state.q, ROBOT.joints.lying_pos, atol=1e-6)


def test_nan_action_latches_damping_on_that_tick_until_reset() -> None:
    rig = Rig()
    rig.stand()
    rig.sup.request("policy")
    rig.tick(q_policy=np.array(ROBOT.joints.default_pos))
    bad = np.array(ROBOT.joints.default_pos)
    bad[4] = np.nan
    cmd = rig.tick(q_policy=bad)
    assert rig.sup.mode is Mode.DAMPING and not cmd.kp.any() and np.allclose(cmd.kd, ROBOT.gains.damping_kd)
    assert rig.sup.counts["policy_nan"] == 1
    rig.sup.request("stand")
    rig.tick()
    assert rig.sup.mode is Mode.DAMPING  # latched
    rig.sup.request("reset")
    rig.tick()
    assert rig.sup.mode is Mode.PASSIVE


def test_stale_state_latches_damping() -> None:
    rig = Rig()
    rig.stand()
    rig.tick(state_age=0.019)
    assert rig.sup.mode is Mode.STAND
    rig.tick(state_age=0.021)
    assert rig.sup.mode is Mode.DAMPING and rig.sup.counts["state_timeout"] == 1
    assert "21.0 ms" in rig.sup.events[-1].reason


def test_the_fault_that_latched_damping_is_kept_not_the_ones_after_it() -> None:
    rig = Rig()
    rig.stand()
    assert rig.sup.latched is None
    rig.tick(state_age=0.025)
    t_trip = rig.t
    rig.tick(5, state_age=0.030)  # still stale, and e-stopped on top
    rig.sup.estop("remote e-stop")
    rig.tick()
    assert rig.sup.counts["state_timeout"] == 1 and rig.sup.counts["estop"] == 1
    assert (rig.sup.latched.kind, rig.sup.latched.t) == ("state_timeout", t_trip)
    assert "25.0 ms" in rig.sup.latched.reason
    rig.sup.request("reset")
    rig.tick()
    rig.sup.request("damping", "operator pressed damping")
    rig.tick()
    assert (rig.sup.latched.kind, rig.sup.latched.reason) == ("damping_request", "operator pressed damping")


def test_a_late_tick_says_so_in_the_watchdog_trip_it_raises() -> None:
    rig = Rig()
    rig.stand()
    rig.t += DT
    rig.sup.tick(rig.t, rig.state, state_age=0.024, tick_late_s=0.018)
    assert rig.sup.latched.kind == "state_timeout" and rig.sup.latched.tick_late_s == 0.018
    assert rig.sup.latched.reason.endswith("(limit 20 ms); this tick started 18.0 ms late")


def test_estop_from_another_thread_acts_on_next_tick() -> None:
    rig = Rig()
    rig.stand()
    rig.sup.estop("remote e-stop")
    cmd = rig.tick()
    assert rig.sup.mode is Mode.DAMPING and not cmd.kp.any() and rig.sup.counts["estop"] == 1


def test_tilt_latches_damping() -> None:
    rig = Rig()
    rig.stand()
    a = 0.9  # rad of roll, past the 0.8 limit
    rig.state.quat[:] = [math.cos(a / 2), math.sin(a / 2), 0.0, 0.0]
    rig.tick()
    assert rig.sup.mode is Mode.DAMPING and rig.sup.counts["tilt"] == 1


def test_joint_velocity_limit_latches_damping() -> None:
    rig = Rig()
    rig.stand()
    rig.state.dq[2] = 16.0  # calf limit 15.7 rad/s
    rig.tick()
    assert rig.sup.mode is Mode.DAMPING and "FR_calf_joint" in rig.sup.events[-1].reason


def test_target_beyond_joint_limit_is_clamped_and_counted() -> None:
    rig = Rig()
    rig.stand()
    rig.sup.request("policy")
    target = np.array(ROBOT.joints.default_pos)
    rig.tick(q_policy=target)
    target[0] = 3.0  # hip limit 1.0472
    for _ in range(200):
        cmd = rig.tick(q_policy=target)
    assert cmd.q[0] == pytest.approx(ROBOT.joints.pos_max[0] - ROBOT.safety.joint_margin)
    assert rig.sup.counts["joint_limit"] > 0 and rig.sup.mode is Mode.POLICY


def test_rate_limit_and_torque_clamp() -> None:
    rig = Rig()
    rig.stand()
    rig.sup.request("policy")
    target = np.array(ROBOT.joints.default_pos)
    rig.tick(q_policy=target)
    rig.state.q[:] = target
    jump = target.copy()
    jump[1] += 0.5
    cmd = rig.sup.tick(rig.t + DT, rig.state, state_age=0.0, q_policy=jump)
    step = cmd.q[1] - target[1]
    assert step == pytest.approx(ROBOT.safety.max_target_step) and rig.sup.counts["rate_limit"] == 1
    # a target that would need more than the torque limit is pulled in
    rig.sup.policy_kp[:] = 1000.0
    cmd = rig.sup.tick(rig.t + 2 * DT, rig.state, state_age=0.0, q_policy=jump)
    tau = cmd.kp * (cmd.q - rig.state.q) - cmd.kd * rig.state.dq
    assert np.all(np.abs(tau) <= np.array(ROBOT.joints.tau_max) + 1e-9) and rig.sup.counts["torque_limit"] >= 1


def test_roll_pitch_of_known_quaternions() -> None:
    assert roll_pitch(np.array([1.0, 0, 0, 0])) == (0.0, 0.0)
    a = 0.3
    r, p = roll_pitch(np.array([math.cos(a / 2), 0.0, math.sin(a / 2), 0.0]))
    assert r == pytest.approx(0.0, abs=1e-12) and p == pytest.approx(a)


def test_roll_pitch_takes_any_four_numbers() -> None:
    a = -0.4
    r, p = roll_pitch([math.cos(a / 2), math.sin(a / 2), 0.0, 0.0])
    assert r == pytest.approx(a) and p == pytest.approx(0.0, abs=1e-12)
    assert all(math.isnan(v) for v in roll_pitch(np.array([np.nan, 0.0, 0.0, 0.0])))


def test_huge_finite_readings_are_no_bad_state() -> None:
    # Their sum overflows to Inf: each field is then looked at, and every value is finite.
    rig = Rig()
    rig.stand()
    rig.state.gyro[:] = (1e308, 1e308, 0.0)
    rig.state.acc[:] = (-1e308, -1e308, 9.8)
    rig.tick()
    assert rig.sup.mode is Mode.STAND and "bad_state" not in rig.sup.counts


def test_huge_finite_policy_targets_are_clamped_not_taken_for_nan() -> None:
    rig = Rig()
    rig.stand()
    rig.sup.request("policy")
    rig.tick(q_policy=np.array(ROBOT.joints.default_pos))
    cmd = rig.tick(q_policy=np.full(12, 1e308))
    assert rig.sup.mode is Mode.POLICY and "policy_nan" not in rig.sup.counts
    assert rig.sup.counts["joint_limit"] == 1 and cmd.is_finite()


def test_unknown_request_is_rejected() -> None:
    with pytest.raises(ValueError, match="unknown supervisor request 'jump'"):
        Supervisor(ROBOT).request("jump")


# ---- fail-safe: damping from any state, an authoritative e-stop, IMU faults ---------------------------
def test_a_nan_joint_position_damps_with_a_command_that_can_be_sent() -> None:
    rig = Rig()
    rig.stand()
    rig.state.q[4] = np.nan
    cmd = rig.tick()
    assert rig.sup.mode is Mode.DAMPING and rig.sup.latched.kind == "bad_state"
    assert "q holds NaN" in rig.sup.latched.reason
    # Nothing measured is in it: the driver sends it, the motors hold no position and damp.
    assert cmd.is_finite() and not cmd.kp.any() and not cmd.dq.any() and np.allclose(cmd.kd, ROBOT.gains.damping_kd)


@pytest.mark.parametrize(
    ("field", "value", "why"),
    [
        ("gyro", (np.nan, 0.0, 0.0), "gyro holds NaN"),
        ("acc", (0.0, np.inf, 9.8), "acc holds NaN or Inf"),
        ("quat", (0.0, 0.0, 0.0, 0.0), "quaternion norm 0.000"),
        ("quat", (2.0, 0.0, 0.0, 0.0), "quaternion norm 2.000"),
    ],
)
def test_a_broken_imu_reading_is_a_bad_state(field, value, why) -> None:
    rig = Rig()
    rig.stand()
    getattr(rig.state, field)[:] = value
    rig.tick()
    assert rig.sup.mode is Mode.DAMPING and rig.sup.latched.kind == "bad_state" and why in rig.sup.latched.reason


def test_an_estop_drops_every_request_queued_with_it() -> None:
    rig = Rig()
    rig.stand()
    rig.sup.request("sit")
    rig.sup.estop("test")
    rig.tick()
    assert rig.sup.mode is Mode.DAMPING
    # reset, stand, e-stop within one tick: the e-stop wins and nothing queued with it survives.
    for action in ("reset", "stand"):
        rig.sup.request(action)
    rig.sup.estop("again")
    rig.tick(5)
    assert rig.sup.mode is Mode.DAMPING and rig.sup.counts["dropped_by_estop"] == 3
    # A reset on its own, later, is still honoured.
    rig.sup.request("reset")
    rig.tick()
    assert rig.sup.mode is Mode.PASSIVE
