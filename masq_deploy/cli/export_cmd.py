"""``masq-deploy export`` and ``masq-deploy inspect``.

``export`` needs torch and imports it only when it runs (through :func:`masq_deploy.export.export_policy`);
``inspect`` reads the ONNX file with onnxruntime and onnx alone, so it works on the robot computer.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from masq_deploy.cli import argtypes, command
from masq_deploy.contract import PolicyContract, format_values
from masq_deploy.export import export_policy
from masq_deploy.export.parity import ATOL, RTOL
from masq_deploy.runtime.onnx_policy import (
    META_CHECKPOINT_SHA256,
    META_SOURCE_CHECKPOINT,
    META_VERSION,
    OnnxPolicy,
    graph_parameter_count,
)


def _add_export(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", type=Path,
                   help="actor checkpoint: MAPPO actor.pt, HARL actor_agent0.pt, rsl_rl model_*.pt, or their folder")
    p.add_argument("--spec", type=Path, required=True, help="policy spec (TOML) of the training run")
    p.add_argument("-o", "--out", type=Path, required=True, help="ONNX file to write")
    p.add_argument("--steps", type=argtypes.whole_number(1), default=200,
                   help="length of the torch/onnxruntime parity rollout")
    p.add_argument("--atol", "--tol", dest="atol", type=argtypes.number(at_least=0.0), default=ATOL,
                   help=f"parity: absolute tolerance, each value |a - b| <= atol + rtol |b| (default {ATOL:g})")
    p.add_argument("--rtol", type=argtypes.number(at_least=0.0), default=RTOL,
                   help=f"parity: relative tolerance (default {RTOL:g})")
    p.add_argument("--seed", type=argtypes.seed, default=0, help="seed of the parity observations")


@command("export", help="export a training checkpoint to a verified ONNX policy", add_arguments=_add_export)
def run_export(args: argparse.Namespace) -> int:
    """Export, print the layout found, the parity figure and the written file."""
    r = export_policy(args.checkpoint, args.spec, args.out, steps=args.steps, atol=args.atol, rtol=args.rtol,
                      seed=args.seed)
    p = r.parity
    c = r.contract
    print(f"checkpoint  {r.checkpoint} (sha256 {r.checkpoint_sha256[:16]}...)")
    print(f"layout      {r.actor.describe()}")
    print(f"spec        {args.spec}: {c.policy.name}, {c.policy.kind}, {c.policy.activation}, dt {c.policy.dt:g} s")
    segments = ", ".join(f"{name} {err:.2g}" for name, err in p.segments.items())
    if r.actor.recurrent:
        detail = (f", GRU reset at step {p.reset_step} (actions {p.action_err:.3g}, state {p.hidden_err:.3g}; "
                  f"{segments})")
    else:
        detail = f" ({segments})"
    print(f"parity      max abs error {r.max_abs_err:.3g}, max rel error {r.max_rel_err:.3g} within atol {r.atol:g} "
          f"+ rtol {r.rtol:g} |value| over {p.steps} steps{detail}")
    print(f"wrote       {r.path} ({r.file_bytes} bytes, {r.num_params} parameters, sha256 {r.onnx_sha256[:16]}...)")
    return 0


def _add_inspect(p: argparse.ArgumentParser) -> None:
    p.add_argument("policy", type=Path, help="an .onnx file written by 'masq-deploy export'")
    p.add_argument("--json", action="store_true", help="print the contract as JSON instead")


def _table(rows: list[list[str]], indent: str = "  ") -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return [indent + "  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip() for r in rows]


def describe_contract(c: PolicyContract) -> list[str]:
    """The contract as readable text, one list entry per line."""
    out = []
    clip = f"clip +-{c.obs_clip:g}" if c.obs_clip > 0 else "no clip"
    out.append(f"observation ({c.obs_dim} per agent, whole vector {clip} after the terms)")
    rows = [["offset", "size", "term", "scale", "clip", "history"]]
    for term, sl in zip(c.observation, c.term_slices().values(), strict=True):
        tclip = (f"{term.clip:g}" + (" before scale" if term.clip_first else "")) if term.clip else "-"
        hist = "-" if term.history == 1 else (f"{term.history} {term.history_order.replace('_', ' ')}, "
                                              f"fill {term.history_fill}")
        rows.append([str(sl.start), str(term.size), term.term, format_values(term.scale), tclip, hist])
    out += _table(rows)

    joints = c.policy_joint_names()
    a = c.action
    if c.multi_agent:
        out.append("agents (one batch row per leg)")
        rows = [["row", "leg", "agent_id", "actions"]]
        for i, (leg, aid) in enumerate(zip(c.policy.leg_order, c.policy.agent_ids, strict=True)):
            rows.append([str(i), leg, f"{aid:g}", ", ".join(joints[3 * i:3 * i + 3])])
        out += _table(rows)
    order = "joint_order" if c.policy.joint_order is not None else "leg order"
    aclip = f"clip(action, +-{a.clip:g})" if a.clip > 0 else "action"
    out.append(f"action: q_des = default_pos + scale * {aclip}; per joint ({order}):")
    rows = [["index", "joint", "default", "scale", "kp", "kd"]]
    for i, (name, q, sc, kp, kd) in enumerate(zip(joints, c.default_pose(), c.joint_values("scale"),
                                                  c.joint_values("kp"), c.joint_values("kd"), strict=True)):
        rows.append([str(i), name, f"{q:g}", f"{sc:g}", f"{kp:g}", f"{kd:g}"])
    out += _table(rows)

    out.append(f"timing: dt {c.policy.dt:g} s ({1.0 / c.policy.dt:g} Hz)")
    if any(t.term == "director" for t in c.observation):
        out.append(f"gait (default {c.gait.default}; leg offsets Delta_i in cycles, legs in leg order)")
        rows = [["gait", "freq Hz", "stance", *c.policy.leg_order]]
        for name, g in c.gait.table.items():
            offsets = c.leg_phase_offsets(name)
            rows.append([name, f"{g.frequency:g}", f"{g.duration:g}", *(f"{d:g}" for d in offsets)])
        out += _table(rows)

    cm = c.commands
    out.append(f"commands ({len(cm.names)})")
    rows = [["index", "name", "default", "scale", "min", "max"]]
    for i, name in enumerate(cm.names):
        rows.append([str(i), name, f"{cm.defaults[i]:g}", f"{cm.scales[i]:g}", f"{cm.min[i]:g}", f"{cm.max[i]:g}"])
    out += _table(rows)
    return out


@command("inspect", help="show an exported policy's inputs, outputs and contract", add_arguments=_add_inspect)
def run_inspect(args: argparse.Namespace) -> int:
    """Load the policy with the runtime's own checks, then print what it holds."""
    import onnx  # a few hundred ms to load: only for this verb

    policy = OnnxPolicy.load(args.policy)
    c = policy.contract
    if args.json:
        print(json.dumps(c.to_dict(), indent=2))
        return 0
    model = onnx.load(str(args.policy), load_external_data=False)
    opset = max((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), default=0)
    net = c.network
    meta = policy.metadata
    size = args.policy.stat().st_size
    print(f"file        {args.policy} ({size} bytes, {graph_parameter_count(args.policy)} parameters in the graph, "
          f"opset {opset})")
    print(f"written by  masq-deploy {meta[META_VERSION]} from {meta[META_SOURCE_CHECKPOINT]} "
          f"(sha256 {meta[META_CHECKPOINT_SHA256]})")
    print(f"policy      {c.policy.name}: {c.policy.kind}, activation {c.policy.activation}"
          + (f" - {c.policy.description}" if c.policy.description else ""))
    rnn = f", {net.rnn_type.upper()} {net.rnn_hidden} x {net.recurrent_n}" if net.recurrent_n else ""
    print(f"network     {net.architecture}: obs {net.obs_dim}, hidden {net.hidden}{rnn}, act {net.act_dim}")
    for label, io in (("inputs", policy.inputs), ("outputs", policy.outputs)):
        for i, (name, (shape, elem)) in enumerate(io.items()):
            dtype = elem.removeprefix("tensor(").removesuffix(")").replace("float", "float32")
            print(f"{label if i == 0 else '':<11} {name} {list(shape)} {dtype}")
    print()
    for line in describe_contract(c):
        print(line)
    return 0
