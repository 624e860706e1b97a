"""Read a training checkpoint, recognise its actor layout and size the network from its tensor shapes.

Layouts are a registry (:data:`LAYOUTS`), each knowing the key that identifies it, how to infer the network's
dimensions from the shapes, the full set of keys and shapes it then expects, and how its keys map onto the
module in :mod:`masq_deploy.export.actor`. Every failure is one :class:`CheckpointError` line naming the file.

torch is imported only inside functions that read a file or build a module, so this module (and
``import masq_deploy.export``) stays importable without torch.
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from masq_deploy.contract import NetworkSection
from masq_deploy.errors import CheckpointError, require_package

if TYPE_CHECKING:
    from torch import nn

#: Keys under which training code wraps the actor's state_dict, tried in this order.
WRAPPER_KEYS = ("model_state_dict", "actor", "actor_state_dict", "state_dict", "model")

#: File names looked for when a directory is given (MAPPO saves actor.pt, HARL one actor_agent{i}.pt per agent;
#: MASQ shares one actor between the legs, so agent 0's file is the policy).
CHECKPOINT_NAMES = ("actor.pt", "actor_agent0.pt")

Shape = tuple[int | None, ...]


@dataclasses.dataclass(frozen=True, kw_only=True)
class ActorSpec:
    """What a checkpoint says about its actor network."""

    #: Layout name, a key of :data:`LAYOUTS` and a ``NetworkSection.architecture`` value.
    layout: str
    obs_dim: int
    act_dim: int
    #: Widths of the hidden layers, input side first.
    hidden: tuple[int, ...]
    #: GRU layers; 0 for a feed-forward actor.
    recurrent_n: int = 0
    #: GRU state size; 0 for a feed-forward actor.
    rnn_hidden: int = 0
    #: Whether a LayerNorm is applied to the raw observation (MAPPO/HARL ``use_feature_normalization``).
    feature_norm: bool = False
    #: Whether rsl_rl observation-normalizer statistics are baked in front of the MLP.
    obs_normalizer: bool = False
    #: The key obs_dim was read from, for error messages.
    obs_dim_key: str = ""
    #: The key act_dim was read from, for error messages.
    act_dim_key: str = ""

    @property
    def recurrent(self) -> bool:
        """True when the actor carries a GRU state between steps."""
        return self.recurrent_n > 0

    def network_section(self) -> NetworkSection:
        """The contract's ``network`` section for this actor."""
        return NetworkSection(architecture=self.layout, obs_dim=self.obs_dim, act_dim=self.act_dim,
                              hidden=list(self.hidden), recurrent_n=self.recurrent_n, rnn_hidden=self.rnn_hidden)

    def describe(self) -> str:
        """The network on one line.

        For example ``MAPPO R_Actor (GRU): obs 35 -> LayerNorm -> MLP [64, 64] -> GRU 64 x1 + LayerNorm -> act 3``.
        """
        parts = [f"{LAYOUTS[self.layout].title}: obs {self.obs_dim}"]
        if self.obs_normalizer:
            parts.append("normalizer")
        if self.feature_norm:
            parts.append("LayerNorm")
        parts.append(f"MLP {list(self.hidden)}")
        if self.recurrent:
            parts.append(f"GRU {self.rnn_hidden} x{self.recurrent_n} + LayerNorm")
        parts.append(f"act {self.act_dim}")
        return " -> ".join(parts)


def _no_optional_keys(spec: ActorSpec) -> dict[str, Shape]:
    return {}


@dataclasses.dataclass(frozen=True, kw_only=True)
class Layout:
    """One known checkpoint layout."""

    #: Short name used in the contract.
    name: str
    #: Human-readable origin, shown in messages.
    title: str
    #: A key prefix that identifies the layout (the first MLP layer's parameters).
    signature: str
    #: state_dict -> ActorSpec (dims may be inferred from partial data; validation comes after).
    infer: Callable[[Mapping[str, Any]], ActorSpec]
    #: ActorSpec -> {checkpoint key: expected shape}; keys the actor needs.
    expected: Callable[[ActorSpec], dict[str, Shape]]
    #: Keys the checkpoint may hold that the deployed actor ignores (the critic's).
    ignored: Callable[[str], bool]
    #: ActorSpec -> {checkpoint key: expected shape}; keys that may be present and are then shape-checked.
    optional: Callable[[ActorSpec], dict[str, Shape]] = _no_optional_keys
    #: checkpoint key -> module key.
    to_module: Callable[[str], str]


#: Registered layouts, filled by :func:`_register`.
LAYOUTS: dict[str, Layout] = {}


def _register(layout: Layout) -> Layout:
    LAYOUTS[layout.name] = layout
    return layout


def _dim(sd: Mapping[str, Any], key: str, axis: int) -> int | None:
    t = sd.get(key)
    shape = tuple(getattr(t, "shape", ()))
    return int(shape[axis]) if -len(shape) <= axis < len(shape) else None


def _first_dim(sd: Mapping[str, Any], *candidates: tuple[str, int]) -> tuple[int, str]:
    """The first dimension found among (key, axis) candidates, and its key; (0, first key) if none."""
    for key, axis in candidates:
        d = _dim(sd, key, axis)
        if d is not None:
            return d, key
    return 0, candidates[0][0]


def _indices(keys: Any, pattern: str) -> list[int]:
    rx = re.compile(pattern)
    return sorted({int(m.group(1)) for k in keys if (m := rx.fullmatch(k))})


def _ln(n: int | None) -> dict[str, Shape]:
    return {"weight": (n,), "bias": (n,)}


def _linear(n_out: int | None, n_in: int | None) -> dict[str, Shape]:
    return {"weight": (n_out, n_in), "bias": (n_out,)}


def _put(out: dict[str, Shape], prefix: str, params: dict[str, Shape]) -> None:
    out.update({f"{prefix}.{name}": shape for name, shape in params.items()})


def _gru_expected(spec: ActorSpec, n_in: int | None) -> dict[str, Shape]:
    out: dict[str, Shape] = {}
    h = spec.rnn_hidden
    for k in range(spec.recurrent_n):
        k_in = n_in if k == 0 else h
        out[f"rnn.rnn.weight_ih_l{k}"] = (3 * h, k_in)
        out[f"rnn.rnn.weight_hh_l{k}"] = (3 * h, h)
        out[f"rnn.rnn.bias_ih_l{k}"] = (3 * h,)
        out[f"rnn.rnn.bias_hh_l{k}"] = (3 * h,)
    _put(out, "rnn.norm", _ln(h))
    return out


def _gru_dims(sd: Mapping[str, Any]) -> tuple[int, int]:
    recurrent_n = len(_indices(sd, r"rnn\.rnn\.weight_ih_l(\d+)"))
    rnn_hidden, _ = _first_dim(sd, ("rnn.rnn.weight_hh_l0", 1), ("rnn.norm.weight", 0))
    return recurrent_n, rnn_hidden


# ---- MAPPO (on-policy R_Actor) ---------------------------------------------------------------------------------

def _mappo_infer(sd: Mapping[str, Any]) -> ActorSpec:
    feature_norm = "base.feature_norm.weight" in sd
    obs_dim, obs_key = _first_dim(sd, ("base.feature_norm.weight", 0), ("base.mlp.fc1.0.weight", 1))
    width, _ = _first_dim(sd, ("base.mlp.fc1.0.weight", 0), ("base.mlp.fc1.0.bias", 0), ("base.mlp.fc1.2.weight", 0))
    layer_n = len(_indices(sd, r"base\.mlp\.fc2\.(\d+)\.0\.weight"))
    recurrent_n, rnn_hidden = _gru_dims(sd)
    act_dim, act_key = _first_dim(sd, ("act.action_out.fc_mean.weight", 0), ("act.action_out.fc_mean.bias", 0))
    return ActorSpec(layout="mappo_rnn", obs_dim=obs_dim, act_dim=act_dim, hidden=(width,) * (layer_n + 1),
                     recurrent_n=recurrent_n, rnn_hidden=rnn_hidden, feature_norm=feature_norm,
                     obs_dim_key=obs_key, act_dim_key=act_key)


def _mappo_expected(spec: ActorSpec) -> dict[str, Shape]:
    out: dict[str, Shape] = {}
    if spec.feature_norm:
        _put(out, "base.feature_norm", _ln(spec.obs_dim))
    widths = [spec.obs_dim, *spec.hidden]
    _put(out, "base.mlp.fc1.0", _linear(widths[1], widths[0]))
    _put(out, "base.mlp.fc1.2", _ln(widths[1]))
    for j in range(len(spec.hidden) - 1):
        _put(out, f"base.mlp.fc2.{j}.0", _linear(widths[j + 2], widths[j + 1]))
        _put(out, f"base.mlp.fc2.{j}.2", _ln(widths[j + 2]))
    out.update(_gru_expected(spec, spec.hidden[-1]))
    _put(out, "act.action_out.fc_mean", _linear(spec.act_dim, spec.rnn_hidden))
    out["act.action_out.logstd._bias"] = (spec.act_dim, 1)
    return out


_register(Layout(name="mappo_rnn", title="MAPPO R_Actor (GRU)", signature="base.mlp.fc1.",
                 infer=_mappo_infer, expected=_mappo_expected, ignored=lambda key: False, to_module=lambda key: key))


# ---- HARL (StochasticPolicy, recurrent) --------------------------------------------------------------------------

_HARL_FC = re.compile(r"base\.mlp\.fc\.(\d+)\.(weight|bias)")


def _harl_infer(sd: Mapping[str, Any]) -> ActorSpec:
    feature_norm = "base.feature_norm.weight" in sd
    obs_dim, obs_key = _first_dim(sd, ("base.feature_norm.weight", 0), ("base.mlp.fc.0.weight", 1))
    linears = [i for i in _indices(sd, r"base\.mlp\.fc\.(\d+)\.weight") if i % 3 == 0]
    hidden = tuple(_dim(sd, f"base.mlp.fc.{i}.weight", 0) or 0 for i in linears)
    recurrent_n, rnn_hidden = _gru_dims(sd)
    act_dim, act_key = _first_dim(sd, ("act.action_out.fc_mean.weight", 0), ("act.action_out.log_std", 0))
    return ActorSpec(layout="harl_rnn", obs_dim=obs_dim, act_dim=act_dim, hidden=hidden or (0,),
                     recurrent_n=recurrent_n, rnn_hidden=rnn_hidden, feature_norm=feature_norm,
                     obs_dim_key=obs_key, act_dim_key=act_key)


def _harl_expected(spec: ActorSpec) -> dict[str, Shape]:
    out: dict[str, Shape] = {}
    if spec.feature_norm:
        _put(out, "base.feature_norm", _ln(spec.obs_dim))
    widths = [spec.obs_dim, *spec.hidden]
    for k in range(len(spec.hidden)):
        _put(out, f"base.mlp.fc.{3 * k}", _linear(widths[k + 1], widths[k]))
        _put(out, f"base.mlp.fc.{3 * k + 2}", _ln(widths[k + 1]))
    out.update(_gru_expected(spec, spec.hidden[-1]))
    _put(out, "act.action_out.fc_mean", _linear(spec.act_dim, spec.rnn_hidden))
    out["act.action_out.log_std"] = (spec.act_dim,)
    return out


def _harl_to_module(key: str) -> str:
    m = _HARL_FC.fullmatch(key)
    if m:
        index, param = int(m.group(1)), m.group(2)
        block, part = divmod(index, 3)
        prefix = "base.mlp.fc1" if block == 0 else f"base.mlp.fc2.{block - 1}"
        return f"{prefix}.{part}.{param}"
    if key == "act.action_out.log_std":
        return "act.action_out.logstd._bias"
    return key


_register(Layout(name="harl_rnn", title="HARL StochasticPolicy (GRU)", signature="base.mlp.fc.",
                 infer=_harl_infer, expected=_harl_expected, ignored=lambda key: False, to_module=_harl_to_module))


# ---- rsl_rl / legged_gym ActorCritic (whole-body MLP) -----------------------------------------------------------

_RSL_IGNORED = re.compile(r"critic\..*|critic_obs_normalizer\..*")


def _mlp_infer(sd: Mapping[str, Any]) -> ActorSpec:
    linears = _indices(sd, r"actor\.(\d+)\.weight")
    obs_dim, obs_key = _first_dim(sd, ("actor.0.weight", 1), ("actor_obs_normalizer._mean", -1))
    hidden = tuple(_dim(sd, f"actor.{i}.weight", 0) or 0 for i in linears[:-1])
    last = f"actor.{linears[-1]}.weight" if linears else "actor.0.weight"
    act_dim, act_key = _first_dim(sd, (last, 0), ("std", 0), ("log_std", 0))
    return ActorSpec(layout="mlp", obs_dim=obs_dim, act_dim=act_dim, hidden=hidden,
                     obs_normalizer="actor_obs_normalizer._mean" in sd, obs_dim_key=obs_key, act_dim_key=act_key)


def _mlp_expected(spec: ActorSpec) -> dict[str, Shape]:
    out: dict[str, Shape] = {}
    widths = [spec.obs_dim, *spec.hidden, spec.act_dim]
    for k in range(len(widths) - 1):
        # Linear layers sit at even indices: an activation (no parameters) follows each but the last.
        _put(out, f"actor.{2 * k}", _linear(widths[k + 1], widths[k]))
    if spec.obs_normalizer:
        out["actor_obs_normalizer._mean"] = (1, spec.obs_dim)
        out["actor_obs_normalizer._std"] = (1, spec.obs_dim)
    return out


def _mlp_optional(spec: ActorSpec) -> dict[str, Shape]:
    # rsl_rl stores either std or log_std (noise_std_type); the normalizer's running variance and count are
    # training state the frozen normalizer does not use.
    out: dict[str, Shape] = {"std": (spec.act_dim,), "log_std": (spec.act_dim,)}
    if spec.obs_normalizer:
        out["actor_obs_normalizer._var"] = (1, spec.obs_dim)
        out["actor_obs_normalizer.count"] = ()
    return out


_register(Layout(name="mlp", title="rsl_rl ActorCritic (MLP)", signature="actor.", infer=_mlp_infer,
                 expected=_mlp_expected, ignored=lambda key: _RSL_IGNORED.fullmatch(key) is not None,
                 optional=_mlp_optional, to_module=lambda key: key))


# ---- reading files -------------------------------------------------------------------------------------------------

@dataclasses.dataclass(kw_only=True)
class Checkpoint:
    """A checkpoint that was read and validated against its layout."""

    #: The file that was read.
    path: Path
    #: SHA-256 of the file's bytes (hex).
    sha256: str
    #: The recognised network.
    spec: ActorSpec
    #: The actor's tensors under the checkpoint's own key names (critic dropped); floating tensors as float32.
    state_dict: dict[str, Any]
    #: Where the state_dict was found inside the file, e.g. ``"model_state_dict"`` ("" for a raw state_dict).
    wrapper: str = ""

    @property
    def layout(self) -> Layout:
        """The layout entry of :data:`LAYOUTS`."""
        return LAYOUTS[self.spec.layout]

    def build_actor(self, activation: str) -> nn.Module:
        """The torch actor with this checkpoint's weights, in eval mode.

        Args:
            activation: The spec's activation (``relu``, ``tanh``, ``elu``); weights do not record it.

        Returns:
            A :class:`~masq_deploy.export.actor.RecurrentActor` or :class:`~masq_deploy.export.actor.MlpActor`.
        """
        require_package("torch", "export")
        from masq_deploy.export.actor import MlpActor, RecurrentActor  # imports torch


        s = self.spec
        if s.recurrent:
            actor: nn.Module = RecurrentActor(obs_dim=s.obs_dim, act_dim=s.act_dim, hidden=s.hidden,
                                              recurrent_n=s.recurrent_n, rnn_hidden=s.rnn_hidden,
                                              activation=activation, feature_norm=s.feature_norm)
        else:
            actor = MlpActor(obs_dim=s.obs_dim, act_dim=s.act_dim, hidden=s.hidden, activation=activation,
                             normalizer=s.obs_normalizer)
        own = set(actor.state_dict())
        module_sd = {}
        for key, value in self.state_dict.items():
            if key == "act.action_out.log_std":
                value = value.reshape(-1, 1)  # HARL keeps the log-std flat; MAPPO's AddBias stores a column
            elif key == "log_std" and s.layout == "mlp":
                key, value = "std", value.exp()
            module_key = self.layout.to_module(key)
            # Optional training-only extras the frozen module has no slot for; their shapes were checked.
            if module_key in own:
                module_sd[module_key] = value
        if s.layout == "mlp":
            module_sd.setdefault("std", actor.std.detach().clone())
        actor.load_state_dict(module_sd, strict=True)
        return actor.eval()


def _resolve(path: Path) -> Path:
    if path.is_dir():
        for name in CHECKPOINT_NAMES:
            if (path / name).is_file():
                return path / name
        found = sorted(p.name for p in path.glob("*.pt"))[:5]
        raise CheckpointError(f"{path}: a directory without {' or '.join(CHECKPOINT_NAMES)} (found .pt files: "
                              f"{found or 'none'})")
    if not path.exists():
        raise CheckpointError(f"{path}: file not found")
    return path


def _read(path: Path) -> Any:
    torch = require_package("torch", "export")
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read ({exc.strerror})") from None
    # torch.save writes a zip archive (PK) or, with the legacy format, a pickle (protocol byte 0x80); anything
    # else would reach the unpickler and fail with an unhelpful KeyError.
    if not head:
        raise CheckpointError(f"{path}: not a torch checkpoint (empty file)")
    if not (head.startswith(b"PK\x03\x04") or head[0] == 0x80):
        raise CheckpointError(f"{path}: not a torch checkpoint (starts with {head!r}; expected a zip archive or "
                              "a pickle written by torch.save)")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, UnpicklingError, EOFError, ... depending on the damage
        text = " ".join(str(exc).split())
        if text.startswith("Weights only load failed"):
            raise CheckpointError(f"{path}: holds pickled Python objects that torch.load(weights_only=True) "
                                  "refuses to build; save the actor's state_dict() instead") from None
        first = text.split(". ")[0] if text else "no further detail"
        what = "truncated or corrupted zip archive" if head.startswith(b"PK") else "unreadable pickle"
        raise CheckpointError(f"{path}: not a torch checkpoint ({what}; {type(exc).__name__}: {first[:160]})") from None


def _is_tensor(value: Any) -> bool:
    return hasattr(value, "shape") and hasattr(value, "dtype")


def _unwrap(path: Path, obj: Any) -> tuple[dict[str, Any], str]:
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{path}: expected a state_dict (a dict of tensors), got {type(obj).__name__}")
    if obj and all(_is_tensor(v) for v in obj.values()):
        sd, wrapper = dict(obj), ""
    else:
        for key in WRAPPER_KEYS:
            inner = obj.get(key)
            if isinstance(inner, Mapping) and inner and all(_is_tensor(v) for v in inner.values()):
                sd, wrapper = dict(inner), key
                break
        else:
            keys = sorted(map(str, obj))[:8]
            raise CheckpointError(f"{path}: no state_dict found: top-level keys {keys}; expected tensors, or one "
                                  f"of {list(WRAPPER_KEYS)} holding them")
    # rsl_rl 2.x saves the observation normalizer beside the model rather than inside it.
    norm = obj.get("obs_norm_state_dict") if wrapper else None
    if isinstance(norm, Mapping) and "actor_obs_normalizer._mean" not in sd:
        sd.update({f"actor_obs_normalizer.{k}": v for k, v in norm.items() if _is_tensor(v)})
    return sd, wrapper


def _detect(path: Path, sd: Mapping[str, Any]) -> Layout:
    for layout in LAYOUTS.values():
        if any(key.startswith(layout.signature) for key in sd):
            return layout
    found = ", ".join(list(sd)[:5])
    known = "; ".join(f"{lay.name} ({lay.title}, keys {lay.signature}*)" for lay in LAYOUTS.values())
    raise CheckpointError(f"{path}: unknown actor layout: found keys {found}{', ...' if len(sd) > 5 else ''} "
                          f"({len(sd)} in all); known layouts: {known}")


def _fmt(shape: Shape) -> str:
    return "(" + ", ".join("?" if d is None else str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"


def _shape_ok(found: tuple[int, ...], expected: Shape) -> bool:
    return len(found) == len(expected) and all(e is None or f == e for f, e in zip(found, expected, strict=True))


def _listing(names: list[str], limit: int = 6) -> str:
    return ", ".join(names[:limit]) + (f", ... ({len(names)} in all)" if len(names) > limit else "")


def _validate(path: Path, layout: Layout, spec: ActorSpec, sd: Mapping[str, Any]) -> None:
    problems = []
    if spec.layout != "mlp" and spec.recurrent_n == 0:
        problems.append("no GRU (rnn.rnn.weight_ih_l0): only recurrent actors are supported for this layout")
    expected = layout.expected(spec)
    optional = layout.optional(spec)
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected and k not in optional and not layout.ignored(k)]
    shapes = {**optional, **expected}
    wrong = [f"{k} {_fmt(tuple(sd[k].shape))} expected {_fmt(shapes[k])}"
             for k in shapes if k in sd and not _shape_ok(tuple(sd[k].shape), shapes[k])]
    if missing:
        problems.append(f"missing keys: {_listing(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {_listing(unexpected)}")
    if wrong:
        problems.append(f"shapes found vs expected: {_listing(wrong, 4)}")
    if problems:
        raise CheckpointError(f"{path}: does not match the {layout.name} layout ({spec.describe()}): "
                              + "; ".join(problems))


def sha256_file(path: Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read an actor checkpoint and validate it against the layout its keys identify.

    Args:
        path: ``actor.pt`` (MAPPO), ``actor_agent0.pt`` (HARL), an rsl_rl ``model_*.pt``, or a directory
            holding actor.pt / actor_agent0.pt. The file may be a raw state_dict or a dict wrapping one under
            one of :data:`WRAPPER_KEYS`.

    Returns:
        The validated checkpoint; its tensors are float32 on the CPU.

    Raises:
        CheckpointError: Not a torch checkpoint, no state_dict inside, unknown layout, or keys/shapes that do
            not match the layout (missing, unexpected and mis-shaped keys are all listed), or NaN/inf weights.
        MissingDependencyError: torch is not installed.
    """
    path = _resolve(Path(path))
    sd, wrapper = _unwrap(path, _read(path))
    layout = _detect(path, sd)
    spec = layout.infer(sd)
    _validate(path, layout, spec, sd)
    floats = {k: v.float() if v.is_floating_point() else v for k, v in sd.items() if not layout.ignored(k)}
    bad = [k for k, v in floats.items() if v.is_floating_point() and not bool(v.isfinite().all())]
    if bad:
        raise CheckpointError(f"{path}: non-finite values (NaN or inf) in {_listing(bad)}")
    return Checkpoint(path=path, sha256=sha256_file(path), spec=spec, state_dict=floats, wrapper=wrapper)
