"""Import legged_gym / unitree_rl_gym TorchScript policies with the task config they were trained under.

legged_gym's ``export_policy_as_jit`` writes one of two files:

- ``policy_1.pt``: ``torch.jit.script`` of the actor MLP (an ``nn.Sequential``), obs -> actions;
- ``policy_lstm_1.pt``: a scripted ``PolicyExporterLSTM``: the ``nn.LSTM`` as ``memory``, the actor MLP as
  ``actor``, buffers ``hidden_state`` and ``cell_state`` [layers, 1, H] that each call updates in place, and
  ``reset_memory()``. The graph rebuilds it with the state explicit: obs, h_in, c_in -> actions, h_out, c_out.

The task config is unitree_rl_gym's deploy YAML (``deploy/deploy_mujoco/configs/go2.yaml``: per-joint lists in the
policy's joint order) or a YAML/JSON dump of the legged_gym env cfg (``class_to_dict(env_cfg)``: gains by joint-name
substring, default angles by joint name). The observation is ``compute_observations``: [base_lin_vel],
base_ang_vel, projected_gravity, commands[:3], dof_pos - default, dof_vel, actions, each scaled, then the whole
vector clipped to clip_observations; the action is clipped raw, then q_des = default + action_scale * action.

torch is imported only inside functions, so this module imports without it.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from masq_deploy.contract import ALL_JOINTS, LEGS, PolicyContract, PolicySection
from masq_deploy.errors import ContractError, require_package
from masq_deploy.importers.common import ACT_DIM, SourcePolicy
from masq_deploy.importers.legged_gym_config import COMMANDS, TaskConfig, read_task_config
from masq_deploy.importers.torch_nets import ACTIVATIONS, build_mlp, build_rnn, step_module, trace_graph

if TYPE_CHECKING:
    from torch import nn

FORMAT = "legged_gym"
#: Observation sizes of the blind legged_gym layout: with base_lin_vel, and without it.
OBS_WITH_LIN_VEL = 48
OBS_WITHOUT_LIN_VEL = 45
#: The height scan legged_gym appends with terrain.measure_heights (17 x 11 points).
HEIGHT_POINTS = 187
#: torch.nn class names of activations -> rsl_rl names (what the contract records).
_ACTIVATION_NAMES = {cls: name for name, cls in ACTIVATIONS.items()}


# ---- the TorchScript module ----------------------------------------------------------------------------------------
@dataclasses.dataclass(kw_only=True)
class ScriptInfo:
    """What a legged_gym TorchScript policy is."""

    #: ``mlp`` (policy_1.pt) or ``lstm`` (PolicyExporterLSTM).
    kind: str
    obs_dim: int
    hidden: list[int]
    #: The actor's activation, rsl_rl name.
    activation: str
    rnn_layers: int = 0
    rnn_hidden: int = 0


def _open_script(path: Path) -> Any:
    torch = require_package("torch", "export")
    if not path.is_file():
        raise ContractError(f"{path}: file not found")
    try:
        with warnings.catch_warnings():
            # torch announces TorchScript's deprecation; legged_gym's files are TorchScript all the same.
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(str(path), map_location="cpu")
    except Exception as exc:  # RuntimeError from the archive reader, with a multi-line C++ trace
        text = " ".join(str(exc).split())
        if "constants.pkl" in text:
            raise ContractError(f"{path}: a torch.save checkpoint, not the TorchScript file legged_gym's "
                                "export_policy_as_jit writes; an rsl_rl checkpoint (model_N.pt) imports with the "
                                "rsl_rl format") from None
        raise ContractError(f"{path}: not a TorchScript file as legged_gym's export_policy_as_jit writes "
                            f"({type(exc).__name__}: {text[:160]})") from None
    return module.eval()


def _children(module: Any) -> dict[str, Any]:
    return dict(module.named_children())


@dataclasses.dataclass(kw_only=True)
class _ScriptedActor:
    """A scripted actor nn.Sequential taken apart: Linear, activation, ..., Linear."""

    #: Linear tensors by Sequential key (``0.weight``, ``0.bias``, ``2.weight``, ...).
    tensors: dict[str, Any]
    #: The scripted activation modules by Sequential index.
    activations: dict[int, Any]
    #: Inputs of the first Linear, and outputs of each Linear.
    n_in: int
    widths: list[int]
    #: The first activation's rsl_rl name (``identity`` for a single Linear).
    activation: str


def _scripted_actor(path: Path, actor: Any, where: str) -> _ScriptedActor:
    if getattr(actor, "original_name", "") != "Sequential":
        raise ContractError(f"{path}: {where} is a {getattr(actor, 'original_name', type(actor).__name__)}, expected "
                            "the actor nn.Sequential of Linear layers and activations")
    children = _children(actor)
    kinds = [getattr(child, "original_name", type(child).__name__) for child in children.values()]
    unknown = [k for k in kinds if k != "Linear" and k not in _ACTIVATION_NAMES]
    pattern = "".join("L" if k == "Linear" else "A" for k in kinds)
    if unknown or pattern != "L" + "AL" * (len(kinds) // 2):
        raise ContractError(f"{path}: {where} holds {kinds}; expected Linear layers with an activation "
                            f"({', '.join(sorted(_ACTIVATION_NAMES))}) between each")
    tensors: dict[str, Any] = {}
    activations: dict[int, Any] = {}
    widths: list[int] = []
    for (key, child), kind in zip(children.items(), kinds, strict=True):
        if kind != "Linear":
            activations[int(key)] = child
            continue
        sd = child.state_dict()
        if "bias" not in sd:
            raise ContractError(f"{path}: {where}.{key} is a Linear layer without a bias; rsl_rl's have one")
        tensors[f"{key}.weight"] = sd["weight"].detach().float()
        tensors[f"{key}.bias"] = sd["bias"].detach().float()
        widths.append(int(sd["weight"].shape[0]))
    first = tensors[f"{next(iter(children))}.weight"]
    names = [_ACTIVATION_NAMES[k] for k in kinds if k != "Linear"]
    return _ScriptedActor(tensors=tensors, activations=activations, n_in=int(first.shape[1]), widths=widths,
                          activation=names[0] if names else "identity")


def _inspect(path: Path, module: Any) -> ScriptInfo:
    children = _children(module)
    buffers = dict(module.named_buffers())
    if "memory" not in children and "hidden_state" not in buffers:
        actor = _scripted_actor(path, module, "the module")
        return ScriptInfo(kind="mlp", obs_dim=actor.n_in, hidden=actor.widths[:-1], activation=actor.activation)
    memory = children.get("memory")
    if (getattr(memory, "original_name", "") != "LSTM" or "actor" not in children
            or not {"hidden_state", "cell_state"} <= set(buffers)):
        found = sorted(children) + sorted(buffers)
        raise ContractError(f"{path}: a recurrent TorchScript module legged_gym does not write: found {found}; "
                            "expected PolicyExporterLSTM's memory (nn.LSTM), actor, hidden_state and cell_state")
    if memory.bidirectional or memory.proj_size or memory.batch_first or not memory.bias:
        raise ContractError(f"{path}: memory is an LSTM with bidirectional={memory.bidirectional}, proj_size="
                            f"{memory.proj_size}, batch_first={memory.batch_first}, bias={memory.bias}; "
                            "legged_gym's is one-directional, sequence-first, with biases")
    want = (memory.num_layers, 1, memory.hidden_size)
    shapes = {name: tuple(buffers[name].shape) for name in ("hidden_state", "cell_state")}
    if any(shape != want for shape in shapes.values()):
        raise ContractError(f"{path}: buffer shapes {shapes}; expected {want} (layers, 1, hidden) for both")
    actor = _scripted_actor(path, children["actor"], "actor")
    if actor.n_in != memory.hidden_size:
        raise ContractError(f"{path}: actor takes {actor.n_in} inputs but memory outputs {memory.hidden_size}")
    return ScriptInfo(kind="lstm", obs_dim=int(memory.input_size), hidden=actor.widths[:-1],
                      activation=actor.activation, rnn_layers=int(memory.num_layers),
                      rnn_hidden=int(memory.hidden_size))


def _rebuilt_activation(child: Any) -> nn.Module:
    """A torch activation equal to a scripted one, its constants (alpha, negative_slope) read from the module."""
    from torch import nn

    kind = child.original_name
    if kind in ("ELU", "CELU"):
        return getattr(nn, kind)(alpha=float(child.alpha))
    if kind == "LeakyReLU":
        return nn.LeakyReLU(negative_slope=float(child.negative_slope))
    return getattr(nn, kind)()


def rebuild_lstm(path: Path, module: Any) -> nn.Module:
    """PolicyExporterLSTM with its state explicit: ``forward(obs, h, c) -> (actions, h, c)``, the same weights."""
    children = _children(module)
    memory = children["memory"]
    scripted = _scripted_actor(path, children["actor"], "actor")
    actor = build_mlp(scripted.tensors, lambda k: _rebuilt_activation(scripted.activations[k + 1]))
    lstm = build_rnn("lstm", {k: v.detach().float() for k, v in memory.state_dict().items()},
                     int(memory.num_layers), int(memory.hidden_size))
    return step_module(actor, scripted.widths[-1], memory=lstm)


class ScriptReference:
    """The TorchScript policy itself, called as legged_gym's play loop and unitree_rl_gym's deploy call it.

    An LSTM exporter keeps its state in its own buffers; :meth:`reset` calls its ``reset_memory()``.
    """

    def __init__(self, module: Any, obs_dim: int) -> None:
        self.module = module
        self.obs_dim = obs_dim

    def reset(self) -> None:
        """Zero the recurrent state (a no-op for an MLP)."""
        import torch

        if hasattr(self.module, "reset_memory"):
            self.module.reset_memory()
            return
        with torch.no_grad():
            for _name, buf in self.module.named_buffers():
                buf.zero_()

    def step(self, obs: np.ndarray) -> np.ndarray:
        """One step: float32 [1, obs_dim] -> float32 [1, 12] (a copy)."""
        import torch

        x = torch.from_numpy(np.asarray(obs, dtype=np.float32).reshape(1, self.obs_dim))
        with torch.no_grad():
            out = self.module(x)
        return out.detach().numpy().astype(np.float32, copy=True)


def _check_rebuilt(path: Path, module: Any, rebuilt: nn.Module, info: ScriptInfo) -> None:
    """Refuse a scripted exporter whose forward is not PolicyExporterLSTM's (memory, then actor)."""
    import torch

    ref = ScriptReference(module, info.obs_dim)
    ref.reset()
    gen = torch.Generator().manual_seed(0)
    h = torch.zeros(info.rnn_layers, 1, info.rnn_hidden)
    c = torch.zeros_like(h)
    worst = 0.0
    with torch.no_grad():
        for _ in range(3):
            x = torch.randn(1, info.obs_dim, generator=gen)
            a, h, c = rebuilt(x, h, c)
            b = ref.step(x.numpy())
            worst = max(worst, float(np.abs(a.numpy() - b).max()))
    ref.reset()
    if not worst <= 1e-4:
        raise ContractError(f"{path}: the scripted forward does not match PolicyExporterLSTM's (memory, then actor): "
                            f"the rebuilt step differs by {worst:.3g}")


# ---- the contract ----------------------------------------------------------------------------------------------------
def _joint_order(joint_order: Sequence[str] | None) -> list[str]:
    if joint_order is None:
        return list(ALL_JOINTS)
    names = [str(n) for n in joint_order]
    unknown = [n for n in names if n not in ALL_JOINTS]
    if len(names) != ACT_DIM or unknown or len(set(names)) != ACT_DIM:
        raise ContractError(f"joint_order: expected the {ACT_DIM} Go2 joint names (like 'FL_hip_joint'), each once; "
                            f"got {len(names)} names{f', unknown {unknown}' if unknown else ''}")
    return names


def _observation(cfg: TaskConfig, with_lin_vel: bool) -> list[dict[str, Any]]:
    terms: list[dict[str, Any]] = []
    if with_lin_vel:
        terms.append({"term": "base_lin_vel", "scale": cfg.lin_vel_scale})
    terms += [
        {"term": "base_ang_vel", "scale": cfg.ang_vel_scale},
        {"term": "projected_gravity", "scale": 1.0},
        # The command scales live in the commands section; the term reads them from there.
        {"term": "commands", "size": len(COMMANDS), "scale": 1.0},
        {"term": "dof_pos", "scale": cfg.dof_pos_scale},
        {"term": "dof_vel", "scale": cfg.dof_vel_scale},
        {"term": "last_action", "scale": 1.0},
    ]
    return terms


def _one_or_each(values: list[float]) -> float | list[float]:
    return values[0] if all(v == values[0] for v in values) else values


def _layout(path: Path, config: Path, cfg: TaskConfig, info: ScriptInfo) -> bool:
    """True for the 48-value layout (with base_lin_vel), False for 45; refuses anything else in one line."""
    n = info.obs_dim
    if cfg.num_obs is not None and cfg.num_obs != n:
        raise ContractError(f"{config}: {cfg.num_obs_key}: {cfg.num_obs} observations, but {path.name} takes {n}")
    if n == OBS_WITH_LIN_VEL + HEIGHT_POINTS:
        raise ContractError(f"{path}: takes {n} = {OBS_WITH_LIN_VEL} + {HEIGHT_POINTS} observations, the last "
                            f"{HEIGHT_POINTS} a height scan (terrain.measure_heights), which has no source on the "
                            "Go2 (it needs a height map)")
    if n not in (OBS_WITH_LIN_VEL, OBS_WITHOUT_LIN_VEL):
        raise ContractError(f"{path}: takes {n} observations; legged_gym's blind layout has {OBS_WITH_LIN_VEL} (with "
                            f"base_lin_vel) or {OBS_WITHOUT_LIN_VEL} (without)")
    if n == OBS_WITH_LIN_VEL and cfg.lin_vel_scale is None:
        raise ContractError(f"{config}: lin_vel_scale: missing; {path.name} takes {n} observations, the first 3 "
                            "base_lin_vel x lin_vel_scale")
    return n == OBS_WITH_LIN_VEL


def _contract(path: Path, config: Path, cfg: TaskConfig, info: ScriptInfo, joints: list[str],
              notes: list[str]) -> PolicyContract:
    with_lin_vel = _layout(path, config, cfg, info)
    allowed = next(f for f in dataclasses.fields(PolicySection) if f.name == "activation").metadata["choices"]
    policy: dict[str, Any] = {
        "name": path.stem, "kind": "single_agent", "dt": cfg.dt, "leg_order": list(LEGS), "joint_order": joints,
        "description": f"legged_gym TorchScript policy {path.name}; {cfg.kind} {config.name}",
    }
    if info.activation in allowed:
        policy["activation"] = info.activation
    else:
        notes.append(f"activation: the actor uses {info.activation}, which the contract cannot record")
    defaults = [min(max(0.0, lo), hi) for lo, hi in cfg.command_ranges]
    network: dict[str, Any] = {"architecture": "torchscript", "obs_dim": info.obs_dim, "act_dim": ACT_DIM,
                               "hidden": info.hidden}
    if info.kind == "lstm":
        network.update(recurrent_n=info.rnn_layers, rnn_hidden=info.rnn_hidden, rnn_type="lstm")
    data = {
        "policy": policy,
        "observation": _observation(cfg, with_lin_vel),
        "obs_clip": cfg.obs_clip,
        "action": {"scale": cfg.action_scale, "hip_scale_reduction": 1.0, "clip": cfg.action_clip,
                   "kp": _one_or_each(cfg.kp), "kd": _one_or_each(cfg.kd), "default_pos": cfg.default_pos},
        "commands": {"names": list(COMMANDS), "scales": cfg.command_scales, "defaults": defaults,
                     "min": [lo for lo, _ in cfg.command_ranges], "max": [hi for _, hi in cfg.command_ranges]},
        "network": network,
    }
    if not with_lin_vel:
        notes.append(f"observation: {OBS_WITHOUT_LIN_VEL} values, legged_gym's layout without base_lin_vel")
    return PolicyContract.from_dict(data, str(config))


def load(path: Path, *, config: Path, joint_order: Sequence[str] | None = None) -> SourcePolicy:
    """Import a legged_gym / unitree_rl_gym TorchScript policy.

    Args:
        path: ``policy_1.pt`` (the actor MLP) or ``policy_lstm_1.pt`` (PolicyExporterLSTM), as
            ``export_policy_as_jit`` writes them.
        config: unitree_rl_gym's deploy YAML or a YAML/JSON dump of the legged_gym env cfg.
        joint_order: The policy's joint order as 12 SDK joint names; default leg-major (FL, FR, RL, RR, each hip,
            thigh, calf), the order unitree_rl_gym's Go2 deploy feeds its policy.

    Returns:
        The contract, the ONNX graph (obs -> actions, or obs, h_in, c_in -> actions, h_out, c_out) and the
        TorchScript module as the reference.

    Raises:
        ContractError: One line: an unreadable file, a module legged_gym does not write, a config field missing, or
            the config and the module disagreeing (observation size).
        MissingDependencyError: torch (or, for a YAML config, pyyaml) is not installed.
    """
    path, config = Path(path), Path(config)
    joints = _joint_order(joint_order)
    module = _open_script(path)
    info = _inspect(path, module)
    cfg = read_task_config(config, joints)
    notes = list(cfg.notes)
    if joint_order is None:
        notes.insert(0, "joint order: leg-major FL, FR, RL, RR (each hip, thigh, calf), as unitree_rl_gym's Go2 deploy "
                        "feeds the policy; give joint_order if this policy's differs")
    contract = _contract(path, config, cfg, info, joints, notes)
    reference = ScriptReference(module, info.obs_dim)
    reference.reset()
    probe = reference.step(np.zeros((1, info.obs_dim), np.float32))
    reference.reset()
    if probe.shape != (1, ACT_DIM):
        raise ContractError(f"{path}: outputs shape {list(probe.shape)} for one observation; a Go2 policy outputs "
                            f"[1, {ACT_DIM}]")
    if info.kind == "lstm":
        rebuilt = rebuild_lstm(path, module)
        _check_rebuilt(path, module, rebuilt, info)
        graph = trace_graph(rebuilt, info.obs_dim, rnn_type="lstm", layers=info.rnn_layers, hidden=info.rnn_hidden)
        notes.append(f"LSTM {info.rnn_hidden} x{info.rnn_layers}: the buffers hidden_state and cell_state become "
                     "h_in, c_in -> h_out, c_out; reset zeroes them as reset_memory() does")
    else:
        graph = trace_graph(module, info.obs_dim)
    return SourcePolicy(format=FORMAT, contract=contract, graph=graph, reference=reference, source=path, notes=notes)
