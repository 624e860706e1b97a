"""Startup checks: run before anything moves; each failure is one line and a non-zero exit."""

from __future__ import annotations

import numpy as np

from masq_deploy.config import BOUNDS, RobotConfig
from masq_deploy.contract import PolicyContract, format_values
from masq_deploy.drivers.base import RobotState
from masq_deploy.errors import SafetyError

#: How far outside its limits a measured joint may read at startup (rad): encoders and the lying pose
#: can sit a hair past the published range.
STARTUP_JOINT_TOLERANCE = 0.05


#: Commands whose range :func:`check_contract` holds to a bound of :data:`masq_deploy.config.BOUNDS`.
BOUNDED_COMMANDS = ("lin_vel_x", "lin_vel_y", "ang_vel_yaw")
#: Posture commands (rad) that must stay inside the robot's tilt limit: a commanded lean past it trips DAMPING.
TILT_COMMANDS = ("body_pitch", "body_roll")


def check_contract(contract: PolicyContract, robot: RobotConfig) -> None:
    """The policy's contract fits this robot: joints, rates, gains, action scale, command ranges, gaits.

    Gains, action scale and velocity command ranges are held to :data:`masq_deploy.config.BOUNDS`, the bounds the
    robot config's own values are held to; body_pitch and body_roll commands to the config's tilt limit.
    """
    names = set(robot.robot.joint_names)
    missing = [n for n in contract.policy_joint_names() if n not in names]
    if missing:
        raise SafetyError(f"startup check: policy joints {missing} are not joints of {robot.robot.name}")
    # The loop steps the policy every ticks_per_step ticks: refused unless that is dt exactly.
    ticks = contract.policy.dt * robot.rates.command_hz
    if abs(ticks - contract.policy.ticks_per_step(robot.rates.command_hz)) > 1e-6:
        raise SafetyError(
            f"startup check: policy dt {contract.policy.dt} s is not a whole number of "
            f"{robot.rates.command_hz} Hz command ticks"
        )
    joints = contract.policy_joint_names()
    for key in ("kp", "kd", "scale"):
        field = "action.scale" if key == "scale" else f"gains.{key}"
        bound = BOUNDS[field]
        for joint, value in zip(joints, contract.joint_values(key), strict=True):
            if not bound.admits(value):
                given = format_values(getattr(contract.action, key))
                raise SafetyError(
                    f"startup check: policy action.{key} {given}: {joint} {value:g} is outside {bound.describe()} "
                    f"(the bound on {field})"
                )
    cs = contract.commands
    for name in BOUNDED_COMMANDS:
        if name in cs.names:
            i, bound = cs.names.index(name), BOUNDS[f"commands.{name}"]
            if not (bound.admits(cs.min[i]) and bound.admits(cs.max[i])):
                raise SafetyError(
                    f"startup check: policy commands {name} range {cs.min[i]:g}..{cs.max[i]:g} is outside "
                    f"{bound.describe()} (the bound on commands.{name})"
                )
    tilt = robot.safety.tilt_limit
    for name in TILT_COMMANDS:
        if name in cs.names:
            i = cs.names.index(name)
            if not max(abs(cs.min[i]), abs(cs.max[i])) < tilt:
                raise SafetyError(
                    f"startup check: policy commands {name} range {cs.min[i]:g}..{cs.max[i]:g} rad reaches "
                    f"safety.tilt_limit {tilt:g} rad (a commanded lean would trip the tilt check): expected inside "
                    f"(-{tilt:g}, {tilt:g})"
                )
    for name, q in contract.action.joint_pose().items():
        i = robot.robot.joint_names.index(name)
        lo, hi = robot.joints.pos_min[i], robot.joints.pos_max[i]
        if not lo <= q <= hi:
            raise SafetyError(f"startup check: policy default pose {name.removesuffix('_joint')} {q} rad is outside "
                              f"[{lo}, {hi}]")


def check_state(state: RobotState, robot: RobotConfig, *, crc_errors: int = 0, states_valid: int = 1) -> None:
    """The state stream is alive and valid, and every joint is inside its limits."""
    if states_valid < 1:
        raise SafetyError("startup check: no valid LowState received")
    if crc_errors > 0.01 * (crc_errors + states_valid):
        raise SafetyError(
            f"startup check: {crc_errors} of {crc_errors + states_valid} LowState frames failed the "
            "CRC (a bad cable, or a peer that computes the CRC wrong)"
        )
    if not (np.isfinite(state.q).all() and np.isfinite(state.quat).all()):
        raise SafetyError("startup check: the state holds NaN or Inf")
    lo = np.array(robot.joints.pos_min) - STARTUP_JOINT_TOLERANCE
    hi = np.array(robot.joints.pos_max) + STARTUP_JOINT_TOLERANCE
    bad = np.flatnonzero((state.q < lo) | (state.q > hi))
    if bad.size:
        i = int(bad[0])
        raise SafetyError(
            f"startup check: joint {robot.robot.joint_names[i]} reads {state.q[i]:+.3f} rad, outside its limits "
            f"[{robot.joints.pos_min[i]}, {robot.joints.pos_max[i]}]"
            + (f" (and {bad.size - 1} more)" if bad.size > 1 else "")
            + ": move it back by hand with the motors off"
        )
