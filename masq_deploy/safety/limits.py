"""Per-tick limits on joint targets: position clamp, rate limit and predicted-torque clamp."""

from __future__ import annotations

import numpy as np

from masq_deploy.config import RobotConfig


class TargetLimiter:
    """Clamps joint targets in place. Each method returns a (12,) bool mask of the joints it changed.

    Args:
        robot: Limits and margins come from its ``joints`` and ``safety`` sections (SDK order).
    """

    def __init__(self, robot: RobotConfig) -> None:
        margin = robot.safety.joint_margin
        self.pos_lo = np.array(robot.joints.pos_min) + margin
        self.pos_hi = np.array(robot.joints.pos_max) - margin
        self.tau_max = np.array(robot.joints.tau_max)
        self.vel_max = np.array(robot.joints.vel_max) * robot.safety.velocity_limit_factor
        self.max_step = robot.safety.max_target_step
        self._mask = np.zeros(12, dtype=bool)
        self._tmp = np.zeros(12)

    def clamp_position(self, q_des: np.ndarray) -> np.ndarray:
        """Keep targets inside the joint limits minus the margin."""
        np.logical_or(q_des < self.pos_lo, q_des > self.pos_hi, out=self._mask)
        np.clip(q_des, self.pos_lo, self.pos_hi, out=q_des)
        return self._mask

    def rate_limit(self, q_des: np.ndarray, q_prev: np.ndarray) -> np.ndarray:
        """Limit the change from the previous tick's target to ``max_target_step``."""
        np.subtract(q_des, q_prev, out=self._tmp)
        np.greater(np.abs(self._tmp), self.max_step, out=self._mask)
        np.clip(self._tmp, -self.max_step, self.max_step, out=self._tmp)
        np.add(q_prev, self._tmp, out=q_des)
        return self._mask

    def clamp_torque(
        self, q_des: np.ndarray, q: np.ndarray, dq: np.ndarray, kp: np.ndarray, kd: np.ndarray
    ) -> np.ndarray:
        """Move targets so the predicted torque kp (q_des - q) - kd dq stays within the torque limits."""
        tau = kp * (q_des - q) - kd * dq
        np.greater(np.abs(tau), self.tau_max, out=self._mask)
        if self._mask.any():
            stiff = self._mask & (kp > 0)
            tau_c = np.clip(tau, -self.tau_max, self.tau_max)
            q_des[stiff] = q[stiff] + (tau_c[stiff] + kd[stiff] * dq[stiff]) / kp[stiff]
        return self._mask

    def velocity_exceeded(self, dq: np.ndarray) -> np.ndarray:
        """Joints whose measured speed is past its limit."""
        np.greater(np.abs(dq), self.vel_max, out=self._mask)
        return self._mask


def roll_pitch(quat: np.ndarray) -> tuple[float, float]:
    """Roll and pitch (rad) of a (w, x, y, z) quaternion."""
    w, x, y, z = (float(v) for v in quat)
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    return float(roll), float(pitch)
