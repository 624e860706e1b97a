"""Regenerate model.pt: a random-weight whole-body checkpoint in rsl_rl's OnPolicyRunner format.

rsl_rl saves ``{"model_state_dict": ActorCritic.state_dict(), "optimizer_state_dict": ..., "iter": ...,
"infos": ...}``; the ActorCritic holds ``actor.{0,2,4,...}`` Linear layers with ELU between them, a critic of
the same shape ending in one value, and the action noise ``std``. The optimizer state is left out to keep the
file small; the critic stays in so that the importer has to skip it. The hidden widths are [128, 64, 32]
rather than the usual [512, 256, 128], also for size.

Usage: ``python examples/ppo_baseline/make_example.py [--seed 0] [-o examples/ppo_baseline/model.pt]``
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch

OBS_DIM = 45  # legged_gym-style whole-body observation
ACT_DIM = 12  # 4 legs x (hip, thigh, calf)
HIDDEN = (128, 64, 32)


def _mlp(g: torch.Generator, prefix: str, widths: list[int]) -> dict[str, torch.Tensor]:
    out = {}
    for k, (n_in, n_out) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        bound = 1.0 / math.sqrt(n_in)
        # Linear layers at even indices: an ELU (no parameters) sits between each pair.
        out[f"{prefix}.{2 * k}.weight"] = (torch.rand(n_out, n_in, generator=g) * 2 - 1) * bound
        out[f"{prefix}.{2 * k}.bias"] = (torch.rand(n_out, generator=g) * 2 - 1) * bound
    return out


def make_checkpoint(seed: int) -> dict:
    """The checkpoint dict, float32 tensors.

    Args:
        seed: Seed of the generator; the same seed gives the same tensors.

    Returns:
        ``{"model_state_dict": ..., "iter": 0, "infos": None}``.
    """
    g = torch.Generator().manual_seed(seed)
    model = {}
    model.update(_mlp(g, "actor", [OBS_DIM, *HIDDEN, ACT_DIM]))
    model.update(_mlp(g, "critic", [OBS_DIM, *HIDDEN, 1]))
    model["std"] = torch.ones(ACT_DIM)
    return {"model_state_dict": {k: v.float().contiguous() for k, v in model.items()}, "iter": 0, "infos": None}


def main() -> None:
    """Write the checkpoint."""
    here = Path(__file__).resolve().parent
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("-o", "--out", type=Path, default=here / "model.pt")
    args = parser.parse_args()
    torch.save(make_checkpoint(args.seed), args.out)
    print(f"wrote {args.out} ({args.out.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
