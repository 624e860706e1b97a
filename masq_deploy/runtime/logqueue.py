"""Bounded, non-blocking hand-offs from the control thread to writer threads: log records and run files.

The 500 Hz loop logs (supervisor transitions, clamps, warnings) and appends to ``events.jsonl``. Done on the
control thread, each of those is a write to a terminal, a pipe or a disk, and any of them can stop: a terminal
paused with Ctrl-S, an ssh session that froze, a pipe nobody reads, a full disk. Here the control thread only
appends to bounded queues; a writer thread per output (stderr, the run's log file, ``events.jsonl``) does the
formatting and the writing, and whatever goes wrong there (a write that blocks for ever, an ``OSError``) stays
there and is counted. One writer per output, so a stuck terminal does not stop the log file.

What is dropped when the queue is full: the newest item, not the oldest. A writer falls behind because its
output stopped; the first records after that moment are the ones that explain what happened (the fault, the
transition to DAMPING, the e-stop), and later ones are mostly repeats of the same throttled complaint. A ring that
overwrote the oldest would keep the end of the stall and lose its cause. So the queue keeps the oldest records, and
each record refused is counted (by level for logs), and a log writer writes one line saying how many were lost
when it catches up. The supervisor keeps every event in memory as well, so the run's summary has them all.

Locks the control thread can meet, checked against CPython 3.11's ``logging``:

* A handler's own lock (``Handler.handle`` takes ``self.lock`` around ``emit``). The real handlers (stderr, files)
  are only ever called by the writer thread while a run is in progress, so when one of them blocks in a write
  while holding its lock, no producer waits on it. The queue's handler has no lock at all (``createLock`` sets
  ``None``, which ``acquire``/``release`` skip, and ``handle`` is overridden to call ``emit`` directly).
* The module lock (``logging._acquireLock``): taken by configuration calls, ``getLogger``, and by
  ``Logger.isEnabledFor`` on a miss of its per-level cache. Nothing in 3.11 holds it across a write except
  ``logging.config.dictConfig``/``fileConfig`` (which flush old handlers under it); nothing configures logging
  while a run is in progress.
* The queue itself: :class:`queue.SimpleQueue` is a C type whose ``put`` never blocks and takes no Python-level
  lock (it is safe to call from signal handlers and finalizers). Counters are :class:`Tally` cells, one per thread,
  so counting a drop takes no lock either.

The bound is checked before the put, so several producers racing at the last free slot can each get in: the queue
may overshoot its capacity by at most the number of producer threads, which keeps it bounded.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import queue
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Generic, TypeVar

T = TypeVar("T")

#: Records the log queue holds before it drops the newest (about 1 kB each).
LOG_CAPACITY = 4096
#: How long leaving :func:`nonblocking_logging` waits for the writer to write what is queued (s).
FLUSH_TIMEOUT_S = 1.0
#: The log file :func:`nonblocking_logging` writes in a run directory.
LOG_FILE = "run.log"
#: Its line format: wall time and thread, since a run's log is read after the fact.
LOG_FILE_FORMAT = "%(asctime)s %(levelname)s %(threadName)s %(name)s: %(message)s"

_STOP = object()


class Tally:
    """Counters that any thread may bump without a lock.

    Each thread adds to its own cell, keyed by its thread id, so no two threads ever write the same cell and no
    increment is lost; readers sum the cells. A reused thread id only means one live thread per cell.
    """

    def __init__(self) -> None:
        self._cells: dict[tuple[int, str], int] = {}

    def add(self, key: str) -> None:
        """Count one ``key`` for the calling thread."""
        cell = (threading.get_ident(), key)
        self._cells[cell] = self._cells.get(cell, 0) + 1

    def by_key(self) -> dict[str, int]:
        """The totals over all threads, per key."""
        for _ in range(100):
            try:
                cells = list(self._cells.items())
                break
            except RuntimeError:  # a thread added its first cell while the dict was copied
                continue
        else:
            cells = []
        out: dict[str, int] = {}
        for (_, key), n in cells:
            out[key] = out.get(key, 0) + n
        return out

    def total(self, key: str | None = None) -> int:
        """The total of ``key``, or of all keys when None."""
        counts = self.by_key()
        return sum(counts.values()) if key is None else counts.get(key, 0)


class Handoff(Generic[T]):
    """A bounded queue from any number of producer threads to one writer thread.

    Args:
        write: Called on the writer thread with each item, in the order they were offered. What it raises is
            counted (``write_errors``, and the last one kept), never seen by a producer.
        capacity: Items held before :meth:`offer` drops the newest.
        name: The writer thread's name.
        on_idle: Called on the writer thread when the queue has just been emptied, and once more before it stops.
        on_stop: Called last on the writer thread (close a file it owns), even after :meth:`close` gave up on it.
    """

    def __init__(
        self,
        write: Callable[[T], None],
        *,
        capacity: int,
        name: str,
        on_idle: Callable[[], None] | None = None,
        on_stop: Callable[[], None] | None = None,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self._write = write
        self._on_idle = on_idle
        self._on_stop = on_stop
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._offers = Tally()
        #: Counted on the writer thread only.
        self.written = 0
        self.write_errors = 0
        self.last_error: str | None = None
        self._closed = False
        self._stop_put = False
        self._stop_taken = False
        #: Set when :meth:`close` stopped waiting: the writer writes nothing more once it wakes.
        self._abandoned = False
        self.drained: bool | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    # ---- producers --------------------------------------------------------------------------------
    def offer(self, item: T, key: str = "") -> bool:
        """Queue one item for the writer; never blocks.

        Args:
            item: What the writer's ``write`` gets.
            key: Drops are counted per key (a log level).

        Returns:
            Whether the item was queued; False (and counted) when the queue is full or closed.
        """
        if self._closed or self._queue.qsize() >= self.capacity:
            self._offers.add("dropped:" + key)
            return False
        self._queue.put_nowait(item)
        self._offers.add("accepted")
        return True

    # ---- writer thread ----------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            while True:
                item = self._queue.get()
                if self._abandoned:
                    return
                if item is _STOP:
                    self._stop_taken = True
                    self._idle()
                    return
                try:
                    self._write(item)
                    self.written += 1
                except Exception as exc:
                    self.write_errors += 1
                    self.last_error = f"{type(exc).__name__}: {exc}"
                if self._queue.empty() and not self._abandoned:
                    self._idle()
        finally:
            if self._on_stop is not None:
                with contextlib.suppress(Exception):
                    self._on_stop()

    def _idle(self) -> None:
        if self._on_idle is None:
            return
        try:
            self._on_idle()
        except Exception as exc:
            self.last_error = f"{type(exc).__name__}: {exc}"

    # ---- owner ------------------------------------------------------------------------------------
    def stop(self) -> None:
        """Refuse new items and tell the writer to stop once it has written what is queued; returns at once."""
        if self._closed:
            return
        self._closed = True
        self._stop_put = True
        self._queue.put_nowait(_STOP)

    def wait(self, timeout_s: float) -> bool:
        """Wait at most ``timeout_s`` for the writer to stop (after :meth:`stop`).

        A writer still blocked after that is left behind (a daemon thread): it writes nothing more once it wakes.

        Returns:
            Whether everything queued was written (or failed) in time.
        """
        if self.drained is None or not self.drained:
            self._thread.join(max(0.0, timeout_s))
            self.drained = not self._thread.is_alive()
            self._abandoned = not self.drained
        return self.drained

    def close(self, timeout_s: float) -> bool:
        """:meth:`stop`, then :meth:`wait` at most ``timeout_s``."""
        self.stop()
        return self.wait(timeout_s)

    def stats(self) -> dict[str, Any]:
        """The counters: what was offered, written, failed, dropped, and what is left.

        ``offered == written + write_errors + dropped + pending + in_writer``: ``in_writer`` is the item the
        writer has taken but not finished (1 while it is blocked in a write).
        """
        counts = self._offers.by_key()
        accepted = counts.pop("accepted", 0)
        dropped_by = {k.split(":", 1)[1]: n for k, n in counts.items()}
        dropped = sum(dropped_by.values())
        pending = max(0, self._queue.qsize() - (1 if self._stop_put and not self._stop_taken else 0))
        written, errors = self.written, self.write_errors
        return {
            "capacity": self.capacity,
            "offered": accepted + dropped,
            "written": written,
            "write_errors": errors,
            "dropped": dropped,
            "dropped_by": dropped_by,
            "pending": pending,
            "in_writer": max(0, accepted - written - errors - pending),
            "last_error": self.last_error,
            "drained": self.drained,
        }


# ---- logging ------------------------------------------------------------------------------------------
class _Output:
    """One real handler behind its own queue and writer thread, so a stuck stderr does not hold up the log file.

    While it is behind the queue, the handler's ``handleError`` (which would print a traceback to stderr, from the
    writer) keeps the error for the writer's count instead, and is put back by :meth:`restore`.
    """

    def __init__(self, handler: logging.Handler, name: str, capacity: int) -> None:
        self.handler = handler
        self.name = name
        #: What the handler reported while writing the current record (the writer thread's only).
        self._failed: list[BaseException] = []
        self._noted = 0
        self._own_handle_error = handler.__dict__.get("handleError")
        handler.handleError = self._note_error  # type: ignore[method-assign]
        self.handoff: Handoff[logging.LogRecord] = Handoff(
            self._write, capacity=capacity, name="masq-log-writer", on_idle=self._note_drops
        )

    def _note_error(self, record: logging.LogRecord) -> None:
        exc = sys.exc_info()[1]
        self._failed.append(exc if exc is not None else RuntimeError(f"{self.name} reported an error"))

    def _write(self, record: logging.LogRecord) -> None:
        self._failed.clear()
        self.handler.handle(record)
        if self._failed:
            raise self._failed[0]

    def _note_drops(self) -> None:
        """Write one line saying how many records this output lost since the last such line."""
        dropped = self.handoff.stats()["dropped"]
        if dropped <= self._noted:
            return
        n, self._noted = dropped - self._noted, dropped
        msg = f"{n} log records were dropped: the log writer fell behind (queue of {self.handoff.capacity} full)"
        rec = logging.LogRecord(__name__, logging.WARNING, __file__, 0, msg, None, None)
        if rec.levelno >= self.handler.level:
            with contextlib.suppress(Exception):
                self.handler.handle(rec)

    def restore(self) -> None:
        """Give the handler its own ``handleError`` back."""
        if self._own_handle_error is None:
            self.handler.__dict__.pop("handleError", None)
        else:
            self.handler.handleError = self._own_handle_error  # type: ignore[method-assign]


class QueueLogHandler(logging.Handler):
    """A logging handler that hands each record to the queues of the real handlers (:class:`_Output`) behind it.

    It has no lock, and ``emit`` only merges the message with its arguments (so an argument changed after the call,
    a numpy array the loop reuses, is logged as it was) and queues the record for each output whose level it meets.

    Args:
        outputs: The real handlers, each behind its queue.
        level: This handler's level.
    """

    def __init__(self, outputs: tuple[_Output, ...], level: int = logging.NOTSET) -> None:
        super().__init__(level)
        self.outputs = outputs
        self.records = Tally()

    def createLock(self) -> None:  # noqa: N802 - logging's name
        """No lock: producers never wait for each other or for a writer."""
        self.lock = None

    def handle(self, record: logging.LogRecord) -> bool:
        """Filter and queue, without the handler lock ``logging.Handler.handle`` takes."""
        rv = self.filter(record)
        if rv:
            self.emit(record)
        return bool(rv)

    def emit(self, record: logging.LogRecord) -> None:
        """Queue the record for each output; a full queue drops it there (counted by level)."""
        self.records.add("")
        try:
            record.msg, record.args = record.getMessage(), None
        except Exception:
            pass  # left as it is: each writer meets the same error, and counts it
        for out in self.outputs:
            if record.levelno >= out.handler.level:
                out.handoff.offer(record, key=record.levelname)

    def handleError(self, record: logging.LogRecord) -> None:  # noqa: N802 - logging's name
        """Nothing to report: ``emit`` does not fail, and must never write to stderr."""


class LogQueueStats:
    """What the log queues did in one run; live while it runs, fixed when :func:`nonblocking_logging` ends.

    Each output (stderr, ``run.log``, any other handler the root logger had) has its own queue and counters
    (:meth:`Handoff.stats`); the totals add them up.
    """

    def __init__(self, fronts: list[QueueLogHandler], outputs: list[_Output]) -> None:
        self._fronts = fronts
        self._outputs = outputs
        self._final: dict[str, Any] | None = None

    def freeze(self) -> None:
        """Keep the counters as they are now (a writer left blocked may still change the live ones)."""
        self._final = self._now()

    def _now(self) -> dict[str, Any]:
        per = {out.name: out.handoff.stats() for out in self._outputs}
        total = {k: sum(s[k] for s in per.values()) for k in ("dropped", "write_errors", "pending", "in_writer")}
        drained = [s["drained"] for s in per.values()]
        return {
            "records": sum(f.records.total() for f in self._fronts),
            **total,
            "drained": None if None in drained else all(drained),
            "outputs": per,
        }

    def as_dict(self) -> dict[str, Any]:
        """``records`` (logged through the queues), the totals over the outputs (``dropped``, ``write_errors``,
        ``pending``, ``in_writer``), ``drained`` (every writer finished in time; None while running) and
        ``outputs``: each output's own counters by name."""
        return copy.deepcopy(self._final) if self._final is not None else self._now()

    def output(self, handler: logging.Handler) -> dict[str, Any]:
        """The counters of the output that ``handler`` writes."""
        for out in self._outputs:
            if out.handler is handler:
                return self.as_dict()["outputs"][out.name]
        raise KeyError(f"{handler!r} is not one of the outputs: {', '.join(o.name for o in self._outputs)}")

    @property
    def records(self) -> int:
        """Records logged through the queues."""
        return self.as_dict()["records"]

    @property
    def dropped(self) -> int:
        """Records an output's full (or closed) queue refused, over all outputs."""
        return self.as_dict()["dropped"]

    @property
    def write_errors(self) -> int:
        """Records an output failed to write, over all outputs."""
        return self.as_dict()["write_errors"]


def _output_name(handler: logging.Handler, taken: set[str]) -> str:
    if isinstance(handler, logging.FileHandler):
        name = Path(handler.baseFilename).name
    elif isinstance(handler, logging.StreamHandler):
        name = str(getattr(handler.stream, "name", type(handler).__name__))
    else:
        name = type(handler).__name__
    base, n = name, 2
    while name in taken:
        name, n = f"{base}-{n}", n + 1
    taken.add(name)
    return name


@contextlib.contextmanager
def nonblocking_logging(
    run_dir: Path | None = None,
    *,
    capacity: int = LOG_CAPACITY,
    flush_timeout_s: float = FLUSH_TIMEOUT_S,
) -> Iterator[LogQueueStats]:
    """Put logging behind bounded queues and writer threads for the duration of a run.

    The root logger's handlers (or, when it has none, ``logging.lastResort``, which prints warnings to stderr) move
    behind one :class:`QueueLogHandler`, each with its own queue and writer; ``logging.lastResort`` is queued as
    well. Python warnings are logged to ``py.warnings`` through the same queues instead of being printed (formatted
    without their source line, which is a file read). With ``run_dir``, every record that reaches the root logger
    also goes to ``run_dir/run.log``, on a writer of its own: it keeps the log when stderr is stuck.

    On exit the handlers are put back, then the writers get at most ``flush_timeout_s`` in all to write what is
    queued; a writer still blocked is left behind, and what it did not write is counted as pending. A handler whose
    writer was left behind stays locked while that write blocks: whoever logs to it next, after the run, waits.

    Call it from the thread that runs the loop, before anything raises that thread's priority: the writer threads
    must not inherit it. Handlers attached to loggers other than the root are left where they are.

    Args:
        run_dir: The run directory for ``run.log``; None writes no file.
        capacity: Records each output queues before the newest are dropped.
        flush_timeout_s: The longest wait for the writers on exit (s).

    Yields:
        The queues' counters, final once the block has ended.
    """
    root = logging.getLogger()
    moved = list(root.handlers)
    last_resort = logging.lastResort
    file_handler = None
    if run_dir is not None:
        file_handler = logging.FileHandler(Path(run_dir) / LOG_FILE, encoding="utf-8")
        file_handler.setFormatter(logging.Formatter(LOG_FILE_FORMAT))
    taken: set[str] = set()
    resort_out = _Output(last_resort, "lastResort", capacity) if last_resort is not None else None
    outs = [_Output(h, _output_name(h, taken), capacity) for h in moved]
    if not outs and resort_out is not None:
        outs.append(resort_out)
    if file_handler is not None:
        outs.append(_Output(file_handler, _output_name(file_handler, taken), capacity))
    front = QueueLogHandler(tuple(outs))
    fronts = [front]
    resort = None
    if resort_out is not None:
        resort = QueueLogHandler((resort_out,), last_resort.level)
        fronts.append(resort)
    every = outs + ([resort_out] if resort_out is not None and resort_out not in outs else [])
    stats = LogQueueStats(fronts, every)
    py_warnings = logging.getLogger("py.warnings")
    previous_showwarning = warnings.showwarning

    def show_as_log(
        message: Warning | str,
        category: type[Warning],
        filename: str,
        lineno: int,
        file: Any = None,
        line: str | None = None,
    ) -> None:
        text = warnings.formatwarning(message, category, filename, lineno, line if line is not None else "")
        py_warnings.warning("%s", text.rstrip())

    for h in moved:
        root.removeHandler(h)
    root.addHandler(front)
    if resort is not None:
        logging.lastResort = resort
    warnings.showwarning = show_as_log
    try:
        yield stats
    finally:
        if warnings.showwarning is show_as_log:
            warnings.showwarning = previous_showwarning
        if resort is not None and logging.lastResort is resort:
            logging.lastResort = last_resort
        root.removeHandler(front)
        for h in moved:
            root.addHandler(h)
        for out in every:
            out.handoff.stop()
        deadline = time.monotonic() + flush_timeout_s
        for out in every:
            out.handoff.wait(deadline - time.monotonic())
            out.restore()
        stats.freeze()
        if file_handler is not None and stats.output(file_handler)["drained"]:
            # Only once its writer is done with it: a writer blocked inside it holds its lock.
            with contextlib.suppress(OSError):
                file_handler.close()
