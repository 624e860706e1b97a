"""The body state estimator: gravity, contact hysteresis, IMU integration, and velocity against Go2Sim's truth.

The integration tests drive the MuJoCo fake robot in lockstep with the estimator (one estimator update per
physics step, 500 Hz) and compare the estimated body velocity with the simulator's ground truth:

- stand: holding the default pose;
- sway: the trunk swayed on planted feet by joint targets from the inverse kinematics;
- push: lateral and forward shoves while standing, heading 0.7 rad;
- trot forward / backward: an open-loop diagonal trot (foot trajectories through the inverse kinematics),
  with touchdowns, lift-offs and foot slip, sensor noise on;
- drop: free fall with no foot on the ground (the IMU alone), then the landing.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from masq_deploy.config import EstimatorConfig, load_robot_config
from masq_deploy.drivers.base import RobotState
from masq_deploy.drivers.mujoco_sim import Go2Sim, SimFaults
from masq_deploy.runtime.estimator import (
    MAX_SPAN,
    BodyEstimate,
    StateEstimator,
    projected_gravity,
)
from masq_deploy.runtime.kinematics import Go2Kinematics

ROBOT = load_robot_config("go2")
# Each test runs on the compiled update and on the Python one (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("estimator_update")
DT = 0.002


def _quat_axis_angle(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * a])


# ---- gravity ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("quat", "expected"),
    [
        (_quat_axis_angle((1, 0, 0), 0.0), (0.0, 0.0, -1.0)),
        # Yaw does not move gravity in the body frame.
        (_quat_axis_angle((0, 0, 1), 2.0), (0.0, 0.0, -1.0)),
        # Rolled +90 deg (left side up): gravity points to the body's right (-y).
        (_quat_axis_angle((1, 0, 0), np.pi / 2), (0.0, -1.0, 0.0)),
        # Pitched +30 deg (nose down): gravity gains a forward component.
        (_quat_axis_angle((0, 1, 0), np.pi / 6), (0.5, 0.0, -np.sqrt(3) / 2)),
        # Upside down.
        (_quat_axis_angle((1, 0, 0), np.pi), (0.0, 0.0, 1.0)),
    ],
)
def test_projected_gravity_of_known_attitudes(quat: np.ndarray, expected: tuple[float, float, float]) -> None:
    np.testing.assert_allclose(projected_gravity(quat), expected, atol=1e-12)
    est = StateEstimator(ROBOT)
    state = RobotState()
    state.quat[:] = quat
    np.testing.assert_allclose(est.update(state).projected_gravity, expected, atol=1e-12)


def test_projected_gravity_matches_mujoco_rotation_for_random_quaternions() -> None:
    rng = np.random.default_rng(0)
    mat = np.zeros(9)
    for _ in range(100):
        q = rng.normal(size=4)
        unit = q / np.linalg.norm(q)
        mujoco.mju_quat2Mat(mat, unit)
        want = mat.reshape(3, 3).T @ np.array([0.0, 0.0, -1.0])
        # A slightly non-unit quaternion (as float32 on the wire) gives the same direction.
        np.testing.assert_allclose(projected_gravity(q * 1.3), want, atol=1e-12)


# ---- contacts ---------------------------------------------------------------------------------------
def test_contact_hysteresis_does_not_chatter() -> None:
    cfg = EstimatorConfig(contact_on_n=20.0, contact_off_n=10.0)
    est = StateEstimator(ROBOT, config=cfg)
    state = RobotState()
    rng = np.random.default_rng(1)
    hover = 15.0 + rng.uniform(-4.5, 4.5, size=(400, 4))
    # The hovering force crosses its own mean all the time: one threshold at 15 would chatter.
    assert np.count_nonzero(np.diff(hover > 15.0, axis=0)) > 100

    def run(forces: np.ndarray) -> np.ndarray:
        seen = np.zeros((len(forces), 4), dtype=bool)
        for i, f in enumerate(forces):
            state.foot_force[:] = f
            seen[i] = est.update(state).contacts
        return seen

    # Starting out of contact, hovering never enters contact.
    assert not run(hover).any()
    # One reading above the on threshold enters; hovering afterwards keeps the contact.
    seen = run(np.vstack([np.full((1, 4), 25.0), hover]))
    assert seen.all()
    # Dropping below the off threshold leaves; hovering afterwards stays out.
    seen = run(np.vstack([np.full((1, 4), 5.0), hover]))
    assert not seen.any()
    # Legs are independent and in SDK order.
    state.foot_force[:] = (30.0, 0.0, 30.0, 0.0)
    np.testing.assert_array_equal(est.update(state).contacts, [True, False, True, False])


def test_stance_weight_ignores_a_fresh_touchdown_then_ramps_up() -> None:
    cfg = EstimatorConfig(touchdown_delay_s=0.006, touchdown_ramp_s=0.02)
    est = StateEstimator(ROBOT, config=cfg)
    state = RobotState()
    state.foot_force[:] = (50.0, 0.0, 0.0, 0.0)
    weights = [est.update(state).stance_weight[0] for _ in range(20)]
    assert weights[:3] == [0.0, 0.0, 0.0]
    assert all(b >= a for a, b in zip(weights, weights[1:], strict=False))
    assert weights[-1] == 1.0 and 0.0 < weights[8] < 1.0
    # Lift-off resets the leg: the next touchdown starts from zero again.
    state.foot_force[:] = 0.0
    assert est.update(state).stance_weight[0] == 0.0
    state.foot_force[:] = (50.0, 0.0, 0.0, 0.0)
    assert est.update(state).stance_weight[0] == 0.0


def test_config_rejects_inverted_thresholds() -> None:
    with pytest.raises(ValueError, match="contact_off_n"):
        EstimatorConfig(contact_on_n=10.0, contact_off_n=10.0)
    with pytest.raises(ValueError, match="leg_vel_std"):
        EstimatorConfig(leg_vel_std=0.0)


# ---- IMU only ---------------------------------------------------------------------------------------
def test_without_stance_the_imu_is_integrated() -> None:
    est = StateEstimator(ROBOT, dt=DT)
    state = RobotState()
    yaw = _quat_axis_angle((0, 0, 1), 1.2)
    state.quat[:] = yaw
    # Body-frame specific force: 0.5 m/s^2 forward, 0.2 m/s^2 to the right, 0.3 m/s^2 up on top of gravity.
    state.acc[:] = (0.5, -0.2, 9.81 + 0.3)
    for _ in range(500):
        e = est.update(state)
    np.testing.assert_allclose(e.base_lin_vel, (0.5, -0.2, 0.3), atol=1e-9)
    assert not e.contacts.any()
    # Its uncertainty grows while nothing corrects it.
    first = StateEstimator(ROBOT, dt=DT).update(state).lin_vel_std
    assert e.lin_vel_std > first


def test_an_update_after_missed_samples_spans_their_periods() -> None:
    # The robot sends a state every tick; a loop that missed one sees seq jump by two and must integrate both
    # periods, or the velocity falls behind by what the missed samples carried and a touchdown ramps up late.
    state = RobotState()
    state.acc[:] = (0.5, 0.0, 9.81)
    for force in (0.0, 50.0):  # in flight: the IMU alone; leg 0 touching down: its stance weight
        state.foot_force[0] = force
        every, halves = StateEstimator(ROBOT, dt=DT), StateEstimator(ROBOT, dt=DT)
        seen: dict[int, tuple[float, float]] = {}
        for seq in range(1, 501):
            state.seq = seq
            e = every.update(state)
            seen[seq] = (e.base_lin_vel[0], e.stance_weight[0])
        for seq in range(2, 501, 2):
            state.seq = seq
            e = halves.update(state)
            # Its first update counted one period, so it stays one behind: as the other was one sample before.
            got = (e.base_lin_vel[0], e.stance_weight[0])
            if force:
                assert got[1] == seen[seq - 1][1]
            else:
                assert got == pytest.approx(seen[seq - 1], abs=1e-12)
        assert (every.late, every.unseen, every.updates) == (0, 0, 500)
        assert (halves.late, halves.unseen, halves.updates) == (249, 249, 250)
        if not force:
            assert seen[500][0] == pytest.approx(0.5 * 500 * DT, abs=1e-12)
    assert seen[20][1] == 1.0 > seen[8][1] > 0.0  # the ramp was under way in the samples compared
    # A long gap counts MAX_SPAN periods, and a sequence that went back (a new driver) one.
    state.foot_force[:] = 0.0
    gap = StateEstimator(ROBOT, dt=DT)
    for seq, v in ((1, 0.5 * DT), (1 + 50, 0.5 * DT * (1 + MAX_SPAN)), (3, 0.5 * DT * (2 + MAX_SPAN))):
        state.seq = seq
        assert gap.update(state).base_lin_vel[0] == pytest.approx(v, abs=1e-12)
    assert (gap.late, gap.unseen) == (1, 49)


def test_accelerometer_bias_is_learned_in_stance_and_used_in_flight() -> None:
    est = StateEstimator(ROBOT, dt=DT)
    state = RobotState()
    state.q[:] = ROBOT.joints.default_pos
    state.foot_force[:] = 40.0
    # Standing still on a pitched, yawed trunk with a biased accelerometer.
    quat = _quat_axis_angle((0.3, 1.0, 0.5), 0.3)
    state.quat[:] = quat
    bias = np.array([0.2, -0.1, 0.15])
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    state.acc[:] = mat.reshape(3, 3).T @ np.array([0.0, 0.0, 9.81]) + bias
    for _ in range(round(10.0 / DT)):
        e = est.update(state)
    np.testing.assert_allclose(e.acc_bias, bias, atol=0.005)
    assert np.abs(e.base_lin_vel).max() < 1e-3
    # With every foot off the ground the learned bias keeps the integration from drifting:
    # 0.27 m/s^2 of bias over 0.5 s would be 0.13 m/s.
    state.foot_force[:] = 0.0
    for _ in range(round(0.5 / DT)):
        e = est.update(state)
    assert np.abs(e.base_lin_vel).max() < 0.01


def test_estimate_arrays_are_reused_and_reset_clears_them() -> None:
    est = StateEstimator(ROBOT)
    state = RobotState()
    state.acc[:] = (1.0, 0.0, 9.81)
    e1 = est.update(state)
    arrays = {f.name: getattr(e1, f.name) for f in dataclasses.fields(BodyEstimate)
              if isinstance(getattr(e1, f.name), np.ndarray)}
    assert len(arrays) >= 5
    e2 = est.update(state)
    assert e2 is e1
    assert all(getattr(e2, name) is a for name, a in arrays.items())
    assert e2.base_lin_vel[0] > 0.0
    est.reset()
    assert not est.estimate.base_lin_vel.any() and not est.estimate.contacts.any()


def test_a_corrupt_sample_does_not_poison_the_filter() -> None:
    est = StateEstimator(ROBOT)
    state = RobotState()
    state.q[:] = ROBOT.joints.default_pos
    state.foot_force[:] = 40.0
    state.acc[:] = (0.0, 0.0, 9.81)
    for _ in range(50):
        est.update(state)
    bad = state.copy()
    bad.acc[0] = np.nan
    est.update(bad)
    assert est.skipped == 1
    bad = state.copy()
    bad.dq[4] = np.nan
    est.update(bad)
    for _ in range(5):
        e = est.update(state)
    assert np.isfinite(e.base_lin_vel).all() and np.isfinite(e.acc_bias).all()
    assert np.abs(e.base_lin_vel).max() < 1e-9


# ---- against the simulator --------------------------------------------------------------------------
@dataclasses.dataclass
class Run:
    """One lockstep run: per tick, estimate, leg odometry alone and truth (m/s, body frame)."""

    est: np.ndarray
    legs: np.ndarray
    truth: np.ndarray
    contacts: np.ndarray
    truth_contacts: np.ndarray
    world_vel: np.ndarray

    def rms(self, which: str = "est", start_s: float = 0.5, stop_s: float | None = None) -> float:
        sl = slice(round(start_s / DT), None if stop_s is None else round(stop_s / DT))
        err = getattr(self, which)[sl] - self.truth[sl]
        return float(np.sqrt((err**2).sum(axis=1).mean()))


def _trot_targets(kin: Go2Kinematics, feet0: np.ndarray, t: float, speed: float, freq: float,
                  lift: float) -> np.ndarray:
    """Joint targets of an open-loop diagonal trot (FR+RL, then FL+RR), half the cycle in stance: stance feet
    sweep backward at ``speed`` in the body frame, swing feet return along a raised arc."""
    feet = feet0.copy()
    v = speed * min(t, 1.0)
    half = 0.25 * v / freq
    for leg, offset in enumerate((0.0, 0.5, 0.5, 0.0)):
        phase = (freq * t + offset) % 1.0
        if phase < 0.5:
            feet[leg, 0] += half * (1.0 - 4.0 * phase)
        else:
            s = 2.0 * phase - 1.0
            feet[leg, 0] += half * (2.0 * s - 1.0)
            feet[leg, 2] += lift * np.sin(np.pi * s)
    return kin.inverse(feet).reshape(12)


def _drive(scenario: str, seconds: float, noise: float = 0.0, yaw: float = 0.0) -> Run:
    sim = Go2Sim(ROBOT, faults=SimFaults(sensor_noise_std=noise), seed=3)
    if scenario == "drop":
        sim.reset("standing", base_pos=(0.0, 0.0, 0.6), yaw=yaw, settle_s=0.0)
    else:
        sim.reset("standing", yaw=yaw)
    est = StateEstimator(ROBOT, dt=sim.physics_dt)
    kin = Go2Kinematics(legs=ROBOT.robot.legs)
    q0 = np.asarray(ROBOT.joints.default_pos)
    feet0 = kin.forward(q0)
    gains = {"fwd": (80.0, 2.0), "back": (40.0, 1.0)}.get(scenario, (ROBOT.gains.stand_kp, ROBOT.gains.stand_kd))
    kp, kd, zero = np.full(12, gains[0]), np.full(12, gains[1]), np.zeros(12)
    state = RobotState()
    n = round(seconds / sim.physics_dt)
    rec = {k: np.zeros((n, 3)) for k in ("est", "legs", "truth", "world_vel")}
    contacts, truth_contacts = np.zeros((n, 4), bool), np.zeros((n, 4), bool)
    for i in range(n):
        t = i * sim.physics_dt
        target = q0
        if scenario == "sway":
            feet = feet0.copy()
            feet[:, 0] += 0.04 * np.sin(2 * np.pi * 1.0 * t)
            feet[:, 1] += 0.03 * np.sin(2 * np.pi * 0.7 * t)
            feet[:, 2] += 0.03 * np.sin(2 * np.pi * 1.3 * t)
            target = kin.inverse(feet).reshape(12)
        elif scenario == "fwd":
            target = _trot_targets(kin, feet0, t, speed=0.4, freq=2.5, lift=0.08)
        elif scenario == "back":
            target = _trot_targets(kin, feet0, t, speed=-0.4, freq=2.5, lift=0.06)
        elif scenario == "push" and i == round(1.0 / sim.physics_dt):
            sim.push((0.0, 80.0, 0.0), 0.2)
        elif scenario == "push" and i == round(2.5 / sim.physics_dt):
            sim.push((60.0, 0.0, 0.0), 0.2, point_body=(0.1, 0.0, 0.05))
        sim.set_command(target, zero, kp, kd, zero)
        sim.step(1)
        s = sim.state()
        state.q[:], state.dq[:], state.quat[:] = s.q, s.dq, s.imu_quat
        state.gyro[:], state.acc[:], state.foot_force[:] = s.gyro, s.acc, s.foot_force
        e = est.update(state)
        gt = sim.ground_truth()
        rec["est"][i], rec["legs"][i], rec["truth"][i], rec["world_vel"][i] = (
            e.base_lin_vel, e.leg_lin_vel, gt.lin_vel_body, gt.lin_vel_world)
        contacts[i], truth_contacts[i] = e.contacts, gt.foot_contact
    return Run(**rec, contacts=contacts, truth_contacts=truth_contacts)


@pytest.fixture(scope="module")
def runs() -> dict[str, Run]:
    return {
        "stand": _drive("stand", 2.0, noise=0.01),
        "sway": _drive("sway", 3.0, noise=0.01),
        "push": _drive("push", 3.5, noise=0.01, yaw=0.7),
        "fwd": _drive("fwd", 4.0, noise=0.01),
        "back": _drive("back", 4.0, noise=0.01),
    }


def test_standing_still_reads_zero(runs: dict[str, Run]) -> None:
    r = runs["stand"]
    assert r.contacts[-1].all()
    assert r.rms() < 0.008
    # The filter removes most of the leg odometry's joint-velocity noise.
    assert r.rms() < 0.5 * r.rms("legs")


def test_sway_on_planted_feet_is_tracked(runs: dict[str, Run]) -> None:
    r = runs["sway"]
    speed = float(np.sqrt((r.truth[250:] ** 2).sum(axis=1).mean()))
    assert speed > 0.15
    # The feet stay planted, though a lightly loaded foot can dip under the contact threshold.
    assert r.truth_contacts[250:].mean() > 0.99
    # Planted feet leave only sensor noise and contact softness: the model must be near exact here
    # (without the foot-rolling term this reads about 0.02 m/s).
    assert r.rms() < 0.012


def test_pushes_are_tracked_under_a_heading(runs: dict[str, Run]) -> None:
    r = runs["push"]
    assert np.abs(r.truth).max() > 0.1
    assert r.rms() < 0.012


@pytest.mark.parametrize("scenario", ["fwd", "back"])
def test_trot_velocity_rms_within_target(runs: dict[str, Run], scenario: str) -> None:
    r = runs[scenario]
    vx = float(r.truth[500:, 0].mean())
    # The robot really walks, with feet touching down and lifting off.
    assert abs(vx) > 0.1 and np.sign(vx) == (1.0 if scenario == "fwd" else -1.0)
    assert np.count_nonzero(np.diff(r.contacts.astype(int), axis=0)) > 20
    assert r.rms() <= 0.1
    # Fusion beats leg odometry alone.
    assert r.rms() < r.rms("legs")
    # Contacts agree with the simulator's own most of the time (ours lag by the hysteresis only).
    assert (r.contacts == r.truth_contacts).mean() > 0.85


def test_free_fall_is_integrated_from_the_imu() -> None:
    r = _drive("drop", 0.8)
    flight = ~r.truth_contacts.any(axis=1)
    n_flight = int(np.argmin(flight))
    assert n_flight > 50
    assert not r.contacts[:n_flight].any()
    assert r.truth[n_flight - 1, 2] < -1.5
    err = np.abs(r.est[:n_flight] - r.truth[:n_flight]).max()
    assert err < 0.01
    # After the landing the legs pull it back to the truth.
    assert r.rms(start_s=0.6) < 0.05
