"""Command latency over DDS, measured on the fake robot's clock: from a LowState to the motors acting on it.

Two records are joined. The fake robot (``masq-deploy sim --command-log FILE``) keeps a :class:`CommandLog`: the
CRC of each LowCmd that reached its motors and the simulator time from which it acted. The control side keeps
:class:`SentCommands`: for each policy step, the tick of the LowState it was computed from, and the CRC of every
LowCmd sent with its targets until the next step. A CRC identifies a frame on the wire, so nothing is added to
the robot's message.

A step's latency is the first time any of its frames acted, less its state's tick, in command ticks (2 ms on the
Go2). A controller stepped in lockstep with the physics has 0: the motors act on each state's command from that
state on, or 1 with the policy on its own thread (its actions go out on the tick after the state they observed).
That is the unit of the lockstep table's ``Scenario.delay_ticks``.
"""

from __future__ import annotations

import dataclasses
import zipfile
from array import array
from pathlib import Path
from typing import Any

import numpy as np

from masq_deploy.errors import ConfigError
from masq_deploy.safety.supervisor import Mode

#: Most entries either record keeps: at 500 Hz, over an hour of commands that change every tick.
COMMAND_LOG_MAX = 2_000_000
#: When the fake robot's log filled up, a step this close to its end (ms) that matched nothing is left out:
#: its frames may have acted after the log stopped.
LOG_END_MARGIN_MS = 100


class CommandLog:
    """The fake robot's side: each LowCmd that reached the motors, once per run of identical frames.

    Args:
        limit: Most entries kept; later ones are dropped, and :attr:`full_ms` says from when.
    """

    def __init__(self, limit: int = COMMAND_LOG_MAX) -> None:
        self.crc = array("I")
        self.applied_ms = array("q")
        self.limit = limit
        #: The simulator time (ms) of the first entry that did not fit, or None.
        self.full_ms: int | None = None

    def add(self, crc: int, applied_ms: int) -> None:
        """A frame with this CRC acted from simulator time ``applied_ms``; a repeat of the last frame is not kept."""
        if self.crc and self.crc[-1] == crc:
            return
        if len(self.crc) >= self.limit:
            if self.full_ms is None:
                self.full_ms = applied_ms
            return
        self.crc.append(crc)
        self.applied_ms.append(applied_ms)

    def __len__(self) -> int:
        return len(self.crc)

    def snapshot(self, now_ms: int) -> LoggedCommands:
        """The log as arrays; it covers up to :attr:`full_ms`, or ``now_ms`` (the simulator time now) when not full."""
        return LoggedCommands(crc=np.array(self.crc, dtype=np.uint32),
                              applied_ms=np.array(self.applied_ms, dtype=np.int64),
                              until_ms=int(self.full_ms if self.full_ms is not None else now_ms),
                              full=self.full_ms is not None)

    def save(self, path: str | Path, now_ms: int) -> int:
        """Write the log to ``path`` (``.npz``: ``crc``, ``applied_ms``, ``until_ms``, ``full``); returns how many
        entries."""
        snap = self.snapshot(now_ms)
        with open(path, "wb") as f:
            np.savez(f, crc=snap.crc, applied_ms=snap.applied_ms, until_ms=np.int64(snap.until_ms),
                     full=np.bool_(snap.full))
        return len(snap.crc)


@dataclasses.dataclass(frozen=True)
class LoggedCommands:
    """A :class:`CommandLog` as arrays: ``crc`` (uint32) and ``applied_ms`` (int64), in order, up to ``until_ms``
    (``full``: the log filled up then)."""

    crc: np.ndarray
    applied_ms: np.ndarray
    until_ms: int
    full: bool = False


def load_command_log(path: str | Path) -> LoggedCommands:
    """Read a log :meth:`CommandLog.save` wrote.

    Raises:
        ConfigError: No such file, or not such a log; the message names the file and what is wrong with it.
    """
    what = "not a fake robot command log (crc, applied_ms, until_ms, full)"
    if not Path(path).is_file():
        raise ConfigError(f"{path}: no such file; expected a fake robot command log")
    if not zipfile.is_zipfile(path):
        raise ConfigError(f"{path}: {what}: not an .npz archive")
    try:
        with np.load(path) as z:
            crc, applied, until, full = z["crc"], z["applied_ms"], z["until_ms"], z["full"]
    except (OSError, ValueError, KeyError) as exc:
        raise ConfigError(f"{path}: {what}: {exc}") from None
    if crc.shape != applied.shape or crc.ndim != 1:
        raise ConfigError(f"{path}: crc and applied_ms must be two arrays of one length, got {crc.shape} and "
                          f"{applied.shape}")
    return LoggedCommands(crc=crc.astype(np.uint32), applied_ms=applied.astype(np.int64), until_ms=int(until),
                          full=bool(full))


class SentCommands:
    """The control side: per policy step in POLICY, its state's tick and the CRCs of the frames that carried it.

    Pass :meth:`on_tick` as the loop's ``on_tick`` (or call it from one); once the fake robot has written its log,
    :meth:`latency` joins the two. The driver must expose ``last_crc`` (the Go2 driver does).

    Args:
        limit: Most frames kept; recording stops there.
    """

    def __init__(self, limit: int = COMMAND_LOG_MAX) -> None:
        #: LowState tick (ms) of each policy step.
        self.step_tick = array("q")
        #: Each frame sent in POLICY after the first step: its CRC and the step whose targets it carried.
        self.frame_crc = array("I")
        self.frame_step = array("q")
        self.limit = limit

    def on_tick(self, loop: Any) -> None:
        """Call after every loop tick (:class:`~masq_deploy.runtime.loop.ControlLoop`)."""
        if loop.sup.mode is not Mode.POLICY or len(self.frame_crc) >= self.limit:
            return
        if loop.stepped:
            self.step_tick.append(int(loop.step_state_tick))
        elif not self.step_tick:
            return
        self.frame_crc.append(int(loop.driver.last_crc))
        self.frame_step.append(len(self.step_tick) - 1)

    def latency(self, command_log: str | Path, period_s: float) -> CommandLatency | None:
        """The latency against the fake robot's log file; None when no step was taken or there is no file.

        Raises:
            ConfigError: The file is not a command log.
        """
        if not self.step_tick or not Path(command_log).exists():
            return None
        return command_latency(np.array(self.frame_crc, dtype=np.uint32), np.array(self.frame_step, dtype=np.int64),
                               np.array(self.step_tick, dtype=np.int64), load_command_log(command_log), period_s)


@dataclasses.dataclass(frozen=True)
class CommandLatency:
    """How many command ticks after its LowState each policy step's targets reached the motors."""

    #: Each matched step's latency (ticks), in the order taken.
    ticks: np.ndarray
    #: Steps none of whose frames reached the motors.
    unmatched: int

    def stats(self) -> tuple[float, float, float]:
        """Median, 95th percentile and largest latency (ticks) of the matched steps.

        Raises:
            ValueError: No step matched.
        """
        if not len(self.ticks):
            raise ValueError("CommandLatency.stats: no policy step matched")
        p50, p95 = np.percentile(self.ticks, [50, 95])
        return float(p50), float(p95), float(self.ticks.max())

    def summary(self) -> str:
        """One line: median, 95th percentile and largest latency, and the count."""
        if not len(self.ticks):
            return f"no policy step matched ({self.unmatched} taken)"
        p50, p95, worst = self.stats()
        lost = f", {self.unmatched} never applied" if self.unmatched else ""
        return f"median {p50:.0f}, p95 {p95:.0f}, max {worst:.0f} ticks over {len(self.ticks)} policy steps{lost}"


def command_latency(frame_crc: np.ndarray, frame_step: np.ndarray, step_tick: np.ndarray, log: LoggedCommands,
                    period_s: float) -> CommandLatency:
    """Join what the control side sent with the fake robot's log.

    Args:
        frame_crc: CRC of each frame sent.
        frame_step: Index into ``step_tick`` of the step each frame carried.
        step_tick: LowState tick (ms) each step was computed from.
        log: The fake robot's log.
        period_s: The command period (s), the unit of the result.

    Returns:
        Per step, the first application at or after its state's tick of any of its frames. A step that matched
        nothing counts as never applied, unless the log had filled up before it (within :data:`LOG_END_MARGIN_MS`).
    """
    frame_crc = np.asarray(frame_crc, dtype=np.uint64)
    step_tick = np.asarray(step_tick, dtype=np.int64)
    frame_step = np.asarray(frame_step, dtype=np.int64)
    # One sorted key per application, CRC first and time second: a frame's first application at or after its
    # step's tick is then one binary search.
    keys = np.sort((log.crc.astype(np.uint64) << np.uint64(32)) | log.applied_ms.astype(np.uint64))
    never = np.iinfo(np.int64).max
    first = np.full(len(step_tick), never, dtype=np.int64)
    if len(keys) and len(frame_crc):
        query = (frame_crc << np.uint64(32)) | step_tick[frame_step].astype(np.uint64)
        idx = np.minimum(np.searchsorted(keys, query, side="left"), len(keys) - 1)
        found = keys[idx]
        hit = (found >> np.uint64(32)) == frame_crc
        hit &= found >= query
        applied = np.where(hit, (found & np.uint64(0xFFFFFFFF)).astype(np.int64), never)
        np.minimum.at(first, frame_step, applied)
    matched = first != never
    late = ~matched & (step_tick >= log.until_ms - LOG_END_MARGIN_MS) if log.full else np.zeros_like(matched)
    ticks = (first[matched] - step_tick[matched]) / (period_s * 1000.0)
    return CommandLatency(ticks=np.round(ticks, 3), unmatched=int((~matched & ~late).sum()))
