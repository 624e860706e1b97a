"""Latency of one policy step: OnnxPolicy.step vs torch eager, same network, same shapes, one thread each.

Exports examples/masq_example (or --checkpoint/--spec) to a temporary directory, then times:

- ``OnnxPolicy.step`` (preallocated buffers bound through onnxruntime IOBinding), median and p99;
- ``InferenceSession.run`` with a feed dict, the allocation-per-step alternative, median (for comparison);
- the torch actor's eager step under ``torch.inference_mode()`` with ``torch.set_num_threads(1)``, median.

The three run in alternating blocks (``--rounds``), so background load on a shared machine hits all of them.

The last line printed is the headline: ``policy_step_median_us <value> us ratio <torch_median/onnx_median>``.
Targets: OnnxPolicy.step median <= 30 us and >= 4x faster than torch eager.

Usage: ``python benchmarks/policy_latency.py [--steps 5000] [--warmup 500]``
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "masq_example"


def _time_interleaved(fns: dict[str, Callable[[int], object]], steps: int, warmup: int,
                      rounds: int) -> dict[str, np.ndarray]:
    """Per-call durations (us) of each ``fn(i)``, ``steps`` calls each after ``warmup`` untimed ones.

    The calls run in ``rounds`` alternating blocks, so that load from other processes on a shared machine
    falls on every contender alike and the ratio between them stays meaningful.
    """
    for fn in fns.values():
        for i in range(warmup):
            fn(i)
    per_round = max(1, steps // rounds)
    out = {name: np.empty(per_round * rounds) for name in fns}
    clock = time.perf_counter_ns
    for r in range(rounds):
        for name, fn in fns.items():
            buf = out[name]
            for j in range(per_round):
                i = r * per_round + j
                t0 = clock()
                fn(i)
                buf[i] = clock() - t0
    return {name: v / 1e3 for name, v in out.items()}


def main() -> None:
    """Run the three timings and print them, headline last."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=EXAMPLE / "actor.pt")
    parser.add_argument("--spec", type=Path, default=EXAMPLE / "spec.toml")
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--rounds", type=int, default=10, help="alternating blocks per contender")
    args = parser.parse_args()

    import onnxruntime as ort
    import torch

    from masq_deploy.export import export_policy, load_checkpoint
    from masq_deploy.runtime import OnnxPolicy

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        report = export_policy(args.checkpoint, args.spec, Path(tmp) / "policy.onnx")
        policy = OnnxPolicy.load(report.path)
        # The same options OnnxPolicy uses, for the feed-dict comparison.
        so = ort.SessionOptions()
        so.intra_op_num_threads = so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        session = ort.InferenceSession(str(report.path), so, providers=["CPUExecutionProvider"])
    actor = load_checkpoint(args.checkpoint).build_actor(report.contract.policy.activation)
    n, d = policy.num_agents, policy.obs_dim
    # A pool of distinct observations, cycled, so no step sees exactly the previous input.
    pool = np.random.default_rng(0).standard_normal((64, n, d)).astype(np.float32)
    print(f"machine  {platform.machine()} {platform.processor() or ''}, python {platform.python_version()}, "
          f"torch {torch.__version__}")
    print(f"policy   {report.actor.describe()}; obs [{n}, {d}], parity {report.max_abs_err:.2g}")

    feed = {"obs": pool[0]}
    if policy.recurrent:
        feed["h_in"] = np.zeros_like(policy.hidden)

    def plain_run(i: int) -> None:
        feed["obs"] = pool[i % 64]
        outs = session.run(None, feed)
        if policy.recurrent:
            feed["h_in"] = outs[1]

    obs_t = torch.from_numpy(pool)
    state = [torch.zeros(policy.hidden.shape)] if policy.recurrent else []

    def torch_step(i: int) -> None:
        if policy.recurrent:
            _, state[0] = actor.step(obs_t[i % 64], state[0])
        else:
            actor(obs_t[i % 64])

    with torch.inference_mode():
        times = _time_interleaved({"onnx": lambda i: policy.step(pool[i % 64]), "run": plain_run,
                                   "torch": torch_step}, args.steps, args.warmup, args.rounds)
    onnx_us, run_us, torch_us = times["onnx"], times["run"], times["torch"]

    med, p99 = float(np.median(onnx_us)), float(np.percentile(onnx_us, 99))
    torch_med = float(np.median(torch_us))
    print(f"onnx     OnnxPolicy.step (IOBinding)  median {med:7.1f} us  p99 {p99:7.1f} us  "
          f"over {args.steps} steps")
    print(f"onnx     session.run (feed dict)      median {np.median(run_us):7.1f} us  p99 "
          f"{np.percentile(run_us, 99):7.1f} us")
    print(f"torch    eager step, 1 thread         median {torch_med:7.1f} us  p99 "
          f"{np.percentile(torch_us, 99):7.1f} us")
    print(f"targets  median <= 30 us: {'met' if med <= 30 else 'MISSED'}; >= 4x torch: "
          f"{'met' if torch_med / med >= 4 else 'MISSED'} ({torch_med / med:.1f}x); p99 {p99:.1f} us")
    print(f"policy_step_median_us {med:.1f} us ratio {torch_med / med:.1f}")


if __name__ == "__main__":
    main()
