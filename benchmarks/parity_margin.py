"""How much room the export parity bound leaves: healthy actors against one wrong weight, at the default tolerances.

A 128-wide MAPPO recurrent actor (two fc2 blocks, two GRU layers, as a large MASQ actor) is exported with its output
layer scaled so its actions reach a few units, tens or about a hundred; each is held to ``|a - b| <= atol + rtol |b|``
over the parity rollout export runs (200 steps, the GRU reset midway), once as exported and once with its largest
weight off by 0.1 % in the graph. The figure per row is the largest |a - b| / (atol + rtol |b|): at most 1 passes.

Usage: ``python benchmarks/parity_margin.py [--out docs/results/parity_margin.md]``
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch
from results import provenance

from masq_deploy.export.actor import RecurrentActor
from masq_deploy.export.checkpoint import load_checkpoint
from masq_deploy.export.onnx_export import export_policy, parity_observations, run_parity, segment_starts
from masq_deploy.export.parity import ATOL, RTOL
from masq_deploy.runtime.onnx_policy import OnnxPolicy

REPO = Path(__file__).resolve().parent.parent
SPEC = REPO / "examples" / "masq_example" / "spec.toml"
OUTPUT_SCALES = (1.0, 10.0, 60.0)
STEPS = 200


def _perturbed(path: Path, out: Path) -> Path:
    """The graph with its largest weight tensor's largest element off by 0.1 %."""
    model = onnx.load(str(path))
    init = max(model.graph.initializer, key=lambda t: int(np.prod(t.dims)))
    values = onnx.numpy_helper.to_array(init).copy()
    flat = values.reshape(-1)
    flat[int(np.abs(flat).argmax())] *= 1.001
    init.CopyFrom(onnx.numpy_helper.from_array(values, init.name))
    onnx.save(model, str(out))
    return out


def measure(scale: float, tmp: Path) -> dict[str, float]:
    torch.manual_seed(3)
    actor = RecurrentActor(obs_dim=35, act_dim=3, hidden=[128, 128, 128], recurrent_n=2, rnn_hidden=128)
    sd = actor.state_dict()
    sd["act.action_out.fc_mean.weight"] = sd["act.action_out.fc_mean.weight"] * scale
    ckpt = tmp / f"actor_{scale:g}.pt"
    torch.save(sd, ckpt)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        report = export_policy(ckpt, SPEC, tmp / f"p_{scale:g}.onnx", atol=1.0, rtol=1.0)  # kept whatever it says
    net = load_checkpoint(ckpt).build_actor("relu")
    obs = parity_observations(STEPS, 4, 35, seed=0, magnitude=100.0)
    reset = segment_starts(STEPS)[2]
    with torch.inference_mode():
        healthy = run_parity(net, OnnxPolicy.load(report.path), obs, reset)
        wrong = run_parity(net, OnnxPolicy.load(_perturbed(report.path, tmp / "bad.onnx")), obs, reset)
        h, biggest = torch.zeros(2, 4, 128), 0.0
        for o in obs:
            a, h = net.step(torch.from_numpy(o), h)
            biggest = max(biggest, float(a.abs().max()))
    return {"scale": scale, "actions": biggest, "abs": healthy.max_abs_err, "rel": healthy.max_rel_err,
            "healthy": healthy.worst, "wrong": wrong.worst}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="write the results file here")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        rows = [measure(s, Path(tmp)) for s in OUTPUT_SCALES]
    me = "python benchmarks/parity_margin.py" + (f" --out {args.out}" if args.out else "")
    lines = ["# Export parity: the room the default tolerances leave", "",
             f"{provenance(me)[:-1]}. Defaults atol {ATOL:g}, rtol {RTOL:g}; {STEPS}-step rollout, 4 agents.", "",
             "| output layer x | largest action | healthy max abs | healthy max rel | "
             "healthy / bound | one weight +0.1 % / bound |", "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['scale']:g} | {r['actions']:.3g} | {r['abs']:.3g} | {r['rel']:.3g} | {r['healthy']:.3g} | "
                     f"{r['wrong']:.3g} |")
    text = "\n".join(lines) + "\n"
    if args.out:
        args.out.write_text(text)
        print(f"wrote {args.out}")
    else:
        print(text)
    ok = all(r["healthy"] <= 1.0 < r["wrong"] for r in rows)
    print(f"parity_margin_ok {ok}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
