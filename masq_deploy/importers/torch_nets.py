"""The torch side every checkpoint importer shares: rsl_rl's networks rebuilt from tensors, the explicit-state step
module an ONNX graph is traced from, and the references that step a rebuilt actor as its stack does.

torch is imported on first use (:func:`_torch_classes`), so this module imports without it.
"""

from __future__ import annotations

import functools
import io
import warnings
from collections.abc import Mapping
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np

from masq_deploy.errors import require_package

if TYPE_CHECKING:
    import torch
    from torch import nn

#: ONNX opset of the written graph.
OPSET = 17
#: rsl_rl's EmpiricalNormalization default eps (a constructor argument, not stored in the checkpoint).
NORMALIZER_EPS = 1e-2
#: rsl_rl's activation names (``resolve_nn_activation``) -> torch.nn class names.
ACTIVATIONS = {
    "elu": "ELU",
    "selu": "SELU",
    "relu": "ReLU",
    "crelu": "CELU",
    "lrelu": "LeakyReLU",
    "tanh": "Tanh",
    "sigmoid": "Sigmoid",
    "identity": "Identity",
}


# ---- torch modules ---------------------------------------------------------------------------------------------------
@functools.cache
def _torch_classes() -> SimpleNamespace:
    """The torch modules of this importer (defined on first use, so the module imports without torch)."""
    torch = require_package("torch", "export")
    from torch import nn

    class Normalizer(nn.Module):
        """rsl_rl's EmpiricalNormalization, frozen: ``(x - mean) / (std + eps)``."""

        def __init__(self, mean: torch.Tensor, std: torch.Tensor, eps: float) -> None:
            super().__init__()
            self.register_buffer("mean", mean.reshape(1, -1).clone())
            self.register_buffer("std", std.reshape(1, -1).clone())
            self.eps = eps

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return (x - self.mean) / (self.std + self.eps)

    class StepModule(nn.Module):
        """One policy step with the state explicit: normalize -> memory -> actor -> the action mean."""

        def __init__(self, actor: nn.Module, act_dim: int, memory: nn.Module | None = None,
                     normalizer: nn.Module | None = None) -> None:
            super().__init__()
            self.normalizer = normalizer
            self.memory = memory
            self.actor = actor
            self.act_dim = act_dim
            self.lstm = isinstance(memory, nn.LSTM)

        def head(self, x: torch.Tensor) -> torch.Tensor:
            """The actor MLP; its first act_dim outputs are the mean."""
            return self.actor(x)[..., : self.act_dim]

        def features(self, obs: torch.Tensor) -> torch.Tensor:
            """The normalized observation."""
            return obs if self.normalizer is None else self.normalizer(obs)

        def forward(self, obs: torch.Tensor, *state: torch.Tensor) -> Any:
            x = self.features(obs)
            if self.memory is None:
                return self.head(x)
            if self.lstm:
                y, (h, c) = self.memory(x.unsqueeze(0), (state[0], state[1]))
                return self.head(y.squeeze(0)), h, c
            y, h = self.memory(x.unsqueeze(0), state[0])
            return self.head(y.squeeze(0)), h

    return SimpleNamespace(torch=torch, nn=nn, Normalizer=Normalizer, StepModule=StepModule)


def activation_module(name: str) -> nn.Module:
    """A torch activation by rsl_rl name (``elu``, ``relu``, ``lrelu``, ...), as ``resolve_nn_activation`` builds it."""
    nn = _torch_classes().nn
    return getattr(nn, ACTIVATIONS[name])()


def build_mlp(tensors: Mapping[str, Any], activation: Any) -> nn.Sequential:
    """An nn.Sequential of Linear layers at even indices with an activation between them, loaded from ``tensors``.

    Args:
        tensors: ``{"0.weight": ..., "0.bias": ..., "2.weight": ...}``.
        activation: A callable returning a fresh activation module for the slot after Linear ``k``, given ``k``.

    Returns:
        The module, in eval mode.
    """
    nn = _torch_classes().nn
    linears = sorted({int(k.split(".")[0]) for k in tensors})
    layers: list[nn.Module] = []
    for n, index in enumerate(linears):
        weight = tensors[f"{index}.weight"]
        layer = nn.Linear(weight.shape[1], weight.shape[0])
        layer.load_state_dict({"weight": weight, "bias": tensors[f"{index}.bias"]})
        layers.append(layer)
        if n < len(linears) - 1:
            layers.append(activation(index))
    return nn.Sequential(*layers).eval()


def build_rnn(rnn_type: str, tensors: Mapping[str, Any], layers: int, hidden: int) -> nn.Module:
    """An nn.LSTM or nn.GRU (sequence-first) loaded from its parameters by torch name."""
    nn = _torch_classes().nn
    cls = nn.LSTM if rnn_type == "lstm" else nn.GRU
    rnn = cls(input_size=tensors["weight_ih_l0"].shape[1], hidden_size=hidden, num_layers=layers)
    rnn.load_state_dict(dict(tensors), strict=True)
    return rnn.eval()


def trace_graph(module: nn.Module, obs_dim: int, *, rnn_type: str | None = None, layers: int = 0,
                hidden: int = 0) -> bytes:
    """Export one step to ONNX bytes: obs -> actions, plus h (GRU) or h and c (LSTM) in and out.

    Args:
        module: ``forward(obs, *state)`` returning the actions and then the new state.
        obs_dim: Observation size; every input has batch 1.
        rnn_type: ``lstm``, ``gru`` or None (feed-forward).
        layers: RNN layers.
        hidden: RNN state size.

    Returns:
        The serialized model, every weight inside.
    """
    torch = _torch_classes().torch
    args: tuple[Any, ...] = (torch.zeros(1, obs_dim),)
    names_in, names_out = ["obs"], ["actions"]
    if rnn_type is not None:
        pairs = [("h_in", "h_out"), ("c_in", "c_out")] if rnn_type == "lstm" else [("h_in", "h_out")]
        for name_in, name_out in pairs:
            args += (torch.zeros(layers, 1, hidden),)
            names_in.append(name_in)
            names_out.append(name_out)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        # The TorchScript-based exporter announces its deprecation and notes RNN batch sizes; neither applies.
        warnings.simplefilter("ignore")
        torch.onnx.export(module.eval(), args, buf, input_names=names_in,
                          output_names=names_out, opset_version=OPSET, do_constant_folding=True, dynamo=False)
    return buf.getvalue()


# ---- references ------------------------------------------------------------------------------------------------------
class ActorReference:
    """The rebuilt actor stepped as rsl_rl's ``act_inference`` steps it: its RNN state lives inside, None (zeros)
    after a reset, as ``Memory.reset()`` leaves it."""

    def __init__(self, module: nn.Module, obs_dim: int) -> None:
        self.module = module
        self.obs_dim = obs_dim
        self.state: Any = None

    def reset(self) -> None:
        """Forget the RNN state."""
        self.state = None

    def step(self, obs: np.ndarray) -> np.ndarray:
        """One step: float32 [1, obs_dim] -> float32 [1, 12] (a copy)."""
        torch = _torch_classes().torch
        m = self.module
        x = torch.from_numpy(np.asarray(obs, dtype=np.float32).reshape(1, self.obs_dim))
        with torch.no_grad():
            x = m.features(x)
            if m.memory is not None:
                y, self.state = m.memory(x.unsqueeze(0), self.state)
                x = y.squeeze(0)
            out = m.head(x)
        return out.numpy().astype(np.float32, copy=True)


class MlpReference:
    """A feed-forward actor (export's :class:`~masq_deploy.export.actor.MlpActor`): normalizer, then the MLP."""

    def __init__(self, module: nn.Module, obs_dim: int) -> None:
        self.module = module
        self.obs_dim = obs_dim

    def reset(self) -> None:
        """Nothing to forget."""

    def step(self, obs: np.ndarray) -> np.ndarray:
        """One step: float32 [1, obs_dim] -> float32 [1, 12] (a copy)."""
        torch = _torch_classes().torch
        with torch.no_grad():
            out = self.module(torch.from_numpy(np.asarray(obs, dtype=np.float32).reshape(1, self.obs_dim)))
        return out.numpy().astype(np.float32, copy=True)


def step_module(actor: nn.Module, act_dim: int, *, memory: nn.Module | None = None,
                normalizer: tuple[Any, Any] | None = None) -> nn.Module:
    """One policy step with the state explicit: normalize -> memory -> actor -> the first act_dim outputs.

    Args:
        actor: The actor MLP.
        act_dim: Actions (the mean is the actor's first act_dim outputs).
        memory: An nn.LSTM or nn.GRU (sequence-first), or None for a feed-forward actor.
        normalizer: rsl_rl's empirical normalizer statistics (mean, std), or None.

    Returns:
        ``forward(obs, *state) -> actions`` (feed-forward), ``(actions, h)`` (GRU) or ``(actions, h, c)`` (LSTM),
        in eval mode.
    """
    classes = _torch_classes()
    norm = classes.Normalizer(normalizer[0], normalizer[1], NORMALIZER_EPS) if normalizer is not None else None
    return classes.StepModule(actor, act_dim, memory=memory, normalizer=norm).eval()
