"""Import an Isaac Lab (rsl_rl) or unitree_rl_lab policy: its exported ONNX graph and the config beside it.

An Isaac Lab run directory (``logs/rsl_rl/<experiment>/<run>/``) holds ``params/env.yaml`` and, once ``play.py`` ran,
``exported/policy.onnx``; a unitree_rl_lab policy directory holds ``params/deploy.yaml`` and ``exported/policy.onnx``.
The graph, written by Isaac Lab's ``export_policy_as_onnx`` (observation normalizer inside), already has masq-deploy's
input and output names (``obs`` -> ``actions``; recurrent: ``obs, h_in[, c_in]`` -> ``actions, h_out[, c_out]``); it
is checked against the config, its batch dimension fixed to 1, and handed over with its weights inside. The reference
is onnxruntime on the original file, carrying its own recurrent state.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from masq_deploy.contract import PolicyContract
from masq_deploy.errors import ConfigError, ContractError, require_package
from masq_deploy.importers.common import SourcePolicy
from masq_deploy.importers.isaaclab_yaml import env_contract
from masq_deploy.importers.unitree_deploy import deploy_contract

__all__ = ["contract_from_deploy_yaml", "contract_from_env_yaml", "load", "load_unitree_rl_lab"]

#: The exporter's names: feed-forward, GRU, LSTM.
_IO_NAMES = (
    (["obs"], ["actions"]),
    (["obs", "h_in"], ["actions", "h_out"]),
    (["obs", "h_in", "c_in"], ["actions", "h_out", "c_out"]),
)
_MIN_OPSET = 11


def contract_from_env_yaml(env_yaml: Path, *, joint_order: list[str] | None = None,
                           map_term: dict[str, str] | None = None, name: str | None = None) -> dict[str, Any]:
    """The contract dict, without its network section, from an Isaac Lab ``params/env.yaml``.

    Args:
        env_yaml: The run's ``params/env.yaml`` (``params/agent.yaml`` beside it is read when present).
        joint_order: The articulation's 12 joint names in order; default: Isaac Lab's Go2 order (type-grouped).
        map_term: Isaac Lab term name (its key in the policy group) -> masq-deploy term, for terms without a source.
        name: The policy's name; default: the agent's experiment name.
    """
    return env_contract(Path(env_yaml), joint_order=joint_order, map_term=map_term, name=name)[0]


def contract_from_deploy_yaml(deploy_yaml: Path, *, joint_order: list[str] | None = None,
                              map_term: dict[str, str] | None = None, name: str | None = None) -> dict[str, Any]:
    """The contract dict, without its network section, from a unitree_rl_lab ``params/deploy.yaml``.

    Args:
        deploy_yaml: The run's ``params/deploy.yaml``; its ``joint_ids_map`` gives the joint order.
        joint_order: When given, it must agree with ``joint_ids_map``.
        map_term: Term name -> masq-deploy term, for terms without a source.
        name: The policy's name; default: the run directory's name.
    """
    return deploy_contract(Path(deploy_yaml), joint_order=joint_order, map_term=map_term, name=name)[0]


def load(path: Path, *, onnx: Path | None = None, joint_order: list[str] | None = None,
         map_term: dict[str, str] | None = None) -> SourcePolicy:
    """Import an Isaac Lab rsl_rl policy.

    Args:
        path: The run directory (with ``params/env.yaml`` and ``exported/policy.onnx``), its ``policy.onnx`` (the
            params directory is looked up beside it, then one level up) or its ``env.yaml``.
        onnx: The exported graph, when not at ``exported/policy.onnx``.
        joint_order: See :func:`contract_from_env_yaml`.
        map_term: See :func:`contract_from_env_yaml`.
    """
    config, graph_path = _locate(Path(path), onnx, "env.yaml", "an Isaac Lab run directory")
    data, notes = env_contract(config, joint_order=joint_order, map_term=map_term)
    return _finish("isaaclab", config, graph_path, data, notes)


def load_unitree_rl_lab(path: Path, *, onnx: Path | None = None, joint_order: list[str] | None = None,
                        map_term: dict[str, str] | None = None) -> SourcePolicy:
    """Import a unitree_rl_lab policy.

    Args:
        path: The policy directory (with ``params/deploy.yaml`` and ``exported/policy.onnx``), its ``policy.onnx``
            (the params directory is looked up beside it, then one level up) or its ``deploy.yaml``.
        onnx: The exported graph, when not at ``exported/policy.onnx``.
        joint_order: See :func:`contract_from_deploy_yaml`.
        map_term: See :func:`contract_from_deploy_yaml`.
    """
    config, graph_path = _locate(Path(path), onnx, "deploy.yaml", "a unitree_rl_lab policy directory")
    data, notes = deploy_contract(config, joint_order=joint_order, map_term=map_term)
    return _finish("unitree_rl_lab", config, graph_path, data, notes)


# ---- files -----------------------------------------------------------------------------------------------------------
def _locate(path: Path, onnx: Path | None, config_name: str, what: str) -> tuple[Path, Path]:
    """The config YAML and the ONNX graph of a run, from the run directory, the graph or the config."""
    if path.is_dir():
        run = path.parent if not (path / "params").is_dir() and (path.parent / "params").is_dir() else path
    elif path.suffix == ".onnx":
        onnx = onnx or path
        near = [d for d in (path.parent, path.parent.parent) if (d / "params" / config_name).is_file()]
        if not near:
            raise ContractError(f"{path}: no params/{config_name} beside it or one level up ({what} holds "
                                f"params/{config_name} and exported/policy.onnx)")
        run = near[0]
    elif path.name == config_name:
        run = path.parent.parent
    elif not path.exists():
        raise ContractError(f"{path}: not found (expected {what}, its exported/policy.onnx or params/{config_name})")
    else:
        raise ContractError(f"{path}: expected {what}, its exported/policy.onnx or params/{config_name}")
    config = path if path.name == config_name and path.is_file() else run / "params" / config_name
    if not config.is_file():
        raise ContractError(f"{run}: no params/{config_name} ({what} holds params/{config_name} and "
                            "exported/policy.onnx)")
    graph = onnx or run / "exported" / "policy.onnx"
    if not Path(graph).is_file():
        raise ContractError(f"{graph}: not found (export the policy first: the training stack's play script writes "
                            "exported/policy.onnx)")
    return config, Path(graph)


def _finish(fmt: str, config: Path, graph_path: Path, data: dict[str, Any], notes: list[str]) -> SourcePolicy:
    graph, network, io = _graph(graph_path, config, data)
    data["network"] = network
    try:
        contract = PolicyContract.from_dict(data, str(config))
    except ConfigError as exc:
        raise ContractError(str(exc)) from None
    if io["obs"] != "obs" or io["actions"] != "actions":
        notes.append(f"{graph_path.name}: renamed its input {io['obs']!r} to 'obs' and its output {io['actions']!r} "
                     "to 'actions'")
    if network["recurrent_n"]:
        notes.append(f"{graph_path.name}: {network['rnn_type'].upper()} with {network['recurrent_n']} layer(s) of "
                     f"{network['rnn_hidden']}; the state starts at zero")
    return SourcePolicy(format=fmt, contract=contract, graph=graph, reference=_OnnxReference(graph_path, io, network),
                        source=graph_path, notes=notes)


# ---- the graph -------------------------------------------------------------------------------------------------------
def _dims(value_info: Any) -> list[int | None]:
    """Static sizes of a graph input or output; None for a symbolic or unknown one."""
    dims = value_info.type.tensor_type.shape.dim
    return [d.dim_value if d.HasField("dim_value") else None for d in dims]


def _graph(path: Path, config: Path, data: dict[str, Any]) -> tuple[bytes, dict[str, Any], dict[str, str]]:
    """Check the exported graph against the contract; its bytes (batch 1), the network section and its IO names."""
    onnx = require_package("onnx", "import")
    try:
        model = onnx.load(str(path))
    except FileNotFoundError:
        raise ContractError(f"{path}: file not found") from None
    except Exception as exc:  # noqa: BLE001 - onnx raises many kinds on a damaged file
        raise ContractError(f"{path}: not a readable ONNX model ({' '.join(str(exc).split())})") from None
    opset = max((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), default=0)
    if opset < _MIN_OPSET:
        raise ContractError(f"{path}: opset {opset}; expected >= {_MIN_OPSET}")
    g = model.graph
    inits = {t.name for t in g.initializer}
    inputs = {i.name: i for i in g.input if i.name not in inits}
    outputs = {o.name: o for o in g.output}
    io = {n: n for n in (*inputs, *outputs)}
    known = next(((i, o) for i, o in _IO_NAMES if sorted(i) == sorted(inputs) and sorted(o) == sorted(outputs)), None)
    if known is None and len(inputs) == 1 and len(outputs) == 1:
        (old_in, vi_in), (old_out, vi_out) = next(iter(inputs.items())), next(iter(outputs.items()))
        _rename(g, {old_in: "obs", old_out: "actions"})
        io = {"obs": old_in, "actions": old_out}
        inputs, outputs = {"obs": vi_in}, {"actions": vi_out}
    elif known is None:
        raise ContractError(f"{path}: inputs {sorted(inputs)} -> outputs {sorted(outputs)}; expected Isaac Lab's "
                            "exporter names obs -> actions (GRU: obs, h_in -> actions, h_out; LSTM: obs, h_in, c_in "
                            "-> actions, h_out, c_out)")
    for name, vi in (*inputs.items(), *outputs.items()):
        if vi.type.tensor_type.elem_type != onnx.TensorProto.FLOAT:
            raise ContractError(f"{path}: {name}: expected float32, got "
                                f"{onnx.TensorProto.DataType.Name(vi.type.tensor_type.elem_type)}")
    obs_dim = sum(t["size"] * t["history"] for t in data["observation"])
    obs = _dims(inputs["obs"])
    if len(obs) != 2 or obs[0] not in (1, None) or obs[1] is None:
        raise ContractError(f"{path}: input 'obs' has shape {obs}; expected [1, {obs_dim}]")
    if obs[1] != obs_dim:
        raise ContractError(f"{path}: input 'obs' has {obs[1]} values per step but {config.name}'s observation makes "
                            f"{obs_dim} ({_obs_layout(data)})")
    act = _dims(outputs["actions"])
    if len(act) != 2 or act[0] not in (1, None) or act[1] != 12:
        raise ContractError(f"{path}: output 'actions' has shape {act}; expected [1, 12] (the Go2's 12 joints)")
    layers = hidden = 0
    if "h_in" in inputs:
        layers, batch, hidden = (_dims(inputs["h_in"]) + [None] * 3)[:3]
        if len(_dims(inputs["h_in"])) != 3 or not layers or not hidden or batch not in (1, None):
            raise ContractError(f"{path}: input 'h_in' has shape {_dims(inputs['h_in'])}; expected [layers, 1, hidden]")
        for name in ("c_in", "h_out", "c_out"):
            if name in io and _dims((inputs | outputs)[name]) not in ([layers, 1, hidden], [layers, None, hidden]):
                raise ContractError(f"{path}: '{name}' has shape {_dims((inputs | outputs)[name])}; expected "
                                    f"[{layers}, 1, {hidden}] like h_in")
    for name, vi in (*inputs.items(), *outputs.items()):
        dim = vi.type.tensor_type.shape.dim[1 if name[0] in "hc" else 0]
        dim.ClearField("dim_param")
        dim.dim_value = 1
    network = {"architecture": "onnx_graph", "obs_dim": obs_dim, "act_dim": 12, "hidden": [],
               "recurrent_n": layers, "rnn_hidden": hidden, "rnn_type": "lstm" if "c_in" in inputs else "gru"}
    return model.SerializeToString(), network, io


def _rename(graph: Any, names: dict[str, str]) -> None:
    """Rename values of a graph (inputs, outputs and every node reading or writing them)."""
    for vi in (*graph.input, *graph.output):
        if vi.name in names:
            vi.name = names[vi.name]
    for node in graph.node:
        node.input[:] = [names.get(n, n) for n in node.input]
        node.output[:] = [names.get(n, n) for n in node.output]


class _OnnxReference:
    """The original exported graph in onnxruntime, stepping its own recurrent state as the training stack's player."""

    def __init__(self, path: Path, io: dict[str, str], network: dict[str, Any]) -> None:
        ort = require_package("onnxruntime", "import")
        self._session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        self._obs, self._actions = io["obs"], io["actions"]
        pairs = [("h_in", "h_out"), ("c_in", "c_out")] if network["rnn_type"] == "lstm" else [("h_in", "h_out")]
        self._pairs = pairs if network["recurrent_n"] else []
        self._shape = (network["recurrent_n"], 1, network["rnn_hidden"])
        self._outputs = [self._actions] + [o for _i, o in self._pairs]
        self._state: dict[str, np.ndarray] = {}
        self.reset()

    def reset(self) -> None:
        """Zero the recurrent state."""
        self._state = {i: np.zeros(self._shape, dtype=np.float32) for i, _o in self._pairs}

    def step(self, obs: np.ndarray) -> np.ndarray:
        """Actions [1, 12] for observation [1, obs_dim]; the state moves on."""
        feed = {self._obs: np.asarray(obs, dtype=np.float32).reshape(1, -1), **self._state}
        out = self._session.run(self._outputs, feed)
        for (i, _o), value in zip(self._pairs, out[1:], strict=True):
            self._state[i] = np.asarray(value, dtype=np.float32)
        return np.array(out[0], dtype=np.float32).reshape(1, 12)


def _obs_layout(contract: dict[str, Any]) -> str:
    """The observation terms and widths of a contract dict, e.g. ``base_ang_vel 3 + dof_pos 12x3 = 39``."""
    parts = [f"{t['term']} {t['size']}" + (f"x{t['history']}" if t["history"] > 1 else "")
             for t in contract["observation"]]
    total = sum(t["size"] * t["history"] for t in contract["observation"])
    return " + ".join(parts) + f" = {total}"
