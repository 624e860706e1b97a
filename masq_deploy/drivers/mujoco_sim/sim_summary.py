"""What the fake robot reports when it stops: its counters and its stall record, as a JSON file and as a record.

``masq-deploy sim --summary FILE`` writes it at exit (atomically: a reader sees the whole file or none);
:class:`~masq_deploy.drivers.mujoco_sim.process.SimProcess` names the file and reads it back as a
:class:`SimSummary`. The line the fake robot prints at exit carries the same JSON, for people.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

#: The start of the line the fake robot prints at exit; the summary's JSON follows.
LINE_PREFIX = "masq-deploy sim: stopped "
#: A stall explains a state-watchdog trip only if it lasted at least this share of the watchdog's limit.
STALL_SHARE = 0.75


class Stall(NamedTuple):
    """A time the host did not run the fake robot: when it began (monotonic s) and how long it lasted (ms)."""

    start_s: float
    length_ms: float


class FiredFault(NamedTuple):
    """A scheduled fault as it fired: its kind, the monotonic time (s) and the simulator time (s)."""

    kind: str
    wall_s: float
    sim_s: float


@dataclasses.dataclass(frozen=True, kw_only=True)
class SimSummary:
    """The fake robot's counters and stall record at exit.

    The counters are those of the fake robot's tick loop: LowCmd frames received, valid, refused by reason,
    applied, ignored while sport mode owned the motors, held back for a tick that caught up on a stall; LowStates
    sent, dropped, withheld; lockstep answers that timed out. ``other`` keeps the counters this record does not
    name (one ``fault_<kind>`` per fault kind that fired, among them).
    """

    ticks: int = 0
    resyncs: int = 0
    lowcmd_received: int = 0
    lowcmd_valid: int = 0
    lowcmd_bad_frame: int = 0
    lowcmd_bad_crc: int = 0
    lowcmd_applied: int = 0
    lowcmd_ignored_sport_mode: int = 0
    lowcmd_held_ticks: int = 0
    lowstate_sent: int = 0
    lowstate_dropped: int = 0
    lowstate_withheld: int = 0
    clock_sent: int = 0
    answer_timeouts: int = 0
    stalls_over_state_timeout: int = 0
    command_log_entries: int = 0
    trace_ticks: int = 0
    #: The longest stall (ms); 0 without one.
    stall_max_ms: float = 0.0
    #: The latest stalls, oldest first.
    stalls: tuple[Stall, ...] = ()
    #: Each scheduled fault as it fired, so the controller's reaction can be put on the same clock.
    faults_fired: tuple[FiredFault, ...] = ()
    #: In lockstep, the simulator times (ms) of the first ticks that went ahead without the controller's answer.
    answer_timeouts_ms: tuple[int, ...] = ()
    other: dict[str, int] = dataclasses.field(default_factory=dict)

    @classmethod
    def from_counters(
        cls,
        counters: Mapping[str, int],
        *,
        stall_max_ms: float,
        stalls: list[Stall],
        faults_fired: list[FiredFault],
        answer_timeouts_ms: list[int],
    ) -> SimSummary:
        """The summary of a tick loop's counters and its stall record (a counter named like a record is left out:
        the loop's count of stalls is the record's length)."""
        counts = {k: int(v) for k, v in sorted(counters.items()) if k not in _RECORDS}
        return cls(
            **{k: v for k, v in counts.items() if k in _COUNTERS},
            stall_max_ms=round(float(stall_max_ms), 2),
            stalls=tuple(Stall(round(t, 4), round(ms, 2)) for t, ms in stalls),
            faults_fired=tuple(FiredFault(k, round(w, 4), round(s, 4)) for k, w, s in faults_fired),
            answer_timeouts_ms=tuple(answer_timeouts_ms),
            other={k: v for k, v in counts.items() if k not in _COUNTERS},
        )

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> SimSummary:
        """The summary of its JSON form (:meth:`as_dict`)."""
        return cls(
            **{k: int(data[k]) for k in _COUNTERS if k in data},
            stall_max_ms=float(data.get("stall_max_ms", 0.0)),
            stalls=tuple(Stall(float(t), float(ms)) for t, ms in data.get("stalls", ())),
            faults_fired=tuple(FiredFault(str(k), float(w), float(s)) for k, w, s in data.get("faults_fired", ())),
            answer_timeouts_ms=tuple(int(ms) for ms in data.get("answer_timeouts_ms", ())),
            other={k: int(v) for k, v in data.items() if k not in _COUNTERS and k not in _RECORDS},
        )

    @classmethod
    def read(cls, path: str | Path) -> SimSummary:
        """Read a summary file.

        Raises:
            OSError: It cannot be read. ValueError: It is not a summary.
        """
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a JSON object")
        return cls.from_json(data)

    def write(self, path: str | Path) -> None:
        """Write the summary to ``path`` at once: through a file beside it, renamed over it."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(self.as_dict()) + "\n", encoding="utf-8")
        os.replace(tmp, path)

    def as_dict(self) -> dict[str, Any]:
        """The JSON form: the counters that are not 0, by name (sorted), then the stall record."""
        counts = {k: v for k in _COUNTERS if (v := getattr(self, k))} | self.other
        return {
            **dict(sorted(counts.items())),
            "stall_max_ms": self.stall_max_ms,
            "stalls": self.stalls,
            "faults_fired": self.faults_fired,
            "answer_timeouts_ms": self.answer_timeouts_ms,
        }

    def line(self) -> str:
        """The line the fake robot prints at exit."""
        return LINE_PREFIX + json.dumps(self.as_dict())

    def fault_count(self, kind: str) -> int:
        """How many times a fault of ``kind`` fired."""
        return self.other.get(f"fault_{kind}", 0)


_RECORDS = ("stall_max_ms", "stalls", "faults_fired", "answer_timeouts_ms")
_COUNTERS = tuple(f.name for f in dataclasses.fields(SimSummary) if f.name not in _RECORDS and f.name != "other")


def stall_behind(summary: SimSummary, t: float, state_timeout_s: float) -> Stall | None:
    """The fake robot's own stall that explains a state-watchdog trip at monotonic time ``t``, if there is one.

    Args:
        summary: The fake robot's summary, with its stalls.
        t: When the watchdog tripped (the loop's clock; the same host's monotonic clock).
        state_timeout_s: The watchdog's limit (s).

    Returns:
        A stall that began before ``t``, overlapped the watchdog's window and lasted at least :data:`STALL_SHARE`
        of it (a shorter one leaves the rest of the silence to another cause, the controller's own host among
        them), or None.
    """
    for stall in reversed(summary.stalls):
        start, ms = stall
        long_enough = ms / 1e3 >= STALL_SHARE * state_timeout_s
        if long_enough and start <= t and start + ms / 1e3 >= t - state_timeout_s:
            return stall
    return None


def host_stall_behind(fault: object, summary: SimSummary | None, state_timeout_s: float) -> tuple[str, float] | None:
    """Which side the host held up when a state-watchdog trip ended a HIL run, if either.

    Args:
        fault: The event that latched DAMPING (:class:`~masq_deploy.safety.supervisor.SafetyEvent`), or None.
        summary: The fake robot's summary, with its stalls; None when it wrote none.
        state_timeout_s: The watchdog's limit (s).

    Returns:
        ``("the fake robot", ms)`` when its own stall covered the watchdog's window (:func:`stall_behind`),
        ``("the control loop", ms)`` when the tick that tripped started at least :data:`STALL_SHARE` of the
        limit late, or None: the trip had another cause.
    """
    if fault is None or getattr(fault, "kind", None) != "state_timeout":
        return None
    stall = stall_behind(summary, fault.t, state_timeout_s) if summary is not None else None
    if stall is not None:
        return "the fake robot", stall.length_ms
    late = float(getattr(fault, "tick_late_s", 0.0))
    if late >= STALL_SHARE * state_timeout_s:
        return "the control loop", late * 1e3
    return None
