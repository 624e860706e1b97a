"""Robot configuration (firmware_configs/<robot>.toml): typed, validated, units in comments.

Every array over joints is in SDK (motor) order. Loading fails with one line that names the file, the
key and what was expected.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from pathlib import Path
from typing import Any

from masq_deploy.config_estimator import EstimatorConfig
from masq_deploy.config_health import HealthConfig
from masq_deploy.config_overrides import apply_overrides
from masq_deploy.config_schema import check, from_dict, read_toml, to_dict, toml_value
from masq_deploy.errors import ConfigError

NUM_JOINTS = 12
_J = {"length": NUM_JOINTS}


def _per_joint(hip: float, front_thigh: float, rear_thigh: float, calf: float) -> tuple[float, ...]:
    """One value per joint in SDK order (FR, FL, RR, RL; each hip, thigh, calf)."""
    front, rear = (hip, front_thigh, calf), (hip, rear_thigh, calf)
    return front + front + rear + rear


# ---- Hard bounds ---------------------------------------------------------------------------------------------------
# Every bound on a robot-config value lives here, with its source or reason. A file outside them does not load: no
# config can switch a safety check off (a 1e9 s watchdog, a tilt limit past pi/2, a damping mode with no damping).
# Figures of the Go2 are those of shared/GO2_FACTS.md (Unitree's go2 description, the newer of the two).

#: Mechanical joint ranges of the Go2 (rad), SDK order: hip +-1.0472; front thigh -1.5708..3.4907, rear thigh
#: -0.5236..4.5379; calf -2.7227..-0.83776.
GO2_POS_MIN = _per_joint(-1.0472, -1.5708, -0.5236, -2.7227)
GO2_POS_MAX = _per_joint(1.0472, 3.4907, 4.5379, -0.83776)
#: Motor speed limits (rad/s): hip and thigh 30.1, calf 15.70.
GO2_VEL_MAX = _per_joint(30.1, 30.1, 30.1, 15.70)
#: Motor peak torques (N m): hip and thigh 23.7, calf 45.43.
GO2_TAU_MAX = _per_joint(23.7, 23.7, 23.7, 45.43)
#: The fastest Go2 motor (rad/s): a joint target may move no faster than this, so max_target_step * command_hz is
#: held to it. A target that runs ahead of what any motor can follow only stores up PD error, i.e. torque.
MAX_TARGET_SPEED = max(GO2_VEL_MAX)


@dataclasses.dataclass(frozen=True)
class Bound:
    """A hard bound on one config value: ``min``/``max`` inclusive, ``above``/``below`` exclusive.

    A bound on a list of numbers holds every element; a tuple bound holds element ``i`` to entry ``i``.
    """

    min: float | tuple[float, ...] | None = None
    max: float | tuple[float, ...] | None = None
    above: float | None = None
    below: float | None = None
    #: Unit of the value, for messages.
    unit: str = ""
    #: Where the bound comes from, or why a safety engineer would hold it.
    why: str = ""

    def meta(self) -> dict:
        """The field metadata of :mod:`masq_deploy.config_schema` for this bound."""
        return {k: getattr(self, k) for k in ("min", "max", "above", "below") if getattr(self, k) is not None}

    def admits(self, value: float) -> bool:
        """Whether a scalar ``value`` is inside this bound (only for scalar bounds)."""
        return (
            math.isfinite(value)
            and (self.min is None or value >= self.min)
            and (self.max is None or value <= self.max)
            and (self.above is None or value > self.above)
            and (self.below is None or value < self.below)
        )

    def describe(self) -> str:
        """The bound as an interval, e.g. ``(0, 0.1] s`` (only for scalar bounds)."""
        lo = f"[{self.min:g}" if self.min is not None else f"({self.above:g}" if self.above is not None else "(-inf"
        hi = f"{self.max:g}]" if self.max is not None else f"{self.below:g})" if self.below is not None else "inf)"
        return f"{lo}, {hi}" + (f" {self.unit}" if self.unit else "")


#: Bounds on robot-config keys (dotted, as in the file) and on policy-contract values checked against the robot
#: (``action.*``, ``commands.*``: see :func:`masq_deploy.safety.checks.check_contract`).
BOUNDS: dict[str, Bound] = {
    "joints.pos_min": Bound(
        min=GO2_POS_MIN, unit="rad", why="a limit past the mechanical range lets a target drive the joint into its stop"
    ),
    "joints.pos_max": Bound(
        max=GO2_POS_MAX, unit="rad", why="a limit past the mechanical range lets a target drive the joint into its stop"
    ),
    "joints.vel_max": Bound(
        above=0.0, max=GO2_VEL_MAX, unit="rad/s", why="the velocity fault must trip at or below the motor's speed"
    ),
    "joints.tau_max": Bound(
        above=0.0, max=GO2_TAU_MAX, unit="N m", why="the torque clamp must never allow more than the motor's peak"
    ),
    # Walking gains: published Go2 policies train with kp 20-40 and kd 0.5-1 (legged_gym 20/0.5, walk-these-ways
    # 25/0.6, the bundled reference 40/1); Unitree's stand-up example uses 60/5. At kp 100 a 0.25 rad error already
    # asks for more than the hip's 23.7 N m; kd above 10 turns dq noise into torque chatter; zero is a limp leg.
    "gains.kp": Bound(above=0.0, max=100.0, unit="N m/rad", why="Go2 stiffness in use: 20 to 60"),
    "gains.kd": Bound(above=0.0, max=10.0, unit="N m s/rad", why="Go2 damping in use: 0.5 to 5"),
    "gains.stand_kp": Bound(above=0.0, max=100.0, unit="N m/rad", why="Go2 stiffness in use: 20 to 60"),
    "gains.stand_kd": Bound(above=0.0, max=10.0, unit="N m s/rad", why="Go2 damping in use: 0.5 to 5"),
    # DAMPING is kp 0 and this kd: it must slow the fall. Standing, each knee carries about 5 N m (37 N per foot,
    # 0.137 m from knee to foot) and the trunk drops 0.137 m per radian of knee: kd 1 lets it sink at about 0.7 m/s,
    # kd 3 (packaged) at about 0.25 m/s; below 1 it nears the 2 m/s of a free fall from standing height.
    "gains.damping_kd": Bound(min=1.0, max=10.0, unit="N m s/rad", why="below 1 DAMPING is close to limp"),
    # PASSIVE is meant limp (the robot is on the floor): 0 is allowed; above the damping range it is not passive.
    "gains.passive_kd": Bound(min=0.0, max=10.0, unit="N m s/rad", why="passive: limp, at most lightly damped"),
    "rates.command_hz": Bound(min=1, max=2000, unit="Hz", why="the Go2 streams LowState at 500 Hz"),
    # DDSI-RTPS port mapping (7400 + 250 * domain + offsets) leaves no UDP port above domain 232.
    "dds.domain": Bound(min=0, max=232, why="CycloneDDS domain ids are 0..232"),
    "safety.joint_margin": Bound(min=0.0, max=0.5, unit="rad", why="a margin above 0.5 rad eats the joint's range"),
    "safety.max_target_step": Bound(
        above=0.0, unit="rad", why=f"with rates.command_hz, a target speed of at most {MAX_TARGET_SPEED} rad/s"
    ),
    # Pitch from arcsin never exceeds pi/2: a limit at or past it turns the tilt check off.
    "safety.tilt_limit": Bound(above=0.0, below=math.pi / 2, unit="rad", why="pitch never exceeds pi/2"),
    # The velocity fault trips at vel_max * factor: above 1 the motors may run past their rated speed unnoticed.
    "safety.velocity_limit_factor": Bound(above=0.0, max=1.0, why="trip at or below the motor's rated speed"),
    # The packaged watchdog is 20 ms: 10 frames of the robot's 500 Hz LowState stream. It is the only one: Unitree
    # documents no LowCmd watchdog on the robot (assume it holds the last command). Without fresh state the policy
    # steps blind on its last observation. 100 ms is five times the packaged value, 50 frames, 5 policy steps and
    # less than half the 0.25 s swing of a 2 Hz trot: room for a stalling host, never a whole blind step.
    "safety.state_timeout_s": Bound(above=0.0, max=0.1, unit="s", why="packaged 20 ms; at most 5 blind policy steps"),
    # A lost operator's last velocity command goes on this long: at 1 m/s, 1 s is 1 m walked unattended.
    "safety.operator_timeout_s": Bound(above=0.0, max=1.0, unit="s", why="a lost operator's command lasts this long"),
    # STAND from lying moves a calf 1.15 rad and lifts the trunk about 0.2 m: in 0.5 s (a quarter of the packaged
    # 2 s) that is already 2.3 rad/s on average; a shorter ramp is a jump. Longer than 10 s protects nothing.
    "safety.stand_duration_s": Bound(min=0.5, max=10.0, unit="s", why="a shorter STAND is a jump"),
    "safety.sit_duration_s": Bound(min=0.5, max=10.0, unit="s", why="a shorter SIT is a drop"),
    "heading.gain": Bound(min=0.0, max=10.0, unit="(rad/s)/rad", why="a heading correction, not a yaw controller"),
    "heading.max_correction": Bound(min=0.0, max=2.0, unit="rad/s", why="the correction stays small"),
    "heading.leash": Bound(min=0.0, max=math.pi, unit="rad", why="half a turn at most"),
    "velocity.gain": Bound(min=0.0, max=5.0, unit="1/s", why="a slow trim on the command, not a velocity controller"),
    "velocity.max_correction": Bound(min=0.0, max=0.5, unit="m/s", why="the correction stays small"),
    "velocity.lag_s": Bound(min=0.0, max=2.0, unit="s", why="a policy follows a new command within a stride or two"),
    "velocity.leak": Bound(min=0.0, max=1.0, unit="1/s", why="a correction fades over a second or more"),
    "velocity.max_speed": Bound(min=0.0, max=5.0, unit="m/s", why="a trim at walking speeds, not past them"),
    # Policy contract values, checked against this robot before anything moves. legged_gym's Go2, walk-these-ways and
    # the bundled and example policies train with an action scale of 0.25 rad: 0.5 is twice that.
    "action.scale": Bound(above=0.0, max=0.5, unit="rad per unit action", why="twice the usual Go2 scale, 0.25"),
    # Velocity command ranges: twice what the bundled and example Go2 policies train on (1 m/s, 0.6 m/s, 1 rad/s).
    # body_pitch and body_roll commands must also stay inside safety.tilt_limit (checked with the contract).
    "commands.lin_vel_x": Bound(min=-2.0, max=2.0, unit="m/s", why="twice the example policies' range"),
    "commands.lin_vel_y": Bound(min=-1.0, max=1.0, unit="m/s", why="about twice the example policies' range"),
    "commands.ang_vel_yaw": Bound(min=-2.0, max=2.0, unit="rad/s", why="twice the example policies' range"),
}


def _bound(key: str, **extra: object) -> dict:
    """Field metadata for the config key ``key``: its entry of :data:`BOUNDS`, plus ``extra``."""
    return {**BOUNDS[key].meta(), **extra}

#: Where firmware configs live: $MASQ_DEPLOY_CONFIG_DIR, else the package's firmware_configs/ (the repository's
#: top-level firmware_configs/, which a wheel carries as package data).
_PACKAGED_CONFIGS = (Path(__file__).parent / "firmware_configs").resolve()
CONFIG_DIR = Path(os.environ.get("MASQ_DEPLOY_CONFIG_DIR", _PACKAGED_CONFIGS))


@dataclasses.dataclass(kw_only=True, frozen=True)
class RobotSection:
    """Identity and joint naming of the robot."""

    #: Robot name, as passed to ``--robot``.
    name: str
    #: Joint names in SDK (motor) order.
    joint_names: list[str] = dataclasses.field(metadata=_J)
    #: Leg names in SDK order; foot_force[i] on the wire belongs to legs[i].
    legs: list[str] = dataclasses.field(metadata={"length": 4})
    #: Motor slots on the wire; the first len(joint_names) are used.
    num_motor_slots: int = dataclasses.field(default=20, metadata={"min": NUM_JOINTS})
    #: Per-robot override files applied over this file (set by the loader: :mod:`masq_deploy.config_overrides`).
    overrides: list[str] = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
        check(len(set(self.joint_names)) == NUM_JOINTS, "joint_names", "12 distinct names")
        check(len(set(self.legs)) == 4, "legs", "4 distinct leg names")
        for i, name in enumerate(self.joint_names):
            check(
                name.split("_")[0] == self.legs[i // 3],
                f"joint_names[{i}]",
                f"a joint of leg {self.legs[i // 3]} (three joints per leg, legs in the order of 'legs'), got {name!r}",
            )


@dataclasses.dataclass(kw_only=True, frozen=True)
class JointMapSection:
    """The explicit map between the training code's joint order and the SDK's."""

    #: Joint names in the order most training code uses (FL, FR, RL, RR).
    policy_joint_names: list[str] = dataclasses.field(metadata=_J)
    #: policy index i -> SDK index (a permutation of 0..11).
    policy_to_sdk: list[int] = dataclasses.field(metadata={**_J, "min": 0, "max": NUM_JOINTS - 1})

    def __post_init__(self) -> None:
        check(
            sorted(self.policy_to_sdk) == list(range(NUM_JOINTS)),
            "policy_to_sdk",
            f"a permutation of 0..11, got {self.policy_to_sdk}",
        )


#: The named rest poses of a robot config (:meth:`JointsSection.rest_pose`): "lying", as the robot is powered on,
#: and "standing", the default pose.
REST_POSES = ("lying", "standing")


@dataclasses.dataclass(kw_only=True, frozen=True)
class JointsSection:
    """Poses and limits, SDK order."""

    #: Default standing pose (rad).
    default_pos: list[float] = dataclasses.field(metadata=_J)
    #: Lying pose after power-up (rad).
    lying_pos: list[float] = dataclasses.field(metadata=_J)
    #: Lower position limits (rad).
    pos_min: list[float] = dataclasses.field(metadata=_bound("joints.pos_min", **_J))
    #: Upper position limits (rad).
    pos_max: list[float] = dataclasses.field(metadata=_bound("joints.pos_max", **_J))
    #: Velocity limits (rad/s).
    vel_max: list[float] = dataclasses.field(metadata=_bound("joints.vel_max", **_J))
    #: Torque limits (N m).
    tau_max: list[float] = dataclasses.field(metadata=_bound("joints.tau_max", **_J))

    def __post_init__(self) -> None:
        for i, (lo, hi) in enumerate(zip(self.pos_min, self.pos_max, strict=True)):
            check(lo < hi, f"pos_min[{i}]", f"pos_min < pos_max, got min {lo} >= max {hi}")
        for key in ("default_pos", "lying_pos"):
            for i, q in enumerate(getattr(self, key)):
                check(
                    self.pos_min[i] <= q <= self.pos_max[i],
                    f"{key}[{i}]",
                    f"a value inside [{self.pos_min[i]}, {self.pos_max[i]}], got {q}",
                )

    def rest_pose(self, name: str) -> list[float]:
        """The joint angles (rad, SDK order) of a named rest pose, one of :data:`REST_POSES`.

        Raises:
            ValueError: Another name.
        """
        if name not in REST_POSES:
            raise ValueError(f"pose must be one of {', '.join(REST_POSES)}, got {name!r}")
        return self.lying_pos if name == "lying" else self.default_pos


@dataclasses.dataclass(kw_only=True, frozen=True)
class GainsSection:
    """PD gains (N m/rad, N m s/rad)."""

    kp: float = dataclasses.field(metadata=_bound("gains.kp"))
    kd: float = dataclasses.field(metadata=_bound("gains.kd"))
    stand_kp: float = dataclasses.field(metadata=_bound("gains.stand_kp"))
    stand_kd: float = dataclasses.field(metadata=_bound("gains.stand_kd"))
    damping_kd: float = dataclasses.field(metadata=_bound("gains.damping_kd"))
    passive_kd: float = dataclasses.field(metadata=_bound("gains.passive_kd"))


@dataclasses.dataclass(kw_only=True, frozen=True)
class RatesSection:
    """Loop rate (Hz). The policy's own rate is its contract's ``dt``: the policy was trained at it."""

    command_hz: int = dataclasses.field(metadata=_bound("rates.command_hz"))


@dataclasses.dataclass(kw_only=True, frozen=True)
class DdsSection:
    """DDS link to the robot."""

    domain: int = dataclasses.field(metadata=_bound("dds.domain"))
    interface: str
    lowcmd_topic: str
    lowstate_topic: str
    sportstate_topic: str
    wireless_topic: str
    motion_switcher_service: str
    state_timeout_s: float = dataclasses.field(metadata={"min": 0.0})
    rpc_timeout_s: float = dataclasses.field(metadata={"min": 0.0})


@dataclasses.dataclass(kw_only=True, frozen=True)
class SafetySection:
    """Safety limits and watchdogs applied by the supervisor every tick."""

    #: Margin inside the joint limits for targets (rad).
    joint_margin: float = dataclasses.field(metadata=_bound("safety.joint_margin"))
    #: Largest target change per command tick (rad).
    max_target_step: float = dataclasses.field(metadata=_bound("safety.max_target_step"))
    #: Roll/pitch limit (rad) that latches DAMPING.
    tilt_limit: float = dataclasses.field(metadata=_bound("safety.tilt_limit"))
    #: Fraction of vel_max that latches DAMPING.
    velocity_limit_factor: float = dataclasses.field(metadata=_bound("safety.velocity_limit_factor"))
    #: Longest silence of the state stream (s) before DAMPING.
    state_timeout_s: float = dataclasses.field(metadata=_bound("safety.state_timeout_s"))
    #: Longest silence of the operator (s) before the velocity command goes to zero.
    operator_timeout_s: float = dataclasses.field(metadata=_bound("safety.operator_timeout_s"))
    #: STAND interpolation time (s).
    stand_duration_s: float = dataclasses.field(metadata=_bound("safety.stand_duration_s"))
    #: SIT interpolation time (s).
    sit_duration_s: float = dataclasses.field(metadata=_bound("safety.sit_duration_s"))


@dataclasses.dataclass(kw_only=True, frozen=True)
class HeadingSection:
    """Heading hold in POLICY (see :mod:`masq_deploy.runtime.heading`)."""

    #: Hold the heading in POLICY. Off: the operator's yaw rate goes to the policy unchanged.
    hold: bool = True
    #: Yaw-rate correction per radian of heading error ((rad/s)/rad).
    gain: float = dataclasses.field(default=1.0, metadata=_bound("heading.gain"))
    #: Largest correction added to the operator's yaw rate (rad/s).
    max_correction: float = dataclasses.field(default=0.3, metadata=_bound("heading.max_correction"))
    #: Largest heading error kept (rad); the reference is pulled back to within it of the measured heading.
    leash: float = dataclasses.field(default=0.3, metadata=_bound("heading.leash"))
    #: Gaits (names of the policy's gait table) the hold acts in; in any other the yaw rate goes through, and the
    #: reference starts afresh on the way back. Only gaits that follow a yaw command belong here.
    gaits: list[str] = dataclasses.field(default_factory=lambda: ["trot"])

    def __post_init__(self) -> None:
        check(not self.hold or self.gain > 0.0, "gain", "a value > 0 while heading.hold is true")


@dataclasses.dataclass(kw_only=True, frozen=True)
class VelocitySection:
    """Velocity hold in POLICY (see :mod:`masq_deploy.runtime.velocity_hold`)."""

    #: Hold the planar velocity in POLICY. Off: the operator's vx and vy go to the policy unchanged.
    hold: bool = False
    #: Correction per metre the estimated velocity has fallen short of the expected command (1/s).
    gain: float = dataclasses.field(default=1.0, metadata=_bound("velocity.gain"))
    #: Largest correction added to the operator's vx or vy (m/s).
    max_correction: float = dataclasses.field(default=0.2, metadata=_bound("velocity.max_correction"))
    #: How far the expected command lags the operator's (s): a first-order lag, what the policy takes to follow.
    lag_s: float = dataclasses.field(default=1.0, metadata=_bound("velocity.lag_s"))
    #: Rate at which the correction decays (1/s); 0 keeps it.
    leak: float = dataclasses.field(default=0.0, metadata=_bound("velocity.leak"))
    #: Fastest operator command (planar speed, m/s) the hold acts on; above it the command goes through and the
    #: hold starts afresh. At the top of its range a policy has no margin for a trim: the reference policy's
    #: training draws nothing on two axes past 0.8 m/s, the envelope its teacher walks.
    max_speed: float = dataclasses.field(default=0.8, metadata=_bound("velocity.max_speed"))
    #: Gaits (names of the policy's gait table) the hold acts in; in any other the command goes through, and the
    #: hold starts afresh on the way back.
    gaits: list[str] = dataclasses.field(default_factory=lambda: ["trot"])

    def __post_init__(self) -> None:
        check(not self.hold or self.gain > 0.0, "gain", "a value > 0 while velocity.hold is true")


@dataclasses.dataclass(kw_only=True, frozen=True)
class RobotConfig:
    """A whole firmware config file."""

    robot: RobotSection
    joint_map: JointMapSection
    joints: JointsSection
    gains: GainsSection
    rates: RatesSection
    dds: DdsSection
    safety: SafetySection
    #: Heading hold; on with the defaults when the file has no [heading] table.
    heading: HeadingSection = dataclasses.field(default_factory=HeadingSection)
    #: Velocity hold; off with the defaults when the file has no [velocity] table.
    velocity: VelocitySection = dataclasses.field(default_factory=VelocitySection)
    #: State estimator parameters; the defaults when the file has no [estimator] table.
    estimator: EstimatorConfig = dataclasses.field(default_factory=EstimatorConfig)
    #: Health monitor thresholds (motor temperature and flags, battery); the defaults when there is no [health] table.
    health: HealthConfig = dataclasses.field(default_factory=HealthConfig)

    def __post_init__(self) -> None:
        names = self.robot.joint_names
        check(
            sorted(self.joint_map.policy_joint_names) == sorted(names),
            "joint_map.policy_joint_names",
            "the same 12 names as robot.joint_names",
        )
        derived = [names.index(n) for n in self.joint_map.policy_joint_names]
        check(
            derived == list(self.joint_map.policy_to_sdk),
            "joint_map.policy_to_sdk",
            f"{derived} (the SDK index of each policy_joint_names entry), got {self.joint_map.policy_to_sdk}",
        )
        step, hz = self.safety.max_target_step, self.rates.command_hz
        check(
            step * hz <= MAX_TARGET_SPEED * (1 + 1e-9),
            "safety.max_target_step",
            f"a value <= {MAX_TARGET_SPEED / hz:.6g} rad per tick ({MAX_TARGET_SPEED} rad/s, the fastest Go2 motor, "
            f"at rates.command_hz {hz}), got {step}",
        )

    def with_heading_hold(self, hold: bool | None) -> RobotConfig:
        """This config with the heading hold switched on or off (None: as it is), everything else as it is."""
        return self if hold is None else dataclasses.replace(self, heading=dataclasses.replace(self.heading,
                                                                                               hold=hold))

    def with_velocity_hold(self, hold: bool | None) -> RobotConfig:
        """This config with the velocity hold switched on or off (None: as it is), everything else as it is."""
        return self if hold is None else dataclasses.replace(self, velocity=dataclasses.replace(self.velocity,
                                                                                                 hold=hold))

    def to_dict(self) -> dict:
        """Plain values, as they would be written back to TOML."""
        return to_dict(self)


def available_robots() -> list[str]:
    """Names of the robots that have a config file in :data:`CONFIG_DIR`."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def load_robot_config(robot_or_path: str | Path, *, overrides: bool = True) -> RobotConfig:
    """Load and validate a robot config.

    Args:
        robot_or_path: A robot name (looked up in :data:`CONFIG_DIR`) or a path to a TOML file.
        overrides: Apply the robot's per-robot override file, if it has one (:mod:`masq_deploy.config_overrides`).

    Returns:
        The validated config.
    """
    path = Path(robot_or_path)
    if path.suffix != ".toml":
        path = CONFIG_DIR / f"{robot_or_path}.toml"
        if not path.exists():
            raise ConfigError(
                f"--robot {robot_or_path}: no config {path}; known robots: {', '.join(available_robots())}"
            )
    data, source = apply_overrides(read_toml(path), path) if overrides else (read_toml(path), str(path))
    return from_dict(RobotConfig, data, source)


#: The packaged Go2 config, which :func:`departures` compares with (whatever $MASQ_DEPLOY_CONFIG_DIR says).
PACKAGED_CONFIG = _PACKAGED_CONFIGS / "go2.toml"


@functools.lru_cache(maxsize=1)
def _packaged() -> dict:
    return _effective(load_robot_config(PACKAGED_CONFIG, overrides=False))


def _effective(robot: RobotConfig) -> dict:
    """Plain values, defaults filled in (a file may leave them out)."""
    return robot.to_dict()


def departures(robot: RobotConfig) -> list[str]:
    """Every value of ``robot`` that differs from the packaged firmware_configs/go2.toml, one line each.

    Lines read ``safety.tilt_limit = 0.6 (packaged 0.8)``, in the file's order; a list of the packaged length
    differs element by element (``joints.tau_max[2] = 40.0 (packaged 45.43)``). Empty for the packaged config.
    """
    out: list[str] = []
    _diff("", _effective(robot), _packaged(), out)
    return out


_ABSENT = object()


def _diff(key: str, mine: Any, theirs: Any, out: list[str]) -> None:
    if isinstance(mine, dict) and isinstance(theirs, dict):
        for k in [*mine, *(k for k in theirs if k not in mine)]:
            _diff(f"{key}.{k}" if key else k, mine.get(k, _ABSENT), theirs.get(k, _ABSENT), out)
    elif isinstance(mine, list) and isinstance(theirs, list) and len(mine) == len(theirs):
        for i, (a, b) in enumerate(zip(mine, theirs, strict=True)):
            _diff(f"{key}[{i}]", a, b, out)
    elif mine is _ABSENT or theirs is _ABSENT or type(mine) is not type(theirs) or mine != theirs:
        out.append(f"{key} = {_toml(mine)} (packaged {_toml(theirs)})")


def _toml(value: Any) -> str:
    """A value as TOML would write it ("not set" for one the file does not set)."""
    if value is _ABSENT:
        return "not set"
    try:
        return toml_value(value)
    except ValueError:
        return repr(value)  # a value no TOML file can hold (None): shown as Python writes it
