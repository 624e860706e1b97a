"""The task config a legged_gym / unitree_rl_gym policy was trained under, read from either form it comes in.

unitree_rl_gym's deploy YAML (``deploy/deploy_mujoco/configs/go2.yaml``) gives per-joint lists in the policy's joint
order; a YAML/JSON dump of the legged_gym env cfg (``class_to_dict(env_cfg)``) gives gains by joint-name substring
(the last matching key wins, as legged_gym's loop leaves it) and default angles by joint name.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from masq_deploy.errors import ContractError, require_package
from masq_deploy.importers.common import ACT_DIM

#: The velocity commands legged_gym observes (commands[:, :3]), in order.
COMMANDS = ("lin_vel_x", "lin_vel_y", "ang_vel_yaw")
#: legged_gym's default command ranges (LeggedRobotCfg.commands.ranges), used when the config has none.
DEFAULT_RANGES = ((-1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0))
#: legged_gym's default clip_observations and clip_actions.
DEFAULT_CLIP = 100.0
_DEPLOY_KEYS = ("kps", "kds", "default_angles", "simulation_dt", "control_decimation")
_CFG_KEYS = ("env", "init_state", "control", "normalization", "sim")


@dataclasses.dataclass(kw_only=True)
class TaskConfig:
    """What the task config says, whichever form it came in; per-joint values in the policy's joint order."""

    #: ``unitree_rl_gym deploy config`` or ``legged_gym cfg dump``.
    kind: str
    #: Observation count the config states, and the key it was read from.
    num_obs: int | None
    num_obs_key: str
    lin_vel_scale: float | None
    ang_vel_scale: float
    dof_pos_scale: float
    dof_vel_scale: float
    command_scales: list[float]
    command_ranges: list[tuple[float, float]]
    default_pos: dict[str, float]
    kp: list[float]
    kd: list[float]
    action_scale: float
    obs_clip: float
    action_clip: float
    dt: float
    notes: list[str] = dataclasses.field(default_factory=list)


# ---- the task config ---------------------------------------------------------------------------------------------
def _read_mapping(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ContractError(f"{path}: file not found")
    text = path.read_text(encoding="utf-8", errors="replace")
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ContractError(f"{path}: not valid JSON ({exc})") from None
    else:
        yaml = require_package("yaml", "import")
        try:
            data = yaml.safe_load(text)  # type: ignore[attr-defined]
        except Exception as exc:  # yaml.YAMLError and its subclasses
            first = " ".join(str(exc).split())[:160]
            raise ContractError(f"{path}: not valid YAML ({first})") from None
    if not isinstance(data, dict):
        raise ContractError(f"{path}: expected a mapping of settings, got {type(data).__name__}")
    return data


class _Fields:
    """Typed look-ups in a config mapping; every failure is one line naming the file and the dotted key."""

    def __init__(self, path: Path, data: Mapping[str, Any], kind: str) -> None:
        self.path, self.data, self.kind = path, data, kind

    def fail(self, key: str, what: str) -> ContractError:
        return ContractError(f"{self.path}: {key}: {what}")

    def has(self, key: str) -> bool:
        node: Any = self.data
        for part in key.split("."):
            if not isinstance(node, Mapping) or part not in node:
                return False
            node = node[part]
        return True

    def get(self, key: str) -> Any:
        node: Any = self.data
        for part in key.split("."):
            if not isinstance(node, Mapping) or part not in node:
                raise self.fail(key, f"missing (a {self.kind} has it)")
            node = node[part]
        return node

    def number(self, key: str) -> float:
        value = self.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(key, f"expected a number, got {value!r}")
        return float(value)

    def integer(self, key: str) -> int:
        value = self.get(key)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, f"expected an integer, got {value!r}")
        return value

    def numbers(self, key: str, n: int) -> list[float]:
        value = self.get(key)
        ok = isinstance(value, list) and len(value) == n and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
        if not ok:
            got = f"{len(value)} values" if isinstance(value, list) else repr(value)
            raise self.fail(key, f"expected {n} numbers, got {got}")
        return [float(v) for v in value]

    def table(self, key: str) -> dict[str, float]:
        value = self.get(key)
        if not isinstance(value, Mapping) or not value:
            raise self.fail(key, f"expected a mapping of joint names (or name parts) to numbers, got {value!r}")
        out = {}
        for k, v in value.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise self.fail(f"{key}.{k}", f"expected a number, got {v!r}")
            out[str(k)] = float(v)
        return out


def _deploy_config(f: _Fields, joints: Sequence[str]) -> TaskConfig:
    """unitree_rl_gym's deploy YAML: lists in the policy's joint order, dt = simulation_dt x control_decimation."""
    num_actions = f.integer("num_actions") if f.has("num_actions") else ACT_DIM
    if num_actions != ACT_DIM:
        raise f.fail("num_actions", f"expected {ACT_DIM} for a Go2, got {num_actions}")
    angles = f.numbers("default_angles", ACT_DIM)
    sim_dt, decimation = f.number("simulation_dt"), f.integer("control_decimation")
    cmd_init = f.get("cmd_init") if f.has("cmd_init") else None
    notes = [f"dt = simulation_dt {sim_dt:g} x control_decimation {decimation} = {sim_dt * decimation:g} s",
             f"commands: ranges are legged_gym's defaults {list(DEFAULT_RANGES[0])} (the deploy config has none)",
             f"observation and action clips: legged_gym's {DEFAULT_CLIP:g} (the deploy config has none)"]
    if cmd_init is not None:
        notes.append(f"commands: cmd_init {cmd_init} is not the start command; every command starts at 0")
    return TaskConfig(
        kind="unitree_rl_gym deploy config",
        num_obs=f.integer("num_obs") if f.has("num_obs") else None, num_obs_key="num_obs",
        lin_vel_scale=f.number("lin_vel_scale") if f.has("lin_vel_scale") else None,
        ang_vel_scale=f.number("ang_vel_scale"), dof_pos_scale=f.number("dof_pos_scale"),
        dof_vel_scale=f.number("dof_vel_scale"), command_scales=f.numbers("cmd_scale", 3),
        command_ranges=list(DEFAULT_RANGES), default_pos=dict(zip(joints, angles, strict=True)),
        kp=f.numbers("kps", ACT_DIM), kd=f.numbers("kds", ACT_DIM), action_scale=f.number("action_scale"),
        obs_clip=DEFAULT_CLIP, action_clip=DEFAULT_CLIP, dt=sim_dt * decimation, notes=notes)


def _gain(f: _Fields, key: str, table: Mapping[str, float], joint: str) -> float:
    """legged_gym's rule: every key that is part of the joint name applies, the last one wins."""
    value = None
    for part, v in table.items():
        if part in joint:
            value = v
    if value is None:
        raise f.fail(key, f"no key is part of the joint name {joint!r} (legged_gym would leave it unpowered); "
                          f"keys {sorted(table)}")
    return value


def _cfg_dump(f: _Fields, joints: Sequence[str]) -> TaskConfig:
    """A dump of the legged_gym env cfg (``class_to_dict``): dicts by joint name, dt = sim.dt x control.decimation."""
    if f.has("env.num_actions") and f.integer("env.num_actions") != ACT_DIM:
        raise f.fail("env.num_actions", f"expected {ACT_DIM} for a Go2, got {f.get('env.num_actions')}")
    control_type = f.get("control.control_type") if f.has("control.control_type") else "P"
    if control_type != "P":
        raise f.fail("control.control_type", f"expected 'P' (position targets), got {control_type!r}")
    angles = f.table("init_state.default_joint_angles")
    missing = [j for j in joints if j not in angles]
    if missing:
        raise f.fail("init_state.default_joint_angles", f"no angle for {missing} (legged_gym looks each joint up by "
                                                         "name)")
    stiffness, damping = f.table("control.stiffness"), f.table("control.damping")
    lin, ang = f.number("normalization.obs_scales.lin_vel"), f.number("normalization.obs_scales.ang_vel")
    sim_dt, decimation = f.number("sim.dt"), f.integer("control.decimation")
    ranges = []
    for name, default in zip(COMMANDS, DEFAULT_RANGES, strict=True):
        key = f"commands.ranges.{name}"
        lo, hi = f.numbers(key, 2) if f.has(key) else default
        if lo > hi:
            raise f.fail(key, f"expected [min, max], got [{lo}, {hi}]")
        ranges.append((lo, hi))
    notes = [f"dt = sim.dt {sim_dt:g} x control.decimation {decimation} = {sim_dt * decimation:g} s"]
    if not all(f.has(f"commands.ranges.{n}") for n in COMMANDS):
        notes.append(f"commands: ranges missing from commands.ranges are legged_gym's defaults "
                     f"{list(DEFAULT_RANGES[0])}")
    if f.has("commands.heading_command") and f.get("commands.heading_command") is True:
        notes.append("commands: trained with heading_command (ang_vel_yaw came from a heading error, clipped to "
                     "[-1, 1]); the robot commands ang_vel_yaw directly")
    return TaskConfig(
        kind="legged_gym cfg dump",
        num_obs=f.integer("env.num_observations"), num_obs_key="env.num_observations",
        lin_vel_scale=lin, ang_vel_scale=ang, dof_pos_scale=f.number("normalization.obs_scales.dof_pos"),
        dof_vel_scale=f.number("normalization.obs_scales.dof_vel"), command_scales=[lin, lin, ang],
        command_ranges=ranges, default_pos={j: angles[j] for j in joints},
        kp=[_gain(f, "control.stiffness", stiffness, j) for j in joints],
        kd=[_gain(f, "control.damping", damping, j) for j in joints],
        action_scale=f.number("control.action_scale"), obs_clip=f.number("normalization.clip_observations"),
        action_clip=f.number("normalization.clip_actions"), dt=sim_dt * decimation, notes=notes)


def read_task_config(path: Path, joints: Sequence[str]) -> TaskConfig:
    """Read a unitree_rl_gym deploy YAML or a legged_gym cfg dump, told apart by their keys.

    Args:
        path: The YAML or JSON file.
        joints: The policy's joint order (12 SDK joint names): the order of the deploy config's lists, and the
            order the cfg dump's per-name values are laid out in.

    Raises:
        ContractError: One line naming the file and the missing or malformed field.
    """
    data = _read_mapping(path)
    if all(k in data for k in _DEPLOY_KEYS[:3]) or (not any(k in data for k in _CFG_KEYS)
                                                    and any(k in data for k in _DEPLOY_KEYS)):
        return _deploy_config(_Fields(path, data, "unitree_rl_gym deploy config"), joints)
    if any(k in data for k in _CFG_KEYS):
        return _cfg_dump(_Fields(path, data, "legged_gym cfg dump"), joints)
    raise ContractError(f"{path}: neither a unitree_rl_gym deploy config (keys {list(_DEPLOY_KEYS)}) nor a legged_gym "
                        f"cfg dump (keys {list(_CFG_KEYS)}); found keys {sorted(map(str, data))[:8]}")
