"""Isaac Lab and unitree_rl_lab importers: contracts from their configs, graphs checked, their conventions kept."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("yaml")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from isaaclab_sources import (  # noqa: E402
    GO2_DEFAULT_POSE,
    GO2_JOINTS,
    GO2_SDK_JOINTS,
    dump_isaaclab_yaml,
    go2_deploy_cfg,
    go2_flat_env,
    write_isaaclab_run,
    write_unitree_policy,
)

from masq_deploy.config import load_robot_config  # noqa: E402
from masq_deploy.contract import ObsTerm, PolicyContract  # noqa: E402
from masq_deploy.errors import ContractError  # noqa: E402
from masq_deploy.importers import isaaclab  # noqa: E402
from masq_deploy.importers.isaaclab_yaml import read_yaml  # noqa: E402

ROBOT = load_robot_config("go2")
LEG_MAJOR = [f"{leg}_{j}_joint" for leg in ("FL", "FR", "RL", "RR") for j in ("hip", "thigh", "calf")]


def _validate(data: dict, obs_dim: int) -> PolicyContract:
    net = {"architecture": "onnx_graph", "obs_dim": obs_dim, "act_dim": 12, "hidden": []}
    return PolicyContract.from_dict({**data, "network": net}, "test")


def _refusal(exc: pytest.ExceptionInfo[ContractError], *parts: str) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    for part in parts:
        assert part in msg, f"{part!r} not in {msg!r}"
    return msg


# ---- contracts from env.yaml -----------------------------------------------------------------------------------------
def test_env_yaml_go2_flat_contract(tmp_path: Path) -> None:
    w = write_isaaclab_run(tmp_path)
    data = isaaclab.contract_from_env_yaml(w.config)
    c = _validate(data, 48)
    assert c.policy.kind == "single_agent" and c.policy.name == "unitree_go2_flat"
    assert c.policy.joint_order == GO2_JOINTS
    assert c.policy.dt == pytest.approx(0.02)
    assert c.default_pose() == pytest.approx(GO2_DEFAULT_POSE)
    assert c.joint_values("kp") == [25.0] * 12 and c.joint_values("kd") == [0.5] * 12
    assert c.joint_values("scale") == [0.25] * 12
    assert c.action.clip == 0.0 and c.obs_clip == 0.0
    assert [(t.term, t.size, t.history) for t in c.observation] == [
        ("base_lin_vel", 3, 1), ("base_ang_vel", 3, 1), ("projected_gravity", 3, 1), ("commands", 3, 1),
        ("dof_pos", 12, 1), ("dof_vel", 12, 1), ("last_action", 12, 1)]
    assert all(t.clip_first and t.history_order == "oldest_first" and t.history_fill == "first"
               for t in c.observation)
    assert c.commands.names == ["lin_vel_x", "lin_vel_y", "ang_vel_yaw"]
    assert c.commands.scales == [1.0] * 3 and c.commands.min == [-1.0] * 3 and c.commands.max == [1.0] * 3


def test_env_yaml_scales_clips_and_term_history(tmp_path: Path) -> None:
    env = go2_flat_env()
    pol = env["observations"]["policy"]
    pol["base_ang_vel"]["scale"] = 0.25
    pol["joint_vel"]["scale"] = 0.05
    pol["projected_gravity"]["scale"] = (1.0, 1.0, 0.5)
    pol["base_lin_vel"]["clip"] = (-5.0, 5.0)
    pol["joint_pos"]["history_length"] = 3
    w = write_isaaclab_run(tmp_path, env=env)
    c = _validate(isaaclab.contract_from_env_yaml(w.config), 72)
    by = {t.term: t for t in c.observation}
    assert by["base_ang_vel"].scale == 0.25 and by["dof_vel"].scale == 0.05
    assert by["projected_gravity"].scale == [1.0, 1.0, 0.5]
    assert by["base_lin_vel"].clip == 5.0 and by["base_lin_vel"].clip_first
    assert by["dof_pos"].history == 3 and by["dof_vel"].history == 1


def test_env_yaml_group_history_overrides_terms(tmp_path: Path) -> None:
    env = go2_flat_env(group_history=5)
    env["observations"]["policy"]["joint_pos"]["history_length"] = 2  # the group's value wins, as in Isaac Lab
    w = write_isaaclab_run(tmp_path, env=env)
    c = _validate(isaaclab.contract_from_env_yaml(w.config), 240)
    assert {t.history for t in c.observation} == {5}


def test_env_yaml_regex_gains_scale_and_joint_order(tmp_path: Path) -> None:
    env = go2_flat_env()
    robot = env["scene"]["robot"]
    robot["actuators"] = {
        "hips": {"class_type": "isaaclab.actuators.actuator_pd:ImplicitActuator", "joint_names_expr": [".*_hip_joint"],
                 "stiffness": {"F.*_hip_joint": 30.0, "R.*_hip_joint": 35.0}, "damping": 1.0},
        "legs": {"class_type": "isaaclab.actuators.actuator_pd:ImplicitActuator",
                 "joint_names_expr": [".*_thigh_joint", ".*_calf_joint"],
                 "stiffness": {".*_thigh_joint": 40.0, ".*_calf_joint": 45.0}, "damping": {".*": 1.5}},
    }
    env["actions"]["joint_pos"]["scale"] = {".*_hip_joint": 0.125, ".*_(thigh|calf)_joint": 0.25}
    w = write_isaaclab_run(tmp_path, env=env)
    c = _validate(isaaclab.contract_from_env_yaml(w.config, joint_order=LEG_MAJOR, name="go2_leg_major"), 48)
    assert c.policy.name == "go2_leg_major" and c.policy.joint_order == LEG_MAJOR
    kinds = [n.split("_")[1] for n in LEG_MAJOR]
    stiff = {"thigh": 40.0, "calf": 45.0}
    assert c.joint_values("kp") == [(30.0 if n[0] == "F" else 35.0) if k == "hip" else stiff[k]
                                    for n, k in zip(LEG_MAJOR, kinds, strict=True)]
    assert c.joint_values("kd") == [1.0 if k == "hip" else 1.5 for k in kinds]
    assert c.joint_values("scale") == [0.125 if k == "hip" else 0.25 for k in kinds]
    pose = dict(zip(GO2_JOINTS, GO2_DEFAULT_POSE, strict=True))
    assert c.default_pose() == pytest.approx([pose[n] for n in LEG_MAJOR])


def test_env_yaml_clip_actions_and_map_term(tmp_path: Path) -> None:
    env = go2_flat_env()
    pol = env["observations"]["policy"]
    pol["gravity_b"] = pol.pop("projected_gravity") | {"func": "my_ext.tasks.mdp:gravity_in_body"}
    w = write_isaaclab_run(tmp_path, env=env, obs_dim=48)
    agent = w.config.parent / "agent.yaml"
    dump_isaaclab_yaml(agent, read_yaml(agent) | {"clip_actions": 10.0})
    with pytest.raises(ContractError) as exc:
        isaaclab.contract_from_env_yaml(w.config)
    _refusal(exc, str(w.config), "observations.policy.gravity_b", "my_ext.tasks.mdp:gravity_in_body", "--map-term")
    c = _validate(isaaclab.contract_from_env_yaml(w.config, map_term={"gravity_b": "projected_gravity"}), 48)
    assert [t.term for t in c.observation][-1] == "projected_gravity"
    assert c.action.clip == 10.0


def test_yaml_python_tags_are_data_never_objects(tmp_path: Path) -> None:
    path = tmp_path / "env.yaml"
    path.write_text("a: !!python/tuple [1, 2]\nb: !!python/object/apply:builtins.slice [null, null, null]\n"
                    "c: !!python/object/apply:os.system ['exit 3']\nd: !!python/name:os.getcwd ''\n")
    assert read_yaml(path) == {"a": [1, 2], "b": slice(None), "c": ["exit 3"], "d": ""}


# ---- refusals --------------------------------------------------------------------------------------------------------
def test_refuses_a_term_without_a_go2_source(tmp_path: Path) -> None:
    w = write_isaaclab_run(tmp_path, env=go2_flat_env(height_scan=True))
    with pytest.raises(ContractError) as exc:
        isaaclab.contract_from_env_yaml(w.config)
    _refusal(exc, str(w.config), "observations.policy.height_scan", "isaaclab.envs.mdp.observations:height_scan",
             "height map", "--map-term height_scan=")


def test_refuses_a_graph_of_another_size(tmp_path: Path) -> None:
    w = write_isaaclab_run(tmp_path, obs_dim=45)
    with pytest.raises(ContractError) as exc:
        isaaclab.load(w.root)
    _refusal(exc, str(w.onnx), "'obs' has 45 values", "makes 48", "dof_pos 12")


def test_refuses_a_joint_no_regex_matches(tmp_path: Path) -> None:
    env = go2_flat_env()
    del env["scene"]["robot"]["init_state"]["joint_pos"]["R[L,R]_thigh_joint"]
    w = write_isaaclab_run(tmp_path, env=env)
    with pytest.raises(ContractError) as exc:
        isaaclab.contract_from_env_yaml(w.config)
    _refusal(exc, str(w.config), "scene.robot.init_state.joint_pos", "no key matches RL_thigh_joint")


def test_refuses_a_graph_without_params(tmp_path: Path) -> None:
    w = write_isaaclab_run(tmp_path)
    lone = tmp_path / "elsewhere" / "exported" / "policy.onnx"
    lone.parent.mkdir(parents=True)
    w.onnx.rename(lone)
    with pytest.raises(ContractError) as exc:
        isaaclab.load(lone)
    _refusal(exc, str(lone), "no params/env.yaml beside it or one level up")
    with pytest.raises(ContractError) as exc:
        isaaclab.load(w.root)
    _refusal(exc, "exported/policy.onnx: not found")


@pytest.mark.parametrize(("edit", "parts"), [
    (lambda e: e["observations"]["policy"]["joint_vel"].update(clip=(-1.0, 2.0)),
     ("observations.policy.joint_vel.clip", "symmetric")),
    (lambda e: e["actions"]["joint_pos"].update(clip={".*": (-1.0, 1.0)}),
     ("actions.joint_pos.clip", "joint-target clip")),
    (lambda e: e["actions"]["joint_pos"].update(joint_names=[".*_calf_joint", ".*"], preserve_order=True),
     ("actions.joint_pos.joint_names", "articulation's joint order")),
    (lambda e: e["scene"]["robot"]["actuators"]["base_legs"].update(stiffness=None),
     ("scene.robot.actuators.base_legs.stiffness", "null")),
    (lambda e: e["observations"]["policy"]["joint_pos"].update(modifiers=[{"func": "x:y"}]),
     ("observations.policy.joint_pos.modifiers",)),
])
def test_refuses_what_the_contract_cannot_say(tmp_path: Path, edit, parts) -> None:  # noqa: ANN001
    env = go2_flat_env()
    edit(env)
    w = write_isaaclab_run(tmp_path, env=env)
    with pytest.raises(ContractError) as exc:
        isaaclab.contract_from_env_yaml(w.config)
    _refusal(exc, str(w.config), *parts)


def test_a_wide_target_clip_is_left_out_with_a_note(tmp_path: Path) -> None:
    env = go2_flat_env()
    env["actions"]["joint_pos"]["clip"] = {".*": (-100.0, 100.0)}
    src = isaaclab.load(write_isaaclab_run(tmp_path, env=env).root)
    assert any("never binds" in n for n in src.notes)


# ---- graphs and references -------------------------------------------------------------------------------------------
def _session(graph: bytes) -> ort.InferenceSession:
    return ort.InferenceSession(graph, providers=["CPUExecutionProvider"])


def test_load_mlp_run(tmp_path: Path) -> None:
    w = write_isaaclab_run(tmp_path, dynamic_batch=True)
    for path in (w.root, w.onnx, w.config):
        src = isaaclab.load(path)
        assert src.format == "isaaclab" and src.source == w.onnx
    net = src.contract.network
    assert (net.architecture, net.obs_dim, net.act_dim, net.hidden, net.recurrent_n) == ("onnx_graph", 48, 12, [], 0)
    model = onnx.load_from_string(src.graph)
    assert [i.name for i in model.graph.input] == ["obs"] and [o.name for o in model.graph.output] == ["actions"]
    assert [d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim] == [1, 48]
    obs = np.random.default_rng(0).normal(size=(1, 48)).astype(np.float32)
    import torch

    with torch.no_grad():
        expected = w.module(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(src.reference.step(obs), expected, atol=1e-5)
    np.testing.assert_allclose(_session(src.graph).run(None, {"obs": obs})[0], expected, atol=1e-5)


def test_load_renames_a_single_input_graph(tmp_path: Path) -> None:
    w = write_isaaclab_run(tmp_path)
    model = onnx.load(str(w.onnx))
    names = {"obs": "input", "actions": "output"}
    for vi in (*model.graph.input, *model.graph.output):
        vi.name = names.get(vi.name, vi.name)
    for node in model.graph.node:
        node.input[:] = [names.get(n, n) for n in node.input]
        node.output[:] = [names.get(n, n) for n in node.output]
    onnx.save(model, str(w.onnx))
    src = isaaclab.load(w.root)
    assert any("renamed its input 'input' to 'obs'" in n for n in src.notes)
    obs = np.ones((1, 48), np.float32)
    np.testing.assert_allclose(_session(src.graph).run(["actions"], {"obs": obs})[0], src.reference.step(obs))


def test_load_takes_weights_stored_beside_the_graph(tmp_path: Path) -> None:
    from onnx.external_data_helper import uses_external_data

    w = write_isaaclab_run(tmp_path)
    onnx.save_model(onnx.load(str(w.onnx)), str(w.onnx), save_as_external_data=True, location="policy.onnx.data",
                    size_threshold=0)
    src = isaaclab.load(w.root)
    assert not any(uses_external_data(t) for t in onnx.load_from_string(src.graph).graph.initializer)
    obs = np.ones((1, 48), np.float32)
    np.testing.assert_allclose(_session(src.graph).run(None, {"obs": obs})[0], src.reference.step(obs))


@pytest.mark.parametrize("rnn", ["lstm", "gru"])
def test_load_recurrent_run_steps_its_own_state(tmp_path: Path, rnn: str) -> None:
    w = write_isaaclab_run(tmp_path, rnn=rnn)
    src = isaaclab.load(w.root)
    net = src.contract.network
    assert (net.recurrent_n, net.rnn_hidden, net.rnn_type) == (1, 32, rnn)
    states = ["h_in", "c_in"] if rnn == "lstm" else ["h_in"]
    sess = _session(src.graph)
    assert [i.name for i in sess.get_inputs()] == ["obs", *states]
    obs = np.random.default_rng(1).normal(size=(6, 1, 48)).astype(np.float32)
    state = {n: np.zeros((1, 1, 32), np.float32) for n in states}
    src.reference.reset()
    first = src.reference.step(obs[0])
    for k in range(6):
        out = sess.run(None, {"obs": obs[k], **state})
        state = dict(zip(states, out[1:], strict=True))
        ref = first if k == 0 else src.reference.step(obs[k])
        np.testing.assert_allclose(ref, out[0], atol=1e-5)
    assert not np.allclose(src.reference.step(obs[0]), first, atol=1e-4)  # the state moved on
    src.reference.reset()
    np.testing.assert_allclose(src.reference.step(obs[0]), first, atol=1e-6)


def test_imported_file_passes_parity(tmp_path: Path) -> None:
    from masq_deploy.importers.common import write_imported
    from masq_deploy.runtime.onnx_policy import OnnxPolicy

    src = isaaclab.load(write_isaaclab_run(tmp_path, rnn="lstm").root)
    report = write_imported(src, tmp_path / "go2.onnx", steps=16)
    assert report.parity.ok
    assert OnnxPolicy.load(tmp_path / "go2.onnx").contract.policy.joint_order == GO2_JOINTS


# ---- unitree_rl_lab deploy.yaml --------------------------------------------------------------------------------------
def test_deploy_yaml_contract(tmp_path: Path) -> None:
    cfg = go2_deploy_cfg(history=2)
    kinds = {"hip": 20.0, "thigh": 25.0, "calf": 30.0}
    cfg["stiffness"] = [kinds[n.split("_")[1]] for n in GO2_SDK_JOINTS]  # SDK order, as export_deploy_cfg writes it
    w = write_unitree_policy(tmp_path, deploy=cfg)
    text = w.config.read_text()
    assert "!!python/object/apply:builtins.slice" in text
    c = _validate(isaaclab.contract_from_deploy_yaml(w.config), 45 * 2)
    assert c.policy.joint_order == GO2_JOINTS
    assert c.joint_values("kp") == [kinds[n.split("_")[1]] for n in GO2_JOINTS]
    assert c.default_pose() == pytest.approx(GO2_DEFAULT_POSE)
    assert [(t.term, t.clip, t.clip_first, t.history) for t in c.observation][:2] == [
        ("base_ang_vel", 100.0, True, 2), ("projected_gravity", 100.0, True, 2)]
    assert c.observation[0].scale == 0.2 and c.commands.max == [1.0, 0.4, 1.0]
    src = isaaclab.load_unitree_rl_lab(w.root)
    assert src.format == "unitree_rl_lab" and src.contract.network.obs_dim == 90
    assert any("never binds" in n for n in src.notes)
    with pytest.raises(ContractError) as exc:
        isaaclab.contract_from_deploy_yaml(w.config, joint_order=LEG_MAJOR)
    _refusal(exc, str(w.config), "joint_ids_map")


def test_deploy_yaml_refuses_an_unknown_term(tmp_path: Path) -> None:
    cfg = go2_deploy_cfg()
    cfg["observations"]["gait_phase"] = {"params": {"period": 0.8}, "clip": None, "scale": [1.0, 1.0],
                                         "history_length": 1}
    w = write_unitree_policy(tmp_path, deploy=cfg)
    with pytest.raises(ContractError) as exc:
        isaaclab.load_unitree_rl_lab(w.onnx)
    _refusal(exc, str(w.config), "observations.gait_phase", "--map-term gait_phase=")


# ---- the Isaac Lab convention, reproduced by the runtime -------------------------------------------------------------
class _IsaacLabPolicyGroup:
    """Isaac Lab's ObservationManager for one group: clip, then scale, then a CircularBuffer per term."""

    def __init__(self, terms: list[tuple[str, float | np.ndarray, float, int]]) -> None:
        self.terms = terms  # (name, scale, clip, history_length)
        self.buffers: dict[str, np.ndarray | None] = {}

    def reset(self) -> None:
        self.buffers = {name: None for name, *_ in self.terms}

    def compute(self, raw: dict[str, np.ndarray]) -> np.ndarray:
        parts = []
        for name, scale, clip, history in self.terms:
            x = raw[name].astype(np.float64)
            if clip:
                x = np.clip(x, -clip, clip)
            x = x * scale
            buf = self.buffers[name]
            buf = np.repeat(x[None], history, axis=0) if buf is None else np.concatenate([buf[1:], x[None]])
            self.buffers[name] = buf
            parts.append(buf.reshape(-1))  # oldest first
        return np.concatenate(parts)


@pytest.mark.skipif("history" not in {f.name for f in dataclasses.fields(ObsTerm)},
                    reason="the runtime's ObsTerm has no history yet")
def test_observation_builder_matches_isaaclab_convention(tmp_path: Path) -> None:
    from masq_deploy.runtime.observation import ObservationBuilder, ObsInputs

    env = go2_flat_env(group_history=3)
    pol = env["observations"]["policy"]
    pol["base_ang_vel"]["scale"] = 0.25
    pol["joint_vel"].update(scale=0.05, clip=(-20.0, 20.0))
    pol["base_lin_vel"]["clip"] = (-0.5, 0.5)
    w = write_isaaclab_run(tmp_path, env=env)
    c = _validate(isaaclab.contract_from_env_yaml(w.config), 48 * 3)
    builder = ObservationBuilder(c, ROBOT)
    isaac = _IsaacLabPolicyGroup([("base_lin_vel", 1.0, 0.5, 3), ("base_ang_vel", 0.25, 0.0, 3),
                                  ("projected_gravity", 1.0, 0.0, 3), ("velocity_commands", 1.0, 0.0, 3),
                                  ("joint_pos", 1.0, 0.0, 3), ("joint_vel", 0.05, 20.0, 3), ("actions", 1.0, 0.0, 3)])
    sdk_index = [ROBOT.robot.joint_names.index(n) for n in GO2_JOINTS]
    rng = np.random.default_rng(7)
    x = ObsInputs.zeros(c)
    for episode in range(2):
        builder.reset()
        isaac.reset()
        for _ in range(5):
            x.q[:] = rng.normal(size=12)
            x.dq[:] = rng.normal(size=12) * 30.0  # some beyond the clip of 20 rad/s
            x.base_lin_vel[:] = rng.normal(size=3)
            x.base_ang_vel[:] = rng.normal(size=3)
            x.projected_gravity[:] = rng.normal(size=3)
            x.commands[:] = rng.uniform(-1.0, 1.0, size=3)
            x.last_action[:] = rng.normal(size=(1, 12))
            raw = {"base_lin_vel": x.base_lin_vel, "base_ang_vel": x.base_ang_vel,
                   "projected_gravity": x.projected_gravity, "velocity_commands": x.commands[:3],
                   "joint_pos": x.q[sdk_index] - np.array(GO2_DEFAULT_POSE), "joint_vel": x.dq[sdk_index],
                   "actions": x.last_action[0]}
            np.testing.assert_allclose(builder.build(x)[0], isaac.compute(raw), atol=1e-5, err_msg=f"ep {episode}")


def test_action_decoder_matches_joint_position_action(tmp_path: Path) -> None:
    from masq_deploy.runtime.observation import ActionDecoder

    env = go2_flat_env()
    env["actions"]["joint_pos"]["scale"] = {".*_hip_joint": 0.125, ".*_(thigh|calf)_joint": 0.25}
    c = _validate(isaaclab.contract_from_env_yaml(write_isaaclab_run(tmp_path, env=env).config), 48)
    a = np.random.default_rng(3).normal(size=(1, 12))
    scale = np.array([0.125 if "hip" in n else 0.25 for n in GO2_JOINTS])
    processed = a[0] * scale + np.array(GO2_DEFAULT_POSE)  # Isaac Lab: raw * scale + default offset, its joint order
    q_des = ActionDecoder(c, ROBOT).decode(a.copy())
    for i, name in enumerate(GO2_JOINTS):
        assert q_des[ROBOT.robot.joint_names.index(name)] == pytest.approx(processed[i])
