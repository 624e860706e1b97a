"""Per-tick limits on joint targets: position clamp, rate limit and predicted-torque clamp.

Three forms of the same limits: :meth:`TargetLimiter.apply` takes one command's 12 values as Python floats and runs
all three limits in one pass (on this few values a Python loop costs less than the dozen numpy calls of the array
form); the array methods clamp (12,) arrays in place, one limit each; and :meth:`TargetLimiter.command`, the
supervisor's every tick, runs the one pass straight into a :class:`~masq_deploy.drivers.base.JointCommand`, in C
where ``_limits.c`` was built at install (:mod:`masq_deploy.native`) and through :meth:`~TargetLimiter.apply` where
not. All do the same IEEE operations per joint, so they give the same bits (a zero limit aside, where the sign of a
clamped zero may differ).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from masq_deploy import native
from masq_deploy.config import RobotConfig

_LIMITS_NAME = "masq_deploy.safety._limits"
#: The compiled one pass (built from ``_limits.c`` at install), or None where :meth:`TargetLimiter.apply` runs.
_LIMITS = native.load(_LIMITS_NAME)


def describe_limits() -> str:
    """Which code runs the supervisor's limits by default, in words (for run summaries and benchmark reports)."""
    return native.describe(_LIMITS, _LIMITS_NAME)


class TargetLimiter:
    """Clamps joint targets. Each array method clamps in place and returns a (12,) bool mask of the joints it changed.

    Args:
        robot: Limits and margins come from its ``joints`` and ``safety`` sections (SDK order).
        compiled: :meth:`command` in C (True: it must be there), through :meth:`apply` (False), or in C where it was
            built (None, the default). Both give the same bits.
    """

    def __init__(self, robot: RobotConfig, *, compiled: bool | None = None) -> None:
        margin = robot.safety.joint_margin
        self.pos_lo = np.array(robot.joints.pos_min) + margin
        self.pos_hi = np.array(robot.joints.pos_max) - margin
        self.tau_max = np.array(robot.joints.tau_max)
        self.vel_max = np.array(robot.joints.vel_max) * robot.safety.velocity_limit_factor
        self.max_step = robot.safety.max_target_step
        self._mask = np.zeros(12, dtype=bool)
        self._above = np.zeros(12, dtype=bool)
        self._tmp = np.zeros(12)
        self._abs = np.zeros(12)
        # The same limits as Python floats, for apply() and fast_joints().
        self._lo, self._hi, self._tau = self.pos_lo.tolist(), self.pos_hi.tolist(), self.tau_max.tolist()
        self._vel = self.vel_max.tolist()
        self._vel_floor = min(self._vel)
        module = native.pick(_LIMITS, _LIMITS_NAME, compiled, "TargetLimiter", "the compiled limits are not there")
        self._c = module.command if module is not None else None
        self._bounds = np.concatenate((self.pos_lo, self.pos_hi, self.tau_max))

    @property
    def compiled(self) -> bool:
        """Whether :meth:`command` runs in C."""
        return self._c is not None

    def describe(self) -> str:
        """Which code :meth:`command` runs, in words (for run summaries)."""
        return native.describe_choice(self._c is not None, _LIMITS, _LIMITS_NAME)

    def command(self, cmd: object, target: np.ndarray, prev: np.ndarray, use_prev: bool, q: np.ndarray,
                dq: np.ndarray) -> int:
        """:meth:`apply` into a command: ``cmd.q`` gets the limited targets and so does ``prev``; ``cmd.dq`` and
        ``cmd.tau`` are zeroed; ``cmd.kp`` and ``cmd.kd`` are the gains the torque limit predicts with.

        Args:
            cmd: The :class:`~masq_deploy.drivers.base.JointCommand` (its kp and kd already set).
            target: (12,) float64 targets before the limits.
            prev: (12,) float64 the previous tick's limited targets; overwritten with this tick's.
            use_prev: Whether to limit the change from ``prev`` (False: no previous target yet).
            q, dq: (12,) float64 the measured joints.

        Returns:
            Flags: 1 a position was clamped, 2 a change was limited, 4 a torque was clamped.
        """
        if self._c is not None:
            return self._c(cmd.buf, target, prev, use_prev, q, dq, self._bounds, self.max_step)
        out, clamped, rated, torqued = self.apply(target.tolist(), prev.tolist() if use_prev else None, q.tolist(),
                                                  dq.tolist(), cmd.kp.tolist(), cmd.kd.tolist())
        cmd.q[...] = out
        cmd.dq.fill(0.0)
        cmd.tau.fill(0.0)
        prev[...] = out
        return clamped | rated << 1 | torqued << 2

    # ---- the supervisor's form: one command as Python floats -----------------------------------------------------
    def apply(
        self,
        target: Sequence[float],
        prev: Sequence[float] | None,
        q: Sequence[float],
        dq: Sequence[float],
        kp: Sequence[float],
        kd: Sequence[float],
    ) -> tuple[list[float], bool, bool, bool]:
        """The three limits of one command, in order: :meth:`clamp_position`, :meth:`rate_limit` against ``prev``
        (skipped when None) and :meth:`clamp_torque`; each joint's value is what those methods make of it.

        Returns:
            The limited targets, and whether the position clamp, the rate limit and the torque clamp changed any.
        """
        step, neg_step = self.max_step, -self.max_step
        clamped = rated = torqued = False
        out: list[float] = []
        append = out.append
        limit_rate = prev is not None
        for v, lo, hi, tau_max, p, qj, w, k, c in zip(target, self._lo, self._hi, self._tau,
                                                      prev if limit_rate else target, q, dq, kp, kd, strict=True):
            if v < lo:
                v = lo
                clamped = True
            elif v > hi:
                v = hi
                clamped = True
            if limit_rate:
                d = v - p
                if d > step:
                    d = step
                    rated = True
                elif d < neg_step:
                    d = neg_step
                    rated = True
                v = p + d  # also when not limited: the array form adds the step back to prev too
            damp = c * w
            tau = k * (v - qj) - damp
            if tau > tau_max or tau < -tau_max:
                torqued = True
                if k > 0.0:  # move the target to where the torque is at its limit: the clipped torque
                    v = qj + ((tau_max if tau > 0.0 else -tau_max) + damp) / k
            append(v)
        return out, clamped, rated, torqued

    def fast_joints(self, dq: Sequence[float]) -> list[int]:
        """The joints (indices) whose measured speed, as Python floats, is past its limit: :meth:`velocity_exceeded`
        as a list, empty when none."""
        # Most ticks every joint is slower than the lowest limit: a max() and a min() instead of 12 comparisons.
        floor = self._vel_floor
        if max(dq) <= floor and min(dq) >= -floor:
            return []
        return [i for i, (v, m) in enumerate(zip(dq, self._vel, strict=True)) if abs(v) > m]

    # ---- the array form ------------------------------------------------------------------------------------------
    def clamp_position(self, q_des: np.ndarray) -> np.ndarray:
        """Keep targets inside the joint limits minus the margin."""
        np.less(q_des, self.pos_lo, out=self._mask)
        np.greater(q_des, self.pos_hi, out=self._above)
        np.logical_or(self._mask, self._above, out=self._mask)
        # What np.clip does (max with the low limit, then min with the high one, NaN kept) without its overhead.
        np.maximum(q_des, self.pos_lo, out=q_des)
        np.minimum(q_des, self.pos_hi, out=q_des)
        return self._mask

    def rate_limit(self, q_des: np.ndarray, q_prev: np.ndarray) -> np.ndarray:
        """Limit the change from the previous tick's target to ``max_target_step``."""
        d = self._tmp
        np.subtract(q_des, q_prev, out=d)
        np.absolute(d, out=self._abs)
        np.greater(self._abs, self.max_step, out=self._mask)
        np.maximum(d, -self.max_step, out=d)
        np.minimum(d, self.max_step, out=d)
        np.add(q_prev, d, out=q_des)
        return self._mask

    def clamp_torque(
        self, q_des: np.ndarray, q: np.ndarray, dq: np.ndarray, kp: np.ndarray, kd: np.ndarray
    ) -> np.ndarray:
        """Move targets so the predicted torque kp (q_des - q) - kd dq stays within the torque limits."""
        tau, damp = self._tmp, self._abs
        np.subtract(q_des, q, out=tau)
        np.multiply(kp, tau, out=tau)
        np.multiply(kd, dq, out=damp)
        np.subtract(tau, damp, out=tau)
        np.absolute(tau, out=damp)
        np.greater(damp, self.tau_max, out=self._mask)
        if self._mask.any():
            stiff = self._mask & (kp > 0)
            tau_c = np.clip(tau, -self.tau_max, self.tau_max)
            q_des[stiff] = q[stiff] + (tau_c[stiff] + kd[stiff] * dq[stiff]) / kp[stiff]
        return self._mask

    def velocity_exceeded(self, dq: np.ndarray) -> np.ndarray:
        """Joints whose measured speed is past its limit."""
        np.absolute(dq, out=self._abs)
        np.greater(self._abs, self.vel_max, out=self._mask)
        return self._mask


def roll_pitch(quat: Sequence[float]) -> tuple[float, float]:
    """Roll and pitch (rad) of a (w, x, y, z) quaternion."""
    w, x, y, z = quat.tolist() if isinstance(quat, np.ndarray) else (float(v) for v in quat)
    return roll_pitch_of(w, x, y, z)


def roll_pitch_of(w: float, x: float, y: float, z: float) -> tuple[float, float]:
    """:func:`roll_pitch` of a quaternion given as four Python floats (w, x, y, z)."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    # min/max keep a NaN as NaN (math.asin would raise on a value past +-1, never on NaN).
    pitch = math.asin(min(max(2.0 * (w * y - z * x), -1.0), 1.0))
    return roll, pitch
