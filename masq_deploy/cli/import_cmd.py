"""``masq-deploy import``: a policy from Isaac Lab, unitree_rl_lab, legged_gym or rsl_rl -> a verified ONNX file.

The file written is the same self-describing policy ``export`` writes: ``inspect``, ``check``, ``dry-run`` and
``run`` take it as they take any other.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from masq_deploy.cli import argtypes, command
from masq_deploy.contract import ALL_JOINTS, LEG_JOINTS, LEGS, OBS_TERMS, PolicyContract
from masq_deploy.export.parity import ATOL, RTOL
from masq_deploy.importers import FORMATS

#: Named joint orders --joint-order takes besides a list of 12 names.
JOINT_ORDERS = {
    "leg-major": list(ALL_JOINTS),
    "type-grouped": [f"{leg}_{j}_joint" for j in LEG_JOINTS for leg in LEGS],
}


def joint_order(text: str) -> list[str]:
    """``leg-major``, ``type-grouped``, or 12 comma-separated joint names."""
    if text in JOINT_ORDERS:
        return JOINT_ORDERS[text]
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in ALL_JOINTS]
    if len(names) != 12 or unknown or len(set(names)) != 12:
        raise argparse.ArgumentTypeError(
            f"expected {' or '.join(JOINT_ORDERS)} or the 12 joint names (like FL_hip_joint) comma-separated, each "
            f"once, got {len(names)} names" + (f" ({', '.join(unknown[:3])} unknown)" if unknown else ""))
    return names


def term_mapping(text: str) -> tuple[str, str]:
    """``NAME=TERM``: the source's term NAME is masq-deploy's TERM."""
    name, sep, term = text.partition("=")
    if not sep or not name or term not in OBS_TERMS:
        raise argparse.ArgumentTypeError(f"expected NAME=TERM with TERM one of {', '.join(OBS_TERMS)}, got {text!r}")
    return name, term


def _add_import(p: argparse.ArgumentParser) -> None:
    p.add_argument("format", choices=list(FORMATS), metavar="FORMAT",
                   help="; ".join(f"{k}: {v}" for k, v in FORMATS.items()))
    p.add_argument("source", type=Path, help="the run directory, policy file or checkpoint the format reads")
    p.add_argument("-o", "--out", type=Path, required=True, help="ONNX file to write")
    p.add_argument("--config", type=Path, help="legged_gym: the task config (unitree_rl_gym deploy yaml, cfg dump)")
    p.add_argument("--spec", type=Path, help="rsl_rl: a policy spec (TOML) instead of the run's params/env.yaml")
    p.add_argument("--onnx", type=Path, help="isaaclab, unitree_rl_lab: the graph, if not at exported/policy.onnx")
    p.add_argument("--joint-order", type=joint_order, metavar="ORDER",
                   help="the policy's joint order: leg-major, type-grouped, or 12 comma-separated joint names "
                        "(default: the format's own)")
    p.add_argument("--map-term", type=term_mapping, action="append", metavar="NAME=TERM",
                   help="read the source's observation term NAME from masq-deploy's TERM (repeatable)")
    p.add_argument("--name", help="the policy's name (default: the source's)")
    p.add_argument("--steps", type=argtypes.whole_number(8), default=200, help="length of the parity rollout")
    p.add_argument("--atol", type=argtypes.number(at_least=0.0), default=ATOL,
                   help=f"parity: absolute tolerance, each action |a - b| <= atol + rtol |b| (default {ATOL:g})")
    p.add_argument("--rtol", type=argtypes.number(at_least=0.0), default=RTOL,
                   help=f"parity: relative tolerance (default {RTOL:g})")
    p.add_argument("--seed", type=argtypes.seed, default=0, help="seed of the parity observations")


@command("import", help="import a policy from Isaac Lab, unitree_rl_lab, legged_gym or rsl_rl",
         add_arguments=_add_import)
def run_import(args: argparse.Namespace) -> int:
    """Read the source, write the verified file, print what was read, assumed and measured."""
    # Imported when the verb runs: `masq-deploy --help` imports every verb's module.
    from masq_deploy.importers import load_source, write_imported

    src = load_source(args.format, args.source, config=args.config, spec=args.spec, onnx=args.onnx,
                      joint_order=args.joint_order, map_term=dict(args.map_term or []))
    if args.name:
        data = src.contract.to_dict()
        data["policy"]["name"] = args.name
        src = dataclasses.replace(src, contract=PolicyContract.from_dict(data, str(args.source)))
    r = write_imported(src, args.out, steps=args.steps, atol=args.atol, rtol=args.rtol, seed=args.seed)
    c, net, p = r.contract, r.contract.network, r.parity
    assert net is not None
    rnn = f", {net.rnn_type.upper()} {net.rnn_hidden} x {net.recurrent_n}" if net.recurrent_n else ""
    terms = " + ".join(f"{t.term} {t.size}" + (f" x{t.history}" if t.history > 1 else "") for t in c.observation)
    print(f"source      {r.format}: {r.source} (sha256 {r.source_sha256[:16]}...)")
    print(f"policy      {c.policy.name}: obs {net.obs_dim} ({terms}) -> act {net.act_dim}{rnn}, dt {c.policy.dt:g} s")
    print(f"joints      {', '.join(c.policy_joint_names())}")
    for note in r.notes:
        print(f"note        {note}")
    print(f"parity      max abs error {p.max_abs:.3g}, max rel error {p.max_rel:.3g} within atol {p.atol:g} + rtol "
          f"{p.rtol:g} |value| over {r.steps} steps (state reset at step {r.reset_step})")
    print(f"wrote       {r.path} ({r.file_bytes} bytes, sha256 {r.onnx_sha256[:16]}...)")
    return 0
