"""What a run is asked to do (:class:`RunOptions`, the CLI's flags), and :func:`preflight`: every input a run
reads, loaded and checked before a robot link opens."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from masq_deploy.config import RobotConfig, load_robot_config
from masq_deploy.errors import PolicyLoadError, SafetyError
from masq_deploy.runtime.autopilot import CommandProfile, load_profile
from masq_deploy.runtime.gains import with_gains
from masq_deploy.runtime.loop import Policy
from masq_deploy.runtime.onnx_policy import OnnxPolicy
from masq_deploy.safety import checks

#: The policy ``dry-run`` and ``run`` use without --policy.
DEFAULT_POLICY = Path(__file__).resolve().parent.parent / "assets" / "policies" / "default.onnx"

@dataclasses.dataclass(kw_only=True)
class RunOptions:
    """What a run was asked to do (the CLI's flags)."""

    robot: str = "go2"
    policy: Path | None = None
    interface: str | None = None
    domain: int | None = None
    auto: bool = False
    gait: str | None = None
    command: tuple[float, float, float] = (0.0, 0.0, 0.0)
    duration: float | None = None
    profile: Path | None = None
    run_root: Path = Path("runs")
    realtime: bool = True
    cpu: int | None = None
    keyboard: bool = True
    use_remote: bool = True
    #: Give up waiting for SIT to finish after Ctrl-C, then damp (s).
    sit_timeout_s: float = 6.0
    #: Heading hold on or off for this run; None keeps the robot config's [heading] hold.
    heading_hold: bool | None = None
    #: Velocity hold on or off for this run; None keeps the robot config's [velocity] hold.
    velocity_hold: bool | None = None
    #: Whose clock the loop runs on: "wall" (the robot's only one), or "sim", the fake robot's simulated clock
    #: (lockstep over the same DDS link; see :mod:`~masq_deploy.drivers.mujoco_sim.simtime`).
    clock: str = "wall"
    #: Run everything on live LowState and never send a LowCmd (nor release sport mode).
    shadow: bool = False
    #: ``--kp``/``--kd`` over the contract's gains (:class:`~masq_deploy.runtime.gains.GainSetting`), or None.
    kp: Any = None
    kd: Any = None
    #: Step the policy on a thread of its own, its actions one tick behind (:mod:`~masq_deploy.runtime.policy_thread`);
    #: False: on the control thread, the same tick.
    policy_thread: bool = True


def load_policy(path: Path | None) -> Policy:
    """Load an ONNX policy (the bundled default when ``path`` is None)."""
    path = path or DEFAULT_POLICY
    if not path.exists() and path == DEFAULT_POLICY:
        raise PolicyLoadError(f"{path}: the bundled default policy is missing; pass --policy FILE.onnx")
    return OnnxPolicy.load(path)


@dataclasses.dataclass(frozen=True)
class Preflight:
    """A run's inputs, loaded and checked before anything starts: config, policy, command profile."""

    robot: RobotConfig
    policy: Policy
    profile: CommandProfile | None = None
    #: The contract's gains and those the run uses (:func:`~masq_deploy.runtime.gains.with_gains`).
    gains: dict | None = None


def preflight(opts: RunOptions, *, robot: RobotConfig | None = None, policy: Policy | None = None) -> Preflight:
    """Load and check what a run reads: every bad input ends here, before a robot link opens.

    Args:
        opts: The run's options.
        robot: The robot config; loaded from ``opts.robot`` when None.
        policy: A loaded policy, instead of loading ``opts.policy``.

    Returns:
        The checked inputs (the robot config with the options' heading and velocity holds applied).

    Raises:
        ConfigError, PolicyLoadError, SafetyError: one line naming the file, the field and what was expected.
    """
    robot = robot or load_robot_config(opts.robot)
    robot = robot.with_heading_hold(opts.heading_hold).with_velocity_hold(opts.velocity_hold)
    policy = policy if policy is not None else load_policy(opts.policy)
    contract, gains = with_gains(policy.contract, opts.kp, opts.kd)
    if contract is not policy.contract:
        policy.contract = contract
    checks.check_contract(policy.contract, robot)
    profile = load_profile(opts.profile) if opts.profile else None
    gaits = set(policy.contract.gait.table)
    asked = [("--gait", opts.gait)] if opts.gait else []
    asked += [(f"{opts.profile}: a segment's gait", g) for g in sorted(profile.gaits() if profile else [])]
    for where, g in asked:
        if g not in gaits:
            raise SafetyError(f"{where} {g!r} is not in the policy's gait table ({', '.join(sorted(gaits))})")
    return Preflight(robot=robot, policy=policy, profile=profile, gains=gains)
