"""Regenerate actor.pt: a random-weight checkpoint in the exact layout the MAPPO reference saves.

The weights are random (seeded), so the policy does nothing useful on a robot; it exists to exercise import,
export, parity and the runtime with the real key names and shapes. The file is a plain state_dict, as
MAPPO's ``torch.save(actor.state_dict(), "actor.pt")`` writes it, built tensor by tensor without any
masq-deploy code so the example stays an independent check of the importer.

Usage: ``python examples/masq_example/make_example.py [--seed 0] [-o examples/masq_example/actor.pt]``
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch

OBS_DIM = 35  # the paper's per-leg observation
ACT_DIM = 3  # hip, thigh, calf of the agent's leg
HIDDEN = 64  # H: MLP width and GRU size (MAPPO's default hidden_size)
LAYER_N = 1  # fc2 blocks after fc1 (MAPPO default)
RECURRENT_N = 1  # GRU layers (MAPPO default)


def make_state_dict(seed: int, obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM, hidden: int = HIDDEN,
                    layer_n: int = LAYER_N, recurrent_n: int = RECURRENT_N) -> dict[str, torch.Tensor]:
    """MAPPO R_Actor tensors under MAPPO's key names.

    Linear and GRU weights are uniform in +-1/sqrt(fan_in) (torch's default scale); LayerNorm gains and
    biases are perturbed away from 1 and 0 so that a loader which dropped or swapped them would show.

    Args:
        seed: Seed of the generator; the same seed gives the same tensors.
        obs_dim: Observation size per agent.
        act_dim: Action size per agent.
        hidden: H.
        layer_n: Number of fc2 blocks.
        recurrent_n: GRU layers.

    Returns:
        An ordered state_dict, float32.
    """
    g = torch.Generator().manual_seed(seed)

    def uniform(*shape: int, fan_in: int) -> torch.Tensor:
        bound = 1.0 / math.sqrt(fan_in)
        return (torch.rand(*shape, generator=g) * 2.0 - 1.0) * bound

    def layer_norm(prefix: str, n: int) -> None:
        sd[f"{prefix}.weight"] = 1.0 + 0.1 * torch.randn(n, generator=g)
        sd[f"{prefix}.bias"] = 0.1 * torch.randn(n, generator=g)

    def linear(prefix: str, n_out: int, n_in: int) -> None:
        sd[f"{prefix}.weight"] = uniform(n_out, n_in, fan_in=n_in)
        sd[f"{prefix}.bias"] = uniform(n_out, fan_in=n_in)

    sd: dict[str, torch.Tensor] = {}
    layer_norm("base.feature_norm", obs_dim)
    linear("base.mlp.fc1.0", hidden, obs_dim)
    layer_norm("base.mlp.fc1.2", hidden)
    for j in range(layer_n):
        linear(f"base.mlp.fc2.{j}.0", hidden, hidden)
        layer_norm(f"base.mlp.fc2.{j}.2", hidden)
    for k in range(recurrent_n):
        sd[f"rnn.rnn.weight_ih_l{k}"] = uniform(3 * hidden, hidden, fan_in=hidden)
        sd[f"rnn.rnn.weight_hh_l{k}"] = uniform(3 * hidden, hidden, fan_in=hidden)
        sd[f"rnn.rnn.bias_ih_l{k}"] = uniform(3 * hidden, fan_in=hidden)
        sd[f"rnn.rnn.bias_hh_l{k}"] = uniform(3 * hidden, fan_in=hidden)
    layer_norm("rnn.norm", hidden)
    linear("act.action_out.fc_mean", act_dim, hidden)
    sd["act.action_out.logstd._bias"] = torch.full((act_dim, 1), -0.5)
    return {k: v.float().contiguous() for k, v in sd.items()}


def main() -> None:
    """Write the checkpoint."""
    here = Path(__file__).resolve().parent
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("-o", "--out", type=Path, default=here / "actor.pt")
    args = parser.parse_args()
    torch.save(make_state_dict(args.seed), args.out)
    print(f"wrote {args.out} ({args.out.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
