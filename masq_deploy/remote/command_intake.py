"""The robot's command intake: one reader thread per ``cmd/*`` key, each behind a token bucket and a replay guard.

Samples wait in zenoh's own small ring buffers, one per key, which drop the oldest without running any Python.
Each key has a token bucket, judged before a sample is even taken: a key over its rate leaves its reader asleep
until the next token, so a flood costs this process the GIL for its rate's worth of messages and no more; what
the ring shed meanwhile is counted as ``rate_limited`` from the gap in the sender's numbering. A payload over the
limit is refused by its length before it is copied. What is refused is counted per reason
(:data:`messages.REASONS`) and logged once. While the loop ticks, a reader does its work just after a tick ends,
when the control thread sleeps until its next deadline; an e-stop is handled at once.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from masq_deploy.remote import messages as m

log = logging.getLogger(__name__)

#: Commands that move the robot or change what it does; refused while no operator is there.
MOTION = ("cmd/twist", "cmd/gait", "cmd/mode")

#: Per command key: (messages per second, burst) of its token bucket. A teleop streams twists at up to 100 Hz.
RATES: dict[str, tuple[float, float]] = {
    "cmd/twist": (200.0, 40.0),
    "cmd/gait": (10.0, 5.0),
    "cmd/mode": (10.0, 5.0),
    "cmd/estop": (50.0, 20.0),
}
#: Samples zenoh keeps waiting per command key; beyond, it drops the oldest, without Python. A burst of twists
#: (a link that stalled, then delivered what it held) fits; a flood is shed here. The e-stop's reader starts first.
RINGS = {"cmd/estop": 16, "cmd/mode": 8, "cmd/gait": 4, "cmd/twist": 16}
#: Longest wait for a reader thread to end at shutdown (s).
_JOIN_S = 2.0
#: While the loop ticks, a reader starts on a command only this soon after a tick ended (s), when the control
#: thread is asleep until its next deadline; later, it waits for the next tick's end. Its work then keeps clear of
#: the moment the control thread wakes and needs the GIL.
_SLACK_S = 0.0005
#: The loop counts as ticking while its last tick ended less than this long ago (s).
_TICKING_S = 0.05


class TokenBucket:
    """``rate`` tokens per second, at most ``burst`` saved up; one per message. Used by one thread.

    Wall-clock time: it protects this computer, whatever clock the loop runs on.
    """

    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.rate, self.burst, self.clock = rate, burst, clock
        self.tokens = burst
        self._t = clock()

    def _refill(self) -> None:
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self._t) * self.rate)
        self._t = now

    def wait_s(self) -> float:
        """Seconds until a token is there (0 when one is)."""
        self._refill()
        return 0.0 if self.tokens >= 1.0 else (1.0 - self.tokens) / self.rate

    def take(self) -> bool:
        """Spend a token; False when there is none."""
        self._refill()
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class CommandIntake:
    """Reads, judges and hands on the commands of one robot's keys.

    Args:
        keys: The robot's key expressions.
        lock: The robot link's lock: the counters here and the hand-over are under it.
        gated: Called under ``lock`` with the key of a command that passed every check: True refuses it as
            ``no_operator`` (a motion command while no operator is there).
        apply: Called under ``lock`` with a command taken: hands it to the operator input.
        gaits: Gait names ``cmd/gait`` may select.
        allow_remote_reset: Take ``cmd/mode reset``; refused and counted otherwise.
        rates: Token buckets per command key, ``(per second, burst)``.
    """

    def __init__(
        self,
        keys: m.Keys,
        lock: threading.Lock,
        gated: Callable[[str], bool],
        apply: Callable[[str, dict], None],
        *,
        gaits: frozenset[str],
        allow_remote_reset: bool,
        rates: dict[str, tuple[float, float]],
    ) -> None:
        self.keys, self._lock, self._gated, self._apply = keys, lock, gated, apply
        self.gaits = gaits
        self.allow_remote_reset = allow_remote_reset
        # One reader thread per command key; each bucket and guard is used by its key's reader only.
        self._buckets = {suffix: TokenBucket(*rates[suffix]) for suffix in RINGS}
        self._guards = {suffix: m.ReplayGuard() for suffix in RINGS}
        # Session id -> the last cmd/mode seq its latest e-stop came after: written by the e-stop reader only (one
        # assignment), read by the commands reader.
        self._estop_marks: collections.OrderedDict[str, int] = collections.OrderedDict()
        #: Accepted commands per key suffix; dropped messages per reason (:data:`messages.REASONS`).
        self.received: collections.Counter[str] = collections.Counter()
        self.dropped: collections.Counter[str] = collections.Counter()
        #: Commands never taken, from the gaps in the senders' numbering, when the key was not over its rate
        #: (lost on the way, or shed by a buffer); gaps while it was are counted as ``rate_limited``.
        self.missed = 0
        #: ``time.monotonic()`` at the end of the loop's last tick, and the loop's tick period (s) once known.
        self.tick_end: float | None = None
        self.tick_period: float | None = None
        self._readers: list[tuple[Any, threading.Thread]] = []

    def start(self, session: Any) -> None:
        """Start one reader per key, the e-stop's first."""
        for suffix in RINGS:
            sub = session.declare_subscriber(self.keys.key(suffix), zenoh.handlers.RingChannel(RINGS[suffix]))
            thread = threading.Thread(
                target=self._serve, args=(sub.handler, suffix), name=f"zenoh-{suffix}", daemon=True
            )
            self._readers.append((sub, thread))
            thread.start()

    def stop(self) -> None:
        """Undeclare the subscribers and wait for the readers to end. Safe to call twice."""
        readers, self._readers = self._readers, []
        for sub, _thread in readers:
            sub.undeclare()  # its ring closes: the reader's recv raises and it ends
        for _sub, thread in readers:
            thread.join(timeout=_JOIN_S)
            if thread.is_alive():
                log.warning("zenoh link: reader %s still running after %.0f s", thread.name, _JOIN_S)

    def _drop(self, reason: str, suffix: str, detail: str = "", n: int = 1) -> None:
        with self._lock:
            first = self.dropped[reason] == 0
            self.dropped[reason] += n
        if first:  # later ones are only counted, so a flood cannot flood the log
            log.warning(
                "zenoh %s dropped (%s%s); further drops for this reason are only counted",
                suffix,
                reason,
                f": {detail}" if detail else "",
            )

    def _serve(self, handler: Any, suffix: str) -> None:
        """One key's reader: take samples from zenoh's ring until it closes (:meth:`stop`).

        It takes a sample only with a token of the key's bucket in hand, and sleeps until the next token when
        there is none: a key over its rate costs no Python at all, zenoh's ring sheds the excess (counted from
        the gap in the numbering of the next command taken).
        """
        bucket = self._buckets[suffix]
        over = False  # the key went over its rate since the last command taken
        while True:
            wait = bucket.wait_s()
            if wait > 0.0:
                over = True
                time.sleep(wait)
                continue
            try:
                sample = handler.recv()  # waits without the GIL
            except zenoh.ZError:
                return  # the subscriber was undeclared
            bucket.take()
            if suffix != "cmd/estop":  # an e-stop goes at once
                self._after_a_tick()
            try:
                self._take(sample, suffix, over)
            except Exception:  # a bug here must not end the link: the e-stop still has to come through
                log.exception("zenoh link: a %s could not be handled", suffix)
            over = False

    def _after_a_tick(self) -> None:
        """Wait, while the loop ticks, for the quiet moment after a tick (at most one period)."""
        end, period = self.tick_end, self.tick_period
        if end is None or period is None:
            return
        since = time.monotonic() - end
        if since <= _SLACK_S or since > _TICKING_S:
            return
        time.sleep(max(0.0, period - since) + 0.0001)

    def _take(self, sample: Any, suffix: str, over: bool) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            self._drop("delete", suffix)
            return
        size = len(sample.payload)  # before the payload becomes a Python object
        if size > m.MAX_PAYLOAD["cmd"]:
            self._drop("too_large", suffix, f"{size} bytes")
            return
        try:
            msg = m.decode_command(suffix, sample.payload.to_bytes(), gaits=self.gaits)
            gap = self._guards[suffix].check(suffix, msg)
        except m.InvalidMessageError as exc:
            self._drop(exc.reason, suffix, str(exc))
            return
        if gap:
            if over:
                self._drop("rate_limited", suffix, f"{suffix} over {self._buckets[suffix].rate:g}/s", n=gap)
            else:
                with self._lock:
                    self.missed += gap
        if suffix == "cmd/estop":
            self._mark_estop(msg)
        elif suffix == "cmd/mode" and msg["seq"] <= self._estop_marks.get(msg["sid"], 0):
            self._drop("estopped", suffix, f"session {msg['sid']} sent it before an e-stop that came first")
            return
        if suffix == "cmd/mode" and msg["action"] == "reset" and not self.allow_remote_reset:
            self._drop(
                "remote_reset",
                suffix,
                "a latched fault is reset at the robot (keyboard, wireless remote) unless it runs with "
                "--allow-remote-reset",
            )
            return
        # Judged and applied under the lock, so a twist cannot slip in after the last operator's token
        # went and the velocity was zeroed.
        with self._lock:
            gated = self._gated(suffix)
            if not gated:
                self.received[suffix] += 1
                self._apply(suffix, msg)
        if gated:
            self._drop("no_operator", suffix)

    def _mark_estop(self, msg: dict) -> None:
        marks, sid = self._estop_marks, msg["sid"]
        mark = max(marks.get(sid, 0), int(msg.get("mode_seq", 0)))
        marks[sid] = mark
        marks.move_to_end(sid)
        while len(marks) > m.MAX_SESSIONS:
            marks.popitem(last=False)
