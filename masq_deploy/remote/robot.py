"""The robot's end of the operator link: telemetry out, commands and e-stop in, the operator's liveliness.

One zenoh session serves three roles:

- a telemetry :class:`~masq_deploy.telemetry.tap.Sink` (it runs on the telemetry thread): ``state`` at
  ``state_hz``, every safety ``event``, the ``summary`` at the end;
- an operator source: validated ``cmd/*`` messages become calls on an
  :class:`~masq_deploy.runtime.operator.OperatorInput`, from reader threads of this link's own, one per
  command key (an e-stop never waits behind a twist);
- a watch on operators' liveliness tokens. When the last one goes, the velocity command drops to zero at
  once and further motion commands are dropped until an operator is back; on the next control tick
  :meth:`RobotLink.on_tick` records an ``operator_left`` event, and with ``require_operator`` a robot in
  POLICY sits down.

A flood cannot reach the control loop: the commands come in through a
:class:`~masq_deploy.remote.command_intake.CommandIntake` (token buckets, replay guards, refusals counted). Zenoh's
own threads (its network I/O) run at ``nice`` 10 on Linux, so the receiving end of a flood yields the CPU to the
rest of the robot's process.

A twist not refreshed within the operator timeout is taken back to zero, with or without ``--auto``. A remote
``reset`` is refused unless the robot was started with ``allow_remote_reset`` (``--allow-remote-reset``): a
latched fault is reset at the robot.

Wire it into a run with ``run_session(..., operator=link.operator, sinks=[link.sink], on_tick=link.on_tick)``.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

from masq_deploy.remote import messages as m
from masq_deploy.remote.command_intake import MOTION, RATES, CommandIntake
from masq_deploy.remote.link_config import LinkConfig, RemoteLinkError, open_session
from masq_deploy.runtime.operator import OperatorInput
from masq_deploy.safety.limits import roll_pitch
from masq_deploy.safety.supervisor import Mode

if TYPE_CHECKING:
    from masq_deploy.telemetry.tap import TickSnapshot

log = logging.getLogger(__name__)


def _rpy(quat: Any) -> tuple[float, float, float]:
    """Roll, pitch (the supervisor's own computation) and yaw (rad) of a (w, x, y, z) quaternion."""
    roll, pitch = roll_pitch(quat)
    w, x, y, z = (float(v) for v in quat)
    return roll, pitch, math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class RobotLink:
    """The robot side of the zenoh operator link.

    Args:
        link: The session's configuration (:meth:`LinkConfig.for_robot`).
        robot_id: Names this robot's keys, ``masq/<robot_id>/...``; robots sharing a router need distinct ids.
        operator: Where commands go; a streaming one (velocity falls to zero without twists) when None.
        require_operator: Accept motion commands only while an operator holds a liveliness token, and sit
            down from POLICY when the last one leaves.
        clock: Time for the operator heartbeats; must be the control loop's clock (s).
        state_hz: Rate of ``telemetry/state`` (Hz); the tap hands over every tick, most are skipped.
        limits: Velocity commands are clipped to these; the policy's command ranges replace them once the
            contract is known (:meth:`sink`).
        gaits: Gait names ``cmd/gait`` may select; the policy's gait table replaces them (:meth:`sink`).
        duplicate_check_s: How long :meth:`open` listens for another robot with this id (s).
        allow_remote_reset: Take ``cmd/mode reset`` (it clears a latched fault); refused and counted otherwise.
        twist_timeout_s: A twist not refreshed for this long (s, on ``clock``) is taken back to zero; the robot
            config's operator timeout replaces it (:meth:`sink`).
        rates: Token buckets per command key, ``(per second, burst)``; :data:`RATES` when None.
        nice: Niceness of zenoh's own threads (Linux; see :func:`~masq_deploy.remote.link_config.open_session`): the
            receiving end of a flood then yields the CPU to the rest of the robot's process. 0 to leave them be.
    """

    def __init__(
        self,
        link: LinkConfig,
        *,
        robot_id: str = "go2",
        operator: OperatorInput | None = None,
        require_operator: bool = False,
        clock: Callable[[], float] = time.monotonic,
        state_hz: float = 50.0,
        limits: m.VelocityLimits | None = None,
        gaits: tuple[str, ...] = m.DEFAULT_GAITS,
        duplicate_check_s: float = 0.2,
        allow_remote_reset: bool = False,
        twist_timeout_s: float = 0.5,
        rates: dict[str, tuple[float, float]] | None = None,
        nice: int = 10,
    ) -> None:
        self.link = link
        self.keys = m.Keys(robot_id)
        self.operator = operator if operator is not None else OperatorInput(streaming=True, clock=clock)
        self.require_operator = require_operator
        self.clock = clock
        self.state_period = 1.0 / state_hz
        self.limits = limits or m.VelocityLimits()
        self.duplicate_check_s = duplicate_check_s
        self.twist_timeout_s = twist_timeout_s
        self.nice = nice
        # Protects the counters, the operator set and the gate among this link's threads (the readers, zenoh's
        # liveliness callbacks, the telemetry thread). The control thread never takes it: on_tick reads the
        # deque and the twist time below, whose updates are single atomic steps.
        self._lock = threading.Lock()
        self.intake = CommandIntake(
            self.keys,
            self._lock,
            self._gates,
            self._apply,
            gaits=frozenset(gaits),
            allow_remote_reset=allow_remote_reset,
            rates=RATES if rates is None else rates,
        )
        #: Telemetry messages sent, per key suffix.
        self.published: collections.Counter[str] = collections.Counter()
        self._operators: set[str] = set()
        self._gated = require_operator
        self._pending: collections.deque[str] = collections.deque(maxlen=32)
        self._twist_at: float | None = None  # when the last twist was applied (clock); None once taken back
        #: Twists taken back to zero because none came within ``twist_timeout_s``.
        self.stale_twists = 0
        #: When the last e-stop was handed to the operator input (clock), or None.
        self.estop_at: float | None = None
        self._last_state_t: float | None = None
        self._run_dir: Path | None = None
        self._session: Any = None
        self._pubs: dict[str, Any] = {}
        self._handles: list[Any] = []

    @property
    def received(self) -> collections.Counter[str]:
        """Accepted commands per key suffix."""
        return self.intake.received

    @property
    def dropped(self) -> collections.Counter[str]:
        """Dropped messages per reason (:data:`messages.REASONS`)."""
        return self.intake.dropped

    @property
    def allow_remote_reset(self) -> bool:
        """Whether ``cmd/mode reset`` is taken (it clears a latched fault)."""
        return self.intake.allow_remote_reset

    @property
    def missed(self) -> int:
        """Commands never taken, from the gaps in the senders' numbering (see :class:`CommandIntake`)."""
        return self.intake.missed

    # ---- lifecycle --------------------------------------------------------------------------------
    def open(self) -> RobotLink:
        """Open the session, take the robot's token and start listening for commands and operators.

        Raises:
            RemoteLinkError: zenoh could not open the session, or a robot with this id is already on the
                network (two robots obeying the same commands).
        """
        self._session = s = open_session(self.link, nice=self.nice)
        others = threading.Event()
        try:
            # Another holder of our token answers this subscriber's history; a liveliness get would be the
            # obvious tool, but from a client it sometimes returns empty at once.
            probe = s.liveliness().declare_subscriber(
                self.keys.robot_token,
                lambda sample: others.set() if sample.kind == zenoh.SampleKind.PUT else None,
                history=True,
            )
            t_probe = time.monotonic()
            self._pubs = {
                "telemetry/state": s.declare_publisher(
                    self.keys.key("telemetry/state"), congestion_control=zenoh.CongestionControl.DROP, express=True
                ),
                # Events and the summary are rare and worth waiting for; this blocks the telemetry thread
                # at worst, never the control thread.
                "telemetry/event": s.declare_publisher(
                    self.keys.key("telemetry/event"), congestion_control=zenoh.CongestionControl.BLOCK
                ),
                "telemetry/summary": s.declare_publisher(
                    self.keys.key("telemetry/summary"), congestion_control=zenoh.CongestionControl.BLOCK
                ),
            }
            # Operators first, with history: tokens already there count before any command is judged.
            # Every handle is kept: zenoh undeclares a liveliness token as soon as its object is dropped.
            self._handles = [s.liveliness().declare_subscriber(self.keys.operators, self._on_operator, history=True)]
            others.wait(max(0.0, self.duplicate_check_s - (time.monotonic() - t_probe)))
            probe.undeclare()
            if others.is_set():
                raise RemoteLinkError(
                    f"another robot already holds {self.keys.robot_token} on this zenoh network "
                    f"(or this robot's previous run, for up to {self.link.lease_s:.0f} s after it ended); "
                    "give each robot its own --robot-id"
                )
            self.intake.start(s)
            self._handles.append(s.liveliness().declare_token(self.keys.robot_token))
        except BaseException:
            self.shutdown()
            raise
        log.info("zenoh link up: %s on %s", self.keys.prefix, ", ".join(self.link.listen + self.link.connect))
        return self

    def __enter__(self) -> RobotLink:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    def shutdown(self) -> None:
        """Stop the readers and close the session (operators see the robot's token go). Safe to call twice."""
        self.intake.stop()
        s, self._session = self._session, None
        self._handles, self._pubs = [], {}
        if s is not None and not s.is_closed():
            s.close()

    # ---- telemetry sink (telemetry thread) --------------------------------------------------------
    def sink(self, run_dir: Path | None, robot: Any, contract: Any) -> RobotLink:
        """The sink factory ``run_session`` calls: adopts the policy's gaits and command ranges, and the robot
        config's operator timeout for twists."""
        self._run_dir = Path(run_dir) if run_dir is not None else None
        timeout = getattr(getattr(robot, "safety", None), "operator_timeout_s", None)
        if isinstance(timeout, int | float) and timeout > 0:
            self.twist_timeout_s = float(timeout)
        hz = getattr(getattr(robot, "rates", None), "command_hz", None)
        if isinstance(hz, int | float) and hz > 0:
            self.intake.tick_period = 1.0 / hz
        if contract is not None:
            self.intake.gaits = frozenset(contract.gait.table)
            self.limits = m.VelocityLimits.from_contract(contract, self.limits)
        return self

    def _put(self, suffix: str, body: bytes) -> None:
        pub = self._pubs.get(suffix)
        if pub is None or self._session is None:
            return
        pub.put(body)
        with self._lock:
            self.published[suffix] += 1

    def handle(self, snap: TickSnapshot) -> None:
        """One tick; published when ``state_period`` has passed since the last one published."""
        # A clock that went back (a new run on the same link) restarts the decimation rather than stalling it.
        if self._last_state_t is not None and 0.0 <= snap.t - self._last_state_t < self.state_period - 1e-9:
            return
        self._last_state_t = snap.t
        body = m.encode(
            "telemetry/state",
            t=round(float(snap.t), 6),
            tick=int(snap.tick),
            mode=snap.mode,
            gait=snap.gait,
            vel=m.numbers(snap.lin_vel),
            cmd=m.numbers(snap.commands),
            contact=m.numbers(snap.contact),
            stance=m.numbers(snap.expected_stance),
            force=m.numbers(snap.foot_force),
            rpy=m.numbers(_rpy(snap.quat)),
        )
        self._put("telemetry/state", body)

    def event(self, ev: Any) -> None:
        """One supervisor event."""
        mode = ev.mode.value if isinstance(ev.mode, Mode) else str(ev.mode)
        reason = ev.reason if len(ev.reason) <= 500 else ev.reason[:497] + "..."
        self._put("telemetry/event", m.encode("telemetry/event", t=float(ev.t), kind=ev.kind, reason=reason, mode=mode))

    def close(self, summary: dict) -> None:
        """The run is over: publish the summary and write ``remote.json`` into the run directory.

        The session stays open for :meth:`shutdown`, so the summary is not cut off by closing it.
        """
        stats = self.stats()
        self._put("telemetry/summary", m.encode("telemetry/summary", summary=summary, link=stats))
        if self._run_dir is not None and self._run_dir.is_dir():
            (self._run_dir / "remote.json").write_text(json.dumps(stats, indent=2) + "\n", encoding="utf-8")

    def stats(self) -> dict:
        """The link's counters: commands received, messages dropped per reason, ``missed`` (gaps in the senders'
        numbering: rate-limited, shed by a buffer or lost), twists timed out, when the last e-stop was handed on,
        telemetry published, and the operator input's own counts."""
        with self._lock:
            return {
                "robot_id": self.keys.robot_id,
                "received": dict(self.received),
                "dropped": dict(self.dropped),
                "missed": self.missed,
                "stale_twists": self.stale_twists,
                "estop_at": self.estop_at,
                "published": dict(self.published),
                "operators": sorted(self._operators),
                "operator_input": self.operator.stats(),
            }

    # ---- commands (the intake's reader threads, under the lock) -----------------------------------
    def _gates(self, suffix: str) -> bool:
        """Whether a command on ``suffix`` is refused now: a motion command while no operator is there."""
        return suffix in MOTION and self._gated and not self._operators

    def _apply(self, suffix: str, msg: dict) -> None:
        op = self.operator
        if suffix == "cmd/twist":
            vx, vy, wz = self.limits.clip(msg["vx"], msg["vy"], msg["wz"])
            now = self.clock()
            self._twist_at = now
            op.set_velocity(vx, vy, wz, now=now)
        elif suffix == "cmd/gait":
            op.set_gait(msg["name"])
        elif suffix == "cmd/mode":
            op.request(msg["action"], f"remote {msg['action']}", now=self.clock())
        elif suffix == "cmd/estop":
            self.estop_at = self.clock()
            op.estop(f"remote e-stop: {msg.get('reason') or 'no reason given'}")

    # ---- operators' liveliness (zenoh threads) ----------------------------------------------------
    def _on_operator(self, sample: Any) -> None:
        name = self.keys.suffix(str(sample.key_expr)).removeprefix("operator/")
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._operators.add(name)
                self._gated = False
                log.info("operator %s joined", name)
                return
            self._operators.discard(name)
            if self._operators:
                return
            self._gated = True
            self._pending.append(name)
            # Zero at once rather than on the next tick: a policy step may come first.
            self._twist_at = None
            self.operator.set_velocity(0.0, 0.0, 0.0)

    @property
    def operators(self) -> set[str]:
        """Names of the operators whose liveliness tokens are alive."""
        with self._lock:
            return set(self._operators)

    # ---- control thread ---------------------------------------------------------------------------
    def on_tick(self, loop: Any) -> None:
        """Take a twist that was not refreshed back to zero; record an operator that left, and with
        ``require_operator`` sit down from POLICY.

        Pass as ``on_tick`` to ``run_session``; it runs on the control thread after every tick, where the
        supervisor may be touched. It takes no lock; nothing to do costs two clock reads and a deque check.
        """
        self.intake.tick_end = time.monotonic()
        t = self._twist_at
        if t is not None and self.clock() - t > self.twist_timeout_s:
            self._twist_at = None
            self.operator.set_velocity(0.0, 0.0, 0.0)
            self.stale_twists += 1
            if not self.operator.streaming:  # a streaming input's own timeout already says so
                loop.sup.note(
                    "twist_timeout",
                    f"no cmd/twist for more than {self.twist_timeout_s} s: velocity command set to zero",
                )
        if not self._pending:
            return
        names = []
        while True:
            try:
                names.append(self._pending.popleft())
            except IndexError:
                break
        mode = loop.sup.mode
        for name in names:
            reason = (
                f"operator {name} left (its liveliness token {self.keys.key('operator/' + name)} is gone) "
                f"in {mode.value}: velocity command set to zero"
            )
            if self.require_operator and mode is Mode.POLICY:
                # Halt, then sit: sitting straight out of a trot can throw the robot over its own momentum.
                reason += "; halting, then sitting down (--require-operator)"
                loop.soft_stop(f"operator {name} left (--require-operator)")
            loop.sup.note("operator_left", reason)
