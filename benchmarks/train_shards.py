"""Training speed of the reference student: one batch gradient against two shards side by side.

Each case times optimizer steps of :func:`masq_deploy.training.student.train_epoch` on the same synthetic batch
(16 episodes, four legs each, 50-step chunks, H = 128), one torch thread per shard:

- ``whole``: the batch's gradient in one piece (``grad_shards=1``), the baseline.
- ``sharded``: two shards of 8 episodes, summed (``grad_shards=2``), computed one after the other.
- ``threads``: the same two shards, the second in a thread beside the first (``shard_threads``), as
  ``train-reference`` trains while its collection workers wait.

The last line is the headline: ``train_shards threads <ms> ms/step ratio <whole / threads>``. On a machine
with one free core the ratio is about 1 or below; ``TrainConfig.estimate_s`` plans with the two-core figure.

Usage: ``python benchmarks/train_shards.py [--seconds 5]``
"""

from __future__ import annotations

import argparse
import time

import torch

from masq_deploy.training.student import ShardedGradient, build_student, shard_slices


def ms_per_step(shards: int, threads: bool, seconds: float, episodes: int = 16, hidden: int = 128) -> float:
    """Wall milliseconds of one chunk's forward, backward and Adam step."""
    torch.manual_seed(0)
    actor = build_student(hidden, 0)
    actor.train()
    optim = torch.optim.Adam(actor.parameters(), lr=1e-3)
    n = 4 * episodes
    obs, lab, mask = torch.randn(50, n, 35), torch.randn(50, n, 3), torch.ones(50, n)
    slices = shard_slices(episodes, shards)
    grads = ShardedGradient(actor, shards, threads=threads)
    try:
        h = [torch.zeros(1, sl.stop - sl.start, hidden) for sl in slices]
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds or steps < 5:
            _, h = grads.backward(obs, lab, mask, h, slices)
            torch.nn.utils.clip_grad_norm_(actor.parameters(), 1.0)
            optim.step()
            grads.sync()
            steps += 1
        return (time.perf_counter() - t0) / steps * 1e3
    finally:
        grads.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="time per case (s)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    whole = ms_per_step(1, False, args.seconds)
    sharded = ms_per_step(2, False, args.seconds)
    threads = ms_per_step(2, True, args.seconds)
    print(f"whole    {whole:7.1f} ms/step")
    print(f"sharded  {sharded:7.1f} ms/step  ratio {whole / sharded:.2f}")
    print(f"threads  {threads:7.1f} ms/step  ratio {whole / threads:.2f}")
    print(f"train_shards threads {threads:.1f} ms/step ratio {whole / threads:.2f}")


if __name__ == "__main__":
    main()
