"""legged_gym / unitree_rl_gym TorchScript policies -> contract, graph and reference."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("yaml")

from legged_gym_sources import (  # noqa: E402
    GO2_DEFAULT_ANGLES,
    go2_cfg_dict,
    rollout,
    save_script,
    write_cfg_dump,
    write_go2_yaml,
    write_policy_lstm,
    write_policy_mlp,
    write_rsl_checkpoint,
)

from masq_deploy.contract import ALL_JOINTS  # noqa: E402
from masq_deploy.errors import ContractError  # noqa: E402
from masq_deploy.importers import legged_gym  # noqa: E402

SDK_ORDER = [f"{leg}_{j}_joint" for leg in ("FR", "FL", "RR", "RL") for j in ("hip", "thigh", "calf")]
LAYOUT_48 = [("base_lin_vel", 3, 2.0), ("base_ang_vel", 3, 0.25), ("projected_gravity", 3, 1.0), ("commands", 3, 1.0),
             ("dof_pos", 12, 1.0), ("dof_vel", 12, 0.05), ("last_action", 12, 1.0)]


def _layout(contract) -> list[tuple[str, int, float]]:
    return [(t.term, t.size, t.scale) for t in contract.observation]


def test_mlp_with_deploy_yaml(tmp_path: Path) -> None:
    src = legged_gym.load(write_policy_mlp(tmp_path), config=write_go2_yaml(tmp_path))
    c = src.contract
    assert src.format == "legged_gym" and src.source.name == "policy_1.pt"
    assert _layout(c) == LAYOUT_48 and c.obs_dim == 48
    assert all(t.clip == 0.0 and not t.clip_first and t.history == 1 for t in c.observation)
    assert c.obs_clip == 100.0 and c.action.clip == 100.0
    assert c.commands.names == ["lin_vel_x", "lin_vel_y", "ang_vel_yaw"] and c.commands.scales == [2.0, 2.0, 0.25]
    assert c.commands.defaults == [0.0, 0.0, 0.0] and c.commands.min == [-1.0] * 3 and c.commands.max == [1.0] * 3
    assert c.action.scale == 0.25 and c.action.kp == 20.0 and c.action.kd == 0.5
    assert c.policy.dt == pytest.approx(0.02) and c.policy.kind == "single_agent" and c.policy.activation == "elu"
    assert c.policy_joint_names() == list(ALL_JOINTS)
    assert c.action.joint_pose() == pytest.approx(GO2_DEFAULT_ANGLES)
    assert c.default_pose() == pytest.approx([0.1, 0.8, -1.5, -0.1, 0.8, -1.5, 0.1, 1.0, -1.5, -0.1, 1.0, -1.5])
    net = c.network
    assert (net.architecture, net.obs_dim, net.act_dim, net.hidden, net.recurrent_n) == ("torchscript", 48, 12,
                                                                                         [64, 32], 0)
    assert any("cmd_init" in n for n in src.notes) and all("\n" not in n for n in src.notes)
    assert rollout(src) <= 1.0


def test_lstm_with_cfg_dump(tmp_path: Path) -> None:
    path = write_policy_lstm(tmp_path, layers=2, rnn_hidden=32, hidden=(48, 32))
    src = legged_gym.load(path, config=write_cfg_dump(tmp_path / "env_cfg.yaml"))
    c = src.contract
    assert _layout(c) == LAYOUT_48
    assert c.policy.dt == pytest.approx(0.005 * 4) and c.action.kp == 20.0 and c.action.kd == 0.5
    assert c.commands.min == [-1.0] * 3 and c.commands.max == [1.0] * 3
    net = c.network
    assert (net.architecture, net.recurrent_n, net.rnn_hidden, net.rnn_type, net.hidden) == ("torchscript", 2, 32,
                                                                                             "lstm", [48, 32])
    assert net.state_names() == (("h_in", "h_out"), ("c_in", "c_out"))
    assert any("heading_command" in n for n in src.notes)
    assert rollout(src) <= 1.0
    # The reference is the TorchScript module, its state in its own buffers; reset calls its reset_memory().
    module = src.reference.module
    src.reference.step(torch.ones(1, 48).numpy())
    assert float(module.hidden_state.abs().sum()) > 0.0
    src.reference.reset()
    assert float(module.hidden_state.abs().sum()) == 0.0 and float(module.cell_state.abs().sum()) == 0.0


def test_lstm_rebuilt_with_leaky_relu(tmp_path: Path) -> None:
    path = write_policy_lstm(tmp_path, activation=torch.nn.LeakyReLU, hidden=(32, 32))
    src = legged_gym.load(path, config=write_go2_yaml(tmp_path))
    assert src.contract.policy.activation == "lrelu"  # rsl_rl's name, recorded as the graph has it
    assert rollout(src) <= 1.0


def test_without_base_lin_vel_json_dump(tmp_path: Path) -> None:
    cfg = go2_cfg_dict(num_observations=45)
    cfg["control"]["stiffness"] = {"joint": 20.0, "hip": 25.0, "calf": 30.0}
    cfg["control"]["damping"] = {"joint": 0.5}
    cfg["commands"]["ranges"]["lin_vel_x"] = [-0.5, 1.5]
    src = legged_gym.load(write_policy_mlp(tmp_path, obs_dim=45), config=write_cfg_dump(tmp_path / "cfg.json", cfg))
    c = src.contract
    assert _layout(c) == LAYOUT_48[1:] and c.obs_dim == 45
    # legged_gym: every stiffness key that is part of the joint name applies, the last one wins.
    assert c.action.kp == [25.0, 20.0, 30.0] * 4 and c.joint_values("kp") == [25.0, 20.0, 30.0] * 4
    assert c.commands.min == [-0.5, -1.0, -1.0] and c.commands.max == [1.5, 1.0, 1.0]
    assert any("without base_lin_vel" in n for n in src.notes)
    assert rollout(src) <= 1.0


def test_deploy_yaml_45_without_lin_vel_scale(tmp_path: Path) -> None:
    yaml_path = write_go2_yaml(tmp_path, num_obs=45, lin_vel_scale=False)
    src = legged_gym.load(write_policy_mlp(tmp_path, obs_dim=45), config=yaml_path)
    assert [t.term for t in src.contract.observation][0] == "base_ang_vel"


def test_joint_order_given(tmp_path: Path) -> None:
    kps = [float(20 + i) for i in range(12)]
    yaml_path = write_go2_yaml(tmp_path, kps=kps)
    src = legged_gym.load(write_policy_mlp(tmp_path), config=yaml_path, joint_order=SDK_ORDER)
    c = src.contract
    assert c.policy_joint_names() == SDK_ORDER
    # The deploy config's lists are in the policy's joint order: its first entry is now FR_hip_joint's.
    assert c.action.joint_pose()["FR_hip_joint"] == 0.1 and c.action.joint_pose()["FL_hip_joint"] == -0.1
    assert c.joint_values("kp") == kps
    assert not any("leg-major" in n for n in src.notes)


def _one_line(exc: pytest.ExceptionInfo[ContractError], *words: str) -> None:
    text = str(exc.value)
    assert "\n" not in text, text
    for w in words:
        assert w in text, text


@pytest.mark.parametrize(("yaml_changes", "words"), [
    ({"num_obs": 45}, ("go2.yaml", "num_obs: 45 observations", "takes 48")),
    ({"lin_vel_scale": None}, ("go2.yaml", "lin_vel_scale: missing")),
    ({"kps": None}, ("go2.yaml", "kps: missing")),
    ({"kds": [0.5] * 10}, ("go2.yaml", "kds: expected 12 numbers, got 10 values")),
    ({"num_actions": 10}, ("go2.yaml", "num_actions: expected 12")),
    ({"ang_vel_scale": "fast"}, ("go2.yaml", "ang_vel_scale: expected a number")),
])
def test_deploy_yaml_refusals(tmp_path: Path, yaml_changes: dict, words: tuple[str, ...]) -> None:
    policy = write_policy_mlp(tmp_path)
    with pytest.raises(ContractError) as exc:
        legged_gym.load(policy, config=write_go2_yaml(tmp_path, **yaml_changes))
    _one_line(exc, *words)


def _drop(cfg: dict, dotted: str) -> dict:
    *parents, last = dotted.split(".")
    node = cfg
    for p in parents:
        node = node[p]
    del node[last]
    return cfg


@pytest.mark.parametrize(("edit", "words"), [
    (lambda c: _drop(c, "control.stiffness"), ("control.stiffness: missing",)),
    (lambda c: _drop(c, "sim.dt"), ("sim.dt: missing",)),
    (lambda c: _drop(c, "init_state.default_joint_angles.RR_calf_joint"),
     ("init_state.default_joint_angles", "RR_calf_joint")),
    (lambda c: c["control"].update(stiffness={"hip": 20.0, "thigh": 20.0}), ("control.stiffness", "FL_calf_joint")),
    (lambda c: c["control"].update(control_type="T"), ("control.control_type", "'P'")),
    (lambda c: c["env"].update(num_observations=235), ("env.num_observations: 235 observations",)),
])
def test_cfg_dump_refusals(tmp_path: Path, edit, words: tuple[str, ...]) -> None:
    cfg = go2_cfg_dict()
    edit(cfg)
    with pytest.raises(ContractError) as exc:
        legged_gym.load(write_policy_mlp(tmp_path), config=write_cfg_dump(tmp_path / "env_cfg.json", cfg))
    _one_line(exc, "env_cfg.json", *words)


def test_height_scan_policy_refused(tmp_path: Path) -> None:
    cfg = go2_cfg_dict(num_observations=235)
    with pytest.raises(ContractError) as exc:
        legged_gym.load(write_policy_mlp(tmp_path, obs_dim=235), config=write_cfg_dump(tmp_path / "c.yaml", cfg))
    _one_line(exc, "policy_1.pt", "235 = 48 + 187", "height")


def test_other_refusals(tmp_path: Path) -> None:
    policy = write_policy_mlp(tmp_path)
    unknown = tmp_path / "other.json"
    unknown.write_text(json.dumps({"robot": "go2"}))
    with pytest.raises(ContractError) as exc:
        legged_gym.load(policy, config=unknown)
    _one_line(exc, "other.json", "neither a unitree_rl_gym deploy config", "found keys ['robot']")
    ckpt = write_rsl_checkpoint(tmp_path / "model_100.pt")
    with pytest.raises(ContractError) as exc:
        legged_gym.load(ckpt, config=write_go2_yaml(tmp_path))
    _one_line(exc, "model_100.pt", "not the TorchScript file", "rsl_rl format")
    with pytest.raises(ContractError) as exc:
        legged_gym.load(policy, config=write_go2_yaml(tmp_path), joint_order=SDK_ORDER[:11])
    _one_line(exc, "joint_order", "12 Go2 joint names")
    with pytest.raises(ContractError) as exc:
        legged_gym.load(tmp_path / "missing.pt", config=write_go2_yaml(tmp_path))
    _one_line(exc, "missing.pt", "file not found")


class _GruExporter(torch.nn.Module):
    """Not a legged_gym export: a GRU where PolicyExporterLSTM has its LSTM."""

    def __init__(self) -> None:
        super().__init__()
        self.actor = torch.nn.Sequential(torch.nn.Linear(16, 12))
        self.memory = torch.nn.GRU(48, 16)
        self.register_buffer("hidden_state", torch.zeros(1, 1, 16))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y, h = self.memory(x.unsqueeze(0), self.hidden_state)
        self.hidden_state[:] = h
        return self.actor(y.squeeze(0))


@pytest.mark.parametrize(("module", "words"), [
    (_GruExporter, ("recurrent TorchScript module legged_gym does not write", "memory (nn.LSTM)")),
    (lambda: torch.nn.Sequential(torch.nn.Linear(48, 32), torch.nn.LayerNorm(32), torch.nn.Linear(32, 12)),
     ("holds ['Linear', 'LayerNorm', 'Linear']",)),
])
def test_foreign_torchscript_refused(tmp_path: Path, module, words: tuple[str, ...]) -> None:
    path = tmp_path / "policy_1.pt"
    save_script(module(), path)
    with pytest.raises(ContractError) as exc:
        legged_gym.load(path, config=write_go2_yaml(tmp_path))
    _one_line(exc, "policy_1.pt", *words)
