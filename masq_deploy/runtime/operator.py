"""Operator input: what the person (or a script) wants, gathered from any thread, read once per tick.

Sources (keyboard, the Go2's wireless remote, a command profile, the zenoh link) write into one
:class:`OperatorInput`; the control loop reads it every tick. Streaming sources call ``heartbeat`` on
every message: when a streaming operator falls silent for longer than the timeout, the loop drops the
velocity command to zero.

The control loop's side never waits: it takes no lock, and what it does per tick is bounded. Writers
replace whole values (one reference assignment each, atomic under the GIL) and append to bounded deques
(``append`` and ``popleft`` are atomic too), so a writer stalled mid-call cannot hold the loop up.
Requests are bounded, coalesced and expire; an e-stop is never lost and cancels every request queued
before it.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import logging
import math
import struct
from collections.abc import Callable

log = logging.getLogger(__name__)

#: Requests an operator may make; they go to the supervisor (or, for gait, to the gait clock).
ACTIONS = ("stand", "policy", "sit", "damping", "reset")

#: Why a request never reached the supervisor, or why an e-stop reason was not kept (counted, not logged each).
DROPS = (
    "coalesced",  # the same action as the newest pending request: that one stands for both
    "overflow",  # the request queue was full: its oldest request made room
    "expired",  # older than the request time-to-live when the loop came to it
    "estopped",  # queued before an e-stop, which cancels it
    "estop_reasons",  # an e-stop's reason text, beyond the e-stop queue's room (the e-stop itself stands)
)

#: Drops worth a warning (the first of each; the others are what an e-stop or a repeated key is meant to do).
_WARN = ("overflow", "expired", "estop_reasons")

#: Requests kept waiting at most (a full queue lets its oldest go).
MAX_PENDING = 8
#: Requests handed to the loop per tick at most; the rest wait for the next tick.
MAX_PER_TICK = 4
#: E-stop reasons kept between two ticks (one e-stop is enough; the rest are counted).
MAX_ESTOPS = 16
#: A request older than this when the loop comes to it is dropped (s): a stalled loop does not act on old wishes.
REQUEST_TTL_S = 0.5


@dataclasses.dataclass(frozen=True)
class OperatorSnapshot:
    """What the operator wants right now (a value: it never changes after it is made)."""

    vx: float = 0.0
    vy: float = 0.0
    wz: float = 0.0
    gait: str | None = None
    last_heard: float | None = None


class OperatorInput:
    """Operator state written from any thread and read by the control loop without a lock.

    Velocity, gait and the last time heard are three separate values, each replaced whole by a writer,
    so writers of different ones never undo each other; two writers of the same one race as last writer
    wins (a keyboard nudge racing a remote twist may lose one of them).

    Args:
        streaming: True when the commands come from a live stream that must keep talking (keyboard,
            remote, zenoh); False for a constant command or a profile, which never times out.
        clock: The control loop's clock (s): stamps requests made without a time and judges their age
            when :meth:`pop_requests` is given none. Without it such requests never expire.
        request_ttl_s: Age (s) past which a queued request is dropped.
        max_pending: Requests kept waiting at most.
        max_per_tick: Requests one :meth:`pop_requests` returns at most.
    """

    def __init__(
        self,
        *,
        streaming: bool = False,
        clock: Callable[[], float] | None = None,
        request_ttl_s: float = REQUEST_TTL_S,
        max_pending: int = MAX_PENDING,
        max_per_tick: int = MAX_PER_TICK,
    ) -> None:
        self.streaming = streaming
        self.clock = clock
        self.request_ttl_s = request_ttl_s
        self.max_per_tick = max_per_tick
        self._vel: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._gait: str | None = None
        self._heard: float | None = None
        self._nonfinite = False  # the last velocity given was not finite (warned once per run of them)
        # Every request and e-stop takes the next number: "queued before the e-stop" is a comparison of two.
        self._order = itertools.count(1)
        # [order, action, reason, stamp]: a list, so a coalesced request can refresh the stamp of the pending one.
        self._requests: collections.deque[list] = collections.deque(maxlen=max_pending)
        self._estops: collections.deque[tuple[int, str]] = collections.deque(maxlen=MAX_ESTOPS)
        self._estop_last = 0  # order of the latest e-stop given (writers)
        self._estop_seen = 0  # order of the latest e-stop the loop took (reader)
        #: E-stops given since the start (an int: it cannot overflow).
        self.estops = 0
        #: Requests dropped (or e-stop reasons not kept) per reason of :data:`DROPS`. The keys are fixed, so a
        #: copy is never taken while another thread adds one.
        self.dropped: dict[str, int] = dict.fromkeys(DROPS, 0)
        self._snap = (self._vel, OperatorSnapshot(*self._vel, self._gait, self._heard))  # (velocity it was made of, it)

    # ---- writers (any thread) ---------------------------------------------------------------------
    def set_velocity(self, vx: float, vy: float, wz: float, now: float | None = None) -> None:
        """Body velocity command (m/s, m/s, rad/s). One that is not finite (NaN, inf) commands zero."""
        v = (float(vx), float(vy), float(wz))
        bad = not all(math.isfinite(x) for x in v)
        # A clip would pass NaN through (min and max keep it) and turn inf into full speed.
        self._vel = (0.0, 0.0, 0.0) if bad else v
        first = bad and not self._nonfinite
        self._nonfinite = bad
        if now is not None:
            self._heard = now
        if first:
            log.warning("operator velocity (%s, %s, %s) is not finite: commanding zero", *v)

    def nudge(self, dvx: float = 0.0, dvy: float = 0.0, dwz: float = 0.0, now: float | None = None) -> None:
        """Change the velocity command by a step (keyboard arrows)."""
        vx, vy, wz = self._vel
        self._vel = (vx + dvx, vy + dvy, wz + dwz)
        if now is not None:
            self._heard = now

    def set_gait(self, name: str) -> None:
        """Switch gait at the next policy step."""
        self._gait = name

    def heartbeat(self, now: float) -> None:
        """The operator is still there."""
        self._heard = now

    def request(self, action: str, reason: str = "operator", now: float | None = None) -> None:
        """Ask for a supervisor transition: stand, policy, sit, damping or reset.

        Args:
            action: One of :data:`ACTIONS`.
            reason: Why, for the supervisor's event.
            now: When it was asked, on the control loop's clock (s); the input's clock when None.

        A request equal to the newest pending one (and not cancelled by an e-stop since) is not queued
        again: it refreshes that one's time. A full queue drops its oldest request.
        """
        if action not in ACTIONS:
            raise ValueError(f"unknown operator action {action!r}; known: {', '.join(ACTIONS)}")
        stamp = now if now is not None else (self.clock() if self.clock is not None else None)
        q = self._requests
        try:
            last = q[-1]
        except IndexError:
            last = None
        if last is not None and last[1] == action and last[0] > self._estop_last:
            last[3] = stamp
            self._drop("coalesced")
            return
        if len(q) >= (q.maxlen or 0):
            self._drop("overflow")
        q.append([next(self._order), action, reason, stamp])

    def estop(self, reason: str = "operator e-stop") -> None:
        """Emergency stop: DAMPING on the next tick; every request queued before it is cancelled."""
        n = next(self._order)
        if len(self._estops) >= (self._estops.maxlen or 0):
            self._drop("estop_reasons")  # the oldest reason goes; the queue is never empty, so the e-stop stands
        self._estops.append((n, reason))
        self._estop_last = max(self._estop_last, n)
        self.estops += 1

    def _drop(self, reason: str) -> None:
        self.dropped[reason] += 1
        if self.dropped[reason] == 1 and reason in _WARN:
            log.warning("operator input: a request was dropped (%s); further ones are only counted", reason)

    # ---- the control loop -------------------------------------------------------------------------
    def snapshot(self) -> OperatorSnapshot:
        """The current wishes, as a value."""
        vel, gait, heard = self._vel, self._gait, self._heard
        made_from, snap = self._snap
        # Writers replace whole values, so the same three objects mean the same wishes: the last snapshot stands
        # (the loop asks every tick, and a frozen dataclass costs more to make than to check).
        if vel is not made_from or gait is not snap.gait or heard is not snap.last_heard:
            snap = OperatorSnapshot(*vel, gait, heard)
            self._snap = (vel, snap)  # one assignment: a reader on another thread never sees half of it
        return snap

    def pop_estops(self) -> list[str]:
        """The reasons of the e-stops given since the last call (at most :data:`MAX_ESTOPS`)."""
        out = []
        while True:
            try:
                n, reason = self._estops.popleft()
            except IndexError:
                break
            self._estop_seen = max(self._estop_seen, n)
            out.append(reason)
        return out

    def pop_requests(self, now: float | None = None) -> list[tuple[str, str]]:
        """Requests to act on now, oldest first: at most ``max_per_tick``, none older than the TTL, none queued
        before an e-stop (even one :meth:`pop_estops` has not returned yet).

        Args:
            now: The loop's time (s); the input's clock when None; without either, requests do not expire.

        Returns:
            ``(action, reason)`` pairs.
        """
        if now is None and self.clock is not None:
            now = self.clock()
        mark = max(self._estop_seen, self._estop_last)
        out: list[tuple[str, str]] = []
        while len(out) < self.max_per_tick:
            try:
                order, action, reason, stamp = self._requests.popleft()
            except IndexError:
                break
            if order < mark:
                self._drop("estopped")
            elif now is not None and stamp is not None and now - stamp > self.request_ttl_s:
                self._drop("expired")
            else:
                out.append((action, reason))
        return out

    def stats(self) -> dict:
        """E-stops given, requests waiting, and what was dropped per reason."""
        return {"estops": self.estops, "pending": len(self._requests), "dropped": dict(self.dropped)}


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


#: The fields of the 40 remote bytes :func:`decode_remote` reads: keys u16 at 2, lx, rx, ry f32 at 4..16, ly f32 at 20.
_REMOTE = struct.Struct("<2xH3f4xf16x")


def _pressed(keys: int) -> frozenset[str]:
    return frozenset(name for bit, name in enumerate(REMOTE_KEYS) if keys >> bit & 1)


def decode_remote(raw: bytes | bytearray | memoryview) -> RemoteState:
    """Decode LowState.wireless_remote: keys u16 at bytes 2..4; lx, rx, ry f32 at 4..16; ly f32 at 20..24."""
    if len(raw) != 40:
        raise ValueError(f"wireless_remote: expected 40 bytes, got {len(raw)}")
    keys, lx, rx, ry, ly = _REMOTE.unpack(bytes(raw))
    return RemoteState(keys=_pressed(keys), lx=lx, rx=rx, ry=ry, ly=ly)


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
        self._prev_bits = 0  # the key field of self._prev
        self._zero = bytes(40)
        self._active = False  # a frame of a remote in use came since the last all-zero one
        # The last frame and the velocity it commands (with the scales and deadband it was worked out with): a
        # remote repeats the same bytes while nothing moves, and the loop feeds every LowState's copy.
        self._last: tuple = (None, None, None, (0.0, 0.0, 0.0))

    def update(self, raw: bytes | bytearray | memoryview, now: float) -> None:
        """Feed one LowState's remote bytes.

        All 40 bytes zero is the frame of a remote switched off (or never paired): when the remote was in use,
        the velocity drops to zero at once and its held keys are let go; such frames are no heartbeat.
        """
        b = bytes(raw)
        if b == self._zero:
            if self._active:
                self._active = False
                self._prev = frozenset()
                self._prev_bits = 0
                self._last = (None, None, None, (0.0, 0.0, 0.0))  # the next frame's held keys count as pressed
                self.op.set_velocity(0.0, 0.0, 0.0)
            return
        self._active = True
        last_b, last_max, last_deadband, vel = self._last
        if b != last_b or self.max is not last_max or self.deadband != last_deadband:
            if len(b) != 40:
                decode_remote(b)  # raises, with its message
            keys, lx, rx, ry, ly = _REMOTE.unpack(b)
            if keys != self._prev_bits:  # the same keys held: nothing pressed
                self._prev_bits = keys
                self._keys(_pressed(keys), now)
            vel = (self._db(ly) * self.max[0], -self._db(lx) * self.max[1], -self._db(rx) * self.max[2])
            self._last = (b, self.max, self.deadband, vel)
        self.op.set_velocity(*vel, now=now)

    def _keys(self, held: frozenset[str], now: float) -> None:
        """Act on the keys pressed since the last frame."""
        pressed = held - self._prev
        self._prev = held
        if "select" in pressed:
            if "L2" in held:
                self.op.request("reset", "remote L2+select", now=now)
            else:
                self.op.estop("remote select (e-stop)")
        if "A" in pressed and "L2" in held:
            self.op.request("stand", "remote L2+A", now=now)
        if "B" in pressed and "L2" in held:
            self.op.request("sit", "remote L2+B", now=now)
        if "start" in pressed:
            self.op.request("policy", "remote start", now=now)
        for key, gait in (("up", "trot"), ("right", "bound"), ("down", "pace"), ("left", "pronk")):
            if key in pressed:
                self.op.set_gait(gait)

    def _db(self, v: float) -> float:
        # A NaN stick would pass the clip as full deflection (min(1.0, nan) is 1.0): it reads as centred.
        return 0.0 if not math.isfinite(v) or abs(v) < self.deadband else max(-1.0, min(1.0, v))
