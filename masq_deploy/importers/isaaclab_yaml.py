"""Read the configs Isaac Lab and unitree_rl_lab write next to a trained policy into a masq-deploy contract.

Two sources, one convention (Isaac Lab's ObservationManager and JointPositionAction):

- ``params/env.yaml`` of an Isaac Lab rsl_rl run, as ``dump_yaml`` writes it (the env config through
  ``class_to_dict``: functions as ``"module:name"``, tuples tagged ``!!python/tuple``, slices tagged
  ``!!python/object/apply:builtins.slice``), with ``params/agent.yaml`` beside it;
- ``params/deploy.yaml`` of a unitree_rl_lab run, as its ``export_deploy_cfg`` writes it (resolved per-joint lists,
  ``joint_ids_map`` from the policy's joint order to the SDK's).

Each observation term is clipped, then scaled; a term with history stacks its frames oldest first, and after a reset
every frame holds the first one (Isaac Lab's CircularBuffer). The YAML is read with a safe loader that turns Python
tags into plain data and never constructs objects.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

from masq_deploy.contract import LEG_JOINTS, LEGS, OBS_TERMS
from masq_deploy.errors import ContractError, require_package

#: Go2 SDK joint names in motor order (legs FR, FL, RR, RL), as unitree_rl_lab's ``joint_sdk_names``.
SDK_JOINTS = tuple(f"{leg}_{j}_joint" for leg in ("FR", "FL", "RR", "RL") for j in LEG_JOINTS)
#: The Go2 articulation's joint order in Isaac Lab (PhysX): all hips, then thighs, then calves, each FL, FR, RL, RR.
ISAACLAB_GO2_JOINTS = tuple(f"{leg}_{j}_joint" for j in LEG_JOINTS for leg in LEGS)

#: Isaac Lab observation functions (and unitree_rl_lab deploy term names) -> masq-deploy terms.
_TERM_OF_FUNC = {
    "base_lin_vel": "base_lin_vel",
    "base_ang_vel": "base_ang_vel",
    "projected_gravity": "projected_gravity",
    "generated_commands": "commands",
    "velocity_commands": "commands",
    "joint_pos_rel": "dof_pos",
    "joint_vel_rel": "dof_vel",
    "last_action": "last_action",
}
#: Why a known function has no source on the Go2, keyed by a word of its name.
_NO_SOURCE_WHY = {
    "height": "it needs a height map",
    "contact": "it needs contact sensors",
    "ray": "it needs a ray caster",
    "image": "it needs a camera",
    "effort": "it needs joint torques",
    "root_": "it needs the world-frame base state",
    "gait_phase": "masq-deploy has no gait-phase clock term",
}
#: Keys of an ObservationGroupCfg that are settings, not terms.
_GROUP_SETTINGS = ("concatenate_terms", "concatenate_dim", "enable_corruption", "history_length", "flatten_history_dim")
#: A joint-target clip wider than this on both sides (rad) never binds on the Go2.
_NO_OP_TARGET_CLIP = 2.0 * math.pi
_COMMANDS = (("lin_vel_x", "lin_vel_x"), ("lin_vel_y", "lin_vel_y"), ("ang_vel_z", "ang_vel_yaw"))


# ---- YAML ------------------------------------------------------------------------------------------------------------
def read_yaml(path: Path) -> dict[str, Any]:
    """Parse a config YAML written by Isaac Lab or unitree_rl_lab, Python tags read as plain data."""
    yaml = require_package("yaml", "import")

    class Loader(yaml.SafeLoader):  # type: ignore[name-defined,misc]
        """A safe loader that reads Python-tagged nodes as lists, dicts and strings."""

    def plain(loader: Any, _suffix: str, node: Any) -> Any:
        if isinstance(node, yaml.SequenceNode):
            return loader.construct_sequence(node, deep=True)
        if isinstance(node, yaml.MappingNode):
            return loader.construct_mapping(node, deep=True)
        return loader.construct_scalar(node)

    def as_slice(loader: Any, node: Any) -> slice:
        args = loader.construct_sequence(node, deep=True) if isinstance(node, yaml.SequenceNode) else []
        if len(args) > 3 or not all(a is None or isinstance(a, int) for a in args):
            raise yaml.constructor.ConstructorError(None, None, f"a slice of integers, got {args}", node.start_mark)
        return slice(*args)

    Loader.add_constructor("tag:yaml.org,2002:python/tuple", lambda lo, n: lo.construct_sequence(n, deep=True))
    Loader.add_constructor("tag:yaml.org,2002:python/object/apply:builtins.slice", as_slice)
    Loader.add_multi_constructor("", plain)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ContractError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ContractError(f"{path}: cannot read ({exc})") from None
    try:
        data = yaml.load(text, Loader=Loader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise ContractError(f"{path}: not valid YAML ({' '.join(str(exc).split())})") from None
    if not isinstance(data, dict):
        raise ContractError(f"{path}: expected a YAML mapping at the top level, got {type(data).__name__}")
    return data


# ---- small readers ---------------------------------------------------------------------------------------------------
class ConfigSource:
    """A file and the one-line errors about its fields."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, key: str, expected: str) -> ContractError:
        return ContractError(f"{self.path}: {key}: {expected}")

    def get(self, data: Any, key: str) -> Any:
        """The value at a dotted key; an error naming the first missing part."""
        node, walked = data, []
        for part in key.split("."):
            walked.append(part)
            if not isinstance(node, dict) or node.get(part) is None:
                raise self.fail(".".join(walked), "missing (expected it in this file)")
            node = node[part]
        return node

    def number(self, value: Any, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(key, f"expected a finite number, got {value!r}")
        return float(value)

    def numbers(self, value: Any, key: str, n: int) -> list[float]:
        if not isinstance(value, list) or len(value) != n:
            raise self.fail(key, f"expected a list of {n} numbers, got {value!r}")
        return [self.number(v, f"{key}[{i}]") for i, v in enumerate(value)]

    def per_joint(self, value: Any, key: str, joints: list[str]) -> list[float]:
        """A number or a {regex: number} dict resolved to one value per joint (each joint matched exactly once)."""
        if not isinstance(value, dict):
            return [self.number(value, key)] * len(joints)
        out = []
        for joint in joints:
            hits = [k for k in value if self.fullmatch(k, joint, key)]
            if not hits:
                raise self.fail(key, f"no key matches {joint} (keys {sorted(value)}); every joint needs one")
            if len(hits) > 1:
                raise self.fail(key, f"{joint} matches more than one key {hits}; expected exactly one")
            out.append(self.number(value[hits[0]], f"{key}.{hits[0]}"))
        return out

    def fullmatch(self, pattern: str, name: str, key: str) -> bool:
        try:
            return re.fullmatch(str(pattern), name) is not None
        except re.error as exc:
            raise self.fail(key, f"{pattern!r} is not a regular expression ({exc})") from None


def _func_name(func: Any) -> str:
    """The function's name from Isaac Lab's ``"module:name"`` string."""
    return str(func).rsplit(":", 1)[-1].rsplit(".", 1)[-1]


def _joint_names(joint_order: list[str] | None, src: ConfigSource) -> list[str]:
    if joint_order is None:
        return list(ISAACLAB_GO2_JOINTS)
    if sorted(joint_order) != sorted(ISAACLAB_GO2_JOINTS):
        raise ContractError(f"{src.path}: joint_order: expected the 12 Go2 joint names (like FL_hip_joint) once each, "
                            f"got {joint_order}")
    return list(joint_order)


def _collapse(values: list[float]) -> float | list[float]:
    return values[0] if len(set(values)) == 1 else values


class TermTable:
    """Observation terms mapped one by one to masq-deploy terms."""

    def __init__(self, src: ConfigSource, where: str, map_term: dict[str, str] | None) -> None:
        self.src, self.where, self.map_term = src, where, dict(map_term or {})
        self.terms: list[dict[str, Any]] = []
        self.mapped: set[str] = set()
        self.names: list[str] = []
        for name, target in self.map_term.items():
            if OBS_TERMS.get(target, (None, None))[1] is None:
                choices = sorted(t for t, (_m, s) in OBS_TERMS.items() if s is not None)
                raise ContractError(f"--map-term {name}={target}: expected a masq-deploy term, one of {choices}")

    def target(self, name: str, func: str, params: Any) -> str:
        """The masq-deploy term that feeds Isaac Lab term ``name`` (its function ``func``), or a one-line refusal."""
        key = f"{self.where}.{name}"
        if name in self.map_term:
            self.mapped.add(name)
            return self.map_term[name]
        fname = _func_name(func)
        term = _TERM_OF_FUNC.get(fname)
        if term is None:
            why = next((w for word, w in _NO_SOURCE_WHY.items() if word in fname), "masq-deploy has no term for it")
            raise self.src.fail(key, f"term '{name}' ({func}) has no masq-deploy source on the Go2 ({why}); remove it "
                                     f"from the policy group or map it with --map-term {name}=<term>")
        params = params if isinstance(params, dict) else {}
        if term == "commands" and params.get("command_name", "base_velocity") != "base_velocity":
            raise self.src.fail(f"{key}.params.command_name", f"expected 'base_velocity' (lin_vel_x, lin_vel_y, "
                                f"ang_vel_z), got {params['command_name']!r}; map it with --map-term {name}=<term>")
        asset = params.get("asset_cfg")
        if term in ("dof_pos", "dof_vel") and isinstance(asset, dict):
            names, ids = asset.get("joint_names"), asset.get("joint_ids")
            if names not in (None, ".*", [".*"]) or not (ids is None or ids == slice(None) or ids == list(range(12))):
                raise self.src.fail(f"{key}.params.asset_cfg", f"expected all 12 joints in the articulation's order, "
                                    f"got joint_names {names!r}, joint_ids {ids!r}")
        return term

    def add(self, name: str, func: str, cfg: dict[str, Any], history: int) -> None:
        """Append term ``name`` with Isaac Lab's scale, clip (before the scale) and history."""
        key = f"{self.where}.{name}"
        self.names.append(name)
        term = self.target(name, func, cfg.get("params"))
        if any(t["term"] == term for t in self.terms):
            raise self.src.fail(key, f"a second term feeding masq-deploy term '{term}'; expected each once")
        size = 3 if term == "commands" else OBS_TERMS[term][1]
        assert size is not None
        scale: float | list[float] = 1.0
        if cfg.get("scale") is not None:
            raw = cfg["scale"]
            scale = _collapse(self.src.numbers(raw, f"{key}.scale", size) if isinstance(raw, list)
                              else [self.src.number(raw, f"{key}.scale")])
        clip = 0.0
        raw_clip = cfg.get("clip")
        if raw_clip is not None and raw_clip != [-math.inf, math.inf]:
            lo, hi = self.src.numbers(raw_clip, f"{key}.clip", 2)
            if not (lo == -hi and hi > 0):
                raise self.src.fail(f"{key}.clip", f"expected a symmetric clip (-c, c) (masq-deploy clips a term to "
                                    f"[-c, c]), got ({lo:g}, {hi:g})")
            clip = hi
        self.terms.append({"term": term, "size": size, "scale": scale, "clip": clip, "clip_first": True,
                           "history": history, "history_order": "oldest_first", "history_fill": "first"})

    def finish(self) -> list[dict[str, Any]]:
        """The terms, once every --map-term named a term of the group."""
        unused = sorted(set(self.map_term) - self.mapped)
        if unused:
            raise self.src.fail(self.where, f"has no term {unused[0]!r} to map with --map-term (terms: "
                                            f"{', '.join(sorted(self.names))})")
        if not self.terms:
            raise self.src.fail(self.where, "expected at least one observation term")
        return self.terms


def command_section(ranges: Any, src: ConfigSource, key: str) -> dict[str, list[Any]]:
    """The three velocity commands with Isaac Lab's ranges, observed unscaled."""
    out: dict[str, list[Any]] = {"names": [], "scales": [], "defaults": [], "min": [], "max": []}
    for isaac, ours in _COMMANDS:
        if ranges is None:
            lo = hi = 0.0
        else:
            lo, hi = src.numbers(src.get(ranges, isaac), f"{key}.{isaac}", 2)
            if lo > hi:
                raise src.fail(f"{key}.{isaac}", f"expected (min, max) with min <= max, got ({lo:g}, {hi:g})")
        out["names"].append(ours)
        out["scales"].append(1.0)
        out["defaults"].append(min(max(0.0, lo), hi))
        out["min"].append(lo)
        out["max"].append(hi)
    return out


def target_clip(bounds: list[list[float]], src: ConfigSource, key: str, notes: list[str]) -> None:
    """Accept a per-joint clip of the joint targets only when it never binds; refuse otherwise."""
    if all(lo <= -_NO_OP_TARGET_CLIP and hi >= _NO_OP_TARGET_CLIP for lo, hi in bounds):
        notes.append(f"{key}: the joint-target clip ({bounds[0][0]:g}, {bounds[0][1]:g}) lies beyond any Go2 joint's "
                     "range; it never binds and is left out")
        return
    raise src.fail(key, f"a joint-target clip {bounds} (applied after scale and offset) has no masq-deploy equivalent "
                        "(action.clip bounds the raw action); retrain without it or with bounds beyond +-2 pi")


def contract_dict(name: str, description: str, dt: float, joints: list[str], terms: TermTable, action: dict[str, Any],
              commands: dict[str, list[Any]]) -> dict[str, Any]:
    return {
        "policy": {"name": name, "kind": "single_agent", "activation": "elu", "dt": dt, "leg_order": list(LEGS),
                   "joint_order": joints, "description": description},
        "observation": terms.finish(),
        "obs_clip": 0.0,
        "action": action,
        "commands": commands,
    }


# ---- Isaac Lab env.yaml ----------------------------------------------------------------------------------------------
def env_contract(env_yaml: Path, *, joint_order: list[str] | None = None, map_term: dict[str, str] | None = None,
                 name: str | None = None) -> tuple[dict[str, Any], list[str]]:
    """The contract (no network section) from an Isaac Lab ``params/env.yaml``, and notes on what it assumed."""
    src, env, notes = ConfigSource(env_yaml), read_yaml(env_yaml), []
    agent_src = ConfigSource(env_yaml.parent / "agent.yaml")
    agent = read_yaml(agent_src.path) if agent_src.path.exists() else {}
    joints = _joint_names(joint_order, src)
    if joint_order is None:
        notes.append("joint order: Isaac Lab's Go2 articulation (PhysX) order, hips then thighs then calves, each FL, "
                     "FR, RL, RR; pass --joint-order if the run used another backend or robot file")
    dt = src.number(src.get(env, "sim.dt"), "sim.dt") * src.number(src.get(env, "decimation"), "decimation")
    terms = _env_observations(src, env, map_term, notes)

    robot = src.get(env, "scene.robot")
    pose = src.per_joint(src.get(robot, "init_state.joint_pos"), "scene.robot.init_state.joint_pos", joints)
    kp, kd = _gains(src, src.get(robot, "actuators"), joints, notes)
    scale, pose = _env_action(src, env, joints, pose, terms, notes)
    raw_clip = agent.get("clip_actions")
    if not agent:
        notes.append(f"{agent_src.path}: not found; assuming clip_actions null (no clip of the raw action)")
    action = {"scale": scale, "hip_scale_reduction": 1.0,
              "clip": 0.0 if raw_clip is None else agent_src.number(raw_clip, "clip_actions"),
              "kp": kp, "kd": kd, "default_pos": dict(zip(joints, pose, strict=True))}

    run = env_yaml.resolve().parent.parent
    contract = contract_dict(name or str(agent.get("experiment_name") or f"{run.parent.name}_{run.name}"),
                         f"imported from Isaac Lab run {run.name}", dt, joints, terms, action,
                         _env_commands(src, env, terms, notes))
    activation = str((agent.get("policy") or {}).get("activation", "elu"))
    if activation in ("relu", "tanh", "elu"):
        contract["policy"]["activation"] = activation
    return contract, notes


def _env_observations(src: ConfigSource, env: dict[str, Any], map_term: dict[str, str] | None,
                      notes: list[str]) -> TermTable:
    """The policy group's terms, in vector order, with the group's history applied as Isaac Lab does."""
    group = src.get(env, "observations.policy")
    if group.get("concatenate_terms", True) is not True:
        raise src.fail("observations.policy.concatenate_terms", "expected true (masq-deploy feeds one vector)")
    if group.get("concatenate_dim", -1) not in (-1, 0):
        raise src.fail("observations.policy.concatenate_dim", f"expected -1, got {group['concatenate_dim']!r}")
    group_history = group.get("history_length")
    terms = TermTable(src, "observations.policy", map_term)
    for key, cfg in group.items():
        if key in _GROUP_SETTINGS or not isinstance(cfg, dict) or "func" not in cfg:
            continue  # a group setting, or a term set to None
        where = f"observations.policy.{key}"
        if cfg.get("modifiers"):
            raise src.fail(f"{where}.modifiers", "expected none (masq-deploy does not run observation modifiers)")
        owner = group if group_history is not None else cfg
        history, flatten = owner.get("history_length") or 0, owner.get("flatten_history_dim", True)
        if not isinstance(history, int) or history < 0:
            raise src.fail(f"{where}.history_length", f"expected a whole number >= 0, got {history!r}")
        if history > 0 and flatten is not True:
            raise src.fail(f"{where}.flatten_history_dim", "expected true with history (one flat vector)")
        terms.add(key, cfg["func"], cfg, max(history, 1))
    terms.finish()
    if group.get("enable_corruption"):
        notes.append("observation noise (enable_corruption) corrupts training observations only; not applied here")
    return terms


def _env_action(src: ConfigSource, env: dict[str, Any], joints: list[str], pose: list[float], terms: TermTable,
                notes: list[str]) -> tuple[list[float], list[float]]:
    """Per-joint action scale and the default pose, from the one JointPositionAction over all 12 joints."""
    action_terms = {k: v for k, v in src.get(env, "actions").items() if isinstance(v, dict)}
    if len(action_terms) != 1:
        raise src.fail("actions", f"expected one action term (a JointPositionAction), got {sorted(action_terms)}")
    (aname, act), = action_terms.items()
    key = f"actions.{aname}"
    if _func_name(act.get("class_type", "")) != "JointPositionAction":
        raise src.fail(f"{key}.class_type", f"expected a JointPositionAction, got {act.get('class_type')!r}")
    if act.get("chunk_length", 1) != 1 or act.get("interpolate"):
        raise src.fail(f"{key}.chunk_length", "expected 1 (one joint target per step, no interpolation)")
    order = _action_joints(src, act.get("joint_names", [".*"]), bool(act.get("preserve_order")), joints, key)
    if order != joints:
        raise src.fail(f"{key}.joint_names", f"expected the actions in the articulation's joint order {joints}, got "
                                             f"{order}")
    scale = src.per_joint(src.get(act, "scale"), f"{key}.scale", joints)
    offset = pose if act.get("use_default_offset") else src.per_joint(act.get("offset", 0.0), f"{key}.offset", joints)
    pose = offset_pose(src, f"{key}.offset", pose, offset, terms, notes)
    clip = act.get("clip")
    if clip is not None:
        if not isinstance(clip, dict):
            raise src.fail(f"{key}.clip", f"expected a {{regex: (min, max)}} mapping, got {clip!r}")
        bounds = []
        for joint in joints:  # as Isaac Lab: a joint no key matches is not clipped
            hits = [k for k in clip if src.fullmatch(k, joint, f"{key}.clip")]
            if len(hits) > 1:
                raise src.fail(f"{key}.clip", f"{joint} matches more than one key {hits}; expected at most one")
            bounds.append(src.numbers(clip[hits[0]], f"{key}.clip.{hits[0]}", 2) if hits else [-math.inf, math.inf])
        target_clip(bounds, src, f"{key}.clip", notes)
    return scale, pose


def _env_commands(src: ConfigSource, env: dict[str, Any], terms: TermTable, notes: list[str]) -> dict[str, list[Any]]:
    """The velocity commands from commands.base_velocity (its limit_ranges when it has them)."""
    base = (env.get("commands") or {}).get("base_velocity")
    key = "commands.base_velocity.ranges"
    if base is None:
        if any(t["term"] == "commands" for t in terms.terms):
            raise src.fail("commands.base_velocity", "missing, but the policy observes velocity commands")
        notes.append("commands: no commands.base_velocity; the velocity commands stay at 0")
        return command_section(None, src, key)
    if base.get("limit_ranges") is not None:
        key = "commands.base_velocity.limit_ranges"
        notes.append("commands: ranges from commands.base_velocity.limit_ranges (the curriculum's limits)")
    if base.get("heading_command"):
        notes.append("commands: training drove ang_vel_z from a heading controller (heading_command); here "
                     "ang_vel_yaw is commanded directly")
    return command_section(src.get(env, key), src, key)


def _gains(src: ConfigSource, actuators: Any, joints: list[str], notes: list[str]) -> tuple[list[float], list[float]]:
    """kp and kd per joint from the actuator groups (each joint in exactly one group)."""
    if not isinstance(actuators, dict):
        raise src.fail("scene.robot.actuators", f"expected a mapping of actuator groups, got {actuators!r}")
    gains: dict[str, list[float]] = {"stiffness": [], "damping": []}
    for joint in joints:
        groups = []
        for gname, g in actuators.items():
            exprs = g.get("joint_names_expr") if isinstance(g, dict) else None
            exprs = [exprs] if isinstance(exprs, str) else exprs or []
            if any(src.fullmatch(e, joint, f"scene.robot.actuators.{gname}.joint_names_expr") for e in exprs):
                groups.append(gname)
        if len(groups) != 1:
            raise src.fail("scene.robot.actuators", f"{joint} is in {len(groups)} actuator groups {groups}; "
                                                    "expected one")
        gname, g = groups[0], actuators[groups[0]]
        kind = _func_name(g.get("class_type", ""))
        if "ActuatorNet" in kind:
            raise src.fail(f"scene.robot.actuators.{gname}.class_type", f"{kind} is a learned actuator model; "
                           "masq-deploy drives the motors with PD gains only")
        for field in gains:
            value = g.get(field)
            key = f"scene.robot.actuators.{gname}.{field}"
            if value is None:
                raise src.fail(key, "null (the robot file's drive gains, which env.yaml does not carry); expected "
                                    "a number or a {regex: number} mapping")
            gains[field].append(src.per_joint(value, key, [joint])[0])
    for gname, g in actuators.items():
        kind = _func_name(g.get("class_type", "")) if isinstance(g, dict) else ""
        if kind and kind != "ImplicitActuator":
            notes.append(f"scene.robot.actuators.{gname}: a {kind} model in training; on the robot its stiffness and "
                         "damping become the motors' PD gains (torque limits are the firmware's)")
    return gains["stiffness"], gains["damping"]


def _action_joints(src: ConfigSource, names: Any, preserve_order: bool, joints: list[str], key: str) -> list[str]:
    """The joints an action term drives, in its order (Isaac Lab's find_joints)."""
    exprs = [names] if isinstance(names, str) else list(names or [])
    if preserve_order:
        out = []
        for e in exprs:
            out += [j for j in joints if src.fullmatch(e, j, f"{key}.joint_names") and j not in out]
        return out
    return [j for j in joints if any(src.fullmatch(e, j, f"{key}.joint_names") for e in exprs)]


def offset_pose(src: ConfigSource, key: str, pose: list[float], offset: list[float], terms: TermTable,
                 notes: list[str]) -> list[float]:
    """One default pose for both the joint observation and the action offset."""
    if all(abs(a - b) <= 1e-6 for a, b in zip(pose, offset, strict=True)):
        return pose
    if any(t["term"] == "dof_pos" for t in terms.terms):
        raise src.fail(key, f"the action offset {offset} differs from the default pose {pose} that joint_pos_rel "
                            "observes from; masq-deploy has one default pose for both")
    notes.append(f"{key}: the action offset is the default pose (the policy observes no relative joint positions)")
    return offset
