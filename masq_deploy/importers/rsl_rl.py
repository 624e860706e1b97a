"""Import rsl_rl checkpoints (``model_N.pt``): ActorCritic MLP and ActorCriticRecurrent (LSTM or GRU) actors.

The policy is found under one of two keys, by rsl_rl generation:

- ``model_state_dict`` (rsl_rl 1.x to 3.x, ``OnPolicyRunner.save``): the actor MLP ``actor.{2k}.*``, the action
  noise ``std`` or ``log_std``, a recurrent actor's ``memory_a.rnn.*``; with empirical normalization the observation
  statistics lie beside it as ``obs_norm_state_dict`` (2.x) or inside it as ``actor_obs_normalizer.*`` (3.x). A 3.x
  actor with a state-dependent std has no std key and a last layer of 2 x actions rows, the mean first.
  ``critic.*``, ``memory_c.*`` and ``critic_obs_normalizer.*`` are the critic's and are ignored.
- ``actor_state_dict`` (rsl_rl 4.x and later, actor and critic saved apart): ``mlp.{2k}.*``, ``rnn.rnn.*``,
  ``obs_normalizer.*``, and ``std`` / ``log_std`` (4.x) or ``distribution.std_param`` / ``log_std_param`` (5.x).

A step is ``act_inference``: normalize, then the RNN (one step, its state carried), then the actor MLP, whose mean is
the action. The graph carries the state explicitly (obs, h_in[, c_in] -> actions, h_out[, c_out]) with the
normalizer inside; the reference steps the same weights holding its own state, as rsl_rl's ``Memory`` does.

torch is imported only inside functions, so this module imports without it.
"""

from __future__ import annotations

import dataclasses
import re
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from masq_deploy.contract import PolicyContract
from masq_deploy.errors import CheckpointError, ContractError, require_package
from masq_deploy.export.checkpoint import load_checkpoint
from masq_deploy.importers.common import ACT_DIM, SourcePolicy
from masq_deploy.importers.torch_nets import (
    ACTIVATIONS,
    NORMALIZER_EPS,
    ActorReference,
    MlpReference,
    activation_module,
    build_mlp,
    build_rnn,
    step_module,
    trace_graph,
)

if TYPE_CHECKING:
    from torch import nn

FORMAT = "rsl_rl"
_GATES = {4: "lstm", 3: "gru"}
_RNN_KEY = re.compile(r"(weight_ih|weight_hh|bias_ih|bias_hh)_l(\d+)")
_MLP_KEY = re.compile(r"(\d+)\.(weight|bias)")
_NORM_KEYS = ("_mean", "_var", "_std", "count")


@dataclasses.dataclass(frozen=True)
class _Layout:
    """Where one rsl_rl generation keeps each part of the actor."""

    wrapper: str
    mlp: str
    rnn: str
    normalizer: str
    std_keys: tuple[str, ...]
    ignored: re.Pattern[str] | None
    #: Whether an actor without a std parameter is known to be the state-dependent Gaussian (mean first).
    state_dependent_std: bool


_LAYOUTS = (
    _Layout(wrapper="model_state_dict", mlp="actor.", rnn="memory_a.rnn.", normalizer="actor_obs_normalizer.",
            std_keys=("std", "log_std"), ignored=re.compile(r"(critic|memory_c|critic_obs_normalizer)\..*"),
            state_dependent_std=True),
    _Layout(wrapper="actor_state_dict", mlp="mlp.", rnn="rnn.rnn.", normalizer="obs_normalizer.",
            std_keys=("std", "log_std", "distribution.std_param", "distribution.log_std_param"), ignored=None,
            state_dependent_std=False),
)


@dataclasses.dataclass(kw_only=True)
class RslActor:
    """The policy part of an rsl_rl checkpoint, validated."""

    #: The key the policy was found under (``model_state_dict`` or ``actor_state_dict``).
    wrapper: str
    obs_dim: int
    act_dim: int
    #: Widths of the MLP's hidden layers, input side first.
    hidden: tuple[int, ...]
    #: ``lstm``, ``gru``, or None for a feed-forward actor.
    rnn_type: str | None
    rnn_layers: int
    rnn_hidden: int
    #: Rows of the last Linear: act_dim, or twice that with a state-dependent std (the mean is the first half).
    out_rows: int
    #: The normalizer's (mean, std), each [1, obs_dim], or None without empirical normalization.
    normalizer: tuple[Any, Any] | None
    #: Where the normalizer came from, for notes.
    normalizer_key: str
    #: RNN tensors by nn.LSTM/nn.GRU parameter name.
    rnn: dict[str, Any]
    #: MLP tensors by nn.Sequential key (``0.weight``, ``2.bias``, ...).
    mlp: dict[str, Any]
    #: The key obs_dim was read from.
    obs_key: str

    @property
    def recurrent(self) -> bool:
        """True when the actor carries an RNN state between steps."""
        return self.rnn_type is not None


# ---- reading ---------------------------------------------------------------------------------------------------------
def _read(path: Path) -> Any:
    torch = require_package("torch", "export")
    if not path.is_file():
        raise ContractError(f"{path}: file not found")
    with open(path, "rb") as f:
        head = f.read(4)
    if not head.startswith(b"PK") and head[:1] != b"\x80":
        raise ContractError(f"{path}: not a torch checkpoint (expected the zip archive torch.save writes, starts "
                            f"with {head!r})")
    try:
        with warnings.catch_warnings():
            # torch.load warns before it refuses a TorchScript archive; the refusal below says what to do.
            warnings.simplefilter("ignore")
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, UnpicklingError, EOFError, ... depending on the damage
        text = " ".join(str(exc).split())
        if text.startswith("Weights only load failed"):
            raise ContractError(f"{path}: holds pickled Python objects that torch.load(weights_only=True) refuses "
                                "to build; an rsl_rl checkpoint holds only tensors and plain values") from None
        if "constants.pkl" in text or "TorchScript" in text:
            raise ContractError(f"{path}: a TorchScript file, not an rsl_rl checkpoint; import it with the "
                                "legged_gym format") from None
        raise ContractError(f"{path}: not a torch checkpoint ({type(exc).__name__}: {text[:160]})") from None


def _is_tensor(value: Any) -> bool:
    return hasattr(value, "shape") and hasattr(value, "dtype")


def _listing(names: Sequence[str], limit: int = 6) -> str:
    names = list(names)
    return ", ".join(names[:limit]) + (f", ... ({len(names)} in all)" if len(names) > limit else "")


def _shape(t: Any) -> tuple[int, ...]:
    return tuple(int(d) for d in t.shape)


def _parse_rnn(path: Path, layout: _Layout, sd: Mapping[str, Any]) -> tuple[str | None, int, int, dict[str, Any]]:
    """(rnn_type, layers, hidden, tensors by torch name) of the actor's RNN, or (None, 0, 0, {})."""
    keys = {k[len(layout.rnn):]: k for k in sd if k.startswith(layout.rnn)}
    if not keys:
        return None, 0, 0, {}
    expected = "weight_ih_l{k}, weight_hh_l{k}, bias_ih_l{k}, bias_hh_l{k} (one-directional, no projection)"
    odd = [full for name, full in keys.items() if not _RNN_KEY.fullmatch(name)]
    if odd:
        raise ContractError(f"{path}: unknown rnn key layout: {_listing(odd)}; expected {layout.rnn}{expected}")
    layers = sorted({int(_RNN_KEY.fullmatch(name).group(2)) for name in keys})  # type: ignore[union-attr]
    need = [f"{layout.rnn}{p}_l{k}" for k in range(len(layers)) for p in ("weight_ih", "weight_hh", "bias_ih",
                                                                          "bias_hh")]
    missing = [k for k in need if k not in sd]
    if layers != list(range(len(layers))) or missing:
        raise ContractError(f"{path}: unknown rnn key layout: missing {_listing(missing) or 'layers'} (layers found "
                            f"{layers}); expected {layout.rnn}{expected} for k = 0..layers-1")
    hh = sd[f"{layout.rnn}weight_hh_l0"]
    if len(hh.shape) != 2 or hh.shape[1] == 0 or hh.shape[0] % hh.shape[1]:
        raise ContractError(f"{path}: unknown rnn key layout: {layout.rnn}weight_hh_l0 has shape {_shape(hh)}, "
                            "expected (gates x hidden, hidden)")
    hidden = int(hh.shape[1])
    gates = int(hh.shape[0]) // hidden
    if gates not in _GATES:
        raise ContractError(f"{path}: unknown rnn key layout: {layout.rnn}weight_hh_l0 has {gates} x {hidden} rows; "
                            "an LSTM has 4 x hidden, a GRU 3 x hidden")
    rows = gates * hidden
    n_in = int(sd[f"{layout.rnn}weight_ih_l0"].shape[-1])
    for k in range(len(layers)):
        want = {"weight_ih": (rows, n_in if k == 0 else hidden), "weight_hh": (rows, hidden), "bias_ih": (rows,),
                "bias_hh": (rows,)}
        for p, shape in want.items():
            key = f"{layout.rnn}{p}_l{k}"
            if _shape(sd[key]) != shape:
                raise ContractError(f"{path}: {key} has shape {_shape(sd[key])}, expected {shape} for a "
                                    f"{_GATES[gates].upper()} of {hidden} units")
    tensors = {name: sd[full] for name, full in keys.items()}
    return _GATES[gates], len(layers), hidden, tensors


def _parse_mlp(path: Path, layout: _Layout, sd: Mapping[str, Any]) -> dict[str, Any]:
    """The actor MLP's tensors by Sequential key, checked to chain (Linear layers at even indices)."""
    keys = {k[len(layout.mlp):]: k for k in sd if k.startswith(layout.mlp)}
    odd = [full for name, full in keys.items() if not _MLP_KEY.fullmatch(name)]
    if odd:
        raise ContractError(f"{path}: unknown actor layout: {_listing(odd)}; expected {layout.mlp}{{2k}}.weight "
                            "and .bias (Linear layers with an activation between them)")
    if not keys:
        raise ContractError(f"{path}: {layout.wrapper} has no actor MLP ({layout.mlp}0.weight); found keys "
                            f"{_listing(sorted(sd))}")
    indices = sorted({int(name.split(".")[0]) for name in keys})
    if indices != list(range(0, 2 * len(indices), 2)):
        raise ContractError(f"{path}: unknown actor layout: Linear layers at {layout.mlp}{indices}; rsl_rl's MLP has "
                            "them at 0, 2, 4, ... with an activation between each")
    n_in = None
    for i in indices:
        w, b = sd.get(f"{layout.mlp}{i}.weight"), sd.get(f"{layout.mlp}{i}.bias")
        if w is None or b is None or len(w.shape) != 2 or _shape(b) != (int(w.shape[0]),):
            got = f"weight {None if w is None else _shape(w)}, bias {None if b is None else _shape(b)}"
            raise ContractError(f"{path}: {layout.mlp}{i}: expected a Linear layer (weight [out, in], bias [out]), "
                                f"got {got}")
        if n_in is not None and int(w.shape[1]) != n_in:
            raise ContractError(f"{path}: {layout.mlp}{i}.weight takes {int(w.shape[1])} inputs but the layer before "
                                f"gives {n_in}")
        n_in = int(w.shape[0])
    return {name: sd[full] for name, full in keys.items()}


def _normalizer(obj: Mapping[str, Any], layout: _Layout, sd: Mapping[str, Any]) -> tuple[dict[str, Any] | None, str]:
    """The observation normalizer's state: inside the model (3.x, 4.x+) or beside it (2.x), and where it was."""
    inner = {k[len(layout.normalizer):]: v for k, v in sd.items() if k.startswith(layout.normalizer)}
    if inner:
        return inner, f"{layout.wrapper}.{layout.normalizer}*"
    beside = obj.get("obs_norm_state_dict") if layout.wrapper == "model_state_dict" else None
    if isinstance(beside, Mapping):
        return dict(beside), "obs_norm_state_dict"
    return None, ""


def parse_checkpoint(path: Path, obj: Any) -> RslActor:
    """Recognise and validate the actor of a loaded rsl_rl checkpoint.

    Raises:
        ContractError: One line naming the file: no model_state_dict (or actor_state_dict), an unknown RNN or MLP key
            layout, mismatched shapes, a non-finite tensor, or an action size other than 12.
    """
    if not isinstance(obj, Mapping):
        raise ContractError(f"{path}: expected the dict OnPolicyRunner.save writes, got {type(obj).__name__}")
    layout = next((lay for lay in _LAYOUTS if lay.wrapper in obj), None)
    if layout is None:
        found = sorted(map(str, obj))[:8]
        what = "a bare state_dict" if obj and all(_is_tensor(v) for v in obj.values()) else f"top-level keys {found}"
        raise ContractError(f"{path}: no model_state_dict: {what}; expected an rsl_rl checkpoint as "
                            "OnPolicyRunner.save writes it (model_state_dict, optimizer_state_dict, iter, infos), or "
                            "rsl_rl 4+'s actor_state_dict")
    sd = obj[layout.wrapper]
    if not isinstance(sd, Mapping) or not all(_is_tensor(v) for v in sd.values()):
        raise ContractError(f"{path}: {layout.wrapper} is not a state_dict (a dict of tensors)")
    sd = {k: v for k, v in sd.items() if layout.ignored is None or not layout.ignored.fullmatch(k)}
    rnn_type, layers, hidden, rnn = _parse_rnn(path, layout, sd)
    mlp = _parse_mlp(path, layout, sd)
    norm, norm_key = _normalizer(obj, layout, sd)
    std_keys = [k for k in layout.std_keys if k in sd]
    claimed = {*(layout.rnn + k for k in rnn), *(layout.mlp + k for k in mlp), *std_keys}
    claimed |= {k for k in sd if k.startswith(layout.normalizer)}
    unknown = sorted(k for k in sd if k not in claimed)
    if unknown:
        raise ContractError(f"{path}: unknown keys in {layout.wrapper}: {_listing(unknown)} (known: {layout.mlp}*, "
                            f"{layout.rnn}*, {layout.normalizer}*, {', '.join(layout.std_keys)})")
    first = mlp["0.weight"]
    if rnn_type is not None:
        obs_dim, obs_key = int(rnn["weight_ih_l0"].shape[1]), f"{layout.rnn}weight_ih_l0"
        if int(first.shape[1]) != hidden:
            raise ContractError(f"{path}: {layout.mlp}0.weight takes {int(first.shape[1])} inputs but the "
                                f"{rnn_type.upper()} outputs {hidden}")
    else:
        obs_dim, obs_key = int(first.shape[1]), f"{layout.mlp}0.weight"
    normalizer = None
    if norm is not None:
        missing = [k for k in ("_mean", "_std") if k not in norm]
        extra = [k for k in norm if k not in _NORM_KEYS]
        if missing or extra:
            raise ContractError(f"{path}: {norm_key}: expected EmpiricalNormalization's {list(_NORM_KEYS)}, "
                                f"missing {missing}, unexpected {extra}")
        mean, std = norm["_mean"], norm["_std"]
        if int(mean.numel()) != obs_dim or int(std.numel()) != obs_dim:
            raise ContractError(f"{path}: {norm_key}: the normalizer has {int(mean.numel())} observations but "
                                f"{obs_key} takes {obs_dim}")
        normalizer = (mean.float().reshape(1, -1), std.float().reshape(1, -1))
    last = max(int(k.split(".")[0]) for k in mlp)
    out_rows = int(mlp[f"{last}.weight"].shape[0])
    act_dim = out_rows
    if std_keys:
        std_dim = int(sd[std_keys[0]].numel())
        if std_dim != out_rows:
            raise ContractError(f"{path}: {std_keys[0]} has {std_dim} values but {layout.mlp}{last}.weight outputs "
                                f"{out_rows}")
    elif out_rows == 2 * ACT_DIM:
        if not layout.state_dependent_std:
            raise ContractError(f"{path}: {layout.mlp}{last}.weight outputs {out_rows} = 2 x {ACT_DIM} values and "
                                "there is no std parameter: a state-dependent Gaussian (mean first) or a Beta "
                                "distribution, which the weights do not tell apart; neither is supported")
        act_dim = ACT_DIM
    if act_dim != ACT_DIM:
        raise ContractError(f"{path}: the actor outputs {act_dim} actions ({layout.mlp}{last}.weight); a Go2 "
                            f"policy has {ACT_DIM}")
    tensors = [*rnn.values(), *mlp.values(), *(normalizer or ())]
    if any(not bool(t.float().isfinite().all()) for t in tensors):
        raise ContractError(f"{path}: non-finite values (NaN or inf) in the actor's weights or normalizer")
    hidden_widths = tuple(int(mlp[f"{i}.weight"].shape[0]) for i in sorted({int(k.split('.')[0]) for k in mlp})[:-1])
    return RslActor(wrapper=layout.wrapper, obs_dim=obs_dim, act_dim=act_dim, hidden=hidden_widths,
                    rnn_type=rnn_type, rnn_layers=layers, rnn_hidden=hidden, out_rows=out_rows,
                    normalizer=normalizer, normalizer_key=norm_key,
                    rnn={k: v.float() for k, v in rnn.items()}, mlp={k: v.float() for k, v in mlp.items()},
                    obs_key=obs_key)


def build_step_module(actor: RslActor, activation: str) -> nn.Module:
    """The step module (normalize -> memory -> actor) with the checkpoint's weights, in eval mode."""
    mlp = build_mlp(actor.mlp, lambda _k: activation_module(activation))
    memory = build_rnn(actor.rnn_type, actor.rnn, actor.rnn_layers, actor.rnn_hidden) if actor.recurrent else None
    return step_module(mlp, actor.act_dim, memory=memory, normalizer=actor.normalizer)


def _export_mlp(path: Path, activation: str, actor: RslActor) -> nn.Module | None:
    """export's own MlpActor for a plain rsl_rl ActorCritic it reads (None where its layout does not fit)."""
    fits = (actor.wrapper == "model_state_dict" and not actor.recurrent and actor.out_rows == actor.act_dim
            and activation in ("elu", "relu", "tanh"))
    if not fits:
        return None
    try:
        ckpt = load_checkpoint(path)
    except CheckpointError as exc:
        raise ContractError(str(exc)) from None
    if ckpt.spec.layout != "mlp" or ckpt.spec.obs_dim != actor.obs_dim or ckpt.spec.hidden != actor.hidden:
        return None
    return ckpt.build_actor(activation)


def _network(actor: RslActor) -> dict[str, Any]:
    net: dict[str, Any] = {"architecture": "rsl_rl_rnn" if actor.recurrent else "mlp", "obs_dim": actor.obs_dim,
                           "act_dim": actor.act_dim, "hidden": list(actor.hidden)}
    if actor.recurrent:
        net.update(recurrent_n=actor.rnn_layers, rnn_hidden=actor.rnn_hidden, rnn_type=actor.rnn_type)
    return net


def load(path: Path, *, contract: dict[str, Any]) -> SourcePolicy:
    """Import an rsl_rl checkpoint.

    Args:
        path: ``model_N.pt`` as rsl_rl's OnPolicyRunner saves it.
        contract: The contract without its ``network`` section (from the run's env.yaml or a policy spec);
            ``policy.activation`` is the actor's activation (rsl_rl name; default ``elu``).

    Returns:
        The contract with its network section, the ONNX graph (normalizer inside) and the reference.

    Raises:
        ContractError: The file is no rsl_rl checkpoint, its actor layout is unknown, or it disagrees with the
            contract (observation size, 12 actions).
        MissingDependencyError: torch is not installed.
    """
    path = Path(path)
    actor = parse_checkpoint(path, _read(path))
    activation = str((contract.get("policy") or {}).get("activation") or "elu")
    if activation not in ACTIVATIONS:
        raise ContractError(f"{path}: policy.activation: expected one of rsl_rl's {sorted(ACTIVATIONS)}, got "
                            f"{activation!r}")
    if "network" in contract:
        raise ContractError(f"{path}: the contract given already has a network section; the checkpoint sets it")
    base = PolicyContract.from_dict(dict(contract), str(path))
    if base.obs_dim != actor.obs_dim:
        where = actor.normalizer_key or actor.obs_key
        raise ContractError(f"{path}: {where} takes {actor.obs_dim} observations, the contract's observation layout "
                            f"has {base.obs_dim}")
    full = PolicyContract.from_dict({**contract, "network": _network(actor)}, str(path))
    notes = [f"rsl_rl {actor.wrapper}: {describe(actor, activation)}"]
    if actor.normalizer is not None:
        notes.append(f"observation normalizer from {actor.normalizer_key} is inside the graph: (obs - mean) / "
                     f"(std + {NORMALIZER_EPS:g}), eps being rsl_rl's default (the checkpoint does not store it)")
    if actor.out_rows != actor.act_dim:
        notes.append(f"state-dependent std: the action is the first {actor.act_dim} of the last layer's "
                     f"{actor.out_rows} outputs")
    mlp_actor = _export_mlp(path, activation, actor)
    if mlp_actor is not None:
        graph = trace_graph(mlp_actor, actor.obs_dim)
        reference: Any = MlpReference(mlp_actor, actor.obs_dim)
    else:
        module = build_step_module(actor, activation)
        graph = trace_graph(module, actor.obs_dim, rnn_type=actor.rnn_type, layers=actor.rnn_layers,
                            hidden=actor.rnn_hidden)
        reference = ActorReference(module, actor.obs_dim)
    return SourcePolicy(format=FORMAT, contract=full, graph=graph, reference=reference, source=path, notes=notes)


def describe(actor: RslActor, activation: str) -> str:
    """The actor on one line, e.g. ``obs 48 -> normalizer -> LSTM 64 x1 -> MLP [32, 32] (elu) -> act 12``."""
    parts = [f"obs {actor.obs_dim}"]
    if actor.normalizer is not None:
        parts.append("normalizer")
    if actor.recurrent:
        parts.append(f"{str(actor.rnn_type).upper()} {actor.rnn_hidden} x{actor.rnn_layers}")
    parts.append(f"MLP {list(actor.hidden)} ({activation})")
    parts.append(f"act {actor.act_dim}")
    return " -> ".join(parts)
