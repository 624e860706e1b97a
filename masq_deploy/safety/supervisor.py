"""The supervisor: one explicit state machine between the policy and the motors.

Modes::

    PASSIVE --stand--> STAND --policy--> POLICY
       ^                 ^  \\             |  \\
       |                 |   \\--sit--> SIT <-sit
       |                 +----stand-------+
       +-- (SIT finished)                         any --fault/e-stop/damping--> DAMPING (latched)
       +---------------------- reset (operator) ------------------------------------+

Every tick, whatever the mode: a non-finite or stale state (joints, gyro, accelerometer, or a quaternion whose
norm is not 1) latches DAMPING; the health monitors (:mod:`~masq_deploy.safety.health`) judge each new state and
warn, ask for a SIT that ends in DAMPING (no stand until they allow it), or latch DAMPING. In STAND, POLICY and SIT,
tilt past the limit or a joint faster than its limit latches DAMPING, and targets are clamped to the
joint limits, rate-limited and torque-limited. Every event carries a timestamp and a reason (a transition also
its :class:`Transition`: from, to, why), is counted, and goes to the ``on_event`` callback (the run directory and
telemetry). The log gets faults and refusals as warnings, the limits' and overruns' detail at INFO.

Operator requests and e-stops may come from any thread; they are queued and applied at the start of the
next tick, so an e-stop reaches the motors on the next tick. An e-stop drops every request queued with it.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import logging
import math
from collections.abc import Callable

import numpy as np

from masq_deploy.config import RobotConfig
from masq_deploy.drivers.base import JointCommand, RobotState
from masq_deploy.runtime.console import DETAIL_KINDS, PROGRESS, PROGRESS_KINDS
from masq_deploy.safety.health import HealthMonitor, Level
from masq_deploy.safety.limits import TargetLimiter, roll_pitch_of

log = logging.getLogger(__name__)


class Mode(enum.Enum):
    """Supervisor modes."""

    PASSIVE = "PASSIVE"
    STAND = "STAND"
    POLICY = "POLICY"
    SIT = "SIT"
    DAMPING = "DAMPING"


#: Operator requests and the modes they are allowed from.
_ALLOWED = {
    "stand": {Mode.PASSIVE, Mode.POLICY, Mode.SIT},
    "policy": {Mode.STAND},
    "sit": {Mode.STAND, Mode.POLICY},
    "damping": {Mode.PASSIVE, Mode.STAND, Mode.POLICY, Mode.SIT},
    "reset": {Mode.DAMPING},
}
_TARGET = {"stand": Mode.STAND, "policy": Mode.POLICY, "sit": Mode.SIT, "damping": Mode.DAMPING, "reset": Mode.PASSIVE}

#: After the health monitors ask for SIT in POLICY, the control loop halts the walk (1 s at zero velocity) and asks
#: for SIT: sitting straight out of a trot can throw the robot. A supervisor that no loop halts sits after this (s).
HEALTH_HALT_S = 2.0

#: Repeated limit events (clamps) are counted every tick but logged at most this often (s).
_EVENT_LOG_PERIOD = 1.0


@dataclasses.dataclass(frozen=True, slots=True)
class Transition:
    """A change of mode: from ``frm`` to ``to``, because of ``why``."""

    frm: Mode
    to: Mode
    why: str

    def __str__(self) -> str:
        return f"{self.frm.value} -> {self.to.value}: {self.why}"


@dataclasses.dataclass(frozen=True)
class SafetyEvent:
    """Something the supervisor did and why.

    Attributes:
        t: Time (s, the loop's monotonic clock).
        kind: A short name, e.g. ``transition``, ``tilt``, ``joint_limit``.
        reason: A human-readable reason (for a transition, ``"FROM -> TO: why"``).
        mode: The mode after the event.
        tick_late_s: How late the tick that raised it started against its deadline (s): a loop the host held up
            shows here.
        transition: The change of mode, for a ``transition`` event; None for every other kind.
    """

    t: float
    kind: str
    reason: str
    mode: Mode
    tick_late_s: float = 0.0
    transition: Transition | None = None

    def to_dict(self) -> dict[str, object]:
        """The event as ``events.jsonl`` and telemetry write it: t, kind, reason, mode, and for a transition its
        from, to and why."""
        out: dict[str, object] = {"t": self.t, "kind": self.kind, "reason": self.reason, "mode": self.mode.value}
        if (move := self.transition) is not None:
            out["from"], out["to"], out["why"] = move.frm.value, move.to.value, move.why
        return out


def _smooth(alpha: float) -> float:
    """A cosine ramp from 0 to 1 with zero slope at both ends."""
    a = min(max(alpha, 0.0), 1.0)
    return 0.5 - 0.5 * math.cos(math.pi * a)


#: How far the IMU quaternion's norm may stray from 1 before the orientation is not believed (an all-zero
#: quaternion, which reads as level to a careless conversion, has norm 0).
QUAT_NORM_TOLERANCE = 0.1

#: The state fields the loop reads, in the order a bad one is reported.
_STATE_FIELDS = ("q", "dq", "quat", "gyro", "acc")
#: The modes that send a position target, and so are tilt-checked, velocity-checked and limited.
_HOLDING = frozenset((Mode.STAND, Mode.POLICY, Mode.SIT))


def _bad_state(state: RobotState, q: list[float], dq: list[float], quat: list[float]) -> str | None:
    """Why a state sample cannot be acted on, or None: NaN/Inf anywhere the loop reads, or a broken quaternion.

    ``q``, ``dq`` and ``quat`` are the state's joints and quaternion as Python floats (the caller uses them again).
    """
    w, x, y, z = quat
    # One sum over every value: NaN or Inf anywhere makes it NaN or Inf. Only then (or when huge finite values
    # overflow it) is each field looked at, for the message.
    if not math.isfinite(sum(q) + sum(dq) + w + x + y + z + sum(state.gyro.tolist()) + sum(state.acc.tolist())):
        for name in _STATE_FIELDS:
            if not np.isfinite(getattr(state, name)).all():
                return f"{name} holds NaN or Inf"
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
        return f"IMU quaternion norm {norm:.3f} (expected 1 +- {QUAT_NORM_TOLERANCE})"
    return None


def _finite_target(q_policy: np.ndarray | None) -> np.ndarray | None:
    """The policy's targets as a contiguous float64 array, or None when there are none or one is NaN or Inf."""
    if q_policy is None:
        return None
    target = np.ascontiguousarray(q_policy, dtype=np.float64)
    # A non-finite sum is a NaN or Inf, or finite values that overflow it: only then look at each.
    if math.isfinite(sum(target.tolist())) or np.isfinite(target).all():
        return target
    return None


class Supervisor:
    """Turns the policy's targets into the command actually sent, according to the mode and the limits.

    Args:
        robot: Limits, gains, poses and safety thresholds.
        policy_kp: (12,) stiffness while in POLICY, SDK order (from the policy contract).
        policy_kd: (12,) damping while in POLICY, SDK order.
        on_event: Called with every :class:`SafetyEvent` (from the control thread; keep it cheap).
    """

    def __init__(
        self,
        robot: RobotConfig,
        *,
        policy_kp: np.ndarray | None = None,
        policy_kd: np.ndarray | None = None,
        on_event: Callable[[SafetyEvent], None] | None = None,
    ) -> None:
        self.robot = robot
        self.limits = TargetLimiter(robot)
        self.safety = robot.safety
        g = robot.gains
        self.policy_kp = np.full(12, g.kp) if policy_kp is None else np.asarray(policy_kp, dtype=np.float64)
        self.policy_kd = np.full(12, g.kd) if policy_kd is None else np.asarray(policy_kd, dtype=np.float64)
        self.stand_kp, self.stand_kd = np.full(12, g.stand_kp), np.full(12, g.stand_kd)
        self.default_pos = np.array(robot.joints.default_pos)
        self.lying_pos = np.array(robot.joints.lying_pos)
        self.mode = Mode.PASSIVE
        self.on_event = on_event
        #: Count of every event kind since start.
        self.counts: collections.Counter[str] = collections.Counter()
        #: The most recent events (bounded).
        self.events: collections.deque[SafetyEvent] = collections.deque(maxlen=1000)
        #: Incremented on every entry into POLICY: the loop resets the policy's hidden state when it changes.
        self.policy_epoch = 0
        #: The fault that latched DAMPING most recently, or None.
        self.latched: SafetyEvent | None = None
        self._requests: collections.deque[tuple[str, str]] = collections.deque()
        self._last_logged: dict[str, float] = {}
        self._cmd = JointCommand()
        #: The previous tick's target, once there is one: the rate limit's reference (the limits overwrite it).
        self._q_prev = np.zeros(12)
        self._have_prev = False
        self._interp_from = np.zeros(12)
        self._interp_to = np.zeros(12)
        # The interpolation's span (to - from), and the per-tick target it makes.
        self._interp_span = np.zeros(12)
        self._interp_target = np.zeros(12)
        self._interp_t0 = 0.0
        self._interp_T = 1.0
        self._now = 0.0
        self._tick_late = 0.0
        #: The health monitors (motor temperature and flags, battery), fed every new state in :meth:`tick`.
        self.health = HealthMonitor(robot.health, robot.rates.command_hz, robot.robot.joint_names)
        #: Why the health monitors sit the robot down (that SIT ends in DAMPING, and nothing stands it up), or None;
        #: and when they asked.
        self._health_sit: str | None = None
        self._health_sit_t = 0.0

    # ---- inputs from other threads ----------------------------------------------------------------
    def request(self, action: str, reason: str = "operator") -> None:
        """Queue an operator request: stand, policy, sit, damping or reset."""
        if action not in _ALLOWED:
            raise ValueError(f"unknown supervisor request {action!r}; known: {sorted(_ALLOWED)}")
        self._requests.append((action, reason))

    def estop(self, reason: str = "e-stop") -> None:
        """Latch DAMPING on the next tick."""
        self._requests.append(("estop", reason))

    # ---- events -----------------------------------------------------------------------------------
    def _event(self, kind: str, reason: str, *, throttle: bool = False, transition: Transition | None = None) -> None:
        self.counts[kind] += 1
        if throttle:
            last = self._last_logged.get(kind)
            if last is not None and self._now - last < _EVENT_LOG_PERIOD:
                return
            self._last_logged[kind] = self._now
        ev = SafetyEvent(self._now, kind, reason, self.mode, self._tick_late, transition)
        self.events.append(ev)
        if kind in PROGRESS_KINDS:
            log.info("mode %s" if kind == "transition" else "%s", reason, extra=PROGRESS)
        else:
            log.log(logging.INFO if kind in DETAIL_KINDS else logging.WARNING, "[%s] %s: %s", self.mode.value, kind,
                    reason)
        if self.on_event is not None:
            self.on_event(ev)

    def note(self, kind: str, reason: str, *, throttle: bool = False) -> None:
        """Record an event that changes no mode (an overrun, a lost operator), counted and logged."""
        self._event(kind, reason, throttle=throttle)

    def _enter(self, mode: Mode, reason: str, q: np.ndarray) -> None:
        old = self.mode
        self.mode = mode
        if mode is Mode.DAMPING:
            self._health_sit = None
        if mode is Mode.STAND:
            self._start_interp(q, self.default_pos, self.safety.stand_duration_s)
        elif mode is Mode.SIT:
            self._start_interp(q, self.lying_pos, self.safety.sit_duration_s)
        elif mode is Mode.POLICY:
            self.policy_epoch += 1
        self._q_prev[...] = q
        self._have_prev = True
        move = Transition(old, mode, reason)
        self._event("transition", str(move), transition=move)

    def fault(self, kind: str, reason: str, q: np.ndarray) -> None:
        """Latch DAMPING because of a fault (also callable by the loop, e.g. for a failed policy step)."""
        if self.mode is not Mode.DAMPING:
            self._enter(Mode.DAMPING, f"{kind}: {reason}", q)
            self.latched = SafetyEvent(self._now, kind, reason, Mode.DAMPING, self._tick_late)
        self._event(kind, reason)

    def _start_interp(self, q_from: np.ndarray, q_to: np.ndarray, duration: float) -> None:
        # From the measured pose brought inside the clamp: a joint resting just past it (the Go2 lying on its
        # calves' stops) starts there, instead of every target of the first stretch being clamped and counted.
        self._interp_from[:] = q_from
        self.limits.clamp_position(self._interp_from)
        self._interp_to[:] = q_to
        np.subtract(self._interp_to, self._interp_from, out=self._interp_span)
        self._interp_t0 = self._now
        self._interp_T = max(duration, 1e-6)

    def interpolation_done(self) -> bool:
        """True once STAND or SIT has reached its pose."""
        return self._now - self._interp_t0 >= self._interp_T

    # ---- the tick ---------------------------------------------------------------------------------
    def apply_requests(self, now: float, state: RobotState) -> None:
        """Apply queued operator requests and e-stops (also done at the start of :meth:`tick`).

        The control loop calls this before its policy section, so a tick that enters POLICY also runs
        the policy's first step.
        """
        self._now = now
        q = state.q
        if not self._requests:
            return
        pending = list(self._requests)
        self._requests.clear()
        estops = [reason for action, reason in pending if action == "estop"]
        if estops:
            # An e-stop is authoritative: every request queued with it, before or after, is dropped.
            for reason in estops:
                self.fault("estop", reason, q)
            dropped = len(pending) - len(estops)
            if dropped:
                self.counts["dropped_by_estop"] += dropped
                self._event("refused", f"{dropped} request(s) queued with the e-stop dropped")
            return
        for action, reason in pending:
            if action in ("stand", "policy") and (self._health_sit or self.health.level >= Level.SIT):
                self._event("refused", f"{action} refused while the health monitors hold the robot down ({reason})")
            elif self.mode in _ALLOWED[action]:
                if action == "policy" and not self.interpolation_done():
                    self._event("refused", f"policy requested before STAND reached the default pose ({reason})")
                else:
                    self._enter(_TARGET[action], reason, q)
                    if action == "damping":
                        self.latched = SafetyEvent(now, "damping_request", reason, Mode.DAMPING)
            elif self.mode is not _TARGET[action]:
                self._event("refused", f"{action} is not allowed from {self.mode.value} ({reason})")

    def tick(
        self,
        now: float,
        state: RobotState,
        *,
        state_age: float,
        q_policy: np.ndarray | None = None,
        policy_ok: bool = True,
        tick_late_s: float = 0.0,
    ) -> JointCommand:
        """One command tick.

        Args:
            now: Loop time (s, monotonic).
            state: The latest state.
            state_age: Seconds since that state was received.
            q_policy: (12,) the policy's joint targets (SDK order), in POLICY.
            policy_ok: False when the observation or action held NaN/Inf this tick.
            tick_late_s: How late this tick started (s); kept in the events it raises.

        Returns:
            The command to send (reused between ticks).
        """
        self._tick_late = tick_late_s
        self._now = now
        if self._requests:
            self.apply_requests(now, state)
        q = state.q
        # The state as Python floats, taken once: the checks and the limits below all read them. Nothing leaves
        # DAMPING within a tick, so a tick that starts in DAMPING needs none of them.
        ql = dql = quat = target = None

        if self.mode is not Mode.DAMPING:
            ql, dql, quat = q.tolist(), state.dq.tolist(), state.quat.tolist()
            if (bad := _bad_state(state, ql, dql, quat)) is not None:
                self.fault("bad_state", bad, q)
            elif state_age > self.safety.state_timeout_s:
                late = f"; this tick started {tick_late_s * 1e3:.1f} ms late" if tick_late_s > 0.001 else ""
                self.fault(
                    "state_timeout",
                    f"no fresh LowState for {state_age * 1e3:.1f} ms "
                    f"(limit {self.safety.state_timeout_s * 1e3:.0f} ms){late}",
                    q,
                )
        if self.health.update(state):
            self._on_health(q)
        if self._health_sit and self.mode is Mode.POLICY and self._now - self._health_sit_t >= HEALTH_HALT_S:
            self._enter(Mode.SIT, f"health_sit: {self._health_sit} (no halt within {HEALTH_HALT_S:g} s)", q)
        if self.mode in _HOLDING:
            roll, pitch = roll_pitch_of(*quat)
            tilt = self.safety.tilt_limit
            if abs(roll) > tilt or abs(pitch) > tilt:
                self.fault("tilt", f"roll {roll:+.2f} pitch {pitch:+.2f} rad beyond {self.safety.tilt_limit} rad", q)
            elif fast := self.limits.fast_joints(dql):
                names = [self.robot.robot.joint_names[i] for i in fast]
                self.fault("joint_velocity", f"{', '.join(names)} faster than the limit", q)
            elif self.mode is Mode.POLICY and (not policy_ok or (target := _finite_target(q_policy)) is None):
                self.fault(
                    "policy_nan",
                    "observation or action holds NaN or Inf"
                    if not policy_ok or q_policy is not None
                    else "no policy target",
                    q,
                )
        return self._command(state, target)

    def _on_health(self, q: np.ndarray) -> None:
        """Act on this tick's health events: each is logged; the worst DAMPING latches DAMPING; the worst SIT sits the
        robot down from STAND (from POLICY the loop halts the walk first: :attr:`health_stop`), damps once it sits,
        and latches DAMPING from PASSIVE (it lies)."""
        worst = self.health.worst()
        for ev in self.health.events:
            if ev is not worst:
                self._event(ev.kind, ev.reason)
        if worst.level is Level.DAMPING:
            self.fault(worst.kind, worst.reason, q)
        elif worst.level is Level.SIT and self.mode is Mode.PASSIVE:
            self.fault("health_damping", f"{worst.reason}; lying: damping latched", q)
        elif worst.level is Level.SIT and self.mode in (Mode.STAND, Mode.POLICY, Mode.SIT):
            if self._health_sit is None:
                self._health_sit, self._health_sit_t = worst.reason, self._now
            if self.mode is Mode.STAND:
                self._enter(Mode.SIT, f"{worst.kind}: {worst.reason}", q)
            self._event(worst.kind, worst.reason)
        else:
            self._event(worst.kind, worst.reason)

    @property
    def health_stop(self) -> str | None:
        """Why the health monitors want the robot sat down, while they do (the loop halts the walk, then asks for
        SIT), or None."""
        return self._health_sit

    def _command(self, state: RobotState, target: np.ndarray | None) -> JointCommand:
        """The command of the mode: damping, or ``target`` (POLICY; else the STAND/SIT interpolation) limited."""
        q_state = state.q
        cmd = self._cmd
        mode = self.mode
        g = self.robot.gains
        if mode is Mode.PASSIVE:
            return cmd.set_damping(g.passive_kd)
        if mode is Mode.DAMPING:
            return cmd.set_damping(g.damping_kd)
        if mode is Mode.POLICY:
            kp, kd = self.policy_kp, self.policy_kd
        else:
            a = _smooth((self._now - self._interp_t0) / self._interp_T)
            if mode is Mode.SIT and a >= 1.0:
                if self._health_sit is not None:
                    self.fault("health_damping", f"{self._health_sit}; sat down: damping latched", q_state)
                    return cmd.set_damping(g.damping_kd)
                self._enter(Mode.PASSIVE, "sit finished", q_state)
                return cmd.set_damping(g.passive_kd)
            target = self._interp_target
            np.multiply(self._interp_span, a, out=target)
            np.add(target, self._interp_from, out=target)
            kp, kd = self.stand_kp, self.stand_kd
        # (Copies with [...]: numpy's fast path for a whole-array assignment, cheaper than a [:] slice.)
        cmd.kp[...] = kp
        cmd.kd[...] = kd
        # The targets limited into cmd.q (and into the rate limit's reference); dq and tau zeroed.
        flags = self.limits.command(cmd, target, self._q_prev, self._have_prev, q_state, state.dq)
        if flags:
            if flags & 1:
                self._event("joint_limit", "target clamped to the joint limits", throttle=True)
            if flags & 2:
                self._event("rate_limit", "target change limited per tick", throttle=True)
            if flags & 4:
                self._event("torque_limit", "predicted torque clamped", throttle=True)
        self._have_prev = True
        return cmd
