"""Go2Sim on real MuJoCo physics: model figures, name mapping, motor law, sensors, faults."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.mujoco_sim import BUNDLED_MODEL, NOISE_SCALE, Go2Sim, SimFaults, quat_to_rpy
from masq_deploy.errors import ConfigError

G = 9.81
ZEROS = np.zeros(12)


@pytest.fixture(scope="module")
def robot():
    return load_robot_config("go2")


def hold(sim: Go2Sim, q=None, kp: float | None = None, kd: float | None = None) -> None:
    """Command a PD hold at q (default: the standing pose) with the config's stand gains."""
    gains = sim.robot.gains
    q = sim.robot.joints.default_pos if q is None else q
    sim.set_command(q, ZEROS, np.full(12, gains.stand_kp if kp is None else kp),
                    np.full(12, gains.stand_kd if kd is None else kd), ZEROS)


def qpos_by_name(sim: Go2Sim, name: str) -> float:
    return float(sim.data.qpos[sim.model.joint(name).qposadr[0]])


def total_mass(sim: Go2Sim) -> float:
    return float(sim.model.body_mass.sum())


def write_variant(tmp_path: Path, name: str, edit) -> Path:
    """Write a copy of the bundled MJCF after edit(root) changed its XML tree."""
    tree = ET.parse(BUNDLED_MODEL)
    edit(tree.getroot())
    path = tmp_path / name
    tree.write(path)
    return path


def trunk(root: ET.Element) -> ET.Element:
    return root.find("./worldbody/body[@name='base']")


# ------------------------------------------------------------------------------------------ model


def test_bundled_model_figures(robot):
    sim = Go2Sim(robot)
    assert total_mass(sim) == pytest.approx(15.2, rel=0.05)
    assert sim.physics_dt == pytest.approx(0.002)
    assert sim.joint_names == list(robot.robot.joint_names)
    assert sim.map.torque_via_ctrl
    feet = [sim.model.geom(int(g)).name for g in sim.map.foot_geoms]
    assert feet == ["FR_foot", "FL_foot", "RR_foot", "RL_foot"]
    # The model's joint ranges are the config's, joint by joint, matched by name.
    for i, name in enumerate(sim.joint_names):
        lo, hi = sim.model.joint(name).range
        assert (lo, hi) == pytest.approx((robot.joints.pos_min[i], robot.joints.pos_max[i]), abs=1e-4)


def test_standing_height_with_default_pose(robot):
    sim = Go2Sim(robot)
    sim.reset("standing")
    hold(sim)
    sim.step(500)
    assert 0.27 <= sim.ground_truth().base_pos[2] <= 0.34


def _permute_legs(root: ET.Element) -> None:
    base = trunk(root)
    legs = {b.get("name"): b for b in base.findall("body")}
    for b in legs.values():
        base.remove(b)
    for name in ("RR_hip", "FL_hip", "RL_hip", "FR_hip"):
        base.append(legs[name])
    actuators = root.find("actuator")
    motors = list(actuators)
    for m in motors:
        actuators.remove(m)
    # Motor names need not match joint names: motors are found through the joint they drive.
    for k, m in enumerate(reversed(motors)):
        m.set("name", f"motor{k}")
        actuators.append(m)


def test_joints_are_mapped_by_name_whatever_the_declaration_order(robot, tmp_path):
    permuted = write_variant(tmp_path, "permuted.xml", _permute_legs)
    sim = Go2Sim(robot, permuted)
    assert sim.map.torque_via_ctrl
    assert sim.map.act_ids.tolist() == list(range(11, -1, -1))
    qpos_order = [sim.model.joint(j).name for j in range(1, sim.model.njnt)]
    assert qpos_order[:3] == ["RR_hip_joint", "RR_thigh_joint", "RR_calf_joint"]

    # A distinct angle per SDK index lands on the joint of that name and reads back in SDK order.
    pose = np.asarray(robot.joints.default_pos) + 0.01 * np.arange(12)
    sim.reset(pose, base_pos=(0.0, 0.0, 1.0), settle_s=0.0)
    for i, name in enumerate(robot.robot.joint_names):
        assert qpos_by_name(sim, name) == pytest.approx(pose[i])
    np.testing.assert_allclose(sim.state().q, pose)

    # The motors are mapped too: the same stand-up on both files gives the same SDK-order trajectory.
    ref = Go2Sim(robot)
    for s in (sim, ref):
        s.reset("lying")
        hold(s)
        s.step(400)
    np.testing.assert_allclose(sim.state().q, ref.state().q, atol=1e-3)
    np.testing.assert_allclose(sim.state().tau_est, ref.state().tau_est, atol=0.05)


def test_missing_joint_is_a_one_line_error_naming_file_and_joint(robot, tmp_path):
    def rename(root):
        root.find(".//joint[@name='FL_calf_joint']").set("name", "FL_knee")
        root.find(".//motor[@joint='FL_calf_joint']").set("joint", "FL_knee")

    path = write_variant(tmp_path, "no_calf.xml", rename)
    with pytest.raises(ValueError) as err:
        Go2Sim(robot, path)
    assert isinstance(err.value, ConfigError)
    message = str(err.value)
    assert "\n" not in message and str(path) in message and "FL_calf_joint" in message


@pytest.mark.parametrize("content", [None, "<mujoco><worldbody><geom type='nonsense'/></worldbody></mujoco>"])
def test_unloadable_model_is_a_one_line_error_naming_the_file(robot, tmp_path, content):
    path = tmp_path / "model.xml"
    if content is not None:
        path.write_text(content)
    with pytest.raises(ConfigError) as err:
        Go2Sim(robot, path)
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def _foreign(root: ET.Element, *, menagerie_names: bool) -> None:
    """Position actuators, an unnamed free joint, no IMU sensors and other foot names.

    menagerie_names: feet named after their leg ("FL", as MuJoCo Menagerie names them), the IMU site
    kept, and the floor moved to a scene file that includes the robot. Otherwise the feet are unnamed
    and the IMU site is gone, so the model map must fall back to the calf spheres and the trunk frame.
    """
    actuators = root.find("actuator")
    for m in list(actuators):
        m.tag = "position"
        m.attrib.pop("class")
        m.set("name", m.get("name").replace("_joint", ""))
        m.set("kp", "300")
        m.set("ctrlrange", "-3 3")
    trunk(root).find("freejoint").attrib.pop("name")
    for geom in root.iter("geom"):
        if geom.get("class") == "foot":
            if menagerie_names:
                geom.set("name", geom.get("name").removesuffix("_foot"))
            else:
                geom.attrib.pop("name")
    root.remove(root.find("sensor"))
    if menagerie_names:
        world = root.find("worldbody")
        world.remove(world.find("geom[@name='floor']"))
    else:
        trunk(root).remove(trunk(root).find("site"))


@pytest.mark.parametrize("menagerie_names", [True, False])
def test_foreign_model_fallbacks(robot, tmp_path, menagerie_names):
    path = write_variant(tmp_path, "robot.xml", lambda r: _foreign(r, menagerie_names=menagerie_names))
    if menagerie_names:
        path = tmp_path / "scene.xml"
        path.write_text('<mujoco><include file="robot.xml"/>'
                        '<worldbody><geom name="floor" type="plane" size="0 0 0.05"/></worldbody></mujoco>')
    sim = Go2Sim(robot, path)
    assert not sim.map.torque_via_ctrl
    assert len(sim.map.disabled_actuators) == 12
    feet = sim.map.foot_geoms
    foot_bodies = [sim.model.body(int(sim.model.geom_bodyid[g])).name for g in feet]
    assert foot_bodies == [f"{leg}_calf" for leg in robot.robot.legs]
    np.testing.assert_allclose(sim.model.geom_pos[feet], [[-0.002, 0.0, -0.213]] * 4)
    imu = sim.model.site(sim.map.imu_site)
    assert imu.name == ("imu" if menagerie_names else "masq_imu")

    # The disabled position servos (kp 300) must not hold the robot up, whatever their ctrl says.
    sim.reset("standing")
    sim.data.ctrl[:] = 0.5
    sim.step(500)
    assert sim.ground_truth().base_pos[2] < 0.15
    assert np.all(sim.state().tau_est == 0.0)
    assert not sim.data.qfrc_actuator.any()

    # Torques go through qfrc_applied: the robot stands and its sensors read as the bundled model's.
    sim.reset("standing")
    hold(sim)
    sim.step(500)
    state = sim.state()
    assert sim.ground_truth().base_pos[2] > 0.25
    assert state.acc[2] == pytest.approx(G, abs=0.3)
    assert state.foot_force.sum() == pytest.approx(total_mass(sim) * G, rel=0.15)


# ------------------------------------------------------------------------------------- motor law


def test_stand_up_in_lockstep(robot):
    sim = Go2Sim(robot)
    sim.reset("lying")
    assert sim.ground_truth().base_pos[2] < 0.15
    start = sim.state().q
    target = np.asarray(robot.joints.default_pos)
    times, heights, tilts = [], [], []
    while sim.time < 5.0:
        alpha = min(1.0, sim.time / 1.5)
        hold(sim, (1.0 - alpha) * start + alpha * target)
        sim.step()
        state = sim.state()
        times.append(sim.time)
        heights.append(sim.ground_truth().base_pos[2])
        tilts.append(np.abs(state.rpy[:2]).max())
    times, heights, tilts = map(np.asarray, (times, heights, tilts))
    first = int(np.argmax(heights >= 0.25))
    assert heights[first] >= 0.25 and times[first] <= 3.0
    held = (times >= times[first]) & (times <= times[first] + 2.0)
    assert heights[held].min() >= 0.25
    assert tilts[held].max() < 0.1


def test_no_command_means_zero_torque_and_the_robot_stays_down(robot):
    sim = Go2Sim(robot)
    sim.reset("lying")
    sim.step(500)
    assert np.all(sim.state().tau_est == 0.0)
    assert sim.ground_truth().base_pos[2] < 0.15

    sim.reset("standing")
    sim.step(500)
    assert sim.ground_truth().base_pos[2] < 0.15

    # clear_command after a command goes back to zero torque too.
    sim.reset("standing")
    hold(sim)
    sim.step(10)
    assert np.abs(sim.state().tau_est).max() > 1.0
    sim.clear_command()
    sim.step(1)
    assert np.all(sim.state().tau_est == 0.0)


def test_huge_gains_are_clipped_to_the_torque_limits(robot):
    sim = Go2Sim(robot)
    sim.reset("standing")
    tau_max = np.asarray(robot.joints.tau_max)
    sim.set_command(robot.joints.pos_max, ZEROS, np.full(12, 1e5), ZEROS, ZEROS)
    for _ in range(20):
        sim.step()
        tau = sim.state().tau_est
        assert np.all(np.abs(tau) <= tau_max + 1e-9)
    sim.reset("standing")
    sim.set_command(robot.joints.pos_max, ZEROS, np.full(12, 1e5), ZEROS, ZEROS)
    sim.step()
    np.testing.assert_allclose(sim.state().tau_est, tau_max)


@pytest.mark.parametrize(("speed_fraction", "torque_sign", "expected_fraction"), [
    (0.3, +1.0, 1.0),   # below the knee (half of vel_max): full torque
    (0.9, +1.0, 0.2),   # motoring at 90 % of vel_max: (1 - 0.9) / (1 - 0.5)
    (1.2, +1.0, 0.0),   # beyond vel_max nothing drives it further
    (0.9, -1.0, 1.0),   # braking keeps the full limit
])
def test_torque_speed_envelope(robot, speed_fraction, torque_sign, expected_fraction):
    sim = Go2Sim(robot)
    sim.reset("standing", base_pos=(0.0, 0.0, 1.0), settle_s=0.0)
    vel_max = np.asarray(robot.joints.vel_max)
    tau_max = np.asarray(robot.joints.tau_max)
    sim.data.qvel[sim.map.dof_adr] = speed_fraction * vel_max
    sim.set_command(ZEROS, ZEROS, ZEROS, ZEROS, np.full(12, torque_sign * 1000.0))
    sim.step()
    np.testing.assert_allclose(sim.state().tau_est, torque_sign * expected_fraction * tau_max, atol=1e-9)


def test_non_finite_command_makes_that_motor_passive(robot):
    sim = Go2Sim(robot)
    sim.reset("standing")
    q = np.asarray(robot.joints.default_pos).copy()
    q[4] = np.nan
    hold(sim, q)
    sim.step(5)
    tau = sim.state().tau_est
    assert np.all(np.isfinite(tau)) and tau[4] == 0.0 and np.abs(np.delete(tau, 4)).max() > 0.5
    with pytest.raises(ValueError, match="shape"):
        sim.set_command(ZEROS[:11], ZEROS, ZEROS, ZEROS, ZEROS)


# --------------------------------------------------------------------------------------- sensors


def test_sensors_at_rest_standing(robot):
    sim = Go2Sim(robot)
    sim.reset("standing")
    hold(sim)
    sim.step(500)
    state, truth = sim.state(), sim.ground_truth()
    assert state.tick_ms == 1000
    assert state.acc[2] == pytest.approx(G, abs=0.2)
    assert np.abs(state.acc[:2]).max() < 0.3
    assert np.abs(state.gyro).max() < 0.02
    assert abs(state.imu_quat[0]) > 0.999
    np.testing.assert_allclose(state.rpy, quat_to_rpy(state.imu_quat))
    assert state.foot_force.sum() == pytest.approx(total_mass(sim) * G, rel=0.15)
    assert np.all(state.foot_force > 10.0)
    assert truth.foot_contact.all()
    assert np.abs(truth.lin_vel_world).max() < 0.01


def test_foot_forces_of_a_robot_on_its_back_are_float_zeros(robot):
    # Contacts, but none of them a foot: the trunk on the floor after a roll-over.
    sim = Go2Sim(robot)
    sim.reset("standing")
    sim.data.qpos[2], sim.data.qpos[3:7] = 0.05, (0.0, 1.0, 0.0, 0.0)
    mujoco.mj_forward(sim.model, sim.data)
    sim.step()
    assert sim.data.ncon > 0
    force = sim.state().foot_force
    assert force.dtype == np.float64 and not force.any()


def test_reset_places_the_robot_at_position_and_heading(robot):
    sim = Go2Sim(robot)
    sim.reset("standing", base_pos=(1.0, -2.0), yaw=0.7)
    hold(sim)
    sim.step(250)
    truth = sim.ground_truth()
    np.testing.assert_allclose(truth.base_pos[:2], (1.0, -2.0), atol=0.03)
    assert sim.state().rpy[2] == pytest.approx(0.7, abs=0.02)
    # A push along world +x shows up in the body frame rotated by the heading.
    sim.push((120.0, 0.0, 0.0), 0.1)
    sim.step(50)
    truth = sim.ground_truth()
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, truth.base_quat)
    np.testing.assert_allclose(truth.lin_vel_body, rot.reshape(3, 3).T @ truth.lin_vel_world, atol=1e-9)
    assert truth.lin_vel_body[0] > 0.0 > truth.lin_vel_body[1]


@pytest.mark.parametrize("direction", [(1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (-0.7071, 0.7071, 0.0)])
def test_push_moves_the_base_in_the_push_direction(robot, direction):
    sim = Go2Sim(robot)
    sim.reset("standing")
    hold(sim)
    sim.step(250)
    direction = np.asarray(direction)
    sim.push(100.0 * direction, 0.1)
    sim.step(50)
    velocity = sim.ground_truth().lin_vel_world
    along = velocity @ direction
    assert along > 0.15
    assert np.linalg.norm(velocity[:2] - along * direction[:2]) < 0.5 * along
    # Once the push is over nothing keeps pushing.
    sim.step(1)
    assert not sim.data.xfrc_applied.any()


def test_push_off_the_centre_of_mass_turns_the_trunk(robot):
    sim = Go2Sim(robot)
    sim.reset("standing", base_pos=(0.0, 0.0, 1.0), settle_s=0.0)
    sim.push((0.0, 50.0, 0.0), 0.05, point_body=(0.2, 0.0, 0.0))
    sim.step(25)
    assert sim.ground_truth().ang_vel_body[2] > 0.5


def test_dead_motor_produces_zero_torque(robot):
    sim = Go2Sim(robot, faults=SimFaults(dead_motor=2))
    sim.reset("standing")
    hold(sim)
    sim.step(500)
    state = sim.state()
    assert state.tau_est[2] == 0.0 and np.abs(np.delete(state.tau_est, 2)).max() > 1.0
    error = np.abs(state.q - np.asarray(robot.joints.default_pos))
    assert error[2] > 0.5 and error[2] > 3.0 * np.delete(error, 2).max()

    # Faults are read every step: kill another motor at run time, revive the first.
    sim.faults.dead_motor = 7
    sim.step(1)
    state = sim.state()
    assert state.tau_est[7] == 0.0 and state.tau_est[2] != 0.0


def test_sensor_noise_has_the_set_std_and_is_seeded(robot):
    std = 0.01
    sim = Go2Sim(robot, faults=SimFaults(sensor_noise_std=std), seed=3)
    sim.reset("standing")
    hold(sim)
    sim.step(250)
    sim.faults.sensor_noise_std = 0.0
    clean = sim.state()
    sim.faults.sensor_noise_std = std
    # No stepping in between: every difference from the clean reading is noise.
    samples = [sim.state() for _ in range(2000)]
    for key, scale in NOISE_SCALE.items():
        err = np.stack([getattr(s, key) for s in samples]) - getattr(clean, key)
        assert err.mean() == pytest.approx(0.0, abs=0.1 * std * scale)
        assert err.std() == pytest.approx(std * scale, rel=0.1)
    # Untouched readings stay exact.
    np.testing.assert_array_equal(samples[0].imu_quat, clean.imu_quat)
    np.testing.assert_array_equal(samples[0].foot_force, clean.foot_force)

    def first_noisy_q(seed: int) -> np.ndarray:
        other = Go2Sim(robot, faults=SimFaults(sensor_noise_std=std), seed=seed)
        return other.state().q

    np.testing.assert_array_equal(first_noisy_q(5), first_noisy_q(5))
    assert not np.array_equal(first_noisy_q(5), first_noisy_q(6))


@pytest.mark.parametrize(("field", "value"), [
    ("sensor_noise_std", -0.1), ("dead_motor", 12), ("state_drop_rate", 1.0), ("latency_s", -1.0),
])
def test_bad_faults_are_rejected(field, value):
    with pytest.raises(ConfigError, match=field):
        SimFaults(**{field: value})
