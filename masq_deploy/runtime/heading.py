"""Heading hold: closes the yaw loop around a policy that cannot see its own heading.

The paper's per-leg observation carries no yaw and no yaw rate, so a MASQ policy walking "straight" turns by
whatever its gait's small asymmetries add up to: a few hundredths of a radian per second, which over ten
seconds at 0.5 m/s moves the robot tens of centimetres sideways. The robot does know its heading: the IMU
reports yaw. Heading hold keeps a reference heading that advances at the operator's yaw-rate command and feeds
the policy that command plus a bounded correction toward the reference, as legged_gym's heading command does.

- The reference starts at the measured heading when POLICY starts (:meth:`HeadingHold.reset`).
- Each policy step: ``ref += wz_cmd * dt``; the error ``ref - yaw`` (wrapped to [-pi, pi]) is bounded by
  ``leash``, and the reference is pulled back with it, so a turn the robot cannot keep up with, or a push that
  spins it, never winds up into a long correction; the policy sees
  ``wz_cmd + clip(gain * error, +-max_correction)``.
- A yaw reading that is not finite skips the correction for that step (the operator's command goes through).

The correction is visible in the command the policy observes and in telemetry (``velocity``), not hidden.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from masq_deploy.config import HeadingSection
from masq_deploy.contract import PolicyContract


def observes_yaw_command(contract: PolicyContract) -> bool:
    """Whether the policy observes a yaw-rate command: the only way the hold reaches it."""
    return "ang_vel_yaw" in contract.commands.names and any(t.term == "commands" for t in contract.observation)


def wrap_angle(a: float) -> float:
    """``a`` wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def gaits_unknown(config: HeadingSection, table: Iterable[str]) -> str | None:
    """A warning when the hold is on but some of its gaits are not in the policy's gait table, else None.

    The hold acts only in the gaits it names, so a name the policy lacks (a typo, or a policy with other gaits)
    leaves it resting there without a word. That is not an error: the default config names trot, and a policy
    without a trot runs as well, only unheld.
    """
    names = sorted(set(table))
    missing = [g for g in config.gaits if g not in names]
    if not config.hold or not missing:
        return None
    return (f"heading hold: [heading] gaits {', '.join(repr(g) for g in missing)} not in the policy's gait table "
            f"({', '.join(names) or 'empty'}); the hold never acts in {'it' if len(missing) == 1 else 'them'}")


class HeadingHold:
    """The heading reference and its yaw-rate correction, updated once per policy step.

    Args:
        config: The robot's [heading] table.
        dt: Policy period (s).
    """

    def __init__(self, config: HeadingSection, dt: float) -> None:
        self.config = config
        self.dt = dt
        #: Reference heading (rad, unwrapped as the reference advances); None until the first update.
        self.reference: float | None = None
        #: The last correction added (rad/s).
        self.correction = 0.0

    def reset(self) -> None:
        """Forget the reference: the next update starts it at the measured heading."""
        self.reference = None
        self.correction = 0.0

    def update(self, yaw: float, wz_cmd: float, gait: str | None = None) -> float:
        """The yaw rate to command this step.

        Args:
            yaw: Measured heading (rad), the IMU's yaw.
            wz_cmd: The operator's yaw-rate command (rad/s).
            gait: The gait walked now; outside ``config.gaits`` the hold rests and forgets its reference. None:
                hold whatever the gait.

        Returns:
            ``wz_cmd`` plus the correction; ``wz_cmd`` alone when the hold is off or resting, or ``yaw`` is not
            finite.
        """
        c = self.config
        if gait is not None and gait not in c.gaits:
            self.reset()
            return wz_cmd
        if not c.hold or not math.isfinite(yaw):
            self.correction = 0.0
            return wz_cmd
        ref = yaw if self.reference is None else self.reference
        # wrap_angle and min(max(...)) written out: the same values (NaN included), without three calls.
        error = (ref - yaw + math.pi) % (2.0 * math.pi) - math.pi
        leash = c.leash
        error = -leash if error < -leash else (leash if error > leash else error)
        corr, cap = c.gain * error, c.max_correction
        self.correction = corr = -cap if corr < -cap else (cap if corr > cap else corr)
        # Advance the reference from the bounded error so it never runs more than a leash from the robot.
        self.reference = yaw + error + wz_cmd * self.dt
        return wz_cmd + corr
