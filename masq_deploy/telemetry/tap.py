"""The telemetry tap: the control thread hands over a copy of each tick, a telemetry thread does the rest.

The control thread never blocks on telemetry. :meth:`TelemetryTap.offer` copies the tick's numbers into a
preallocated slot of a ring and returns; when the telemetry thread falls behind, the newest ticks are
dropped and counted. Sinks (the rerun recording, the zenoh link) run on the telemetry thread.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from masq_deploy.drivers.base import STATE_FLOAT_FIELDS, STATE_U32_FIELDS, BufferFloat, BufferViews, field_slices

if TYPE_CHECKING:
    from masq_deploy.drivers.base import JointCommand, RobotState
    from masq_deploy.runtime.estimator import BodyEstimate
    from masq_deploy.safety.supervisor import SafetyEvent

log = logging.getLogger(__name__)


@dataclasses.dataclass(slots=True)
class TickRecord:
    """One control tick as the loop hands it over.

    The loop keeps one record and refills it every tick, and its fields are the loop's own objects, overwritten by
    the next tick: a consumer copies what it keeps (as :meth:`TelemetryTap.offer` does).

    Attributes:
        t: Loop time (s).
        tick: Tick index since the loop started.
        mode: Supervisor mode name.
        state: The state this tick read.
        estimate: The estimator's latest output (None before the first state).
        cmd: The command sent.
        velocity: The velocity command vx, vy, wz given to the policy ((0, 0, 0) with no policy).
        gait: Gait name ("" with no policy).
        expected_stance: (4,) bool, the gait schedule's stance, policy leg order (None with no policy).
        phases: (4,) leg phases of the gait clock (cycles), policy leg order (None with no policy).
        health_level: The health monitors' level (0 OK, 1 WARN, 2 SIT, 3 DAMPING).
    """

    t: float = 0.0
    tick: int = 0
    mode: str = ""
    state: RobotState | None = None
    estimate: BodyEstimate | None = None
    cmd: JointCommand | None = None
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gait: str = ""
    expected_stance: np.ndarray | None = None
    phases: np.ndarray | None = None
    health_level: int = 0


#: A snapshot's arrays, in the order they lie in its row (:attr:`TickSnapshot.row`), with their lengths. The first
#: three groups are copies of a RobotState's float and uint32 buffers and of a JointCommand's, made by the control
#: thread in one call each; the last group is worked out on the telemetry thread.
SNAPSHOT_FIELDS: tuple[tuple[str, int], ...] = (
    *STATE_FLOAT_FIELDS,
    *STATE_U32_FIELDS,
    ("q_des", 12), ("dq_des", 12), ("kp", 12), ("kd", 12), ("tau_ff", 12),
    ("lin_vel", 3), ("projected_gravity", 3), ("contact", 4),
    ("stance_policy", 4), ("phases_policy", 4), ("commands", 3),
    ("tau_pred", 12), ("expected_stance", 4), ("phases", 4), ("battery", 3),
)
_SNAPSHOT_SCALARS = frozenset(("power_v", "power_a", "battery_soc"))
_SNAPSHOT_ARRAYS = frozenset(n for n, _ in SNAPSHOT_FIELDS) - _SNAPSHOT_SCALARS


_SNAPSHOT_SLICES = field_slices(SNAPSHOT_FIELDS)
#: Floats in a snapshot's row.
SNAPSHOT_WIDTH = _SNAPSHOT_SLICES["battery"].stop
_STATE_F = slice(0, sum(n for _, n in STATE_FLOAT_FIELDS))
_STATE_U = slice(_STATE_F.stop, _STATE_F.stop + sum(n for _, n in STATE_U32_FIELDS))
_CMD = slice(_SNAPSHOT_SLICES["q_des"].start, _SNAPSHOT_SLICES["tau_ff"].stop)


class TickSnapshot(BufferViews):
    """One control tick, copied. Joint arrays are SDK order, leg arrays SDK leg order (FR, FL, RR, RL).

    Every array is a view into one float64 row (:attr:`row`, :data:`SNAPSHOT_FIELDS` order); assigning one copies
    into its view.

    Attributes:
        t: Loop time (s, monotonic).
        tick: Tick index since the loop started.
        mode: Supervisor mode name.
        q, dq, tau_est: (12,) measured joints (rad, rad/s, N m).
        q_des, kp, kd: (12,) the command sent (rad, N m/rad, N m s/rad); q_des is NaN where kp is 0 (no target).
        dq_des, tau_ff: (12,) the command's velocity target and feed-forward torque.
        tau_pred: (12,) the torque the command asks for: kp (q_des - q) - kd dq (N m).
        quat: (4,) IMU orientation (w, x, y, z).
        gyro: (3,) body angular velocity (rad/s).
        acc, rpy: (3,) the IMU's specific force (m/s^2) and roll, pitch, yaw (rad).
        lin_vel: (3,) estimated body linear velocity (m/s, body frame).
        projected_gravity: (3,).
        foot_force: (4,) foot force readings.
        contact: (4,) measured contact (estimator's hysteresis), as 0/1.
        expected_stance: (4,) the gait schedule's stance, as 0/1 (zeros when no policy runs).
        phases: (4,) leg phases of the gait clock (cycles), SDK leg order.
        commands: (3,) velocity command vx, vy, wz.
        gait: Gait name.
        motor_temp: (12,) motor temperatures (C).
        motor_lost: (12,) each motor's lost-frame counter.
        motor_error: (12,) each motor's error word.
        battery: (3,) state of charge (%), voltage (V), current (A).
        health_level: The health monitors' level (0 OK, 1 WARN, 2 SIT, 3 DAMPING).
    """

    _ARRAYS = _SNAPSHOT_ARRAYS
    _FIELDS = _SNAPSHOT_ARRAYS | _SNAPSHOT_SCALARS | frozenset(
        ("t", "tick", "mode", "gait", "health_level", "scheduled"))
    power_v = BufferFloat("row", _SNAPSHOT_SLICES["power_v"].start)
    power_a = BufferFloat("row", _SNAPSHOT_SLICES["power_a"].start)
    battery_soc = BufferFloat("row", _SNAPSHOT_SLICES["battery_soc"].start)

    def __init__(self, **fields: Any) -> None:
        object.__setattr__(self, "row", np.zeros(SNAPSHOT_WIDTH))
        for name, sl in _SNAPSHOT_SLICES.items():
            if name not in _SNAPSHOT_SCALARS:
                object.__setattr__(self, name, self.row[sl])
        self.quat[0] = 1.0
        self.t, self.tick, self.mode, self.gait, self.health_level = 0.0, 0, "", "", 0
        #: Whether the tick came with a gait schedule (the loop runs a policy).
        self.scheduled = False
        self._assign(fields)

    def __repr__(self) -> str:
        return f"TickSnapshot(t={self.t}, tick={self.tick}, mode={self.mode!r}, gait={self.gait!r})"


class Sink(Protocol):
    """Something that consumes telemetry on the telemetry thread."""

    def handle(self, snap: TickSnapshot) -> None:
        """One tick."""

    def event(self, ev: SafetyEvent) -> None:
        """One supervisor event."""

    def close(self, summary: dict) -> None:
        """The run is over; ``summary`` is the loop's timing summary plus the tap's counters."""


class TelemetryTap:
    """Bounded hand-over from the control thread to the sinks.

    Args:
        sinks: Consumers, called in order on the telemetry thread.
        every: Keep one tick in ``every`` (1 keeps all 500 per second).
        capacity: Slots in the ring; when all are full, new ticks are dropped and counted.
        leg_policy_to_sdk: SDK leg index of each policy leg, to put the gait schedule in SDK leg order.
    """

    def __init__(self, sinks: list[Sink], *, every: int = 1, capacity: int = 1024,
                 leg_policy_to_sdk: np.ndarray | None = None) -> None:
        self.sinks = sinks
        self.every = max(1, every)
        self._slots = [TickSnapshot() for _ in range(capacity)]
        self._free: deque[TickSnapshot] = deque(self._slots)
        self._ready: deque[TickSnapshot | tuple[str, Any]] = deque()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._leg_map = leg_policy_to_sdk
        self._since_wake = 0
        #: Events handed over, handled by the sinks, and dropped because too many were pending.
        self.events_offered = 0
        self.events_handled = 0
        self.events_dropped = 0
        #: Ticks offered, ticks handed to the sinks, ticks dropped because the ring was full.
        self.offered = 0
        self.delivered = 0
        self.dropped = 0
        #: Exceptions raised by sinks (each sink failure is logged once and counted).
        self.sink_errors = 0
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self._thread.start()

    # ---- control thread ---------------------------------------------------------------------------
    def offer(self, rec: TickRecord) -> None:
        """Copy one tick into a free slot; never blocks.

        About ten calls copy the tick (the state's and the command's buffers whole); what can wait (the predicted
        torque, the schedule in SDK leg order) is worked out on the telemetry thread. That thread is woken once per
        :data:`WAKE_EVERY` ticks, and at once for an event, rather than every tick: each wake-up is a hand-over of
        the interpreter lock the control thread needs.
        """
        self.offered += 1
        if (rec.tick % self.every) != 0:
            return
        try:
            s = self._free.popleft()
        except IndexError:
            self.dropped += 1
            return
        st, est, row = rec.state, rec.estimate, s.row
        s.t, s.tick, s.mode, s.gait, s.health_level = rec.t, rec.tick, rec.mode, rec.gait, rec.health_level
        row[_STATE_F] = st.f
        row[_STATE_U] = st.u
        row[_CMD] = rec.cmd.buf.reshape(-1)
        if est is not None:
            s.lin_vel[:] = est.base_lin_vel
            s.projected_gravity[:] = est.projected_gravity
            s.contact[:] = est.contacts
        s.commands[:] = rec.velocity
        stance = rec.expected_stance
        s.scheduled = stance is not None and self._leg_map is not None
        if s.scheduled:
            s.stance_policy[:] = stance
            s.phases_policy[:] = rec.phases
        self._ready.append(s)
        self._since_wake += 1
        if self._since_wake >= WAKE_EVERY:
            self._since_wake = 0
            self._wake.set()

    def _finish(self, s: TickSnapshot) -> None:
        """The telemetry thread's part of a snapshot: what the command asks for, the schedule in SDK leg order."""
        np.subtract(s.q_des, s.q, out=s.tau_pred)
        s.tau_pred *= s.kp
        s.tau_pred -= s.kd * s.dq
        s.q_des[s.kp <= 0.0] = np.nan  # no stiffness: the target means nothing (a damping command's NO_POSITION)
        if s.scheduled:
            s.expected_stance[self._leg_map] = s.stance_policy
            s.phases[self._leg_map] = s.phases_policy
        else:
            s.expected_stance[:] = 0.0
            s.phases[:] = 0.0
        b = s.battery
        b[0], b[1], b[2] = s.battery_soc, s.power_v, s.power_a

    def event(self, ev: SafetyEvent) -> None:
        """Hand over one supervisor event; beyond :data:`EVENTS_PENDING_MAX` not yet handled, dropped and counted."""
        # Two counters, each written by one thread only, so no lock: offered here, handled on the telemetry thread.
        if self.events_offered - self.events_handled >= EVENTS_PENDING_MAX:
            self.events_dropped += 1
            return
        self.events_offered += 1
        self._ready.append(("event", ev))
        self._wake.set()

    # ---- telemetry thread -------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            self._wake.wait(0.05)
            self._wake.clear()
            while self._ready:
                item = self._ready.popleft()
                if isinstance(item, tuple):
                    self._call("event", item[1])
                    self.events_handled += 1
                    continue
                self._finish(item)
                self._call("handle", item)
                self.delivered += 1
                self._free.append(item)
            if self._stop.is_set() and not self._ready:
                return

    def _call(self, method: str, arg: Any) -> None:
        for sink in self.sinks:
            try:
                getattr(sink, method)(arg)
            except Exception:  # a broken sink must not stop the others, nor the robot
                self.sink_errors += 1
                if self.sink_errors == 1:
                    log.exception("telemetry sink %s failed; continuing without it for this item", sink)

    def close(self, summary: dict, timeout_s: float = 5.0) -> dict:
        """Drain, stop the thread, close the sinks; returns the summary with the tap's counters added."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=timeout_s)
        if self._thread.is_alive():
            log.warning("telemetry thread did not finish within %.0f s", timeout_s)
        full = dict(summary)
        full["telemetry"] = {"offered": self.offered, "delivered": self.delivered, "dropped": self.dropped,
                             "sink_errors": self.sink_errors, "events_dropped": self.events_dropped}
        for sink in self.sinks:
            try:
                sink.close(full)
            except Exception:
                log.exception("closing telemetry sink %s failed", sink)
        return full


#: Supervisor events waiting for the sinks beyond which new ones are dropped (a flood of refusals cannot grow it).
EVENTS_PENDING_MAX = 1000
#: Ticks offered between two wake-ups of the telemetry thread (20 ms at 500 Hz; it also wakes every 50 ms).
WAKE_EVERY = 10


def wait_until(predicate, timeout_s: float, period_s: float = 0.01) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` passes (for tests and shutdown)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())
