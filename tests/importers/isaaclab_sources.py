"""Source artifacts as Isaac Lab and unitree_rl_lab write them, for the importer tests.

- An Isaac Lab rsl_rl run directory for the Go2 flat velocity task: ``params/env.yaml`` and ``params/agent.yaml``
  dumped the way Isaac Lab's ``dump_yaml`` does (the config as nested dicts, ``yaml.dump`` with the full dumper, so
  tuples carry ``!!python/tuple`` and slices ``!!python/object/apply:builtins.slice``), and ``exported/policy.onnx``
  exported like Isaac Lab's ``export_policy_as_onnx`` (opset 11, observation normalizer inside, names ``obs`` ->
  ``actions``, recurrent ``obs, h_in[, c_in]`` -> ``actions, h_out[, c_out]``).
- A unitree_rl_lab policy directory: ``params/deploy.yaml`` as its ``export_deploy_cfg`` writes it (floats to 3
  significant digits, ``default_flow_style=None``) and ``exported/policy.onnx``.

Networks are small (hidden 64, 32) and seeded.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import warnings
from pathlib import Path
from typing import Any

import torch
import yaml
from torch import nn

#: The Go2 joints in Isaac Lab's articulation order (hips, thighs, calves; each FL, FR, RL, RR).
GO2_JOINTS = [f"{leg}_{j}_joint" for j in ("hip", "thigh", "calf") for leg in ("FL", "FR", "RL", "RR")]
#: The same joints' SDK (motor) order, unitree_rl_lab's joint_sdk_names.
GO2_SDK_JOINTS = [f"{leg}_{j}_joint" for leg in ("FR", "FL", "RR", "RL") for j in ("hip", "thigh", "calf")]
#: The default pose in Isaac Lab's joint order.
GO2_DEFAULT_POSE = [0.1, -0.1, 0.1, -0.1, 0.8, 0.8, 1.0, 1.0, -1.5, -1.5, -1.5, -1.5]
#: Values per frame of each observation function the fixtures use.
FUNC_SIZES = {"base_lin_vel": 3, "base_ang_vel": 3, "projected_gravity": 3, "generated_commands": 3,
              "velocity_commands": 3, "joint_pos_rel": 12, "joint_vel_rel": 12, "last_action": 12, "height_scan": 187}

_OBS = "isaaclab.envs.mdp.observations"


def _entity(name: str, **fields: Any) -> dict[str, Any]:
    """A SceneEntityCfg as class_to_dict writes it."""
    out: dict[str, Any] = {"name": name, "joint_names": None, "joint_ids": slice(None), "fixed_tendon_names": None,
                           "fixed_tendon_ids": slice(None), "body_names": None, "body_ids": slice(None),
                           "object_collection_names": None, "object_collection_ids": slice(None),
                           "preserve_order": False}
    out.update(fields)
    return out


def _noise(n: float) -> dict[str, Any]:
    return {"func": "isaaclab.utils.noise.noise_model:uniform_noise", "operation": "add", "n_min": -n, "n_max": n}


def _term(func: str, *, params: dict[str, Any] | None = None, noise: float | None = None,
          clip: tuple[float, float] | None = None, scale: float | tuple[float, ...] | None = None,
          history: int = 0) -> dict[str, Any]:
    """An ObservationTermCfg as class_to_dict writes it."""
    return {"func": func if ":" in func else f"{_OBS}:{func}", "params": params or {}, "modifiers": None,
            "noise": None if noise is None else _noise(noise), "clip": clip, "scale": scale,
            "history_length": history, "flatten_history_dim": True}


def go2_flat_env(*, group_history: int | None = None, height_scan: bool = False) -> dict[str, Any]:
    """The env config of Isaac Lab's Go2 flat velocity task (Isaac-Velocity-Flat-Unitree-Go2-v0), as a dict.

    Args:
        group_history: The policy group's history_length (None: no history).
        height_scan: Keep the rough task's height_scan term in the policy group.
    """
    policy: dict[str, Any] = {
        "concatenate_terms": True,
        "concatenate_dim": -1,
        "enable_corruption": True,
        "history_length": group_history,
        "flatten_history_dim": True,
        "base_lin_vel": _term("base_lin_vel", noise=0.1),
        "base_ang_vel": _term("base_ang_vel", noise=0.2),
        "projected_gravity": _term("projected_gravity", noise=0.05),
        "velocity_commands": _term("generated_commands", params={"command_name": "base_velocity"}),
        "joint_pos": _term("joint_pos_rel", noise=0.01),
        "joint_vel": _term("joint_vel_rel", noise=1.5),
        "actions": _term("last_action"),
        "height_scan": _term("height_scan", params={"sensor_cfg": _entity("height_scanner")}, noise=0.1,
                             clip=(-1.0, 1.0)) if height_scan else None,
    }
    return {
        "viewer": {"eye": (7.5, 7.5, 7.5), "lookat": (0.0, 0.0, 0.0), "cam_prim_path": "/OmniverseKit_Persp",
                   "resolution": (1280, 720), "origin_type": "world", "env_index": 0, "asset_name": None},
        "sim": {"physics_prim_path": "/physicsScene", "device": "cuda:0", "dt": 0.005, "render_interval": 4,
                "gravity": (0.0, 0.0, -9.81), "enable_scene_query_support": False, "use_fabric": True,
                "physx": {"solver_type": 1, "min_position_iteration_count": 1, "max_position_iteration_count": 255,
                          "gpu_max_rigid_patch_count": 327680},
                "physics_material": {"func": "isaaclab.sim.spawners.materials.physics_materials:"
                                             "spawn_rigid_body_material", "static_friction": 1.0,
                                     "dynamic_friction": 1.0, "restitution": 0.0,
                                     "friction_combine_mode": "multiply", "restitution_combine_mode": "multiply"}},
        "ui_window_class_type": "isaaclab.envs.ui.manager_based_rl_env_window:ManagerBasedRLEnvWindow",
        "seed": 42,
        "decimation": 4,
        "scene": {
            "num_envs": 4096, "env_spacing": 2.5, "lazy_sensor_update": True, "replicate_physics": True,
            "robot": {
                "class_type": "isaaclab.assets.articulation.articulation:Articulation",
                "prim_path": "/World/envs/env_.*/Robot",
                "spawn": {"func": "isaaclab.sim.spawners.from_files.from_files:spawn_from_usd", "visible": True,
                          "activate_contact_sensors": True,
                          "usd_path": "http://omniverse-content-production.s3-us-west-2.amazonaws.com/Assets/Isaac/"
                                      "4.5/Isaac/IsaacLab/Robots/Unitree/Go2/go2.usd",
                          "articulation_props": {"enabled_self_collisions": False,
                                                 "solver_position_iteration_count": 4,
                                                 "solver_velocity_iteration_count": 0}},
                "init_state": {
                    "pos": (0.0, 0.0, 0.4), "rot": (1.0, 0.0, 0.0, 0.0), "lin_vel": (0.0, 0.0, 0.0),
                    "ang_vel": (0.0, 0.0, 0.0),
                    "joint_pos": {".*L_hip_joint": 0.1, ".*R_hip_joint": -0.1, "F[L,R]_thigh_joint": 0.8,
                                  "R[L,R]_thigh_joint": 1.0, ".*_calf_joint": -1.5},
                    "joint_vel": {".*": 0.0},
                },
                "collision_group": 0, "debug_vis": False, "soft_joint_pos_limit_factor": 0.9,
                "actuators": {"base_legs": {
                    "class_type": "isaaclab.actuators.actuator_pd:DCMotor",
                    "joint_names_expr": [".*_hip_joint", ".*_thigh_joint", ".*_calf_joint"],
                    "effort_limit": 23.5, "velocity_limit": 30.0, "effort_limit_sim": None,
                    "velocity_limit_sim": None, "stiffness": 25.0, "damping": 0.5, "armature": None,
                    "friction": 0.0, "saturation_effort": 23.5}},
            },
            "height_scanner": None,
            "contact_forces": {"class_type": "isaaclab.sensors.contact_sensor.contact_sensor:ContactSensor",
                               "prim_path": "/World/envs/env_.*/Robot/.*", "update_period": 0.005,
                               "history_length": 3, "track_air_time": True},
        },
        "observations": {"policy": policy},
        "actions": {"joint_pos": {
            "class_type": "isaaclab.envs.mdp.actions.joint_actions:JointPositionAction", "asset_name": "robot",
            "debug_vis": False, "clip": None, "joint_names": [".*"], "scale": 0.25, "offset": 0.0,
            "preserve_order": False, "use_default_offset": True}},
        "events": {"add_base_mass": {
            "func": "isaaclab.envs.mdp.events:randomize_rigid_body_mass",
            "params": {"asset_cfg": _entity("robot", body_names="base"), "mass_distribution_params": (-1.0, 3.0),
                       "operation": "add"},
            "mode": "startup", "interval_range_s": None, "is_global_time": False, "min_step_count_between_reset": 0}},
        "is_finite_horizon": False,
        "episode_length_s": 20.0,
        "rewards": {"track_lin_vel_xy_exp": {
            "func": "isaaclab.envs.mdp.rewards:track_lin_vel_xy_exp",
            "params": {"command_name": "base_velocity", "std": 0.5}, "weight": 1.5}},
        "commands": {"base_velocity": {
            "class_type": "isaaclab.envs.mdp.commands.velocity_command:UniformVelocityCommand",
            "resampling_time_range": (10.0, 10.0), "debug_vis": True, "asset_name": "robot", "heading_command": True,
            "heading_control_stiffness": 0.5, "rel_standing_envs": 0.02, "rel_heading_envs": 1.0,
            "ranges": {"lin_vel_x": (-1.0, 1.0), "lin_vel_y": (-1.0, 1.0), "ang_vel_z": (-1.0, 1.0),
                       "heading": (-math.pi, math.pi)}}},
    }


def go2_agent(*, rnn: str | None = None, hidden: int = 32) -> dict[str, Any]:
    """The rsl_rl runner config (RslRlOnPolicyRunnerCfg) as class_to_dict writes it."""
    policy: dict[str, Any] = {"class_name": "ActorCritic", "init_noise_std": 1.0, "noise_std_type": "scalar",
                              "actor_hidden_dims": [64, 32], "critic_hidden_dims": [64, 32], "activation": "elu"}
    if rnn is not None:
        policy.update(class_name="ActorCriticRecurrent", rnn_type=rnn, rnn_hidden_dim=hidden, rnn_num_layers=1)
    return {"seed": 42, "device": "cuda:0", "num_steps_per_env": 24, "max_iterations": 1500,
            "empirical_normalization": True, "policy": policy,
            "algorithm": {"class_name": "PPO", "num_learning_epochs": 5, "num_mini_batches": 4,
                          "learning_rate": 0.001, "schedule": "adaptive", "gamma": 0.99, "lam": 0.95,
                          "clip_param": 0.2, "symmetry_cfg": None, "rnd_cfg": None},
            "clip_actions": None, "save_interval": 50, "experiment_name": "unitree_go2_flat", "run_name": "",
            "logger": "tensorboard", "resume": False, "load_run": ".*", "load_checkpoint": "model_.*.pt"}


def policy_obs_dim(env: dict[str, Any]) -> int:
    """The width of the policy group's observation vector."""
    group = env["observations"]["policy"]
    total = 0
    for term in group.values():
        if isinstance(term, dict) and "func" in term:
            history = group["history_length"] if group["history_length"] is not None else term["history_length"]
            total += FUNC_SIZES[term["func"].rsplit(":", 1)[1]] * max(history, 1)
    return total


def dump_isaaclab_yaml(path: Path, data: dict[str, Any]) -> None:
    """Write a config the way Isaac Lab's dump_yaml does."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        yaml.dump(data, f, default_flow_style=False, sort_keys=False)


# ---- networks --------------------------------------------------------------------------------------------------------
class _Normalizer(nn.Module):
    """rsl_rl's EmpiricalNormalization at inference: (x - mean) / (std + eps)."""

    def __init__(self, n: int, gen: torch.Generator) -> None:
        super().__init__()
        self.eps = 1e-2
        self.register_buffer("_mean", torch.randn(1, n, generator=gen) * 0.3)
        self.register_buffer("_std", torch.rand(1, n, generator=gen) + 0.5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self._mean) / (self._std + self.eps)


class _PolicyExporter(nn.Module):
    """An actor (with optional normalizer and memory) in the call form of Isaac Lab's ONNX exporter."""

    def __init__(self, obs_dim: int, rnn: str | None, hidden: int, seed: int, normalize: bool) -> None:
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        self.rnn_type = rnn
        self.rnn: nn.Module | None = None
        width = obs_dim
        if rnn == "lstm":
            self.rnn = nn.LSTM(obs_dim, hidden, num_layers=1)
            width = hidden
        elif rnn == "gru":
            self.rnn = nn.GRU(obs_dim, hidden, num_layers=1)
            width = hidden
        self.actor = nn.Sequential(nn.Linear(width, 64), nn.ELU(), nn.Linear(64, 32), nn.ELU(), nn.Linear(32, 12))
        self.normalizer: nn.Module = _Normalizer(obs_dim, gen) if normalize else nn.Identity()
        self.obs_dim, self.hidden = obs_dim, hidden

    def forward(self, obs: torch.Tensor, *state: torch.Tensor) -> Any:
        x = self.normalizer(obs)
        if self.rnn is None:
            return self.actor(x)
        if self.rnn_type == "lstm":
            y, (h, c) = self.rnn(x.unsqueeze(0), (state[0], state[1]))
            return self.actor(y.squeeze(0)), h, c
        y, h = self.rnn(x.unsqueeze(0), state[0])
        return self.actor(y.squeeze(0)), h

    def export(self, path: Path, *, dynamic_batch: bool = False) -> None:
        """torch.onnx.export as Isaac Lab's exporter calls it (opset 11, static batch unless asked otherwise)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        self.eval()
        args: tuple[torch.Tensor, ...] = (torch.zeros(1, self.obs_dim),)
        names_in, names_out = ["obs"], ["actions"]
        if self.rnn_type is not None:
            args += (torch.zeros(1, 1, self.hidden),)
            names_in.append("h_in")
            names_out.append("h_out")
            if self.rnn_type == "lstm":
                args += (torch.zeros(1, 1, self.hidden),)
                names_in.append("c_in")
                names_out.append("c_out")
        axes = {"obs": {0: "batch"}, "actions": {0: "batch"}} if dynamic_batch else {}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the legacy exporter's notices (Isaac Lab's export uses it)
            torch.onnx.export(self, args, str(path), export_params=True, opset_version=11, input_names=names_in,
                              output_names=names_out, dynamic_axes=axes, dynamo=False)


@dataclasses.dataclass
class Written:
    """A written source: its directory, its config file, its graph and the torch module behind the graph."""

    root: Path
    config: Path
    onnx: Path
    module: _PolicyExporter


def write_isaaclab_run(base: Path, *, env: dict[str, Any] | None = None, agent: dict[str, Any] | None = None,
                       rnn: str | None = None, obs_dim: int | None = None, seed: int = 0,
                       dynamic_batch: bool = False) -> Written:
    """Write ``logs/rsl_rl/unitree_go2_flat/<timestamp>/`` with params/ and exported/policy.onnx under ``base``.

    Args:
        env: The env config (default: :func:`go2_flat_env`).
        agent: The runner config (default: :func:`go2_agent`).
        rnn: ``"lstm"`` or ``"gru"`` for a recurrent actor.
        obs_dim: The graph's observation width (default: what ``env`` makes).
        seed: Seeds the network's weights.
        dynamic_batch: Export the batch dimension as symbolic.
    """
    env = copy.deepcopy(env) if env is not None else go2_flat_env()
    agent = agent if agent is not None else go2_agent(rnn=rnn)
    run = base / "logs" / "rsl_rl" / "unitree_go2_flat" / "2025-03-14_09-26-53"
    dump_isaaclab_yaml(run / "params" / "env.yaml", env)
    dump_isaaclab_yaml(run / "params" / "agent.yaml", agent)
    module = _PolicyExporter(obs_dim or policy_obs_dim(env), rnn, 32, seed, normalize=True)
    module.export(run / "exported" / "policy.onnx", dynamic_batch=dynamic_batch)
    return Written(run, run / "params" / "env.yaml", run / "exported" / "policy.onnx", module)


# ---- unitree_rl_lab --------------------------------------------------------------------------------------------------
def _format_value(x: Any) -> Any:
    """export_deploy_cfg's rounding: every float to 3 significant digits."""
    if isinstance(x, float):
        return float(f"{x:.3g}")
    if isinstance(x, list):
        return [_format_value(i) for i in x]
    if isinstance(x, dict):
        return {k: _format_value(v) for k, v in x.items()}
    return x


def go2_deploy_cfg(*, history: int = 1) -> dict[str, Any]:
    """The deploy.yaml of unitree_rl_lab's Unitree-Go2-Velocity task, as export_deploy_cfg builds it."""
    ids = [GO2_SDK_JOINTS.index(j) for j in GO2_JOINTS]  # policy joint i -> SDK index
    obs: dict[str, Any] = {}
    for name, size, scale in (("base_ang_vel", 3, 0.2), ("projected_gravity", 3, 1.0), ("velocity_commands", 3, 1.0),
                              ("joint_pos_rel", 12, 1.0), ("joint_vel_rel", 12, 0.05), ("last_action", 12, 1.0)):
        params = {"command_name": "base_velocity"} if name == "velocity_commands" else {}
        obs[name] = {"params": params, "clip": [-100.0, 100.0], "scale": [scale] * size, "history_length": history}
    return {
        "joint_ids_map": ids,
        "step_dt": 0.005 * 4,
        "stiffness": [25.0] * 12,
        "damping": [0.5] * 12,
        "default_joint_pos": list(GO2_DEFAULT_POSE),
        "commands": {"base_velocity": {"ranges": {"lin_vel_x": [-1.0, 1.0], "lin_vel_y": [-0.4, 0.4],
                                                  "ang_vel_z": [-1.0, 1.0], "heading": None}}},
        "actions": {"JointPositionAction": {"clip": [[-100.0, 100.0]] * 12, "joint_names": [".*"],
                                            "scale": [0.25] * 12, "offset": list(GO2_DEFAULT_POSE),
                                            "joint_ids": slice(None)}},
        "observations": obs,
    }


def write_unitree_policy(base: Path, *, deploy: dict[str, Any] | None = None, rnn: str | None = None,
                         seed: int = 1) -> Written:
    """Write a unitree_rl_lab policy directory: params/deploy.yaml and exported/policy.onnx."""
    deploy = deploy if deploy is not None else go2_deploy_cfg()
    root = base / "logs" / "rsl_rl" / "unitree_go2_velocity" / "2025-09-01_12-00-00"
    path = root / "params" / "deploy.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        yaml.dump(_format_value(deploy), f, default_flow_style=None, sort_keys=False)
    obs_dim = sum(len(t["scale"]) * t["history_length"] for t in deploy["observations"].values())
    module = _PolicyExporter(obs_dim, rnn, 32, seed, normalize=False)
    module.export(root / "exported" / "policy.onnx")
    return Written(root, path, root / "exported" / "policy.onnx", module)
