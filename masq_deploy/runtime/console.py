"""What a run prints on the console: mode changes, warnings a person should act on, and a live status line.

Per-event detail (each clamp, each overrun) goes to the run directory (``events.jsonl``, ``run.log``) and to
telemetry; the console shows a record when it is a warning or worse, or when it is marked for the console with
``extra=PROGRESS`` (a mode change) or ``extra=STATUS`` (the live status line, redrawn in place on a terminal and
left out elsewhere). The handler runs on a log writer thread behind :mod:`masq_deploy.runtime.logqueue`'s queues,
never on the control thread, so a terminal that stops reading holds up nothing but that writer.
"""

from __future__ import annotations

import logging
import sys
from typing import TextIO

#: ``extra`` for a record the console shows as a plain line at INFO (a mode change, a stop).
PROGRESS = {"console": "progress"}
#: ``extra`` for the live status line: redrawn in place on a terminal, not shown elsewhere.
STATUS = {"console": "status"}

#: Supervisor events that are detail, not news: the limits doing their job and ticks that ran long. Counted,
#: written to the run directory and telemetry, and logged at INFO (``run.log``); the run's summary counts them.
DETAIL_KINDS = frozenset({"joint_limit", "rate_limit", "torque_limit", "overrun"})
#: Supervisor events that say what the run is doing: shown on the console at INFO.
PROGRESS_KINDS = frozenset({"transition", "stopping"})

#: How a warning reads on the console.
WARNING_FORMAT = "%(levelname)s %(name)s: %(message)s"
#: Erase the current terminal line and go back to its start.
_CLEAR = "\r\033[K"


class ConsoleHandler(logging.StreamHandler):
    """The console's log handler: warnings and progress lines, and one status line kept at the bottom.

    Args:
        stream: Where to write; stderr when None.
        verbose: Show every record at the handler's level (INFO and up), not only warnings and progress.
    """

    def __init__(self, stream: TextIO | None = None, *, verbose: bool = False) -> None:
        super().__init__(stream if stream is not None else sys.stderr)
        self.setLevel(logging.INFO)
        self.setFormatter(logging.Formatter(WARNING_FORMAT))
        self.verbose = verbose
        self.live = bool(getattr(self.stream, "isatty", lambda: False)())
        self._status_shown = False

    def emit(self, record: logging.LogRecord) -> None:
        """Write the record, or the status line in place of the last one, or nothing."""
        kind = getattr(record, "console", None)
        try:
            if kind == "status":
                if self.live:
                    self.stream.write(_CLEAR + record.getMessage())
                    self.stream.flush()
                    self._status_shown = True
                return
            if not (record.levelno >= logging.WARNING or kind == "progress" or self.verbose):
                return
            if self._status_shown:
                self.stream.write(_CLEAR)
                self._status_shown = False
            if kind == "progress":
                self.stream.write(record.getMessage() + self.terminator)
                self.flush()
            else:
                super().emit(record)
        except Exception:  # noqa: BLE001 - a console that fails must not end the run
            self.handleError(record)

    def end_status(self) -> None:
        """Erase the status line (the run is over; what follows starts on a clean line)."""
        if self._status_shown:
            self.stream.write(_CLEAR)
            self.stream.flush()
            self._status_shown = False


def use_console(*, verbose: bool = False) -> None:
    """Log to the console through a :class:`ConsoleHandler`, with INFO and up kept for ``run.log``.

    Leaves logging as it is when the root logger already has a handler (a program embedding the run, a test
    harness), as :func:`logging.basicConfig` does.
    """
    root = logging.getLogger()
    if root.handlers:
        return
    root.addHandler(ConsoleHandler(verbose=verbose))
    root.setLevel(logging.INFO)


def end_status() -> None:
    """Erase the live status line of every console handler on the root logger."""
    for h in logging.getLogger().handlers:
        if isinstance(h, ConsoleHandler):
            h.end_status()
