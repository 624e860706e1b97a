"""The operator's end of the link: send commands, hold a liveliness token, receive telemetry.

:class:`OperatorLink` is one client session to a robot (or a router) with the operator's token
``masq/<robot_id>/operator/<name>``; the robot reacts when that token goes. Every command it sends carries
the session's random id and a number counting up per key, so the robot can drop a replay. :class:`TeleopStreamer`
forwards a local :class:`~masq_deploy.runtime.operator.OperatorInput` (fed by keyboard keys with the same
meaning as on the robot) and streams the velocity at ~20 Hz, which doubles as the heartbeat the robot's
loop needs. :class:`TelemetryListener` validates what the robot publishes.
"""

from __future__ import annotations

import collections
import logging
import os
import re
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from masq_deploy.remote import messages as m
from masq_deploy.remote.link_config import LinkConfig, open_session
from masq_deploy.runtime.operator import OperatorInput

log = logging.getLogger(__name__)

#: Time given to the last commands to leave before the operator token goes (s).
_FLUSH_S = 0.05


def default_operator_name() -> str:
    """``<host>-<pid>``, made into one key-expression chunk."""
    host = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:40] or "operator"
    return f"{host}-{os.getpid()}"


class OperatorLink:
    """A client session that commands one robot.

    Args:
        link: The session's configuration (:meth:`LinkConfig.for_operator`).
        robot_id: The robot to command.
        name: This operator's name in its liveliness token; ``<host>-<pid>`` when None.
    """

    def __init__(self, link: LinkConfig, *, robot_id: str = "go2", name: str | None = None) -> None:
        self.link = link
        self.keys = m.Keys(robot_id)
        self.name = m.check_name(name or default_operator_name(), "operator name")
        #: Messages sent, per key suffix.
        self.sent: collections.Counter[str] = collections.Counter()
        #: This session's id in every command (``sid``); a new one each time the link opens.
        self.session_id = m.new_session_id()
        # Protects the per-key numbering: the streamer's thread and the caller's may send at once.
        self._send_lock = threading.Lock()
        self._seq: collections.Counter[str] = collections.Counter()
        self._robot_seen = threading.Event()
        self._robot_alive = threading.Event()
        self._session: Any = None
        self._token: Any = None
        self._robot_sub: Any = None
        self._pubs: dict[str, Any] = {}

    def open(self) -> OperatorLink:
        """Connect, take the operator token and watch the robot's token.

        Raises:
            RemoteLinkError: Nothing answers at the endpoint, or it refused the credentials.
        """
        with self._send_lock:
            self.session_id = m.new_session_id()
            self._seq.clear()
        self._session = s = open_session(self.link)
        cc = zenoh.CongestionControl
        try:
            self._robot_sub = s.liveliness().declare_subscriber(self.keys.robot_token, self._on_robot, history=True)
            # Kept: zenoh undeclares a liveliness token as soon as its object is dropped.
            self._token = s.liveliness().declare_token(self.keys.operator_token(self.name))
            # A late twist is worthless (the next one is 50 ms behind it): drop rather than queue.
            self._pubs["cmd/twist"] = s.declare_publisher(
                self.keys.key("cmd/twist"), congestion_control=cc.DROP, express=True
            )
            for suffix in ("cmd/gait", "cmd/mode"):
                self._pubs[suffix] = s.declare_publisher(
                    self.keys.key(suffix), congestion_control=cc.BLOCK, priority=zenoh.Priority.INTERACTIVE_HIGH
                )
            self._pubs["cmd/estop"] = s.declare_publisher(
                self.keys.key("cmd/estop"), congestion_control=cc.BLOCK, priority=zenoh.Priority.REAL_TIME, express=True
            )
        except BaseException:
            self.close()
            raise
        return self

    def __enter__(self) -> OperatorLink:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Drop the operator token (the robot zeroes its velocity command) and close. Safe to call twice."""
        token, self._token = self._token, None
        if token is not None:
            # The token's removal travels at a higher priority than data and would overtake the last
            # commands (a final zero twist, a sit request): give them a moment to leave first.
            time.sleep(_FLUSH_S)
            token.undeclare()
        s, self._session = self._session, None
        self._robot_sub, self._pubs = None, {}
        if s is not None and not s.is_closed():
            s.close()

    @property
    def session(self) -> Any:
        """The zenoh session (to subscribe to telemetry on the same connection)."""
        return self._session

    def _on_robot(self, sample: Any) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._robot_seen.set()
            self._robot_alive.set()
        else:
            self._robot_alive.clear()

    @property
    def robot_alive(self) -> bool:
        """Whether the robot's link token is alive."""
        return self._robot_alive.is_set()

    def wait_for_robot(self, timeout_s: float) -> bool:
        """Wait until the robot's token has been seen; False after ``timeout_s``."""
        return self._robot_seen.wait(timeout_s)

    # ---- commands ---------------------------------------------------------------------------------
    def _send(self, suffix: str, **fields: Any) -> None:
        if self._session is None:
            raise RuntimeError("OperatorLink is closed; call open() first")
        with self._send_lock:
            self._seq[suffix] += 1
            body = m.encode(suffix, **fields, sid=self.session_id, seq=self._seq[suffix])
            self._pubs[suffix].put(body)
            self.sent[suffix] += 1

    def send_twist(self, vx: float, vy: float, wz: float) -> None:
        """Body velocity command (m/s, m/s, rad/s); also the heartbeat, so send it at ~20 Hz."""
        self._send("cmd/twist", vx=float(vx), vy=float(vy), wz=float(wz))

    def send_gait(self, name: str) -> None:
        """Select a gait of the policy's table."""
        self._send("cmd/gait", name=name)

    def send_mode(self, action: str) -> None:
        """Ask for stand, policy, sit, damping or reset."""
        self._send("cmd/mode", action=action)

    def send_estop(self, reason: str = "operator e-stop") -> None:
        """Emergency stop: the robot damps on its next tick; a mode request sent before it that it overtakes
        on the way is dropped there."""
        self._send("cmd/estop", reason=reason[:200], mode_seq=self._seq["cmd/mode"])


class TeleopStreamer:
    """Forwards a local operator input to the robot and streams its velocity.

    Keys go into ``op`` through :func:`~masq_deploy.runtime.keyboard.handle_key`, the same function the
    robot's own keyboard uses; every period this thread sends the queued e-stops, mode requests and a
    changed gait, then the current velocity.

    Args:
        link: An open operator link.
        op: The local input; its velocity is clipped to ``limits`` so that holding a key does not wind
            it up past what the robot accepts.
        rate_hz: Twist rate (Hz); the robot's loop zeroes the command after 0.5 s without one.
        limits: Velocity bounds (m/s, m/s, rad/s).
    """

    def __init__(
        self,
        link: OperatorLink,
        op: OperatorInput,
        *,
        rate_hz: float = 20.0,
        limits: m.VelocityLimits | None = None,
    ) -> None:
        self.link, self.op = link, op
        self.period = 1.0 / rate_hz
        self.limits = limits or m.VelocityLimits()
        self._gait: str | None = op.snapshot().gait
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="teleop", daemon=True)

    def start(self) -> TeleopStreamer:
        """Start streaming."""
        self._thread.start()
        return self

    def step(self) -> tuple[float, float, float]:
        """Send what is queued and one twist; returns the velocity sent."""
        for reason in self.op.pop_estops():
            self.link.send_estop(reason)
        for action, _reason in self.op.pop_requests():
            self.link.send_mode(action)
        snap = self.op.snapshot()
        if snap.gait is not None and snap.gait != self._gait:
            self.link.send_gait(snap.gait)
            self._gait = snap.gait
        v = self.limits.clip(snap.vx, snap.vy, snap.wz)
        if v != (snap.vx, snap.vy, snap.wz):
            self.op.set_velocity(*v)
        self.link.send_twist(*v)
        return v

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self.step()
            except Exception:
                log.exception("teleop: sending failed")
            next_t += self.period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def stop(self, *, sit: bool = False) -> None:
        """Stop streaming after one last zero twist (and a sit request when ``sit``). Safe to call twice."""
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        self.op.set_velocity(0.0, 0.0, 0.0)
        if sit:
            self.op.request("sit", "teleop exit")
        if self.link.session is not None:
            self.step()


class TelemetryListener:
    """Receives a robot's telemetry, validated, and hands each message to a callback.

    Args:
        session: An open zenoh session.
        robot_id: Whose telemetry.
        on_state, on_event, on_summary: Called with the message's fields (zenoh's thread; keep them short).
    """

    def __init__(
        self,
        session: Any,
        *,
        robot_id: str = "go2",
        on_state: Callable[[dict], None] | None = None,
        on_event: Callable[[dict], None] | None = None,
        on_summary: Callable[[dict], None] | None = None,
    ) -> None:
        self.keys = m.Keys(robot_id)
        self._handlers = {"telemetry/state": on_state, "telemetry/event": on_event, "telemetry/summary": on_summary}
        #: Messages taken, per key suffix; dropped, per reason.
        self.received: collections.Counter[str] = collections.Counter()
        self.dropped: collections.Counter[str] = collections.Counter()
        #: Set when the summary (the end of the run) arrived.
        self.finished = threading.Event()
        self._sub = session.declare_subscriber(self.keys.telemetry, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        suffix = self.keys.suffix(str(sample.key_expr))
        try:
            msg = m.decode(suffix, sample.payload.to_bytes())
        except m.InvalidMessageError as exc:
            self.dropped[exc.reason] += 1
            return
        self.received[suffix] += 1
        handler = self._handlers.get(suffix)
        if handler is not None:
            handler(msg)
        if suffix == "telemetry/summary":
            self.finished.set()

    def close(self) -> None:
        """Stop receiving."""
        self._sub.undeclare()
