"""Foot contacts per foot and without foot sensors: per-foot thresholds, the dead-sensor watch, the gait schedule the
fallback follows, and the deployed loop on the lockstep fake robot walking with sensors off, dead or stuck."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from masq_deploy.config import EstimatorConfig, load_robot_config
from masq_deploy.drivers.base import RobotState
from masq_deploy.drivers.mujoco_sim.foot_sensor import FootSensor, FootSensorModel
from masq_deploy.errors import ConfigError
from masq_deploy.evaluation.rig import LockstepRig, quiet_supervisor
from masq_deploy.runtime.contact_estimate import WATCH_EVERY, DeadSensorWatch, GaitSchedule
from masq_deploy.runtime.estimator import StateEstimator
from masq_deploy.runtime.onnx_policy import OnnxPolicy
from masq_deploy.runtime.session import DEFAULT_POLICY

# Each test runs on the compiled update and on the Python one (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("estimator_update")

ROBOT = load_robot_config("go2")
DT = 0.002
GO2 = Path(__file__).resolve().parents[2] / "firmware_configs" / "go2.toml"


def _robot(**estimator: object):
    return dataclasses.replace(ROBOT, estimator=dataclasses.replace(ROBOT.estimator, **estimator))


# ---- per-foot thresholds -------------------------------------------------------------------------------------
def test_per_foot_thresholds_hold_each_foot_to_its_own_sensor() -> None:
    cfg = EstimatorConfig(contact_on_n=[60.0, 80.0, 50.0, 70.0], contact_off_n=[40.0, 60.0, 30.0, 50.0])
    est = StateEstimator(ROBOT, dt=DT, config=cfg)
    st = RobotState(quat=np.array([1.0, 0.0, 0.0, 0.0]), acc=np.array([0.0, 0.0, 9.81]))
    seen = []
    # 65 counts is in for FR (on 60), out for FL (on 80); then 55 holds FR in (off 40) and never brings FL in.
    for seq, force in enumerate(([65, 65, 45, 75], [55, 55, 55, 55], [35, 70, 25, 45])):
        st.foot_force[:] = force
        st.seq = seq + 1
        seen.append(est.update(st).contacts.tolist())
    assert seen == [[True, False, False, True], [True, False, True, True], [False, False, False, False]]


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("contact_on_n = 20.0", "contact_on_n = [60.0, 70.0, 80.0]",
         r"estimator.contact_on_n: expected one number, or 4 \(one per foot, SDK order FR, FL, RR, RL\), got 3"),
        ("contact_off_n = 10.0", "contact_off_n = [10.0, 10.0, 25.0, 10.0]",
         r"estimator.contact_off_n\[2\]: expected a value below contact_on_n \(20\), got 25"),
        ('foot_sensors = "auto"', 'foot_sensors = "maybe"',
         r"estimator.foot_sensors: expected one of 'auto', 'on', 'off', got str 'maybe'"),
        ("dead_sensor_s = 1.0", "dead_sensor_s = 0.0", r"estimator.dead_sensor_s: expected a value >= 0.1"),
        ("contact_torque_nm = 4.0", "contact_torque_nm = -1.0", r"estimator.contact_torque_nm: expected a value >= 0"),
    ],
)
def test_a_bad_contact_setting_is_one_line_naming_the_file_and_key(tmp_path: Path, old: str, new: str,
                                                                 message: str) -> None:
    path = tmp_path / "go2_bad.toml"
    text = GO2.read_text()
    assert text.count(old) == 1
    path.write_text(text.replace(old, new))
    with pytest.raises(ConfigError, match=f"^{path}: {message}") as err:
        load_robot_config(path)
    assert "\n" not in str(err.value)


# ---- the dead-sensor watch -------------------------------------------------------------------------------------
class _Schedule:
    """A trot's schedule at 2 Hz, SDK order (FR+RL, then FL+RR), with a walking switch."""

    def __init__(self) -> None:
        self.walking = True
        self.t = 0.0

    def stance(self, span: int, out: np.ndarray) -> np.ndarray:
        first = (self.t * 2.0) % 1.0 < 0.5
        out[:] = (first, not first, not first, first)
        return out


def _watch(readings, seconds: float, walking: bool = True, cfg: EstimatorConfig | None = None):
    cfg = cfg or EstimatorConfig()
    watch, sched = DeadSensorWatch(cfg, DT), _Schedule()
    sched.walking = walking
    found_at = {}
    for k in range(round(seconds / DT)):
        sched.t = k * DT
        new = watch.update(np.asarray(readings(k), dtype=float), sched, 1)
        if new is not None:
            for i in np.flatnonzero(new):
                found_at[int(i)] = sched.t
    return watch, found_at


def test_a_foot_that_reads_a_constant_while_walking_is_found_dead_after_dead_sensor_s() -> None:
    rng = np.random.default_rng(0)
    # FR reads 0 (not enabled), RL stuck at 57; FL and RR are live sensors with a count of noise.
    watch, found = _watch(lambda k: [0.0, 30 + rng.integers(-1, 2), 40 + rng.integers(-1, 2), 57.0], 3.0)
    assert watch.dead.tolist() == [True, False, False, True]
    assert found.keys() == {0, 3}
    assert all(1.0 <= t <= 1.0 + WATCH_EVERY * DT + 1e-9 for t in found.values()), found


def test_no_foot_is_found_dead_standing_still_or_unless_the_schedule_swung_it() -> None:
    # Not walking: a constant reading says nothing (the robot stands, lies, or is held up).
    watch, _ = _watch(lambda k: [50.0, 50.0, 50.0, 50.0], 3.0, walking=False)
    assert not watch.dead.any()
    # A live foot whose swing reads exactly 0 for each half cycle changes every cycle: never dead.
    watch, _ = _watch(lambda k: [0.0 if (k * DT * 2.0) % 1.0 >= 0.5 else 40.0 + k % 3] * 4, 4.0)
    assert not watch.dead.any()


# ---- the schedule --------------------------------------------------------------------------------------------
def test_the_schedule_is_the_gait_clocks_stance_in_sdk_order_tick_by_tick() -> None:
    policy = OnnxPolicy.load(DEFAULT_POLICY)
    rig = LockstepRig(ROBOT, policy)
    sched = GaitSchedule(rig.loop, rig.period)
    leg_sdk = np.array([ROBOT.robot.legs.index(leg) for leg in policy.contract.policy.leg_order])
    out = np.zeros(4, dtype=bool)
    agree = []
    with quiet_supervisor():
        rig.start_policy("trot", (0.3, 0.0, 0.0))
        g = rig.loop.gait
        for _ in range(1000):
            rig.tick()
            got = sched.stance(1, out).copy()
            # The stance of the most recent step's clock (the clock has advanced past it), in SDK order.
            phases = (g.clock - policy.contract.policy.dt * g.frequency + np.array(
                policy.contract.leg_phase_offsets(g.gait))) % 1.0
            want = np.zeros(4, dtype=bool)
            want[leg_sdk] = phases < g.duration
            agree.append((got == want).all())
        rig.close()
    # Between steps the schedule runs ahead of the last step's phase by up to one policy step: most ticks agree, and
    # a leg order that was wrong would agree on none of a trot's.
    assert 0.8 < np.mean(agree) < 1.0


# ---- the deployed loop without foot sensors ---------------------------------------------------------------------
def _walk(robot, seconds: float, sensor: FootSensorModel | None = None, command=(0.5, 0.0, 0.0)):
    """Trot on the lockstep rig; (rig, mean planar velocity error after the first second, POLICY entry time)."""
    rig = LockstepRig(robot, OnnxPolicy.load(DEFAULT_POLICY))
    if sensor is not None:
        rig.driver.foot_sensor = FootSensor(sensor)
    err = []
    with quiet_supervisor():
        rig.start_policy("trot", command)
        t0 = rig.sim.time
        for _ in range(round(seconds / rig.period)):
            rig.tick()
            gt = rig.sim.ground_truth()
            if rig.sim.time - t0 > 1.0:
                err.append(np.abs(rig.loop.estimate.base_lin_vel[:2] - gt.lin_vel_body[:2]).mean())
        fell = rig.fallen()
        rig.close()
    assert not fell
    return rig, float(np.mean(err)), t0


def _events(rig, kind: str) -> list:
    return [ev for ev in rig.sup.events if ev.kind == kind]


def test_with_foot_sensors_off_the_loop_walks_on_the_schedule_and_says_so() -> None:
    rig, err, _ = _walk(_robot(foot_sensors="off"), 3.0)
    assert rig.loop.estimator.sensorless.all()
    (ev,) = _events(rig, "contacts_from_schedule")
    assert 'foot_sensors = "off"' in ev.reason
    # The sensors' own run of this trot stays under 0.01 m/s; the schedule, gated by height and torque, near it.
    assert err < 0.03, err


def test_a_dead_foot_is_found_while_walking_and_its_contacts_come_from_the_schedule() -> None:
    rig, err, t0 = _walk(ROBOT, 4.0, FootSensorModel(dead=["RL"]))
    est = rig.loop.estimator
    assert est.sensorless.tolist() == [False, False, False, True]
    (ev,) = _events(rig, "foot_sensor_dead")
    assert ev.reason.startswith("foot force of RL (reads 0) unchanged for 1 s of walking"), ev.reason
    assert 1.0 <= ev.t - t0 <= 1.1, ev.t - t0
    assert err < 0.03, err


def test_with_foot_sensors_on_a_stuck_foot_is_never_switched() -> None:
    rig, _, _ = _walk(_robot(foot_sensors="on"), 3.0, FootSensorModel(stuck=["FL"], stuck_at_s=2.5))
    assert not rig.loop.estimator.sensorless.any() and not _events(rig, "foot_sensor_dead")


def test_the_default_watch_changes_nothing_for_healthy_sensors() -> None:
    rig, err, _ = _walk(ROBOT, 3.0)
    assert not rig.loop.estimator.sensorless.any() and not _events(rig, "foot_sensor_dead")
    assert err < 0.02, err


def test_an_estimator_outside_a_loop_has_no_schedule_and_uses_height_alone() -> None:
    robot = _robot(foot_sensors="off")
    est = StateEstimator(robot, dt=DT, config=robot.estimator)
    assert est.schedule is None
    st = RobotState(quat=np.array([1.0, 0.0, 0.0, 0.0]), acc=np.array([0.0, 0.0, 9.81]),
                    q=np.array(ROBOT.joints.default_pos), seq=1)
    st.q[2] = -1.2  # FR's knee straighter: that foot a few cm lower than the others
    assert est.update(st).contacts.tolist() == [True, False, False, False]
    st.q[2], st.seq = -1.5, 2  # the default pose: every foot on the floor
    assert est.update(st).contacts.tolist() == [True, True, True, True]
