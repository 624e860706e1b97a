"""Go2 leg kinematics against MuJoCo's model, an independent rotation chain and finite differences."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import mujoco
import numpy as np
import pytest

from masq_deploy.config import load_robot_config
from masq_deploy.runtime.kinematics import SDK_LEGS, Go2Kinematics, LegGeometry

MODEL = Path(__file__).resolve().parents[2] / "masq_deploy" / "assets" / "go2.xml"
ROBOT = load_robot_config("go2")
Q_MIN = np.asarray(ROBOT.joints.pos_min)
Q_MAX = np.asarray(ROBOT.joints.pos_max)


@pytest.fixture(scope="module")
def kin() -> Go2Kinematics:
    return Go2Kinematics(legs=ROBOT.robot.legs)


def _random_q(n: int, seed: int) -> np.ndarray:
    """(n, 12) joint angles drawn uniformly inside the Go2's joint ranges, SDK order."""
    return np.random.default_rng(seed).uniform(Q_MIN, Q_MAX, size=(n, 12))


def _on_branch(kin: Go2Kinematics, q: np.ndarray) -> np.ndarray:
    """(n, 4) True where the foot is below the thigh axis in the leg plane (the branch the inverse returns)."""
    q4 = q.reshape(-1, 4, 3)
    g = kin.geometry
    l2 = np.hypot(g.foot_x, g.calf_length)
    beta = np.arctan2(-g.foot_x, g.calf_length)
    vz = -g.thigh_length * np.cos(q4[..., 1]) - l2 * np.cos(q4[..., 1] + q4[..., 2] + beta)
    return vz < -0.01


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _chain_foot(leg: str, q3: np.ndarray, g: LegGeometry) -> np.ndarray:
    """The foot centre by composing the leg's rigid transforms one joint at a time (no shared math with the
    module): hip mount, hip about x, thigh offset, thigh about y, thigh link, calf about y, foot offset."""
    hip = np.array([g.hip_x if leg[0] == "F" else -g.hip_x, g.hip_y if leg[1] == "L" else -g.hip_y, 0.0])
    thigh = np.array([0.0, g.thigh_offset if leg[1] == "L" else -g.thigh_offset, 0.0])
    knee = np.array([0.0, 0.0, -g.thigh_length])
    foot = np.array([g.foot_x, 0.0, -g.calf_length])
    r_hip = _rot_x(q3[0])
    r_thigh = r_hip @ _rot_y(q3[1])
    r_calf = r_thigh @ _rot_y(q3[2])
    return hip + r_hip @ thigh + r_thigh @ knee + r_calf @ foot


def test_forward_matches_an_independent_rotation_chain(kin: Go2Kinematics) -> None:
    q = _random_q(300, seed=1)
    p = kin.forward(q)
    assert p.shape == (300, 4, 3)
    chain = np.array([[_chain_foot(leg, qi[3 * k:3 * k + 3], kin.geometry) for k, leg in enumerate(SDK_LEGS)]
                      for qi in q])
    assert np.abs(p - chain).max() < 1e-12


def test_default_pose_puts_feet_under_their_hips_with_the_right_signs(kin: Go2Kinematics) -> None:
    p = kin.forward(np.asarray(ROBOT.joints.default_pos))
    front = np.array([leg[0] == "F" for leg in ROBOT.robot.legs])
    left = np.array([leg[1] == "L" for leg in ROBOT.robot.legs])
    assert np.all((p[:, 0] > 0) == front)
    assert np.all((p[:, 1] > 0) == left)
    assert np.all(p[:, 2] < -0.25)
    # Left and right feet mirror each other in y; FR/FL share x and z.
    fr, fl = ROBOT.robot.legs.index("FR"), ROBOT.robot.legs.index("FL")
    assert p[fl, 1] == pytest.approx(-p[fr, 1], abs=1e-12)
    assert p[fl, [0, 2]] == pytest.approx(p[fr, [0, 2]], abs=1e-12)
    # A positive hip angle rolls a foot toward +y (the hip axis is +x): the right foot tucks in, the left splays.
    q = np.asarray(ROBOT.joints.default_pos).copy()
    q[[3 * fr, 3 * fl]] += 0.2
    p2 = kin.forward(q)
    assert p2[fr, 1] > p[fr, 1] and p2[fl, 1] > p[fl, 1]


@pytest.fixture(scope="module")
def mj() -> tuple:
    if not MODEL.is_file():
        pytest.skip(f"{MODEL} not there yet")
    model = mujoco.MjModel.from_xml_path(str(MODEL))
    data = mujoco.MjData(model)
    qadr = np.array([model.jnt_qposadr[model.joint(n).id] for n in ROBOT.robot.joint_names])
    vadr = np.array([model.jnt_dofadr[model.joint(n).id] for n in ROBOT.robot.joint_names])
    feet = np.array([model.geom(f"{leg}_foot").id for leg in ROBOT.robot.legs])
    calves = np.array([model.body(f"{leg}_calf").id for leg in ROBOT.robot.legs])
    return model, data, qadr, vadr, feet, calves


def _pose_trunk_at_origin(data: object, qadr: np.ndarray, q: np.ndarray) -> None:
    """Trunk at the world origin, unrotated, so world and body frame coincide."""
    data.qpos[:] = 0.0
    data.qpos[3] = 1.0
    data.qpos[qadr] = q
    data.qvel[:] = 0.0


def test_forward_matches_mujoco(kin: Go2Kinematics, mj: tuple) -> None:
    model, data, qadr, _, feet, _ = mj
    worst = 0.0
    for q in _random_q(200, seed=2):
        _pose_trunk_at_origin(data, qadr, q)
        mujoco.mj_kinematics(model, data)
        worst = max(worst, float(np.abs(kin.forward(q) - data.geom_xpos[feet]).max()))
    assert worst < 1e-9


def test_jacobian_and_rates_match_mujoco(kin: Go2Kinematics, mj: tuple) -> None:
    model, data, qadr, vadr, feet, calves = mj
    rng = np.random.default_rng(3)
    jacp = np.zeros((3, model.nv))
    vel6 = np.zeros(6)
    for q in _random_q(50, seed=4):
        dq = rng.normal(0.0, 3.0, size=12)
        _pose_trunk_at_origin(data, qadr, q)
        data.qvel[vadr] = dq
        mujoco.mj_forward(model, data)
        kin.update(q, dq)
        for leg in range(4):
            mujoco.mj_jacGeom(model, data, jacp, None, int(feet[leg]))
            np.testing.assert_allclose(kin.jac[leg], jacp[:, vadr[3 * leg:3 * leg + 3]], atol=1e-9)
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_GEOM, int(feet[leg]), vel6, 0)
            np.testing.assert_allclose(kin.foot_vel[leg], vel6[3:], atol=1e-9)
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, int(calves[leg]), vel6, 0)
            np.testing.assert_allclose(kin.calf_omega[leg], vel6[:3], atol=1e-9)


def test_jacobian_matches_finite_differences(kin: Go2Kinematics) -> None:
    q = _random_q(200, seed=5).reshape(-1, 4, 3)
    jac = kin.jacobian(q)
    assert jac.shape == (200, 4, 3, 3)
    eps = 1e-6
    for j in range(3):
        step = np.zeros(3)
        step[j] = eps
        fd = (kin.forward(q + step) - kin.forward(q - step)) / (2.0 * eps)
        np.testing.assert_allclose(jac[..., j], fd, atol=1e-8)


def test_inverse_recovers_the_joint_angles_over_the_workspace(kin: Go2Kinematics) -> None:
    q = _random_q(5000, seed=6)
    ok = _on_branch(kin, q)
    # Most of the joint box is on the branch; the rest folds the foot above the thigh axis.
    assert ok.mean() > 0.5
    back = kin.inverse(kin.forward(q))
    err = np.abs(back - q.reshape(-1, 4, 3))[ok]
    assert err.max() < 1e-9
    # Off the branch the angles differ, but the foot still lands where asked.
    assert np.abs(kin.forward(back) - kin.forward(q)).max() < 1e-9


def test_inverse_of_the_standing_pose_in_sdk_order(kin: Go2Kinematics) -> None:
    q0 = np.asarray(ROBOT.joints.default_pos)
    out = np.empty((4, 3))
    got = kin.inverse(kin.forward(q0), out=out)
    assert got is out
    np.testing.assert_allclose(got.reshape(12), q0, atol=1e-12)


def test_inverse_out_of_reach_straightens_the_leg_toward_the_target(kin: Go2Kinematics) -> None:
    p = kin.forward(np.asarray(ROBOT.joints.default_pos))
    far = p.copy()
    far[:, 2] = -1.0
    q = kin.inverse(far)
    assert np.isfinite(q).all()
    g = kin.geometry
    beta = np.arctan2(-g.foot_x, g.calf_length)
    # Fully stretched: the calf angle that lines the foot up with the thigh.
    np.testing.assert_allclose(q[:, 2], -beta, atol=1e-9)
    reach = kin.forward(q)
    assert np.all(reach[:, 2] < p[:, 2])
    # Inside the thigh offset's circle the target is unreachable too; still finite.
    assert np.isfinite(kin.inverse(kin.hip_pos[None] + 0.001)).all()


def test_update_matches_batch_api_and_allocates_no_arrays(kin: Go2Kinematics) -> None:
    rng = np.random.default_rng(7)
    q = _random_q(1, seed=8)[0]
    dq = rng.normal(size=12)
    kin.update(q, dq)
    pos, jac, vel = kin.pos, kin.jac, kin.foot_vel
    np.testing.assert_array_equal(pos, kin.forward(q))
    np.testing.assert_array_equal(jac, kin.jacobian(q))
    np.testing.assert_allclose(vel, np.einsum("lij,lj->li", jac, dq.reshape(4, 3)), atol=1e-15)
    tracemalloc.start()
    try:
        for _ in range(200):
            kin.update(q, dq)
        retained, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert kin.pos is pos and kin.jac is jac and kin.foot_vel is vel
    # Nothing kept between calls; only numpy's own transient matmul buffers (well under one (4, 3, 3) array each).
    assert retained == 0
    assert peak < 2048


def test_update_of_a_corrupt_sample_gives_the_batch_apis_nans(kin: Go2Kinematics) -> None:
    # update() works on Python floats: a NaN or infinite joint must neither raise (math.sin(inf) does) nor give
    # other NaNs than forward(), jacobian() and J dq give.
    q0 = np.asarray(ROBOT.joints.default_pos)
    dq0 = np.random.default_rng(9).normal(size=12)
    with np.errstate(invalid="ignore"):
        for i in range(12):
            for bad in (np.nan, np.inf, -np.inf):
                for angle in (True, False):
                    q, dq = q0.copy(), dq0.copy()
                    (q if angle else dq)[i] = bad
                    kin.update(q, dq)
                    jac = kin.jacobian(q)
                    np.testing.assert_array_equal(kin.pos, kin.forward(q))
                    np.testing.assert_array_equal(kin.jac, jac)
                    want = np.einsum("lij,lj->li", jac, dq.reshape(4, 3))
                    np.testing.assert_array_equal(np.isnan(kin.foot_vel), np.isnan(want))


def test_rejects_bad_shapes_and_leg_names() -> None:
    k = Go2Kinematics()
    with pytest.raises(ValueError, match="12"):
        k.forward(np.zeros(11))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 3\)"):
        k.inverse(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="FR"):
        Go2Kinematics(legs=("FR", "FR", "RR", "RL"))
    with pytest.raises(ValueError, match="thigh_length"):
        LegGeometry(thigh_length=0.0)
