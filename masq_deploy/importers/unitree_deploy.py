"""Read unitree_rl_lab's ``params/deploy.yaml`` into a masq-deploy contract.

unitree_rl_lab's ``export_deploy_cfg`` writes resolved per-joint lists and ``joint_ids_map`` (the SDK index of each
policy joint); its observation terms follow Isaac Lab's convention (clip, then scale; history oldest first, filled
with the first frame after a reset), read by :mod:`masq_deploy.importers.isaaclab_yaml`'s term reader.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from masq_deploy.importers.isaaclab_yaml import (
    SDK_JOINTS,
    ConfigSource,
    TermTable,
    command_section,
    contract_dict,
    offset_pose,
    read_yaml,
    target_clip,
)


def deploy_contract(deploy_yaml: Path, *, joint_order: list[str] | None = None, map_term: dict[str, str] | None = None,
                    name: str | None = None) -> tuple[dict[str, Any], list[str]]:
    """The contract (no network section) from a unitree_rl_lab ``params/deploy.yaml``, and notes."""
    src, cfg = ConfigSource(deploy_yaml), read_yaml(deploy_yaml)
    notes = ["deploy.yaml rounds every number to 3 significant digits (unitree_rl_lab export_deploy_cfg)"]
    ids = src.get(cfg, "joint_ids_map")
    if not isinstance(ids, list) or sorted(ids) != list(range(12)) or not all(isinstance(i, int) for i in ids):
        raise src.fail("joint_ids_map", f"expected the 12 SDK indices 0..11 once each, got {ids!r}")
    joints = [SDK_JOINTS[i] for i in ids]
    if joint_order is not None and list(joint_order) != joints:
        raise src.fail("joint_ids_map", f"gives the joint order {joints}, not --joint-order {list(joint_order)}")
    dt = src.number(src.get(cfg, "step_dt"), "step_dt")
    stiffness = src.numbers(src.get(cfg, "stiffness"), "stiffness", 12)
    damping = src.numbers(src.get(cfg, "damping"), "damping", 12)
    kp, kd = [stiffness[i] for i in ids], [damping[i] for i in ids]  # SDK order -> policy order
    pose = src.numbers(src.get(cfg, "default_joint_pos"), "default_joint_pos", 12)

    terms = TermTable(src, "observations", map_term)
    for key, term in src.get(cfg, "observations").items():
        term = term if isinstance(term, dict) else {}
        history = term.get("history_length", 1)
        if not isinstance(history, int) or history < 1:
            raise src.fail(f"observations.{key}.history_length", f"expected a whole number >= 1, got {history!r}")
        terms.add(key, key, term, history)
    terms.finish()

    actions = {k: v for k, v in src.get(cfg, "actions").items() if isinstance(v, dict)}
    if list(actions) != ["JointPositionAction"]:
        raise src.fail("actions", f"expected one JointPositionAction term, got {sorted(actions)}")
    act = actions["JointPositionAction"]
    joint_ids = act.get("joint_ids")
    if not (joint_ids is None or joint_ids == slice(None) or joint_ids == list(range(12))):
        raise src.fail("actions.JointPositionAction.joint_ids", f"expected all 12 joints in order, got {joint_ids!r}")
    raw_scale = src.get(act, "scale")
    scale = src.numbers(raw_scale, "actions.JointPositionAction.scale", 12) if isinstance(raw_scale, list) \
        else [src.number(raw_scale, "actions.JointPositionAction.scale")] * 12
    offset = src.numbers(act.get("offset", [0.0] * 12), "actions.JointPositionAction.offset", 12)
    pose = offset_pose(src, "actions.JointPositionAction.offset", pose, offset, terms, notes)
    if act.get("clip") is not None:
        clip = act["clip"]
        if not isinstance(clip, list) or len(clip) != 12:
            raise src.fail("actions.JointPositionAction.clip", f"expected 12 [min, max] pairs, got {clip!r}")
        bounds = [src.numbers(b, f"actions.JointPositionAction.clip[{i}]", 2) for i, b in enumerate(clip)]
        target_clip(bounds, src, "actions.JointPositionAction.clip", notes)

    commands = command_section(src.get(cfg, "commands.base_velocity.ranges"), src, "commands.base_velocity.ranges")
    run = deploy_yaml.resolve().parent.parent
    action = {"scale": scale, "hip_scale_reduction": 1.0, "clip": 0.0, "kp": kp, "kd": kd,
              "default_pos": dict(zip(joints, pose, strict=True))}
    contract = contract_dict(name or f"{run.parent.name}_{run.name}", f"imported from unitree_rl_lab run {run.name}",
                             dt, joints, terms, action, commands)
    return contract, notes

