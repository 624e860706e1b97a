"""Operator input: what the person (or a script) wants, gathered from any thread, read once per tick.

Sources (keyboard, the Go2's wireless remote, a command profile, the zenoh link) write into one
:class:`OperatorInput`; the control loop reads it every tick. Streaming sources call ``heartbeat`` on
every message: when a streaming operator falls silent for longer than the timeout, the loop drops the
velocity command to zero.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import struct
import threading

log = logging.getLogger(__name__)

#: Requests an operator may make; they go to the supervisor (or, for gait, to the gait clock).
ACTIONS = ("stand", "policy", "sit", "damping", "reset")


@dataclasses.dataclass
class OperatorSnapshot:
    """What the operator wants right now."""

    vx: float = 0.0
    vy: float = 0.0
    wz: float = 0.0
    gait: str | None = None
    last_heard: float | None = None


class OperatorInput:
    """Thread-safe operator state.

    Args:
        streaming: True when the commands come from a live stream that must keep talking (keyboard,
            remote, zenoh); False for a constant command or a profile, which never times out.
    """

    def __init__(self, *, streaming: bool = False) -> None:
        self.streaming = streaming
        # Protects the snapshot fields: writers are input threads, the reader is the control thread.
        self._lock = threading.Lock()
        self._snap = OperatorSnapshot()
        self._nonfinite = False  # the last velocity given was not finite (warned once per run of them)
        self._requests: collections.deque[tuple[str, str]] = collections.deque()
        self._estops: collections.deque[str] = collections.deque()

    def set_velocity(self, vx: float, vy: float, wz: float, now: float | None = None) -> None:
        """Body velocity command (m/s, m/s, rad/s). One that is not finite (NaN, inf) commands zero."""
        v = (float(vx), float(vy), float(wz))
        bad = not all(math.isfinite(x) for x in v)
        with self._lock:
            # A clip would pass NaN through (min and max keep it) and turn inf into full speed.
            self._snap.vx, self._snap.vy, self._snap.wz = (0.0, 0.0, 0.0) if bad else v
            first = bad and not self._nonfinite
            self._nonfinite = bad
            if now is not None:
                self._snap.last_heard = now
        if first:
            log.warning("operator velocity (%s, %s, %s) is not finite: commanding zero", *v)

    def nudge(self, dvx: float = 0.0, dvy: float = 0.0, dwz: float = 0.0, now: float | None = None) -> None:
        """Change the velocity command by a step (keyboard arrows)."""
        with self._lock:
            self._snap.vx += dvx
            self._snap.vy += dvy
            self._snap.wz += dwz
            if now is not None:
                self._snap.last_heard = now

    def set_gait(self, name: str) -> None:
        """Switch gait at the next policy step."""
        with self._lock:
            self._snap.gait = name

    def heartbeat(self, now: float) -> None:
        """The operator is still there."""
        with self._lock:
            self._snap.last_heard = now

    def request(self, action: str, reason: str = "operator") -> None:
        """Ask for a supervisor transition: stand, policy, sit, damping or reset."""
        if action not in ACTIONS:
            raise ValueError(f"unknown operator action {action!r}; known: {', '.join(ACTIONS)}")
        self._requests.append((action, reason))

    def estop(self, reason: str = "operator e-stop") -> None:
        """Emergency stop: DAMPING on the next tick."""
        self._estops.append(reason)

    def snapshot(self) -> OperatorSnapshot:
        """A copy of the current wishes."""
        with self._lock:
            return dataclasses.replace(self._snap)

    def pop_requests(self) -> list[tuple[str, str]]:
        """Requests since the last call, oldest first."""
        out = []
        while self._requests:
            out.append(self._requests.popleft())
        return out

    def pop_estops(self) -> list[str]:
        """E-stops since the last call."""
        out = []
        while self._estops:
            out.append(self._estops.popleft())
        return out


# ---- the Go2 wireless remote (40 bytes in LowState.wireless_remote) -----------------------------
#: Key bits of the remote's 16-bit key field.
REMOTE_KEYS = ("R1", "L1", "start", "select", "R2", "L2", "F1", "F2", "A", "B", "X", "Y", "up", "right", "down", "left")


@dataclasses.dataclass(frozen=True)
class RemoteState:
    """Decoded remote: pressed keys and sticks in [-1, 1]."""

    keys: frozenset[str]
    lx: float
    rx: float
    ry: float
    ly: float


def decode_remote(raw: bytes | bytearray | memoryview) -> RemoteState:
    """Decode LowState.wireless_remote: keys u16 at bytes 2..4; lx, rx, ry f32 at 4..16; ly f32 at 20..24."""
    if len(raw) != 40:
        raise ValueError(f"wireless_remote: expected 40 bytes, got {len(raw)}")
    b = bytes(raw)
    (keys,) = struct.unpack_from("<H", b, 2)
    lx, rx, ry = struct.unpack_from("<3f", b, 4)
    (ly,) = struct.unpack_from("<f", b, 20)
    pressed = frozenset(name for bit, name in enumerate(REMOTE_KEYS) if keys >> bit & 1)
    return RemoteState(keys=pressed, lx=lx, rx=rx, ry=ry, ly=ly)


def encode_remote(
    keys: set[str] | frozenset[str] = frozenset(), lx: float = 0.0, rx: float = 0.0, ry: float = 0.0, ly: float = 0.0
) -> bytes:
    """The 40 remote bytes for given keys and sticks (for the fake robot and tests)."""
    buf = bytearray(40)
    unknown = set(keys) - set(REMOTE_KEYS)
    if unknown:
        raise ValueError(f"unknown remote keys {sorted(unknown)}; known: {', '.join(REMOTE_KEYS)}")
    struct.pack_into("<H", buf, 2, sum(1 << REMOTE_KEYS.index(k) for k in keys))
    struct.pack_into("<3f", buf, 4, lx, rx, ry)
    struct.pack_into("<f", buf, 20, ly)
    return bytes(buf)


class RemoteMapper:
    """Turns remote states into operator input; acts on key presses (edges), not on held keys.

    Mapping: L2+A stand, L2+B sit, start policy, select damping (e-stop), L2+select reset; left stick
    ly/lx -> vx/vy, right stick rx -> yaw; up/right/down/left pick trot/bound/pace/pronk. Sticks are
    scaled by the maximum velocities given.
    """

    def __init__(
        self,
        op: OperatorInput,
        *,
        max_vx: float = 1.0,
        max_vy: float = 0.3,
        max_wz: float = 1.0,
        deadband: float = 0.05,
    ) -> None:
        self.op = op
        self.max = (max_vx, max_vy, max_wz)
        self.deadband = deadband
        self._prev: frozenset[str] = frozenset()
        self._zero = bytes(40)

    def update(self, raw: bytes | bytearray | memoryview, now: float) -> None:
        """Feed one LowState's remote bytes."""
        b = bytes(raw)
        if b == self._zero:
            return  # no remote paired
        rs = decode_remote(b)
        pressed = rs.keys - self._prev
        self._prev = rs.keys
        if "select" in pressed:
            if "L2" in rs.keys:
                self.op.request("reset", "remote L2+select")
            else:
                self.op.estop("remote select (e-stop)")
        if "A" in pressed and "L2" in rs.keys:
            self.op.request("stand", "remote L2+A")
        if "B" in pressed and "L2" in rs.keys:
            self.op.request("sit", "remote L2+B")
        if "start" in pressed:
            self.op.request("policy", "remote start")
        for key, gait in (("up", "trot"), ("right", "bound"), ("down", "pace"), ("left", "pronk")):
            if key in pressed:
                self.op.set_gait(gait)

        def db(v: float) -> float:
            # A NaN stick would pass the clip as full deflection (min(1.0, nan) is 1.0): it reads as centred.
            return 0.0 if not math.isfinite(v) or abs(v) < self.deadband else max(-1.0, min(1.0, v))

        self.op.set_velocity(db(rs.ly) * self.max[0], -db(rs.lx) * self.max[1], -db(rs.rx) * self.max[2], now=now)
