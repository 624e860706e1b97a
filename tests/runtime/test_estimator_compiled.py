"""The compiled estimator update (runtime/_estimate.c) against the Python one: the same bits, sample for sample.

On random samples (NaN and infinite joints, forces and IMU values among them, samples missed and sequences that go
back, resets), and on the deployed loop in lockstep with a foot sensor that dies while walking (the dead-sensor watch,
then the gait schedule for that foot) or with no foot sensors at all.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.base import RobotState
from masq_deploy.drivers.mujoco_sim.foot_sensor import FootSensor, FootSensorModel
from masq_deploy.evaluation.rig import LockstepRig, quiet_supervisor
from masq_deploy.runtime import estimator
from masq_deploy.runtime.estimator import StateEstimator
from masq_deploy.runtime.onnx_policy import OnnxPolicy
from masq_deploy.runtime.session import DEFAULT_POLICY

ROBOT = load_robot_config("go2")
FIELDS = ("projected_gravity", "base_ang_vel", "base_lin_vel", "contacts", "foot_pos", "stance_weight",
          "leg_lin_vel", "acc_bias", "lin_vel_std")


@pytest.fixture(autouse=True)
def _compiled_is_there() -> None:
    if estimator._ESTIMATE is None:
        pytest.fail(f"the compiled estimator update is not loaded: {estimator.describe_update()}")


def _same(a: StateEstimator, b: StateEstimator, where: str) -> None:
    for name in FIELDS:
        x, y = np.asarray(getattr(a.estimate, name)), np.asarray(getattr(b.estimate, name))
        assert np.array_equal(x, y, equal_nan=True), f"{where}: {name} {x} != {y}"
    assert np.array_equal(a.kin.buffer, b.kin.buffer, equal_nan=True), f"{where}: kinematics"
    for counter in ("updates", "late", "unseen", "skipped"):
        assert getattr(a, counter) == getattr(b, counter), f"{where}: {counter}"


def _random_sample(rng: np.random.Generator, st: RobotState) -> None:
    st.q[:] = rng.normal(0.0, 1.0, 12)
    st.dq[:] = rng.normal(0.0, 5.0, 12)
    quat = rng.normal(size=4)
    st.quat[:] = quat / np.linalg.norm(quat) * rng.uniform(0.9, 1.1)  # not exactly unit, as float32 on the wire
    st.gyro[:] = rng.normal(0.0, 1.0, 3)
    st.acc[:] = rng.normal(0.0, 3.0, 3) + (0.0, 0.0, 9.81)
    st.foot_force[:] = rng.uniform(0.0, 60.0, 4)  # around the default thresholds: contacts come and go
    st.tau_est[:] = rng.normal(0.0, 5.0, 12)
    bad = (np.nan, np.inf, -np.inf)
    if rng.random() < 0.02:
        st.q[rng.integers(12)] = bad[rng.integers(3)]
    if rng.random() < 0.02:
        st.dq[rng.integers(12)] = bad[rng.integers(3)]
    if rng.random() < 0.01:
        st.acc[rng.integers(3)] = np.nan
    if rng.random() < 0.01:
        st.quat[rng.integers(4)] = np.inf
    if rng.random() < 0.02:
        st.foot_force[rng.integers(4)] = np.nan


@pytest.mark.parametrize("seed", [0, 1])
def test_random_samples_give_the_same_bits(seed: int) -> None:
    rng = np.random.default_rng(seed)
    fast, ref = StateEstimator(ROBOT, compiled=True), StateEstimator(ROBOT, compiled=False)
    assert fast.compiled and not ref.compiled
    st = RobotState()
    seq = 0
    for i in range(4000):
        # Mostly the next sample; some missed (up to past MAX_SPAN), some repeated or gone back (a new driver).
        seq = max(seq + int(rng.choice([1, 1, 1, 1, 2, 3, 0, -4, 14])), 0)
        st.seq = seq
        _random_sample(rng, st)
        fast.update(st)
        ref.update(st)
        _same(fast, ref, f"sample {i}")
        if i == 2500:
            fast.reset()
            ref.reset()
    # The run went through every branch: skipped IMU samples, late updates, corrections and none.
    assert fast.skipped > 10 and fast.late > 500
    assert np.isfinite(fast.estimate.base_lin_vel).all()


def test_a_steady_stance_converges_the_same_way() -> None:
    # Four feet down, level and still: the corrections run every tick and the covariance settles.
    fast, ref = StateEstimator(ROBOT, compiled=True), StateEstimator(ROBOT, compiled=False)
    st = RobotState(q=np.array(ROBOT.joints.default_pos), quat=np.array([1.0, 0.0, 0.0, 0.0]),
                    acc=np.array([0.05, -0.02, 9.81]), foot_force=np.full(4, 80.0))
    for seq in range(1, 1500):
        st.seq = seq
        fast.update(st)
        ref.update(st)
    _same(fast, ref, "stance")
    assert fast.estimate.stance_weight.tolist() == [1.0] * 4
    assert np.abs(fast.estimate.base_lin_vel).max() < 0.01


def _trot(robot, sensor: FootSensorModel | None, compiled: bool, monkeypatch) -> tuple[np.ndarray, ...]:
    if not compiled:
        monkeypatch.setattr(estimator, "_ESTIMATE", None)
    rig = LockstepRig(robot, OnnxPolicy.load(DEFAULT_POLICY))
    monkeypatch.undo()
    assert rig.loop.estimator.compiled is compiled
    if sensor is not None:
        rig.driver.foot_sensor = FootSensor(sensor)
    vel, contacts, qpos = [], [], []
    with quiet_supervisor():
        rig.start_policy("trot", (0.5, 0.0, 0.0))
        for _ in range(round(2.5 / rig.period)):
            rig.tick()
            vel.append(rig.loop.estimate.base_lin_vel.copy())
            contacts.append(rig.loop.estimate.contacts.copy())
            qpos.append(rig.sim.data.qpos.copy())
        sensorless = rig.loop.estimator.sensorless.copy()
        rig.close()
    return np.array(vel), np.array(contacts), np.array(qpos), sensorless


@pytest.mark.parametrize(("foot_sensors", "sensor"), [
    ("auto", FootSensorModel(dead=["RL"])),  # the watch finds RL dead after 1 s; then the schedule for it
    ("off", None),  # every foot on the schedule from the start
])
def test_the_deployed_loop_walks_the_same_on_both_updates(foot_sensors, sensor, monkeypatch) -> None:
    robot = dataclasses.replace(ROBOT, estimator=dataclasses.replace(ROBOT.estimator, foot_sensors=foot_sensors))
    fast = _trot(robot, sensor, True, monkeypatch)
    ref = _trot(robot, sensor, False, monkeypatch)
    for name, x, y in zip(("velocity", "contacts", "qpos", "sensorless"), fast, ref, strict=True):
        assert np.array_equal(x, y), name
    vel, _, qpos, sensorless = fast
    assert sensorless[3] and (sensorless.all() if foot_sensors == "off" else not sensorless[:3].any())
    assert qpos[-1, 0] - qpos[0, 0] > 0.5  # it walked
    assert 0.3 < vel[-250:, 0].mean() < 0.7


def test_the_core_refuses_what_does_not_fit() -> None:
    est = StateEstimator(ROBOT, compiled=True)
    core = est._core
    st = RobotState()
    with pytest.raises(RuntimeError, match="no begin"):
        core.finish(st.f, 1, None)
    with pytest.raises(ValueError, match="span must be >= 1"):
        core.step(st.f, 0)
    with pytest.raises(ValueError, match="state buffer must hold"):
        core.step(st.f[:-1], 1)
    assert core.begin(st.f) is not None
    with pytest.raises(ValueError, match="override must hold 4 items"):
        core.finish(st.f, 1, [None, None, None])
    with pytest.raises(ValueError, match="must hold 14 values"):
        type(core)(tuple(range(48)), (0, 12, 24, 28, 31, 34), st.f.size, np.zeros(13), np.zeros(19), np.zeros(4, bool),
                   np.zeros(72))
    with pytest.raises(ValueError, match="does not fit a state"):
        type(core)(tuple(range(48)), (0, 12, 24, 28, 31, st.f.size), st.f.size, np.zeros(14), np.zeros(19),
                   np.zeros(4, bool), np.zeros(72))


def test_compiled_true_where_it_is_not_built_says_so(monkeypatch) -> None:
    monkeypatch.setattr(estimator, "_ESTIMATE", None)
    with pytest.raises(RuntimeError, match=r"compiled=True\): the compiled update is not there"):
        StateEstimator(ROBOT, compiled=True)
    assert not StateEstimator(ROBOT).compiled
