"""The run directory: runs/<timestamp>/ with the resolved config, the contract, events and timing."""

from __future__ import annotations

import datetime as _dt
import json
import threading
from pathlib import Path
from typing import Any

from masq_deploy.safety.supervisor import SafetyEvent


class RunDir:
    """Creates and fills one run directory.

    Files: ``config.json`` (resolved robot config), ``contract.json`` (the policy's contract),
    ``events.jsonl`` (every transition and safety event, flushed as it happens), ``timing.json`` (the
    loop's timing summary), ``summary.json`` (how the run ended, counters).
    """

    def __init__(self, root: str | Path = "runs", name: str | None = None) -> None:
        stamp = name or _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        path = Path(root) / stamp
        n = 1
        while path.exists():
            path = Path(root) / f"{stamp}-{n}"
            n += 1
        path.mkdir(parents=True)
        self.path = path
        self._events = open(path / "events.jsonl", "a", encoding="utf-8")  # noqa: SIM115 - closed in close()
        # Protects the events file: events come from the control thread and from the CLI thread.
        self._lock = threading.Lock()

    def write_json(self, name: str, data: Any) -> Path:
        """Write one JSON file in the run directory."""
        p = self.path / name
        p.write_text(json.dumps(data, indent=2, default=str) + "\n", encoding="utf-8")
        return p

    def event(self, ev: SafetyEvent) -> None:
        """Append one event (flushed, so a crash keeps it)."""
        line = json.dumps({"t": round(ev.t, 6), "kind": ev.kind, "reason": ev.reason, "mode": ev.mode.value})
        with self._lock:
            if not self._events.closed:
                self._events.write(line + "\n")
                self._events.flush()

    def close(self) -> None:
        """Close the events file."""
        with self._lock:
            self._events.close()
