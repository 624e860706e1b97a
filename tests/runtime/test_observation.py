"""Observation builder and action decoder: terms land where the contract says, legs in policy order."""

from __future__ import annotations

import numpy as np
import pytest

from masq_deploy.config import load_robot_config
from masq_deploy.contract import ObsTerm, PolicyContract, PolicySection
from masq_deploy.runtime.observation import ActionDecoder, ObservationBuilder, ObsInputs

ROBOT = load_robot_config("go2")
DEFAULT_POLICY_ORDER = np.array([0.1, 0.8, -1.5, -0.1, 0.8, -1.5, 0.1, 1.0, -1.5, -0.1, 1.0, -1.5])


def _inputs(c: PolicyContract) -> ObsInputs:
    x = ObsInputs.zeros(c)
    x.q[:] = np.arange(12) * 0.1  # SDK order: motor i reads 0.1 i
    x.dq[:] = np.arange(12) + 100.0
    x.projected_gravity[:] = [0.1, 0.2, -0.97]
    x.base_lin_vel[:] = [0.5, -0.1, 0.0]
    x.director[:] = [0.9, -0.9, 0.3, -0.3]
    x.last_action[:] = np.arange(c.num_agents * c.act_dim).reshape(c.num_agents, c.act_dim)
    x.last_last_action[:] = -x.last_action
    return x


def test_masq_layout_per_leg_rows() -> None:
    c = PolicyContract()
    b = ObservationBuilder(c, ROBOT)
    obs = b.build(_inputs(c))
    assert obs.shape == (4, 35) and obs.dtype == np.float32
    # row 0 is FL: motors 3, 4, 5
    assert np.allclose(b.term("dof_pos")[0], np.array([0.3, 0.4, 0.5]) - [0.1, 0.8, -1.5])
    assert np.allclose(b.term("dof_pos")[1], np.array([0.0, 0.1, 0.2]) - [-0.1, 0.8, -1.5])  # FR: motors 0-2
    assert np.allclose(b.term("dof_vel")[2], (np.array([109, 110, 111])) * 0.05)  # RL: motors 9-11
    assert np.allclose(b.term("director")[:, 0], [0.9, -0.9, 0.3, -0.3])
    assert np.allclose(b.term("agent_id")[:, 0], [0, 1, 2, 3])
    assert np.allclose(b.term("base_lin_vel"), np.tile([1.0, -0.2, 0.0], (4, 1)))  # scale 2
    assert np.allclose(b.term("last_action")[3], [9, 10, 11]) and np.allclose(
        b.term("last_last_action")[3], [-9, -10, -11]
    )
    assert np.allclose(b.term("commands")[:, 4], 2.0)  # gait_frequency default 2.0 at scale 1


def test_single_agent_layout_and_term_order_from_contract() -> None:
    c = PolicyContract(policy=PolicySection(kind="single_agent"))
    b = ObservationBuilder(c, ROBOT)
    obs = b.build(_inputs(c))
    assert obs.shape == (1, 45)
    q_policy = (np.arange(12) * 0.1)[ROBOT.joint_map.policy_to_sdk]
    assert np.allclose(obs[0, 9:21], q_policy - DEFAULT_POLICY_ORDER)
    assert np.allclose(obs[0, 6:9], [0.0, 0.0, 0.0])  # three velocity commands, default zero


def test_reordered_terms_move_with_the_contract() -> None:
    c = PolicyContract(observation=[ObsTerm(term="agent_id"), ObsTerm(term="projected_gravity", scale=[1.0, 2.0, 3.0])])
    b = ObservationBuilder(c, ROBOT)
    obs = b.build(_inputs(c))
    assert obs.shape == (4, 4)
    assert np.allclose(obs[:, 0], [0, 1, 2, 3]) and np.allclose(obs[1, 1:], [0.1, 0.4, -2.91])


def test_term_and_global_clip() -> None:
    c = PolicyContract(observation=[ObsTerm(term="dof_vel", clip=2.0)], obs_clip=1.5)
    obs = ObservationBuilder(c, ROBOT).build(_inputs(c))
    assert obs.max() == pytest.approx(1.5)


@pytest.mark.parametrize("kind", ["multi_agent", "single_agent"])
def test_action_decoder_zero_action_is_default_pose_in_sdk_order(kind: str) -> None:
    c = PolicyContract(policy=PolicySection(kind=kind))
    d = ActionDecoder(c, ROBOT)
    q = d.decode(np.zeros((c.num_agents, c.act_dim), dtype=np.float32))
    assert np.allclose(q, ROBOT.joints.default_pos)


def test_action_decoder_scales_hips_and_maps_legs() -> None:
    c = PolicyContract()
    c.action.hip_scale_reduction = 0.5
    d = ActionDecoder(c, ROBOT)
    a = np.zeros((4, 3), dtype=np.float32)
    a[0] = [1.0, 1.0, 1.0]  # FL agent
    q = d.decode(a)
    assert np.allclose(q[3:6], np.array(ROBOT.joints.default_pos[3:6]) + [0.125, 0.25, 0.25])
    assert np.allclose(q[:3], ROBOT.joints.default_pos[:3])
    a[0] = 1000.0  # clipped to 100
    assert d.decode(a)[4] == pytest.approx(0.8 + 25.0)
