"""Robot configuration (firmware_configs/<robot>.toml): typed, validated, units in comments.

Every array over joints is in SDK (motor) order. Loading fails with one line that names the file, the
key and what was expected.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

from masq_deploy.config_schema import check, from_dict, read_toml, to_dict
from masq_deploy.errors import ConfigError

NUM_JOINTS = 12
_J = {"length": NUM_JOINTS}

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
    pos_min: list[float] = dataclasses.field(metadata=_J)
    #: Upper position limits (rad).
    pos_max: list[float] = dataclasses.field(metadata=_J)
    #: Velocity limits (rad/s).
    vel_max: list[float] = dataclasses.field(metadata={**_J, "min": 0.0})
    #: Torque limits (N m).
    tau_max: list[float] = dataclasses.field(metadata={**_J, "min": 0.0})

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

    kp: float = dataclasses.field(metadata={"min": 0.0})
    kd: float = dataclasses.field(metadata={"min": 0.0})
    stand_kp: float = dataclasses.field(metadata={"min": 0.0})
    stand_kd: float = dataclasses.field(metadata={"min": 0.0})
    damping_kd: float = dataclasses.field(metadata={"min": 0.0})
    passive_kd: float = dataclasses.field(metadata={"min": 0.0})


@dataclasses.dataclass(kw_only=True, frozen=True)
class RatesSection:
    """Loop rate (Hz). The policy's own rate is its contract's ``dt``: the policy was trained at it."""

    command_hz: int = dataclasses.field(metadata={"min": 1, "max": 2000})


@dataclasses.dataclass(kw_only=True, frozen=True)
class DdsSection:
    """DDS link to the robot."""

    domain: int = dataclasses.field(metadata={"min": 0, "max": 232})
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
    joint_margin: float = dataclasses.field(metadata={"min": 0.0, "max": 0.5})
    #: Largest target change per command tick (rad).
    max_target_step: float = dataclasses.field(metadata={"min": 0.0})
    #: Roll/pitch limit (rad) that latches DAMPING.
    tilt_limit: float = dataclasses.field(metadata={"min": 0.0, "max": 3.2})
    #: Fraction of vel_max that latches DAMPING.
    velocity_limit_factor: float = dataclasses.field(metadata={"min": 0.0})
    #: Longest silence of the state stream (s) before DAMPING.
    state_timeout_s: float = dataclasses.field(metadata={"min": 0.0})
    #: Longest silence of the operator (s) before the velocity command goes to zero.
    operator_timeout_s: float = dataclasses.field(metadata={"min": 0.0})
    #: STAND interpolation time (s).
    stand_duration_s: float = dataclasses.field(metadata={"min": 0.0})
    #: SIT interpolation time (s).
    sit_duration_s: float = dataclasses.field(metadata={"min": 0.0})


@dataclasses.dataclass(kw_only=True, frozen=True)
class HeadingSection:
    """Heading hold in POLICY (see :mod:`masq_deploy.runtime.heading`)."""

    #: Hold the heading in POLICY. Off: the operator's yaw rate goes to the policy unchanged.
    hold: bool = True
    #: Yaw-rate correction per radian of heading error ((rad/s)/rad).
    gain: float = dataclasses.field(default=1.0, metadata={"min": 0.0, "max": 10.0})
    #: Largest correction added to the operator's yaw rate (rad/s).
    max_correction: float = dataclasses.field(default=0.3, metadata={"min": 0.0, "max": 2.0})
    #: Largest heading error kept (rad); the reference is pulled back to within it of the measured heading.
    leash: float = dataclasses.field(default=0.3, metadata={"min": 0.0, "max": math.pi})
    #: Gaits (names of the policy's gait table) the hold acts in; in any other the yaw rate goes through, and the
    #: reference starts afresh on the way back. Only gaits that follow a yaw command belong here.
    gaits: list[str] = dataclasses.field(default_factory=lambda: ["trot"])

    def __post_init__(self) -> None:
        check(not self.hold or self.gain > 0.0, "gain", "a value > 0 while heading.hold is true")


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
    #: State estimator parameters (see :class:`masq_deploy.runtime.estimator.EstimatorConfig`).
    estimator: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        names = self.robot.joint_names
        check(
            sorted(self.joint_map.policy_joint_names) == sorted(names),
            "joint_map.policy_joint_names",
            "the same 12 names as robot.joint_names",
        )
        self.estimator_config()  # reject a bad [estimator] table at load time
        derived = [names.index(n) for n in self.joint_map.policy_joint_names]
        check(
            derived == list(self.joint_map.policy_to_sdk),
            "joint_map.policy_to_sdk",
            f"{derived} (the SDK index of each policy_joint_names entry), got {self.joint_map.policy_to_sdk}",
        )

    def estimator_config(self):  # noqa: ANN201 - the type lives in runtime.estimator, which imports this module
        """The [estimator] table as a validated EstimatorConfig."""
        from masq_deploy.runtime.estimator import EstimatorConfig

        try:
            return from_dict(EstimatorConfig, self.estimator, "", prefix="estimator.")
        except ConfigError as exc:
            # Raised inside RobotConfig's own validation, which names the file: drop the empty source.
            raise ConfigError(str(exc).removeprefix(": ")) from None

    def with_heading_hold(self, hold: bool) -> RobotConfig:
        """This config with the heading hold switched on or off, everything else as it is."""
        return dataclasses.replace(self, heading=dataclasses.replace(self.heading, hold=hold))

    def to_dict(self) -> dict:
        """Plain values, as they would be written back to TOML."""
        return to_dict(self)


def available_robots() -> list[str]:
    """Names of the robots that have a config file in :data:`CONFIG_DIR`."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def load_robot_config(robot_or_path: str | Path) -> RobotConfig:
    """Load and validate a robot config.

    Args:
        robot_or_path: A robot name (looked up in :data:`CONFIG_DIR`) or a path to a TOML file.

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
    return from_dict(RobotConfig, read_toml(path), str(path))
