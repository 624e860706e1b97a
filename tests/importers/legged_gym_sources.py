"""Source artifacts as legged_gym, unitree_rl_gym and rsl_rl write them, built from small seeded networks.

- ``policy_1.pt``: ``torch.jit.script`` of a deep copy of the actor nn.Sequential (legged_gym's export_policy_as_jit);
- ``policy_lstm_1.pt``: a scripted module shaped as legged_gym's PolicyExporterLSTM (``actor``, ``memory``,
  ``is_recurrent``, buffers ``hidden_state`` / ``cell_state`` [layers, 1, H], ``reset_memory()``);
- ``go2.yaml``: unitree_rl_gym's MuJoCo deploy config for the Go2;
- a ``class_to_dict(env_cfg)`` dump of the Go2 env cfg, as YAML or JSON;
- ``model_N.pt``: rsl_rl checkpoints of ActorCritic / ActorCriticRecurrent as OnPolicyRunner.save writes them
  (rsl_rl 2.x: the normalizer beside the model; 3.x: inside it; 5.x: the actor saved apart).

Also :func:`rollout`, the parity check the tests hold every import to.
"""

from __future__ import annotations

import copy
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from masq_deploy.contract import ALL_JOINTS

#: Go2 default pose by joint name (unitree_rl_gym's GO2RoughCfg.init_state.default_joint_angles).
GO2_DEFAULT_ANGLES = {
    "FL_hip_joint": 0.1, "RL_hip_joint": 0.1, "FR_hip_joint": -0.1, "RR_hip_joint": -0.1,
    "FL_thigh_joint": 0.8, "RL_thigh_joint": 1.0, "FR_thigh_joint": 0.8, "RR_thigh_joint": 1.0,
    "FL_calf_joint": -1.5, "RL_calf_joint": -1.5, "FR_calf_joint": -1.5, "RR_calf_joint": -1.5,
}


def make_actor(obs_dim: int, hidden: tuple[int, ...], act_dim: int = 12, activation: type[nn.Module] = nn.ELU,
               seed: int = 0) -> nn.Sequential:
    """An actor MLP as rsl_rl's ActorCritic builds it: Linear, activation, ..., Linear."""
    torch.manual_seed(seed)
    widths = [obs_dim, *hidden]
    layers: list[nn.Module] = []
    for n_in, n_out in zip(widths[:-1], widths[1:], strict=True):
        layers += [nn.Linear(n_in, n_out), activation()]
    layers.append(nn.Linear(widths[-1], act_dim))
    return nn.Sequential(*layers)


# ---- legged_gym TorchScript --------------------------------------------------------------------------------------
def save_script(module: nn.Module, path: Path) -> None:
    """``torch.jit.script(module).save(path)``, as export_policy_as_jit saves its policies."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch announces TorchScript's deprecation
        torch.jit.script(module).save(str(path))


def write_policy_mlp(directory: Path, obs_dim: int = 48, hidden: tuple[int, ...] = (64, 32),
                     activation: type[nn.Module] = nn.ELU, seed: int = 0) -> Path:
    """``policy_1.pt`` of an MLP actor, as export_policy_as_jit writes it."""
    actor = make_actor(obs_dim, hidden, activation=activation, seed=seed)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "policy_1.pt"
    save_script(copy.deepcopy(actor).to("cpu"), path)
    return path


class LstmExporter(nn.Module):
    """A module with PolicyExporterLSTM's attributes: the LSTM steps once per call and keeps its state in buffers."""

    def __init__(self, actor: nn.Sequential, rnn: nn.LSTM) -> None:
        super().__init__()
        self.actor = copy.deepcopy(actor)
        self.is_recurrent = True
        self.memory = copy.deepcopy(rnn).cpu()
        shape = (self.memory.num_layers, 1, self.memory.hidden_size)
        self.register_buffer("hidden_state", torch.zeros(shape))
        self.register_buffer("cell_state", torch.zeros(shape))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y, (h, c) = self.memory(x.unsqueeze(0), (self.hidden_state, self.cell_state))
        self.hidden_state[:] = h
        self.cell_state[:] = c
        return self.actor(y.squeeze(0))

    @torch.jit.export
    def reset_memory(self) -> None:
        self.hidden_state[:] = 0.0
        self.cell_state[:] = 0.0


def write_policy_lstm(directory: Path, obs_dim: int = 48, rnn_hidden: int = 32, layers: int = 1,
                      hidden: tuple[int, ...] = (32,), activation: type[nn.Module] = nn.ELU, seed: int = 0) -> Path:
    """``policy_lstm_1.pt`` of an LSTM actor (rsl_rl ActorCriticRecurrent), as export_policy_as_jit writes it."""
    actor = make_actor(rnn_hidden, hidden, activation=activation, seed=seed)
    torch.manual_seed(seed + 1)
    rnn = nn.LSTM(input_size=obs_dim, hidden_size=rnn_hidden, num_layers=layers)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "policy_lstm_1.pt"
    exporter = LstmExporter(actor, rnn)
    exporter.to("cpu")
    save_script(exporter, path)
    return path


def write_go2_yaml(directory: Path, *, num_obs: int = 48, lin_vel_scale: bool = True, **changes: Any) -> Path:
    """unitree_rl_gym's deploy/deploy_mujoco/configs/go2.yaml (``changes`` replace or, as None, drop fields)."""
    fields: dict[str, Any] = {
        "policy_path": '"{LEGGED_GYM_ROOT_DIR}/deploy/pre_train/go2/motion.pt"',
        "xml_path": '"{LEGGED_GYM_ROOT_DIR}/resources/robots/go2/scene.xml"',
        "simulation_duration": "60.0",
        "simulation_dt": "0.002",
        "control_decimation": "10",
        "kps": "[20.0, 20.0, 20.0, 20.0, 20.0, 20.0, 20.0, 20.0, 20.0, 20.0, 20.0, 20.0]",
        "kds": "[0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5]",
        "default_angles": "[0.1,  0.8,  -1.5,  -0.1, 0.8, -1.5,\n                 0.1,  1.0,  -1.5,  -0.1, 1.0, -1.5]",
        "lin_vel_scale": "2.0",
        "ang_vel_scale": "0.25",
        "dof_pos_scale": "1.0",
        "dof_vel_scale": "0.05",
        "action_scale": "0.25",
        "cmd_scale": "[2.0, 2.0, 0.25]",
        "num_actions": "12",
        "num_obs": str(num_obs),
        "cmd_init": "[0.5, 0, 0]",
    }
    if not lin_vel_scale:
        del fields["lin_vel_scale"]
    for key, value in changes.items():
        if value is None:
            fields.pop(key, None)
        else:
            fields[key] = json.dumps(value)
    comments = {"simulation_dt": "# Simulation time step", "control_decimation": "# Controller update frequency"}
    lines = []
    for key, value in fields.items():
        if key in comments:
            lines.append(comments[key])
        lines.append(f"{key}: {value}")
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "go2.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path


def go2_cfg_dict(num_observations: int = 48) -> dict[str, Any]:
    """``class_to_dict(GO2RoughCfg())`` for the fields that matter (legged_gym sorts the keys, as dir() does)."""
    return {
        "commands": {"curriculum": False, "heading_command": True, "max_curriculum": 1.0, "num_commands": 4,
                     "ranges": {"ang_vel_yaw": [-1, 1], "heading": [-3.14, 3.14], "lin_vel_x": [-1.0, 1.0],
                                "lin_vel_y": [-1.0, 1.0]},
                     "resampling_time": 10.0},
        "control": {"action_scale": 0.25, "control_type": "P", "damping": {"joint": 0.5}, "decimation": 4,
                    "stiffness": {"joint": 20.0}},
        "env": {"env_spacing": 3.0, "episode_length_s": 20, "num_actions": 12, "num_envs": 4096,
                "num_observations": num_observations, "num_privileged_obs": None, "send_timeouts": True,
                "test": False},
        "init_state": {"ang_vel": [0.0, 0.0, 0.0], "default_joint_angles": dict(GO2_DEFAULT_ANGLES),
                       "lin_vel": [0.0, 0.0, 0.0], "pos": [0.0, 0.0, 0.42], "rot": [0.0, 0.0, 0.0, 1.0]},
        "noise": {"add_noise": True, "noise_level": 1.0,
                  "noise_scales": {"ang_vel": 0.2, "dof_pos": 0.01, "dof_vel": 1.5, "gravity": 0.05,
                                   "height_measurements": 0.1, "lin_vel": 0.1}},
        "normalization": {"clip_actions": 100.0, "clip_observations": 100.0,
                          "obs_scales": {"ang_vel": 0.25, "dof_pos": 1.0, "dof_vel": 0.05,
                                         "height_measurements": 5.0, "lin_vel": 2.0}},
        "sim": {"dt": 0.005, "gravity": [0.0, 0.0, -9.81], "substeps": 1, "up_axis": 1,
                "physx": {"contact_collection": 2, "num_position_iterations": 4, "num_threads": 10}},
        "terrain": {"curriculum": True, "measure_heights": True, "mesh_type": "plane"},
    }


def write_cfg_dump(path: Path, cfg: dict[str, Any] | None = None) -> Path:
    """A cfg dump as YAML (``yaml.dump``) or JSON (``json.dump``), by the file's suffix."""
    cfg = go2_cfg_dict() if cfg is None else cfg
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".json":
        path.write_text(json.dumps(cfg, indent=2))
    else:
        import yaml

        path.write_text(yaml.dump(cfg))
    return path


# ---- rsl_rl checkpoints ------------------------------------------------------------------------------------------
class EmpiricalNorm(nn.Module):
    """The buffers of rsl_rl's EmpiricalNormalization, filled with plausible running statistics."""

    def __init__(self, n: int, seed: int) -> None:
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        std = 0.5 + 1.5 * torch.rand(1, n, generator=gen)
        self.register_buffer("_mean", torch.randn(1, n, generator=gen))
        self.register_buffer("_var", std**2)
        self.register_buffer("_std", std)
        self.register_buffer("count", torch.tensor(123456, dtype=torch.long))


class Memory(nn.Module):
    """rsl_rl's Memory: the nn.LSTM / nn.GRU as ``rnn``."""

    def __init__(self, n_in: int, rnn_type: str, layers: int, hidden: int) -> None:
        super().__init__()
        cls = nn.GRU if rnn_type == "gru" else nn.LSTM
        self.rnn = cls(input_size=n_in, hidden_size=hidden, num_layers=layers)


class ActorCriticV2(nn.Module):
    """rsl_rl 1.x/2.x ActorCritic(Recurrent): actor, critic, std (or log_std), then memory_a, memory_c."""

    def __init__(self, obs_dim: int, critic_dim: int, hidden: tuple[int, ...], rnn_type: str | None, layers: int,
                 rnn_hidden: int, std_type: str, seed: int) -> None:
        super().__init__()
        n_in = rnn_hidden if rnn_type else obs_dim
        self.actor = make_actor(n_in, hidden, seed=seed)
        self.critic = make_actor(rnn_hidden if rnn_type else critic_dim, hidden, act_dim=1, seed=seed + 10)
        if std_type == "log":
            self.log_std = nn.Parameter(torch.log(torch.ones(12)))
        else:
            self.std = nn.Parameter(torch.ones(12))
        if rnn_type:
            torch.manual_seed(seed + 1)
            self.memory_a = Memory(obs_dim, rnn_type, layers, rnn_hidden)
            self.memory_c = Memory(critic_dim, rnn_type, layers, rnn_hidden)


class ActorCriticV3(nn.Module):
    """rsl_rl 3.x ActorCriticRecurrent: memory_a, actor, actor_obs_normalizer, memory_c, critic, critic normalizer,
    std; with state_dependent_std the actor outputs [2, 12] (an Unflatten after the last Linear) and there is no std.
    """

    def __init__(self, obs_dim: int, critic_dim: int, hidden: tuple[int, ...], rnn_type: str | None, layers: int,
                 rnn_hidden: int, normalizer: bool, state_dependent_std: bool, seed: int) -> None:
        super().__init__()
        n_in = rnn_hidden if rnn_type else obs_dim
        if rnn_type:
            torch.manual_seed(seed + 1)
            self.memory_a = Memory(obs_dim, rnn_type, layers, rnn_hidden)
        self.actor = make_actor(n_in, hidden, act_dim=24 if state_dependent_std else 12, seed=seed)
        if state_dependent_std:
            self.actor.append(nn.Unflatten(-1, (2, 12)))
        self.actor_obs_normalizer = EmpiricalNorm(obs_dim, seed + 2) if normalizer else nn.Identity()
        if rnn_type:
            self.memory_c = Memory(critic_dim, rnn_type, layers, rnn_hidden)
        self.critic = make_actor(rnn_hidden if rnn_type else critic_dim, hidden, act_dim=1, seed=seed + 10)
        self.critic_obs_normalizer = EmpiricalNorm(critic_dim, seed + 3) if normalizer else nn.Identity()
        if not state_dependent_std:
            self.std = nn.Parameter(torch.ones(12))


class ActorModelV5(nn.Module):
    """rsl_rl 5.x actor (MLPModel / RNNModel): obs_normalizer, distribution (std_param), mlp, rnn."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...], rnn_type: str | None, layers: int, rnn_hidden: int,
                 normalizer: bool, seed: int) -> None:
        super().__init__()
        self.obs_normalizer = EmpiricalNorm(obs_dim, seed + 2) if normalizer else nn.Identity()
        self.distribution = nn.Module()
        self.distribution.std_param = nn.Parameter(torch.ones(12))
        self.mlp = make_actor(rnn_hidden if rnn_type else obs_dim, hidden, seed=seed)
        if rnn_type:
            torch.manual_seed(seed + 1)
            self.rnn = Memory(obs_dim, rnn_type, layers, rnn_hidden)


def write_rsl_checkpoint(path: Path, *, version: str = "2", obs_dim: int = 48, rnn_type: str | None = "lstm",
                         layers: int = 1, rnn_hidden: int = 32, hidden: tuple[int, ...] = (32, 32),
                         normalizer: bool = False, std_type: str = "scalar", state_dependent_std: bool = False,
                         seed: int = 0) -> Path:
    """``model_N.pt`` as rsl_rl's OnPolicyRunner.save writes it, for rsl_rl ``version`` "2", "3" or "5"."""
    critic_dim = obs_dim + 3
    saved: dict[str, Any]
    if version == "2":
        model: nn.Module = ActorCriticV2(obs_dim, critic_dim, hidden, rnn_type, layers, rnn_hidden, std_type, seed)
        saved = {"model_state_dict": model.state_dict()}
        if normalizer:
            saved["obs_norm_state_dict"] = EmpiricalNorm(obs_dim, seed + 2).state_dict()
            saved["critic_obs_norm_state_dict"] = EmpiricalNorm(critic_dim, seed + 3).state_dict()
    elif version == "3":
        model = ActorCriticV3(obs_dim, critic_dim, hidden, rnn_type, layers, rnn_hidden, normalizer,
                              state_dependent_std, seed)
        saved = {"model_state_dict": model.state_dict()}
    elif version == "5":
        model = ActorModelV5(obs_dim, hidden, rnn_type, layers, rnn_hidden, normalizer, seed)
        critic = make_actor(critic_dim, hidden, act_dim=1, seed=seed + 10)
        saved = {"actor_state_dict": model.state_dict(), "critic_state_dict": critic.state_dict()}
    else:
        raise ValueError(f"unknown rsl_rl version {version!r}")
    saved["optimizer_state_dict"] = torch.optim.Adam(model.parameters(), lr=1e-3).state_dict()
    saved["iter"] = 1500
    saved["infos"] = None
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(saved, path)
    return path


def legged_gym_contract(obs_dim: int = 48, activation: str = "elu") -> dict[str, Any]:
    """A contract without network for a legged_gym-layout whole-body policy (what the lead wires from a sidecar)."""
    terms: list[dict[str, Any]] = [{"term": "base_lin_vel", "scale": 2.0}] if obs_dim == 48 else []
    terms += [{"term": "base_ang_vel", "scale": 0.25}, {"term": "projected_gravity"},
              {"term": "commands", "size": 3}, {"term": "dof_pos"}, {"term": "dof_vel", "scale": 0.05},
              {"term": "last_action"}]
    return {
        "policy": {"name": "rsl", "kind": "single_agent", "activation": activation, "dt": 0.02,
                   "joint_order": list(ALL_JOINTS)},
        "observation": terms,
        "obs_clip": 100.0,
        "action": {"scale": 0.25, "clip": 100.0, "kp": 20.0, "kd": 0.5, "default_pos": dict(GO2_DEFAULT_ANGLES)},
        "commands": {"names": ["lin_vel_x", "lin_vel_y", "ang_vel_yaw"], "scales": [2.0, 2.0, 0.25],
                     "defaults": [0.0, 0.0, 0.0], "min": [-1.0, -1.0, -1.0], "max": [1.0, 1.0, 1.0]},
    }


# ---- parity ----------------------------------------------------------------------------------------------------------
def rollout(source: Any, steps: int = 200, seed: int = 0, atol: float = 1e-5, rtol: float = 1e-5) -> float:
    """Step the graph (onnxruntime) and the reference side by side on random observations, resetting both midway.

    Returns:
        The largest |a - b| / (atol + rtol |b|) over every action (at most 1 when they agree).
    """
    import onnxruntime as ort

    net = source.contract.network
    sess = ort.InferenceSession(source.graph, providers=["CPUExecutionProvider"])
    names_in = [i.name for i in sess.get_inputs()]
    names_out = [o.name for o in sess.get_outputs()]
    state_names = [n for n in names_in if n != "obs"]
    assert names_in[0] == "obs" and names_out[0] == "actions"
    assert names_out[1:] == [n.replace("_in", "_out") for n in state_names]
    rng = np.random.default_rng(seed)
    zeros = {n: np.zeros((net.recurrent_n, 1, net.rnn_hidden), np.float32) for n in state_names}
    state = dict(zeros)
    source.reference.reset()
    worst = 0.0
    for k in range(steps):
        if k == steps // 2:
            source.reference.reset()
            state = dict(zeros)
        obs = rng.normal(0.0, 1.0, (1, net.obs_dim)).astype(np.float32)
        outs = sess.run(names_out, {"obs": obs, **state})
        state = dict(zip(state_names, outs[1:], strict=True))
        ref = source.reference.step(obs)
        assert ref.shape == (1, 12) and ref.dtype == np.float32
        worst = max(worst, float((np.abs(outs[0] - ref) / (atol + rtol * np.abs(ref))).max()))
    return worst
