"""Torch actors whose parameter names are the training code's own, so checkpoints load with ``strict=True``.

Importing this module imports torch; the runtime never does. :mod:`masq_deploy.export.checkpoint` imports it
lazily, only once a checkpoint is actually being read.

Two networks:

- :class:`RecurrentActor`, the MAPPO ``R_Actor`` with a GRU (HARL's stochastic policy maps onto it by renaming
  keys): feature LayerNorm -> (Linear, activation, LayerNorm) blocks -> GRU -> LayerNorm -> action mean.
- :class:`MlpActor`, an rsl_rl / legged_gym whole-body actor: Linear layers with an activation between them,
  optionally behind rsl_rl's empirical observation normalizer.

Both produce the deterministic action (the Gaussian mean); the std parameters are loaded only so that a strict
load proves the checkpoint is complete.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

#: Activation names of the policy spec -> module factories. Not visible in a state_dict.
ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}

#: rsl_rl's EmpiricalNormalization adds this to the std before dividing; it is a constructor argument, not a
#: buffer, so it cannot be read from the checkpoint.
RSL_NORMALIZER_EPS = 1e-2


def _activation(name: str) -> nn.Module:
    try:
        return ACTIVATIONS[name]()
    except KeyError:
        raise ValueError(f"activation {name!r} is not one of {sorted(ACTIVATIONS)}") from None


def _block(n_in: int, n_out: int, activation: str) -> nn.Sequential:
    # Index 0 Linear, 1 activation (no parameters), 2 LayerNorm: the ".0" / ".2" of the checkpoint keys.
    return nn.Sequential(nn.Linear(n_in, n_out), _activation(activation), nn.LayerNorm(n_out))


class _MlpLayers(nn.Module):
    """``base.mlp``: ``fc1`` then ``fc2[0..layer_N-1]``, each (Linear, activation, LayerNorm)."""

    def __init__(self, obs_dim: int, hidden: Sequence[int], activation: str) -> None:
        super().__init__()
        self.fc1 = _block(obs_dim, hidden[0], activation)
        self.fc2 = nn.ModuleList(_block(hidden[j], hidden[j + 1], activation) for j in range(len(hidden) - 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.fc1(x)
        for block in self.fc2:
            x = block(x)
        return x


class _Base(nn.Module):
    """``base``: the optional feature LayerNorm over the raw observation, then the MLP."""

    def __init__(self, obs_dim: int, hidden: Sequence[int], activation: str, feature_norm: bool) -> None:
        super().__init__()
        self.feature_norm = nn.LayerNorm(obs_dim) if feature_norm else None
        self.mlp = _MlpLayers(obs_dim, hidden, activation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.feature_norm is not None:
            x = self.feature_norm(x)
        return self.mlp(x)


class _Rnn(nn.Module):
    """``rnn``: a GRU over a sequence of length one, then a LayerNorm on its output (not on the carried state)."""

    def __init__(self, n_in: int, n_hidden: int, num_layers: int) -> None:
        super().__init__()
        self.rnn = nn.GRU(n_in, n_hidden, num_layers=num_layers)
        self.norm = nn.LayerNorm(n_hidden)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step.

        Args:
            x: Features, [N, n_in].
            h: GRU state, [num_layers, N, n_hidden].

        Returns:
            The normalized output [N, n_hidden] and the new state [num_layers, N, n_hidden].
        """
        y, h = self.rnn(x.unsqueeze(0), h)
        return self.norm(y.squeeze(0)), h


class _AddBias(nn.Module):
    """MAPPO's state-independent log-std, stored as a column: ``_bias`` has shape (act_dim, 1)."""

    def __init__(self, act_dim: int) -> None:
        super().__init__()
        self._bias = nn.Parameter(torch.zeros(act_dim, 1))


class _DiagGaussian(nn.Module):
    """``act.action_out``: the action mean; the log-std is kept only for a strict load."""

    def __init__(self, n_in: int, act_dim: int) -> None:
        super().__init__()
        self.fc_mean = nn.Linear(n_in, act_dim)
        self.logstd = _AddBias(act_dim)


class _ActLayer(nn.Module):
    def __init__(self, n_in: int, act_dim: int) -> None:
        super().__init__()
        self.action_out = _DiagGaussian(n_in, act_dim)


class RecurrentActor(nn.Module):
    """The MAPPO recurrent actor (``R_Actor``), producing the deterministic action.

    Its ``state_dict`` keys are exactly MAPPO's: ``base.feature_norm.*``, ``base.mlp.fc1.{0,2}.*``,
    ``base.mlp.fc2.{j}.{0,2}.*``, ``rnn.rnn.{weight,bias}_{ih,hh}_l{k}``, ``rnn.norm.*``,
    ``act.action_out.fc_mean.*`` and ``act.action_out.logstd._bias``.

    Args:
        obs_dim: Observation size per agent.
        act_dim: Action size per agent.
        hidden: Widths of the MLP blocks: ``hidden[0]`` for fc1, then one entry per fc2 block (MAPPO uses the
            same width H for all, ``layer_N + 1`` entries).
        recurrent_n: GRU layers (MAPPO's ``recurrent_N``), >= 1.
        rnn_hidden: GRU state size; MAPPO and HARL use ``hidden[-1]``.
        activation: ``relu``, ``tanh`` or ``elu``.
        feature_norm: Whether the observation goes through a LayerNorm first (MAPPO's
            ``use_feature_normalization``).
    """

    def __init__(self, *, obs_dim: int, act_dim: int, hidden: Sequence[int], recurrent_n: int, rnn_hidden: int,
                 activation: str = "relu", feature_norm: bool = True) -> None:
        super().__init__()
        if recurrent_n < 1:
            raise ValueError(f"recurrent_n must be >= 1, got {recurrent_n}")
        #: GRU layers.
        self.recurrent_n = recurrent_n
        #: GRU state size.
        self.rnn_hidden = rnn_hidden
        self.base = _Base(obs_dim, hidden, activation, feature_norm)
        self.rnn = _Rnn(hidden[-1], rnn_hidden, recurrent_n)
        self.act = _ActLayer(rnn_hidden, act_dim)

    def step(self, obs: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One policy step with the state in GRU order, as exported.

        Args:
            obs: Observations, [N, obs_dim].
            h: GRU state, [recurrent_n, N, rnn_hidden]; zeros at an episode start.

        Returns:
            Actions [N, act_dim] and the next state [recurrent_n, N, rnn_hidden].
        """
        y, h = self.rnn(self.base(obs), h)
        return self.act.action_out.fc_mean(y), h

    def forward(self, obs: torch.Tensor, rnn_states: torch.Tensor,
                masks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One policy step in MAPPO's convention: agent-major state and a reset mask.

        Args:
            obs: Observations, [N, obs_dim].
            rnn_states: GRU state, [N, recurrent_n, rnn_hidden].
            masks: [N, 1]; 0 resets that agent's state before the step, 1 keeps it.

        Returns:
            Actions [N, act_dim] and the next state [N, recurrent_n, rnn_hidden].
        """
        h = (rnn_states * masks.unsqueeze(-1)).transpose(0, 1).contiguous()
        actions, h = self.step(obs, h)
        return actions, h.transpose(0, 1)


class _ObsNormalizer(nn.Module):
    """rsl_rl's empirical normalizer, frozen: ``(x - _mean) / (_std + eps)``; shapes [1, obs_dim]."""

    def __init__(self, obs_dim: int) -> None:
        super().__init__()
        self.register_buffer("_mean", torch.zeros(1, obs_dim))
        self.register_buffer("_var", torch.ones(1, obs_dim))
        self.register_buffer("_std", torch.ones(1, obs_dim))
        self.register_buffer("count", torch.tensor(0, dtype=torch.long))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self._mean) / (self._std + RSL_NORMALIZER_EPS)


class MlpActor(nn.Module):
    """An rsl_rl / legged_gym whole-body actor: ``actor.{2k}`` Linear layers, the activation between them.

    Args:
        obs_dim: Observation size.
        act_dim: Action size (12 for a Go2).
        hidden: Hidden widths, e.g. [512, 256, 128].
        activation: ``elu`` (rsl_rl's default), ``relu`` or ``tanh``.
        normalizer: Whether the checkpoint carries ``actor_obs_normalizer`` statistics, which are then baked
            into the graph in front of the first layer.
    """

    def __init__(self, *, obs_dim: int, act_dim: int, hidden: Sequence[int], activation: str = "elu",
                 normalizer: bool = False) -> None:
        super().__init__()
        widths = [obs_dim, *hidden]
        layers: list[nn.Module] = []
        for n_in, n_out in zip(widths[:-1], widths[1:], strict=True):
            layers += [nn.Linear(n_in, n_out), _activation(activation)]
        layers.append(nn.Linear(widths[-1], act_dim))
        self.actor = nn.Sequential(*layers)
        self.std = nn.Parameter(torch.ones(act_dim))
        self.actor_obs_normalizer = _ObsNormalizer(obs_dim) if normalizer else None

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action.

        Args:
            obs: Observations, [N, obs_dim].

        Returns:
            Actions, [N, act_dim].
        """
        if self.actor_obs_normalizer is not None:
            obs = self.actor_obs_normalizer(obs)
        return self.actor(obs)


class StepGraph(nn.Module):
    """What gets exported: ``(obs, h_in) -> (actions, h_out)`` for a recurrent actor, ``obs -> actions`` else."""

    def __init__(self, actor: nn.Module) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor, *h_in: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        if isinstance(self.actor, RecurrentActor):
            return self.actor.step(obs, h_in[0])
        return self.actor(obs)
