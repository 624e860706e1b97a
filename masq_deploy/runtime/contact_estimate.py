"""Foot contacts without foot sensors, and the watch that finds a sensor dead while the robot walks.

Some Go2 units report zeros (a sensor absent or not enabled), and a sensor can stick. Leg odometry needs to know
which feet stand, so :class:`~masq_deploy.runtime.estimator.StateEstimator` can take contacts from here instead:

- :class:`GaitSchedule`: the stance the policy is asked for. The loop's gait clock advances once per policy step;
  between steps the phase is carried forward tick by tick at the gait's frequency, so the schedule a foot follows is
  the one its targets were computed for.
- :class:`ScheduleContacts`: a foot stands where the schedule says stance, the legs' kinematics put it within
  ``contact_height_m`` of the lowest foot (measured along gravity) and its calf motor carries more than
  ``contact_torque_nm`` (a loaded Go2 leg holds 5-10 N m at the knee, a swinging one 1-2). A policy does not follow
  its schedule to the tick: the gates keep a foot that lands late or lifts early out of the odometry. Outside POLICY
  (standing, sitting, lying) the height alone decides: every foot near the floor stands.
- :class:`DeadSensorWatch`: with ``[estimator] foot_sensors = "auto"``, a foot whose reading stays exactly the same
  for ``dead_sensor_s`` while the schedule walks it through both swing and stance is dead. A live sensor changes
  with its load (and its noise) every cycle; a dead one reads a constant, zero or its last value.

Everything here runs on the control thread, on Python floats and bools (cheaper than numpy calls on four numbers);
the watch looks every :data:`WATCH_EVERY` ticks, which finds a stuck sensor as surely and costs a tenth.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from masq_deploy.config_estimator import EstimatorConfig
from masq_deploy.joints import JointMap
from masq_deploy.safety.supervisor import Mode

#: The dead-sensor watch samples the readings every this many updates (10 ticks, 20 ms at 500 Hz).
WATCH_EVERY = 10


class GaitSchedule:
    """The stance schedule of a control loop's gait clock, per tick, in SDK leg order.

    Args:
        loop: The :class:`~masq_deploy.runtime.loop.ControlLoop` (its ``gait``, ``contract``, ``sup``, ``robot``).
        dt: The command tick (s).
    """

    def __init__(self, loop: Any, dt: float) -> None:
        self._gait = loop.gait
        self._contract = loop.contract
        self._sup = loop.sup
        self._dt = float(dt)
        self._step_dt = float(loop.contract.policy.dt)
        self._leg_sdk = JointMap.build(loop.robot, loop.contract).leg_policy_to_sdk
        self._offsets = np.zeros(4)
        self._offset_list = [0.0] * 4
        self._name: str | None = None
        self._clock = math.nan
        self._ticks = 0

    @property
    def walking(self) -> bool:
        """Whether the policy is walking the robot (the supervisor is in POLICY)."""
        return self._sup.mode is Mode.POLICY

    def stance(self, span: int, out: np.ndarray) -> np.ndarray:
        """The feet the schedule has in stance at this tick, SDK order, into ``out`` (4,) bool.

        Args:
            span: Ticks since the previous call (1, or more after a missed state).
        """
        for i, s in enumerate(self.stance_list(span)):
            out[i] = s
        return out

    def stance_list(self, span: int) -> list[bool]:
        """:meth:`stance` as four Python bools (cheaper than small-array numpy on the control thread)."""
        g = self._gait
        if g.gait != self._name:
            self._name = g.gait
            self._offsets[self._leg_sdk] = self._contract.leg_phase_offsets(g.gait)
            self._offset_list = self._offsets.tolist()
        clock = g.clock
        if clock != self._clock:
            # A policy step has run since the last call: its clock was this one less one step.
            self._clock, self._ticks = clock, span - 1
        else:
            self._ticks += span
        phase = clock - self._step_dt * g.frequency + (self._ticks + 1) * self._dt * g.frequency
        duration = g.duration
        return [(phase + o) % 1.0 < duration for o in self._offset_list]


class ScheduleContacts:
    """Contacts from the gait schedule, gated by each foot's height above the lowest one.

    Args:
        config: The estimator's parameters (``contact_height_m``, ``contact_torque_nm``).
    """

    def __init__(self, config: EstimatorConfig) -> None:
        self.height_m = float(config.contact_height_m)
        self.torque_nm = float(config.contact_torque_nm)
        #: The schedule it follows in POLICY; None until a loop with a policy binds it (height alone then).
        self.schedule: GaitSchedule | None = None

    def update(self, foot_pos: np.ndarray, up: tuple[float, float, float], tau: np.ndarray, span: int,
               out: np.ndarray) -> np.ndarray:
        """The feet in contact now, SDK order, into ``out`` (4,) bool.

        Args:
            foot_pos: (4, 3) foot positions (m), body frame.
            up: The world's up axis in the body frame (the body-to-world rotation's third row).
            tau: (12,) joint torques (N m), SDK order: each leg's third is its calf.
            span: Ticks since the previous update.
        """
        out[:] = self.contact_list(foot_pos, up, tau, span)
        return out

    def contact_list(self, foot_pos: np.ndarray, up: tuple[float, float, float], tau: np.ndarray,
                     span: int) -> list[bool]:
        """:meth:`update` as four Python bools (what the estimator merges with the sensors' contacts)."""
        # Four feet: Python floats cost less here than a dozen numpy calls on (4,) arrays.
        ux, uy, uz = up
        z = [ux * x + uy * y + uz * h for x, y, h in foot_pos.tolist()]
        top = min(z) + self.height_m
        sched = self.schedule
        if sched is not None and sched.walking:
            stance = sched.stance_list(span)
            thr = self.torque_nm if self.torque_nm > 0.0 else -1.0  # 0: the gate is off
            calf = tau[2::3].tolist()
            return [zi <= top and st and abs(t) > thr for zi, st, t in zip(z, stance, calf, strict=True)]
        return [zi <= top for zi in z]


class DeadSensorWatch:
    """Finds foot sensors whose reading does not change while the robot walks.

    Args:
        config: The estimator's parameters (``dead_sensor_s``).
        dt: The command tick (s).
    """

    def __init__(self, config: EstimatorConfig, dt: float) -> None:
        self.limit_ticks = config.dead_sensor_s / dt
        #: (4,) bool: the feet found dead so far (never cleared: a sensor that died is not trusted again in a run).
        self.dead = np.zeros(4, dtype=bool)
        # Per foot, as Python values (cheaper than numpy on four numbers): the last reading compared, the ticks it
        # has stayed the same, whether the schedule had the foot in stance and in swing over those ticks.
        self._last = [math.nan] * 4
        self._ticks = [0.0] * 4
        self._saw_stance = [False] * 4
        self._saw_swing = [False] * 4
        self._sched = np.zeros(4, dtype=bool)
        self._found = np.zeros(4, dtype=bool)
        self._span = 0

    def update(self, force: np.ndarray, schedule: GaitSchedule, span: int) -> np.ndarray | None:
        """Look at this tick's readings; every :data:`WATCH_EVERY` updates while walking, compare them.

        Returns:
            (4,) bool of the feet newly found dead at this update, or None (nothing new).
        """
        self._span += span
        if self._span < WATCH_EVERY:
            return None
        ticks, self._span = self._span, 0
        if not schedule.walking:
            self._ticks = [0.0] * 4
            self._saw_stance = [False] * 4
            self._saw_swing = [False] * 4
            self._last = [math.nan] * 4
            return None
        stance = schedule.stance(ticks, self._sched).tolist()
        limit, counts, saw_stance, saw_swing = self.limit_ticks, self._ticks, self._saw_stance, self._saw_swing
        new = [False] * 4
        readings = zip(force.tolist(), self._last, stance, self.dead.tolist(), strict=True)
        for i, (now, last, st, dead) in enumerate(readings):
            same = now == last
            self._last[i] = now
            # A reading that changed starts its foot's count again.
            counts[i] = t = (counts[i] + ticks) * same
            saw_stance[i] = in_stance = (saw_stance[i] and same) or st
            saw_swing[i] = in_swing = (saw_swing[i] and same) or not st
            # Only the feet not found before.
            new[i] = t >= limit and in_stance and in_swing and not dead
        if not any(new):
            return None
        self._found[:] = new
        self.dead |= self._found
        return self._found
