"""Velocity hold: closes a slow loop on the planar velocity around a policy that walks slower than it is told.

A policy trained on one model tracks its velocity command as well as it learnt to there. On a robot whose motors
are weaker or whose drivers' gains are lower than the model's it walks short of the command by a steady margin
(the gauntlet's low-kp draws, in trot_0.5), and at a zero command a rear-heavy robot walks off backward.
The robot knows its velocity: the state estimator's. Velocity hold adds to the operator's (vx, vy) a bounded
correction that integrates what the estimate falls short of the command, as the heading hold does for yaw.

- The error is taken against the command as the robot is expected to follow it: a first-order lag of ``lag_s``
  behind it, so the acceleration after a start or a new command winds nothing up.
- The correction per axis is ``gain * integral(error)``, bounded by ``max_correction``; it stops integrating
  toward a bound once the command it makes lies outside the policy's range (the range clips it anyway), and it
  decays at ``leak`` per second, so a correction the robot no longer needs fades.
- An estimate that is not finite skips the step (the operator's command goes through, the correction holds).
- It acts only in ``gaits`` and on commands no faster than ``max_speed``; outside them, and at each entry into
  POLICY, it starts afresh. A halt (a stop, a
  lost operator) is the operator's zero as it is: the loop resets the hold for it.

The correction is visible in the command the policy observes and in telemetry (``velocity``), not hidden.
"""

from __future__ import annotations

import math

from masq_deploy.config import VelocitySection


class VelocityHold:
    """The lagged command and the (vx, vy) correction, updated once per policy step.

    Args:
        config: The robot's [velocity] table.
        dt: Policy period (s).
        low: (vx, vy) lower ends of the policy's command ranges.
        high: (vx, vy) upper ends.
    """

    def __init__(self, config: VelocitySection, dt: float, low: tuple[float, float] = (-math.inf, -math.inf),
                 high: tuple[float, float] = (math.inf, math.inf)) -> None:
        self.config = config
        self.dt = dt
        self.low = low
        self.high = high
        self._follow = min(1.0, dt / config.lag_s) if config.lag_s > 0.0 else 1.0
        self._keep = math.exp(-config.leak * dt)
        #: The command as the robot is expected to follow it (m/s), per axis.
        self.expected = [0.0, 0.0]
        #: The correction added (m/s), per axis.
        self.correction = [0.0, 0.0]

    def reset(self) -> None:
        """Start afresh: nothing expected, no correction (the robot stands at POLICY entry)."""
        self.expected = [0.0, 0.0]
        self.correction = [0.0, 0.0]

    def update(self, vx: float, vy: float, v_est: tuple[float, float], gait: str | None = None
               ) -> tuple[float, float]:
        """The (vx, vy) to command this step.

        Args:
            vx: The operator's forward command (m/s).
            vy: The operator's lateral command (m/s).
            v_est: The estimated body velocity (m/s), forward and lateral.
            gait: The gait walked now; outside ``config.gaits`` the hold rests and forgets, as it does while the
                command is faster than ``config.max_speed``. None: hold whatever the gait.

        Returns:
            The commands plus the correction; the commands alone when the hold is off or resting.
        """
        c = self.config
        if not c.hold:
            return vx, vy
        if (gait is not None and gait not in c.gaits) or math.hypot(vx, vy) > c.max_speed:
            self.reset()
            return vx, vy
        cmd = (vx, vy)
        if all(math.isfinite(v) for v in v_est):
            cap, k = c.max_correction, c.gain * self.dt
            for i in range(2):
                self.expected[i] += self._follow * (cmd[i] - self.expected[i])
                err = self.expected[i] - v_est[i]
                out = cmd[i] + self.correction[i]
                # No winding toward a side where the range already clips the command.
                if not ((out >= self.high[i] and err > 0.0) or (out <= self.low[i] and err < 0.0)):
                    corr = self._keep * self.correction[i] + k * err
                    self.correction[i] = -cap if corr < -cap else (cap if corr > cap else corr)
        return vx + self.correction[0], vy + self.correction[1]
