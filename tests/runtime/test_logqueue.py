"""Logging off the control thread: a stuck stderr, a failing handler and a full queue never reach the producer.

The outputs are real: a pipe that is full and never read (what a terminal paused with Ctrl-S, a frozen ssh session
or an unread pipe look like to a writer), ``/dev/full`` (every write fails with ENOSPC), and file descriptor 2 of a
subprocess put on such a pipe.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import subprocess
import sys
import threading
import warnings
from pathlib import Path

import pytest
from pipe_helpers import drain, fill, unread

from masq_deploy.runtime.logqueue import LOG_FILE, Handoff, Tally, nonblocking_logging

HERE = Path(__file__).resolve().parent
#: Wall-clock bounds are for a process that hangs, not for speed: a shared 2-vCPU host may be slow.
GENEROUS_S = 60.0


def _full_pipe() -> tuple[int, int, int]:
    """A pipe whose buffer is full: (read end, blocking write end, bytes in it). The next write blocks."""
    r, w = os.pipe()
    return r, w, fill(w)


def _join_writers(timeout_s: float = GENEROUS_S) -> None:
    for t in threading.enumerate():
        if t.name == "masq-log-writer":
            t.join(timeout_s)


@pytest.fixture
def root_logger():
    """The root logger, its handlers, level, ``lastResort`` and ``warnings.showwarning`` put back afterwards."""
    root = logging.getLogger()
    saved = (list(root.handlers), root.level, logging.lastResort, warnings.showwarning)
    yield root
    for h in list(root.handlers):
        root.removeHandler(h)
    for h in saved[0]:
        root.addHandler(h)
    root.setLevel(saved[1])
    logging.lastResort, warnings.showwarning = saved[2], saved[3]


def test_a_producer_never_waits_for_a_writer_blocked_on_a_full_pipe(root_logger) -> None:
    r, w, filled = _full_pipe()
    stream = open(w, "w", encoding="utf-8")  # noqa: SIM115 - closed below, after the writer is done with it
    stuck = logging.StreamHandler(stream)
    stuck.setFormatter(logging.Formatter("%(message)s"))
    root_logger.addHandler(stuck)
    root_logger.setLevel(logging.INFO)
    n, capacity = 10_000, 500
    log = logging.getLogger("test.producer")
    done = threading.Event()

    def produce() -> None:
        for i in range(n):
            log.info("record %d", i)
        done.set()

    with nonblocking_logging(None, capacity=capacity, flush_timeout_s=GENEROUS_S) as stats:
        producer = threading.Thread(target=produce, daemon=True)
        producer.start()
        producer.join(GENEROUS_S)
        assert done.is_set(), "the producer waited on the blocked writer"
        # It finished while the pipe was still full: nothing got through, the writer is blocked in its first write.
        assert unread(r) == filled
        live = stats.output(stuck)
        assert live["offered"] == n and live["written"] == 0 and live["dropped"] > 0, live
        assert live["pending"] + live["in_writer"] + live["dropped"] == n, live
        assert live["pending"] <= capacity, live
        received = bytearray()
        reader = drain(r, received)
    # Leaving the block let the writer write what was queued, now that the pipe is read.
    assert stats.records == n and stats.as_dict()["drained"] is True
    final = stats.output(stuck)
    assert final["drained"] is True, final
    assert final["written"] + final["dropped"] == n and final["pending"] == final["in_writer"] == 0, final
    assert final["write_errors"] == 0 and final["dropped_by"] == {"INFO": final["dropped"]}, final
    stream.close()
    reader.join(GENEROUS_S)
    lines = received[filled:].decode().splitlines()
    kept = [int(m.group(1)) for line in lines if (m := re.fullmatch(r"record (\d+)", line))]
    # The oldest records are kept, in order: a full queue refuses the newest. (The slot the writer frees when it
    # takes its first record goes to whichever record comes next.)
    assert len(kept) == final["written"] and kept == sorted(set(kept)), kept
    assert kept[:capacity] == list(range(capacity)), kept[:capacity]
    notes = [line for line in lines if "log records were dropped" in line]
    assert notes == [f"{final['dropped']} log records were dropped: the log writer fell behind (queue of 500 full)"]
    assert root_logger.handlers[-1] is stuck, "the real handlers are put back"


def test_leaving_waits_a_bounded_time_for_a_writer_that_stays_blocked(root_logger, tmp_path) -> None:
    r, w, filled = _full_pipe()
    stream = open(w, "w", encoding="utf-8")  # noqa: SIM115 - closed below
    stuck = logging.StreamHandler(stream)
    root_logger.addHandler(stuck)
    log = logging.getLogger("test.blocked")
    with nonblocking_logging(tmp_path, capacity=50, flush_timeout_s=0.2) as stats:
        for i in range(100):
            log.warning("record %d", i)
    assert stats.as_dict()["drained"] is False
    final = stats.output(stuck)
    assert final["drained"] is False and final["written"] == 0, final
    assert final["pending"] + final["in_writer"] + final["dropped"] == 100 and final["pending"] > 0, final
    # Frozen at the end of the block, whatever the writer does once it wakes.
    received = bytearray()
    reader = drain(r, received)
    _join_writers()
    assert stats.output(stuck) == final
    stream.close()
    reader.join(GENEROUS_S)
    assert unread(r) == 0


def test_the_run_log_keeps_every_record_while_stderr_is_stuck(root_logger, tmp_path) -> None:
    r, w, filled = _full_pipe()
    stream = open(w, "w", encoding="utf-8")  # noqa: SIM115 - closed below
    stuck = logging.StreamHandler(stream)
    root_logger.addHandler(stuck)
    log = logging.getLogger("test.runlog")
    with nonblocking_logging(tmp_path, flush_timeout_s=GENEROUS_S) as stats:
        for i in range(300):
            log.warning("record %d", i)
        # Its own writer: the blocked stderr writer holds up nothing else.
        run_log = tmp_path / LOG_FILE
        for _ in range(int(GENEROUS_S * 10)):
            if stats.as_dict()["outputs"]["run.log"]["written"] == 300:
                break
            threading.Event().wait(0.1)
        assert stats.output(stuck)["written"] == 0 and unread(r) == filled
        assert [line.rsplit(": ", 1)[1] for line in run_log.read_text().splitlines()] == [
            f"record {i}" for i in range(300)
        ]
        received = bytearray()
        reader = drain(r, received)
    assert stats.output(stuck)["written"] == 300 and stats.dropped == 0, stats.as_dict()
    stream.close()
    reader.join(GENEROUS_S)


def test_a_failing_handler_is_counted_and_prints_nothing(root_logger, tmp_path, capfd) -> None:
    full = open("/dev/full", "w", encoding="utf-8")  # noqa: SIM115 - closed below
    on_full = logging.StreamHandler(full)
    root_logger.addHandler(on_full)

    class Raises(logging.Handler):
        def handle(self, record: logging.LogRecord) -> bool:
            raise RuntimeError("handler broke")

    raises = Raises()
    root_logger.addHandler(raises)
    log = logging.getLogger("test.failing")
    with nonblocking_logging(tmp_path) as stats:
        for i in range(20):
            log.warning("record %d", i)
    with contextlib.suppress(OSError):  # what the failed flushes left in its buffer fails once more
        full.close()
    assert stats.as_dict()["drained"] and stats.write_errors == 40 and stats.dropped == 0, stats.as_dict()
    s = stats.output(on_full)
    assert s["write_errors"] == 20 and s["written"] == 0, s
    assert s["last_error"] == "OSError: [Errno 28] No space left on device", s
    assert stats.output(raises)["last_error"] == "RuntimeError: handler broke"
    # The other outputs did not notice: the run log got every record.
    assert stats.as_dict()["outputs"]["run.log"]["written"] == 20
    logged = (tmp_path / LOG_FILE).read_text().splitlines()
    assert [line.rsplit(": ", 1)[1] for line in logged] == [f"record {i}" for i in range(20)]
    assert " WARNING MainThread test.failing: record 0" in logged[0]
    assert "Logging error" not in capfd.readouterr().err


def test_handlers_warnings_and_last_resort_are_put_back(root_logger, tmp_path) -> None:
    before = (list(root_logger.handlers), logging.lastResort, warnings.showwarning)
    with nonblocking_logging(tmp_path) as stats:
        assert root_logger.handlers != before[0] and logging.lastResort is not before[1]
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            warnings.warn("a warning goes to the log", RuntimeWarning, stacklevel=1)
    assert (list(root_logger.handlers), logging.lastResort, warnings.showwarning) == before
    assert stats.dropped == 0 and stats.write_errors == 0 and stats.records >= 1
    text = (tmp_path / LOG_FILE).read_text()
    assert "WARNING MainThread py.warnings:" in text and "RuntimeWarning: a warning goes to the log" in text


def test_arguments_are_logged_as_they_were_when_logged(root_logger, tmp_path) -> None:
    root_logger.setLevel(logging.INFO)
    value = [1, 2, 3]
    with nonblocking_logging(tmp_path):
        logging.getLogger("test.args").info("value %s", value)
        value.append(4)
    assert (tmp_path / LOG_FILE).read_text().rstrip().endswith("test.args: value [1, 2, 3]")


def test_stderr_stuck_with_no_logging_configured(tmp_path) -> None:
    """``logging.lastResort`` and Python warnings, with file descriptor 2 on an unread full pipe."""
    result = tmp_path / "result.json"
    proc = subprocess.run(
        [sys.executable, str(HERE / "stuck_stderr.py"), "lastresort", str(result)],
        timeout=120,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    out = json.loads(result.read_text())
    assert proc.returncode == 0 and "error" not in out, out
    assert out["finished"], out
    assert out["stats"]["records"] == out["emitted"] and out["stats"]["drained"] is False, out
    s = out["stats"]["outputs"]["lastResort"]
    assert out["stderr_unread"] == out["stderr_filled"] and s["written"] == 0 and s["drained"] is False, out
    assert s["offered"] == out["emitted"] and s["dropped"] > 0, s
    assert s["pending"] + s["in_writer"] + s["dropped"] == out["emitted"], s


def test_tally_counts_every_increment_from_many_threads() -> None:
    tally, n, threads = Tally(), 20_000, 4

    def bump() -> None:
        for i in range(n):
            tally.add("even" if i % 2 == 0 else "odd")

    workers = [threading.Thread(target=bump) for _ in range(threads)]
    for t in workers:
        t.start()
    for t in workers:
        t.join(GENEROUS_S)
    assert tally.by_key() == {"even": n * threads // 2, "odd": n * threads // 2} and tally.total() == n * threads


def test_a_writer_that_raises_is_counted_and_keeps_going() -> None:
    seen: list[int] = []

    def write(x: int) -> None:
        if x % 3 == 0:
            raise OSError(28, "No space left on device")
        seen.append(x)

    h: Handoff[int] = Handoff(write, capacity=100, name="test-writer")
    assert all(h.offer(i) for i in range(30))
    assert h.close(GENEROUS_S)
    s = h.stats()
    assert seen == [i for i in range(30) if i % 3] and s["written"] == 20 and s["write_errors"] == 10, s
    assert s["last_error"] == "OSError: [Errno 28] No space left on device"
    assert not h.offer(99) and h.stats()["dropped"] == 1
    with pytest.raises(ValueError, match="capacity must be at least 1"):
        Handoff(write, capacity=0, name="test-writer")
