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


# ---- whole-body policies from other stacks: joint order by name, per-joint actions, history ---------------------
GROUPED = [f"{leg}_{j}_joint" for j in ("hip", "thigh", "calf") for leg in ("FL", "FR", "RL", "RR")]


def _single(**policy: object) -> dict:
    return {"policy": {"kind": "single_agent", **policy}}


def test_joint_order_by_name_reorders_joint_terms_and_actions() -> None:
    c = PolicyContract.from_dict({**_single(joint_order=GROUPED), "obs_clip": 0.0,
                                  "observation": [{"term": "dof_pos", "scale": 1.0}, {"term": "dof_vel"}]}, "t")
    b = ObservationBuilder(c, ROBOT)
    x = _inputs(c)
    obs = b.build(x)
    sdk = ROBOT.robot.joint_names
    q_grouped = np.array([x.q[sdk.index(n)] for n in GROUPED])
    default = np.array([c.action.joint_pose()[n] for n in GROUPED])
    assert np.allclose(obs[0, :12], q_grouped - default)
    assert np.allclose(obs[0, 12:], [x.dq[sdk.index(n)] for n in GROUPED])
    # Action i drives GROUPED[i]: a unit action on index 1 (FR hip) moves SDK motor 0 (FR_hip) by the hip's scale.
    d = ActionDecoder(c, ROBOT)
    a = np.zeros((1, 12), np.float32)
    a[0, 1] = 1.0
    q = d.decode(a)
    moved = np.flatnonzero(~np.isclose(q, d.default_pos_sdk))
    assert moved.tolist() == [sdk.index("FR_hip_joint")] and np.isclose(q[moved[0]] - d.default_pos_sdk[moved[0]], 0.25)


def test_per_joint_scale_gains_and_default_pose_follow_the_joint_order() -> None:
    pose = {n: 0.01 * i for i, n in enumerate(GROUPED)}
    c = PolicyContract.from_dict({**_single(joint_order=GROUPED), "action": {
        "scale": [0.1 + 0.01 * i for i in range(12)], "kp": [20.0 + i for i in range(12)], "kd": 0.5,
        "default_pos": pose}}, "t")
    d = ActionDecoder(c, ROBOT)
    sdk = ROBOT.robot.joint_names
    for i, name in enumerate(GROUPED):
        k = sdk.index(name)
        assert d.kp[k] == 20.0 + i and d.default_pos_sdk[k] == pytest.approx(0.01 * i)
    q = d.decode(np.ones((1, 12), np.float32))
    assert np.allclose([q[sdk.index(n)] for n in GROUPED], [0.01 * i + 0.1 + 0.01 * i for i in range(12)])


@pytest.mark.parametrize(("order", "fill"), [("oldest_first", "first"), ("newest_first", "zeros")])
def test_history_stacks_frames_in_order_and_restarts_on_reset(order: str, fill: str) -> None:
    c = PolicyContract.from_dict({**_single(), "observation": [
        {"term": "projected_gravity", "history": 3, "history_order": order, "history_fill": fill, "scale": 2.0},
        {"term": "base_lin_vel"}]}, "t")
    assert c.obs_dim == 12 and c.term_slices()["base_lin_vel"] == slice(9, 12)
    b = ObservationBuilder(c, ROBOT)
    x = ObsInputs.zeros(c)

    def frames(k: int) -> list[list[float]]:
        x.projected_gravity[:] = [k, k + 0.5, -1.0]
        x.base_lin_vel[:] = [k, 0.0, 0.0]
        obs = b.build(x)[0]
        assert obs[9] == k  # no history: this step's value only
        f = obs[:9].reshape(3, 3) / 2.0
        return (f if order == "oldest_first" else f[::-1]).tolist()  # oldest first

    first = [[1.0, 1.5, -1.0]] * 3 if fill == "first" else [[0.0, 0.0, 0.0]] * 2 + [[1.0, 1.5, -1.0]]
    assert frames(1) == first
    assert frames(2) == [*first[1:], [2.0, 2.5, -1.0]]
    assert frames(3) == [*first[2:], [2.0, 2.5, -1.0], [3.0, 3.5, -1.0]]
    assert frames(4) == [[2.0, 2.5, -1.0], [3.0, 3.5, -1.0], [4.0, 4.5, -1.0]]
    b.reset()
    assert frames(9)[-1] == [9.0, 9.5, -1.0] and frames(9)[0] == ([9.0, 9.5, -1.0] if fill == "first" else [0.0] * 3)


def test_clip_first_clips_the_raw_value_then_scales() -> None:
    terms = [{"term": "base_lin_vel", "scale": 2.0, "clip": 1.0, "clip_first": True},
             {"term": "projected_gravity", "scale": 2.0, "clip": 1.0}]
    c = PolicyContract.from_dict({**_single(), "observation": terms}, "t")
    x = ObsInputs.zeros(c)
    x.base_lin_vel[:] = [3.0, 0.75, -0.25]
    x.projected_gravity[:] = [3.0, 0.75, -0.25]
    obs = ObservationBuilder(c, ROBOT).build(x)[0]
    assert np.allclose(obs[:3], [2.0, 1.5, -0.5]) and np.allclose(obs[3:], [1.0, 1.0, -0.5])


# ---- the compiled builder against the term-by-term recipe, bit for bit ----------------------------------------------
def _reference(c: PolicyContract):
    """The observation built one term at a time (fill, clip, scale, clip; a ring per term; global clip; cast)."""
    p2s = ROBOT.joint_map.policy_to_sdk if c.policy.joint_order is None else np.array(
        [ROBOT.robot.joint_names.index(n) for n in c.policy_joint_names()])
    default, rings = np.array(c.default_pose()), {}

    def raw(name: str, size: int, x: ObsInputs) -> np.ndarray:
        shape = (c.num_agents, size)
        if name in ("dof_pos", "dof_vel"):
            return (x.q[p2s] - default if name == "dof_pos" else x.dq[p2s]).reshape(shape)
        if name == "commands":
            return np.broadcast_to(x.commands[:size] * np.array(c.commands.scales[:size]), shape)
        if name == "agent_id":
            return np.array(c.policy.agent_ids).reshape(4, 1)
        if name in ("last_action", "last_last_action", "director"):
            return getattr(x, name).reshape(shape).astype(np.float64)
        return np.broadcast_to(getattr(x, name), shape).astype(np.float64)

    def build(x: ObsInputs) -> np.ndarray:
        parts = []
        for t in c.observation:
            v = raw(t.term, t.size, x)
            if t.clip and t.clip_first:
                v = np.clip(v, -t.clip, t.clip)
            v = v * np.array(t.scales())
            if t.clip and not t.clip_first:
                v = np.clip(v, -t.clip, t.clip)
            if t.history > 1:
                ring = rings.setdefault(t.term, [v if t.history_fill == "first" else np.zeros_like(v)] * t.history)
                ring.append(v)
                del ring[0]
                v = np.concatenate(ring if t.history_order == "oldest_first" else ring[::-1], axis=1)
            parts.append(v)
        obs = np.concatenate(parts, axis=1)
        return (np.clip(obs, -c.obs_clip, c.obs_clip) if c.obs_clip else obs).astype(np.float32)

    return build, rings.clear


@pytest.mark.parametrize("spec", [
    {},
    _single(),
    {"obs_clip": 2.0, "observation": [
        {"term": "dof_vel", "scale": 0.05, "clip": 1.0, "history": 3, "history_order": "newest_first"},
        {"term": "commands", "size": 5, "scale": [1.0, 2.0, 0.5, 1.0, 3.0], "clip": 1.5, "clip_first": True},
        {"term": "dof_pos", "history": 2, "history_fill": "zeros"}, {"term": "agent_id"}, {"term": "director"}]},
    {**_single(joint_order=GROUPED), "obs_clip": 0.0, "observation": [
        {"term": "base_ang_vel", "scale": 0.25, "history": 4}, {"term": "projected_gravity", "clip": 0.5},
        {"term": "last_action", "history": 2, "history_order": "newest_first", "history_fill": "zeros"},
        {"term": "dof_pos", "clip": 0.3, "clip_first": True, "scale": 2.0}, {"term": "last_last_action"}]},
])
def test_compiled_builder_matches_the_term_by_term_recipe_bit_for_bit(spec: dict) -> None:
    c = PolicyContract.from_dict(spec, "t")
    b = ObservationBuilder(c, ROBOT)
    ref, ref_reset = _reference(c)
    x = ObsInputs.zeros(c)
    rng = np.random.default_rng(11)
    for step in range(60):
        if step in (17, 18, 40):
            b.reset()
            ref_reset()
        for v in (x.q, x.dq, x.projected_gravity, x.base_ang_vel, x.base_lin_vel, x.commands, x.director,
                  x.last_action, x.last_last_action):
            v[...] = rng.normal(size=v.shape) * 3.0
        x.dq[rng.integers(12)] = [np.nan, np.inf, -np.inf, -0.0][step % 4]
        assert b.build(x).tobytes() == ref(x).tobytes(), f"step {step}"


def test_action_decoder_clips_in_place_whatever_the_actions_layout() -> None:
    c = PolicyContract(policy=PolicySection(kind="single_agent"))
    c.action.clip = 1.0
    d = ActionDecoder(c, ROBOT)
    for a in (np.full((1, 12), 3.0, np.float32), np.full(12, 3.0), np.full(24, 3.0)[::2]):
        q = d.decode(a).copy()
        assert np.all(a == 1.0) and np.allclose(q, d.default_pos_sdk + 0.25)
