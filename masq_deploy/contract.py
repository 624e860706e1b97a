"""The policy contract: everything the control loop needs to run a policy, carried inside its ONNX file.

A user writes a *policy spec* (TOML) once per training run: what a state_dict cannot say (activation,
observation layout, leg order, action scaling, gains, gait table, commands). Export adds the network's
dimensions and stores the whole contract as JSON in the ONNX file's metadata, so a policy file is
self-describing. See README.md, "Policy spec", for the schema.

Two kinds of policy share this contract:

- ``multi_agent`` (MASQ): one actor shared by the four legs, a batch of 4 agents, each observing its own
  leg plus the shared body state; obs [4, D], actions [4, 3] (hip, thigh, calf of that agent's leg).
- ``single_agent`` (a whole-body policy: rsl_rl, legged_gym, Isaac Lab): obs [1, D], actions [1, 12] over the
  joints in the policy's joint order (leg-major by default, or any order of joint names, as Isaac Lab's
  type-grouped one).

A term may stack past frames (``history``), oldest or newest first, as the training stack did; a recurrent network
carries a GRU state (h) or an LSTM state (h and c).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

from masq_deploy.config_schema import check, from_dict, read_toml, to_dict
from masq_deploy.errors import ConfigError, ContractError

CONTRACT_VERSION = 1
LEGS = ("FL", "FR", "RL", "RR")
LEG_JOINTS = ("hip", "thigh", "calf")
#: Every joint's name, leg-major.
ALL_JOINTS = tuple(f"{leg}_{j}_joint" for leg in LEGS for j in LEG_JOINTS)
HISTORY_ORDERS = ("oldest_first", "newest_first")
HISTORY_FILLS = ("first", "zeros")
ACTIVATIONS = ("relu", "tanh", "elu", "selu", "crelu", "lrelu", "sigmoid", "identity")
ARCHITECTURES = ("mappo_rnn", "harl_rnn", "mlp", "onnx_graph", "rsl_rl_rnn", "torchscript")

#: The 15 walk-these-ways commands MASQ reuses, in order, with their observation scales and defaults.
WTW_COMMANDS = (
    # name, scale, default, min, max
    ("lin_vel_x", 2.0, 0.0, -1.0, 1.0),
    ("lin_vel_y", 2.0, 0.0, -0.6, 0.6),
    ("ang_vel_yaw", 0.25, 0.0, -1.0, 1.0),
    ("body_height", 2.0, 0.0, -0.25, 0.15),
    ("gait_frequency", 1.0, 2.0, 1.5, 4.0),
    ("gait_phase", 1.0, 0.5, 0.0, 1.0),
    ("gait_offset", 1.0, 0.0, 0.0, 1.0),
    ("gait_bound", 1.0, 0.0, 0.0, 1.0),
    ("gait_duration", 1.0, 0.5, 0.1, 0.9),
    ("footswing_height", 0.15, 0.08, 0.03, 0.35),
    ("body_pitch", 0.3, 0.0, -0.4, 0.4),
    ("body_roll", 0.3, 0.0, -0.4, 0.4),
    ("stance_width", 1.0, 0.25, 0.1, 0.45),
    ("stance_length", 1.0, 0.40, 0.35, 0.45),
    ("aux_reward_coef", 1.0, 0.0, 0.0, 1.0),
)

#: Observation terms the builder knows: name -> (size per agent for multi_agent, size for single_agent).
#: None means the term is not available for that kind. Per-leg terms cover the agent's own leg
#: (multi_agent) or all legs in leg order (single_agent).
OBS_TERMS: dict[str, tuple[int | None, int | None]] = {
    "dof_pos": (3, 12),  # q - default pose (rad)
    "dof_vel": (3, 12),  # dq (rad/s)
    "last_action": (3, 12),  # the action the policy produced at the previous step
    "last_last_action": (3, 12),  # the one before it
    "director": (1, 4),  # temporal director sin(2 pi (g + Delta_i))
    "projected_gravity": (3, 3),  # gravity direction in the body frame (unit vector)
    "base_ang_vel": (3, 3),  # body angular velocity (rad/s), body frame
    "base_lin_vel": (3, 3),  # estimated body linear velocity (m/s), body frame
    "commands": (len(WTW_COMMANDS), len(WTW_COMMANDS)),  # a prefix of the command vector, scaled
    "agent_id": (1, None),  # the agent's id value
}

#: The paper's per-leg layout, 35 dims.
MASQ_DEFAULT_OBS = (
    ("dof_pos", 3, 1.0),
    ("dof_vel", 3, 0.05),
    ("last_last_action", 3, 1.0),
    ("last_action", 3, 1.0),
    ("director", 1, 1.0),
    ("projected_gravity", 3, 1.0),
    ("commands", 15, 1.0),
    ("base_lin_vel", 3, 2.0),
    ("agent_id", 1, 1.0),
)

#: A legged_gym-style whole-body layout, 45 dims.
SINGLE_DEFAULT_OBS = (
    ("base_ang_vel", 3, 0.25),
    ("projected_gravity", 3, 1.0),
    ("commands", 3, 1.0),
    ("dof_pos", 12, 1.0),
    ("dof_vel", 12, 0.05),
    ("last_action", 12, 1.0),
)

#: walk-these-ways gaits as (phase, offset, bound); see :meth:`GaitSpec.leg_offsets`.
WTW_GAITS = {"pronk": (0.0, 0.0, 0.0), "trot": (0.5, 0.0, 0.0), "bound": (0.0, 0.5, 0.0), "pace": (0.0, 0.0, 0.5)}


@dataclasses.dataclass(kw_only=True)
class PolicySection:
    """What kind of network this is and how fast it runs."""

    #: A name shown by ``inspect`` and in run directories.
    name: str = "policy"
    #: ``multi_agent`` (MASQ: one actor shared by the legs) or ``single_agent`` (whole body).
    kind: str = dataclasses.field(default="multi_agent", metadata={"choices": ("multi_agent", "single_agent")})
    #: Hidden-layer activation; not visible in a state_dict. rsl_rl's names: an imported policy may use any of them,
    #: ``export`` builds relu, tanh and elu.
    #: Defaults to relu for multi_agent (MAPPO's default) and elu for single_agent (rsl_rl's default).
    activation: str | None = dataclasses.field(default=None, metadata={"choices": ACTIVATIONS})
    #: Policy period (s): one action per dt; the command loop runs faster and holds the target.
    dt: float = dataclasses.field(default=0.02, metadata={"min": 0.001, "max": 1.0})
    #: Leg order of the agents (multi_agent) or of the action vector (single_agent).
    leg_order: list[str] = dataclasses.field(default_factory=lambda: list(LEGS), metadata={"length": 4})
    #: The 12 joints in the order of the policy's joint terms and actions, as SDK joint names (single_agent only);
    #: unset: leg-major, legs in ``leg_order``, each hip, thigh, calf.
    joint_order: list[str] | None = dataclasses.field(default=None, metadata={"length": 12})
    #: Agent id value fed to each agent, in leg order (multi_agent only).
    agent_ids: list[float] = dataclasses.field(default_factory=lambda: [0.0, 1.0, 2.0, 3.0], metadata={"length": 4})
    #: Free text.
    description: str = ""

    def ticks_per_step(self, command_hz: float) -> int:
        """Command ticks per policy step on a loop of ``command_hz``: dt in ticks, rounded, at least one."""
        return max(1, round(self.dt * command_hz))

    def __post_init__(self) -> None:
        if self.activation is None:
            self.activation = "relu" if self.kind == "multi_agent" else "elu"
        check(
            sorted(self.leg_order) == sorted(LEGS), "leg_order", f"a permutation of {list(LEGS)}, got {self.leg_order}"
        )
        if self.joint_order is not None:
            check(self.kind == "single_agent", "joint_order",
                  "no joint_order for a multi_agent policy (each agent is one leg: hip, thigh, calf)")
            unknown = [n for n in self.joint_order if n not in ALL_JOINTS]
            check(not unknown, "joint_order", f"joint names like 'FL_hip_joint' (legs {list(LEGS)}, joints "
                  f"{list(LEG_JOINTS)}), got {unknown}")
            check(len(set(self.joint_order)) == 12, "joint_order", "each of the 12 joints once")


@dataclasses.dataclass(kw_only=True)
class ObsTerm:
    """One named observation term."""

    #: Term name, one of :data:`OBS_TERMS`.
    term: str = dataclasses.field(metadata={"choices": tuple(OBS_TERMS)})
    #: Number of values; defaults to the term's natural size for the policy kind.
    size: int | None = dataclasses.field(default=None, metadata={"min": 1})
    #: Multiplier applied after the offset; one number, or one per value.
    scale: float | list[float] = 1.0
    #: Clip of the scaled values to [-clip, clip]; 0 means no clip.
    clip: float = dataclasses.field(default=0.0, metadata={"min": 0.0})
    #: Clip the raw values, then scale (Isaac Lab's order); by default scale, then clip (legged_gym's).
    clip_first: bool = False
    #: Frames of this term in the vector: the newest and the ones before it, one per policy step.
    history: int = dataclasses.field(default=1, metadata={"min": 1, "max": 100})
    #: Order of the frames: ``oldest_first`` (Isaac Lab) or ``newest_first``.
    history_order: str = dataclasses.field(default="oldest_first", metadata={"choices": HISTORY_ORDERS})
    #: The frames before the first after a reset: ``first`` (each slot holds the first frame, as Isaac Lab's
    #: circular buffer) or ``zeros``.
    history_fill: str = dataclasses.field(default="first", metadata={"choices": HISTORY_FILLS})

    def scales(self) -> list[float]:
        """The scale expanded to one value per element."""
        assert self.size is not None
        return [float(self.scale)] * self.size if isinstance(self.scale, float) else list(self.scale)

    @property
    def width(self) -> int:
        """Values of this term in the vector: ``size`` per frame, ``history`` frames."""
        assert self.size is not None
        return self.size * self.history


@dataclasses.dataclass(kw_only=True)
class ActionSection:
    """How an action becomes joint targets: q_des = default + scale * clip(action).

    Per-joint lists (12 values) follow the policy's joint order (:meth:`PolicyContract.policy_joint_names`).
    """

    #: Action scale (rad per unit action): one value, or 12 (one per joint).
    scale: float | list[float] = dataclasses.field(default=0.25, metadata={"min": 0.0})
    #: Extra factor on the hip joints' scale (walk-these-ways uses 0.5).
    hip_scale_reduction: float = dataclasses.field(default=1.0, metadata={"min": 0.0, "max": 1.0})
    #: Actions are clipped to [-clip, clip] before scaling; 0 means no clip.
    clip: float = dataclasses.field(default=100.0, metadata={"min": 0.0})
    #: Stiffness (N m/rad): one value, [hip, thigh, calf], or 12 (one per joint).
    kp: float | list[float] = 20.0
    #: Damping (N m s/rad): one value, [hip, thigh, calf], or 12 (one per joint).
    kd: float | list[float] = 0.5
    #: Default joint angles (rad) the actions are offsets from: per leg [hip, thigh, calf], or per joint name.
    default_pos: dict[str, list[float] | float] = dataclasses.field(
        default_factory=lambda: {
            "FL": [0.1, 0.8, -1.5],
            "FR": [-0.1, 0.8, -1.5],
            "RL": [0.1, 1.0, -1.5],
            "RR": [-0.1, 1.0, -1.5],
        }
    )

    def __post_init__(self) -> None:
        per_leg = sorted(self.default_pos) == sorted(LEGS)
        check(per_leg or sorted(self.default_pos) == sorted(ALL_JOINTS), "default_pos",
              f"one entry per leg {list(LEGS)} or per joint (12 names like 'FL_hip_joint'), "
              f"got {sorted(self.default_pos)}")
        for key, v in self.default_pos.items():
            if per_leg:
                check(isinstance(v, list) and len(v) == 3, f"default_pos.{key}", "3 values [hip, thigh, calf], got "
                      f"{len(v) if isinstance(v, list) else 'one number'}")
            else:
                check(isinstance(v, float), f"default_pos.{key}", "one number (rad)")
        check(isinstance(self.scale, float) or len(self.scale) == 12, "scale", "one number or 12 values (per joint)")
        for key in ("kp", "kd"):
            v = getattr(self, key)
            check(isinstance(v, float) or len(v) in (3, 12), key,
                  "one number, 3 values [hip, thigh, calf] or 12 (per joint)")

    def joint_pose(self) -> dict[str, float]:
        """The default angle of each joint, by SDK joint name."""
        if sorted(self.default_pos) == sorted(ALL_JOINTS):
            return {name: float(v) for name, v in self.default_pos.items()}  # type: ignore[arg-type]
        return {f"{leg}_{j}_joint": float(v[i])  # type: ignore[index]
                for leg, v in self.default_pos.items() for i, j in enumerate(LEG_JOINTS)}

    def per_joint(self, key: str, joints: list[str]) -> list[float]:
        """``scale``, ``kp`` or ``kd`` for each of ``joints`` (names, the policy's joint order).

        A scale of one number takes ``hip_scale_reduction`` on the hips; three values apply per joint type.
        """
        v = getattr(self, key)
        kinds = [n.split("_")[1] for n in joints]
        if isinstance(v, float):
            reduce = self.hip_scale_reduction if key == "scale" else 1.0
            return [v * reduce if k == "hip" else v for k in kinds]
        if len(v) == 3:
            return [float(v[LEG_JOINTS.index(k)]) for k in kinds]
        return [float(x) for x in v]


@dataclasses.dataclass(kw_only=True)
class GaitSpec:
    """One gait of the temporal director.

    Leg phases follow walk-these-ways: FL = g + phase + offset + bound, FR = g + offset, RL = g + bound,
    RR = g + phase, with the clock g advancing by dt * frequency each policy step. ``offsets`` overrides
    those per leg (the paper's Delta_i). A leg is expected in stance while its phase (mod 1) < duration.
    """

    #: Stepping frequency k (Hz).
    frequency: float = dataclasses.field(default=2.0, metadata={"min": 0.0, "max": 10.0})
    phase: float = dataclasses.field(default=0.5, metadata={"min": 0.0, "max": 1.0})
    offset: float = dataclasses.field(default=0.0, metadata={"min": 0.0, "max": 1.0})
    bound: float = dataclasses.field(default=0.0, metadata={"min": 0.0, "max": 1.0})
    #: Stance fraction of the cycle.
    duration: float = dataclasses.field(default=0.5, metadata={"min": 0.05, "max": 0.95})
    #: Per-leg phase offsets Delta_i (cycles), overriding phase/offset/bound for the director.
    offsets: dict[str, float] | None = None

    def __post_init__(self) -> None:
        if self.offsets is not None:
            check(sorted(self.offsets) == sorted(LEGS), "offsets", f"one value per leg {list(LEGS)}")

    def leg_offsets(self) -> dict[str, float]:
        """Delta_i per leg name (cycles, in [0, 1))."""
        if self.offsets is not None:
            return {leg: self.offsets[leg] % 1.0 for leg in LEGS}
        p, o, b = self.phase, self.offset, self.bound
        return {"FL": (p + o + b) % 1.0, "FR": o % 1.0, "RL": b % 1.0, "RR": p % 1.0}


def _default_gaits() -> dict[str, GaitSpec]:
    return {name: GaitSpec(phase=p, offset=o, bound=b) for name, (p, o, b) in WTW_GAITS.items()}


@dataclasses.dataclass(kw_only=True)
class GaitSection:
    """The gait table and the gait a run starts with."""

    default: str = "trot"
    table: dict[str, GaitSpec] = dataclasses.field(default_factory=_default_gaits)

    def __post_init__(self) -> None:
        check(self.default in self.table, "default", f"one of the gaits in gait.table {sorted(self.table)}")


@dataclasses.dataclass(kw_only=True)
class CommandsSection:
    """The command vector: names in observation order, defaults, observation scales and clips."""

    names: list[str] = dataclasses.field(default_factory=lambda: [c[0] for c in WTW_COMMANDS])
    scales: list[float] = dataclasses.field(default_factory=lambda: [c[1] for c in WTW_COMMANDS])
    defaults: list[float] = dataclasses.field(default_factory=lambda: [c[2] for c in WTW_COMMANDS])
    min: list[float] = dataclasses.field(default_factory=lambda: [c[3] for c in WTW_COMMANDS])
    max: list[float] = dataclasses.field(default_factory=lambda: [c[4] for c in WTW_COMMANDS])

    def __post_init__(self) -> None:
        check(len(set(self.names)) == len(self.names), "names", "distinct names")
        for key in ("scales", "defaults", "min", "max"):
            n = len(getattr(self, key))
            check(n == len(self.names), key, f"a list of {len(self.names)} values (one per entry of names), got {n}")
        for i, (lo, hi, d) in enumerate(zip(self.min, self.max, self.defaults, strict=True)):
            check(lo <= hi, f"min[{i}]", f"min <= max for {self.names[i]}, got {lo} > {hi}")
            check(lo <= d <= hi, f"defaults[{i}]", f"a value inside [{lo}, {hi}] for {self.names[i]}, got {d}")


@dataclasses.dataclass(kw_only=True)
class NetworkSection:
    """The network's dimensions; filled in by export from the checkpoint."""

    #: ``mappo_rnn`` (MAPPO R_Actor with GRU), ``harl_rnn``, ``mlp`` (rsl_rl), or an imported network:
    #: ``onnx_graph`` (Isaac Lab, unitree_rl_lab), ``rsl_rl_rnn``, ``torchscript`` (legged_gym).
    architecture: str = dataclasses.field(metadata={"choices": ARCHITECTURES})
    obs_dim: int = dataclasses.field(metadata={"min": 1})
    act_dim: int = dataclasses.field(metadata={"min": 1})
    hidden: list[int]
    #: Recurrent layers; 0 for a feed-forward policy (then the ONNX file has no h_in/h_out).
    recurrent_n: int = dataclasses.field(default=0, metadata={"min": 0})
    rnn_hidden: int = dataclasses.field(default=0, metadata={"min": 0})
    #: ``gru`` (state h: h_in -> h_out) or ``lstm`` (states h and c: h_in, c_in -> h_out, c_out).
    rnn_type: str = dataclasses.field(default="gru", metadata={"choices": ("gru", "lstm")})

    def state_names(self) -> tuple[tuple[str, str], ...]:
        """The graph's recurrent (input, output) name pairs: none, h, or h and c."""
        if self.recurrent_n == 0:
            return ()
        return (("h_in", "h_out"), ("c_in", "c_out")) if self.rnn_type == "lstm" else (("h_in", "h_out"),)


@dataclasses.dataclass(kw_only=True)
class PolicyContract:
    """A policy spec, and once exported, the full contract inside the ONNX file."""

    policy: PolicySection = dataclasses.field(default_factory=PolicySection)
    observation: list[ObsTerm] = dataclasses.field(default_factory=list)
    #: Clip of the whole observation to [-obs_clip, obs_clip] after scaling; 0 means no clip.
    obs_clip: float = dataclasses.field(default=100.0, metadata={"min": 0.0})
    action: ActionSection = dataclasses.field(default_factory=ActionSection)
    gait: GaitSection = dataclasses.field(default_factory=GaitSection)
    commands: CommandsSection = dataclasses.field(default_factory=CommandsSection)
    network: NetworkSection | None = None
    #: Format version of the contract.
    version: int = CONTRACT_VERSION

    def __post_init__(self) -> None:
        multi = self.policy.kind == "multi_agent"
        if not self.observation:
            layout = MASQ_DEFAULT_OBS if multi else SINGLE_DEFAULT_OBS
            self.observation = [ObsTerm(term=t, size=s, scale=float(sc)) for t, s, sc in layout]
        seen = set()
        for i, term in enumerate(self.observation):
            key = f"observation[{i}]"
            natural = OBS_TERMS[term.term][0 if multi else 1]
            check(
                natural is not None,
                f"{key}.term",
                f"a term available to a {self.policy.kind} policy, got {term.term!r}",
            )
            check(term.term not in seen, f"{key}.term", f"each term once, got {term.term!r} twice")
            seen.add(term.term)
            if term.term == "commands":
                natural = len(self.commands.names)
                term.size = term.size or natural
                check(term.size <= natural, f"{key}.size", f"at most {natural} commands, got {term.size}")
            else:
                term.size = term.size or natural
                check(
                    term.size == natural,
                    f"{key}.size",
                    f"{natural} for {term.term!r} ({self.policy.kind}), got {term.size}",
                )
            if isinstance(term.scale, list):
                check(len(term.scale) == term.size, f"{key}.scale", f"one number or {term.size} values")
        check(self.version == CONTRACT_VERSION, "version", f"{CONTRACT_VERSION}, got {self.version}")
        if self.network is not None:
            check(
                self.network.obs_dim == self.obs_dim,
                "network.obs_dim",
                f"the observation layout's size {self.obs_dim}, got {self.network.obs_dim}",
            )
            check(
                self.network.act_dim == self.act_dim,
                "network.act_dim",
                f"{self.act_dim} for a {self.policy.kind} policy, got {self.network.act_dim}",
            )

    # ---- derived shapes -------------------------------------------------------------------------------
    @property
    def multi_agent(self) -> bool:
        """True for a MASQ policy (a batch of one agent per leg)."""
        return self.policy.kind == "multi_agent"

    @property
    def num_agents(self) -> int:
        """Rows of the obs/action arrays: 4 legs, or 1 whole body."""
        return 4 if self.multi_agent else 1

    @property
    def obs_dim(self) -> int:
        """Observation size per agent, every frame of every term."""
        return sum(t.width for t in self.observation)

    @property
    def act_dim(self) -> int:
        """Action size per agent."""
        return 3 if self.multi_agent else 12

    def term_slices(self) -> dict[str, slice]:
        """Where each term lies in an agent's observation vector (all its frames)."""
        out, start = {}, 0
        for t in self.observation:
            out[t.term] = slice(start, start + t.width)
            start += t.width
        return out

    def policy_joint_names(self) -> list[str]:
        """The 12 joints in the policy's order: ``joint_order``, or legs in leg_order, each hip, thigh, calf."""
        if self.policy.joint_order is not None:
            return list(self.policy.joint_order)
        return [f"{leg}_{j}_joint" for leg in self.policy.leg_order for j in LEG_JOINTS]

    def default_pose(self) -> list[float]:
        """The default joint angles (rad) in the policy's joint order."""
        pose = self.action.joint_pose()
        return [pose[n] for n in self.policy_joint_names()]

    def joint_values(self, key: str) -> list[float]:
        """``action.scale``, ``action.kp`` or ``action.kd`` per joint, in the policy's joint order."""
        return self.action.per_joint(key, self.policy_joint_names())

    def leg_phase_offsets(self, gait: str) -> list[float]:
        """Delta_i of a gait, in the policy's leg order."""
        offsets = self.gait.table[gait].leg_offsets()
        return [offsets[leg] for leg in self.policy.leg_order]

    # ---- (de)serialisation ----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain values, with defaults resolved."""
        return to_dict(self)

    def to_json(self) -> str:
        """The contract as compact JSON, as stored in the ONNX metadata."""
        return json.dumps(self.to_dict(), separators=(",", ":"))

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str) -> PolicyContract:
        """Build and validate a contract from plain values."""
        return from_dict(cls, data, source)

    @classmethod
    def from_json(cls, text: str, source: str) -> PolicyContract:
        """Parse a contract stored as JSON (in an ONNX file's metadata)."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ContractError(f"{source}: the policy contract is not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise ContractError(f"{source}: the policy contract is not a JSON object")
        try:
            return cls.from_dict(data, source)
        except ConfigError as exc:
            raise ContractError(str(exc)) from None


def load_policy_spec(path: str | Path) -> PolicyContract:
    """Load a policy spec file (TOML) written by the user for one training run."""
    return PolicyContract.from_dict(read_toml(path), str(path))


def format_values(v: float | list[float]) -> str:
    """A contract value as written in messages and tables: ``0.25``, or ``[20, 20, 40]``."""
    return f"{v:g}" if isinstance(v, (int, float)) else "[" + ", ".join(f"{x:g}" for x in v) + "]"


def director_values(offsets: list[float], clock: float) -> list[float]:
    """The temporal director sin(2 pi (g + Delta_i)) for each leg, at gait clock g (cycles)."""
    return [math.sin(2.0 * math.pi * (clock + d)) for d in offsets]
