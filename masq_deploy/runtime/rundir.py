"""The run directory: runs/<timestamp>/ with the resolved config, the contract, events and timing."""

from __future__ import annotations

import datetime as _dt
import json
from pathlib import Path
from typing import Any

from masq_deploy.runtime.logqueue import FLUSH_TIMEOUT_S, Handoff
from masq_deploy.safety.supervisor import SafetyEvent

#: Events queued for the events writer before the newest are dropped (a line is about 100 bytes).
EVENT_CAPACITY = 10_000


class RunDir:
    """Creates and fills one run directory.

    Files: ``config.json`` (resolved robot config), ``contract.json`` (the policy's contract),
    ``events.jsonl`` (every transition and safety event, written by a writer thread as it comes), ``timing.json``
    (the loop's timing summary), ``summary.json`` (how the run ended, counters).

    :meth:`event` is called from the control thread, so it never writes: it queues the event for a writer thread
    the run directory owns, which appends each line with one unbuffered write (in the kernel at once, so a crash of
    this process keeps it). A writer that blocks (a stalled disk) or fails (a full disk) costs lines, which
    :meth:`event_stats` counts, never a tick.

    Args:
        root: Where run directories are made.
        name: The directory's name; the current time when None (a ``-N`` suffix when it exists).
        events_path: Where the events are written; ``events.jsonl`` in the run directory when None.
        capacity: Events queued before the newest are dropped.
    """

    def __init__(
        self,
        root: str | Path = "runs",
        name: str | None = None,
        *,
        events_path: str | Path | None = None,
        capacity: int = EVENT_CAPACITY,
    ) -> None:
        stamp = name or _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        path = Path(root) / stamp
        n = 1
        while path.exists():
            path = Path(root) / f"{stamp}-{n}"
            n += 1
        path.mkdir(parents=True)
        self.path = path
        # Opened here, before the run, so a directory that cannot be written to fails the run before it starts.
        # Owned by the writer thread from here on: it writes to it, and closes it when it stops.
        self._events = open(events_path or path / "events.jsonl", "ab", buffering=0)  # noqa: SIM115
        self._writer: Handoff[SafetyEvent] = Handoff(
            self._write_event, capacity=capacity, name="masq-events-writer", on_stop=self._events.close
        )

    def write_json(self, name: str, data: Any) -> Path:
        """Write one JSON file in the run directory."""
        p = self.path / name
        p.write_text(json.dumps(data, indent=2, default=str) + "\n", encoding="utf-8")
        return p

    def event(self, ev: SafetyEvent) -> None:
        """Queue one event for ``events.jsonl``; never blocks and never raises (what is lost is counted)."""
        self._writer.offer(ev)

    def _write_event(self, ev: SafetyEvent) -> None:
        line = json.dumps({**ev.to_dict(), "t": round(ev.t, 6)})
        data = memoryview((line + "\n").encode("utf-8"))
        while data:
            n = self._events.write(data)
            if not n:
                raise OSError(f"{self._events.name}: wrote nothing")
            data = data[n:]

    def event_stats(self) -> dict[str, Any]:
        """What became of the events: offered, written, write_errors (lines a write failed for, e.g. a full disk),
        dropped (the queue was full, or closed), pending and in_writer (not written yet), last_error, drained."""
        return self._writer.stats()

    def close(self, timeout_s: float = FLUSH_TIMEOUT_S) -> dict[str, Any]:
        """Let the writer write what is queued, waiting at most ``timeout_s``, then close the events file.

        A writer still blocked is left behind and closes the file when it wakes (closing a file descriptor under a
        blocked write could hand its number to the next file opened, and the late write to that file).

        Returns:
            :meth:`event_stats`.
        """
        self._writer.close(timeout_s)
        return self.event_stats()
