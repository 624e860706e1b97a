"""events.jsonl off the control thread: a full disk and a stalled file cost counted lines, never a tick.

Real outputs: ``/dev/full`` (every write fails with ENOSPC, as on a full disk) and a FIFO nobody reads (a write
that blocks, as on a stalled disk or network file system). The end-to-end test runs a lockstep dry run in a
subprocess whose stderr is an unread full pipe.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

from pipe_helpers import drain, fill, unread

from masq_deploy.runtime.rundir import RunDir
from masq_deploy.safety.supervisor import Mode, SafetyEvent

HERE = Path(__file__).resolve().parent
#: Wall-clock bounds are for a process that hangs, not for speed: a shared 2-vCPU host may be slow.
GENEROUS_S = 60.0


def _ev(i: int) -> SafetyEvent:
    return SafetyEvent(i * 0.002, "joint_limit", f"target clamped ({i})", Mode.POLICY)


def _stalled_fifo(path: Path) -> tuple[int, int]:
    """A FIFO with a reader that never reads and a full buffer: (read end, bytes in it). The next write blocks."""
    os.mkfifo(path)
    r = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    w = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
    filled = fill(w, b"\n")
    os.close(w)
    return r, filled


def test_events_on_a_full_disk_are_counted_and_never_raised(tmp_path) -> None:
    rd = RunDir(tmp_path, events_path="/dev/full")
    for i in range(50):
        rd.event(_ev(i))  # the old RunDir raised OSError here, out of the supervisor's tick
    stats = rd.close()
    assert stats["drained"] and stats["offered"] == 50, stats
    assert stats["write_errors"] == 50 and stats["written"] == 0 and stats["dropped"] == 0, stats
    assert stats["last_error"] == "OSError: [Errno 28] No space left on device", stats
    rd.event(_ev(50))  # after close: counted, not raised
    assert rd.event_stats()["dropped"] == 1


def test_events_to_a_stalled_file_return_at_once_and_drops_are_counted(tmp_path) -> None:
    fifo = tmp_path / "events.fifo"
    r, filled = _stalled_fifo(fifo)
    n, capacity = 20_000, 1000
    rd = RunDir(tmp_path, events_path=fifo, capacity=capacity)
    done = threading.Event()

    def produce() -> None:
        for i in range(n):
            rd.event(_ev(i))
        done.set()

    producer = threading.Thread(target=produce, daemon=True)
    producer.start()
    producer.join(GENEROUS_S)
    assert done.is_set(), "event() waited on the blocked writer"
    assert unread(r) == filled, "nothing can have been written: the FIFO is full and unread"
    live = rd.event_stats()
    assert live["offered"] == n and live["written"] == 0 and live["dropped"] > 0, live
    assert live["pending"] + live["in_writer"] + live["dropped"] == n and live["pending"] <= capacity, live
    received = bytearray()
    reader = drain(r, received)
    stats = rd.close(timeout_s=GENEROUS_S)
    reader.join(GENEROUS_S)
    assert stats["drained"] and stats["write_errors"] == 0, stats
    assert stats["written"] + stats["dropped"] == n and stats["pending"] == stats["in_writer"] == 0, stats
    events = [json.loads(line) for line in received[filled:].decode().splitlines()]
    kept = [int(e["reason"].removeprefix("target clamped (").removesuffix(")")) for e in events]
    # The oldest events are kept, in order: a full queue refuses the newest. (The slot the writer frees when it
    # takes its first event goes to whichever event comes next.)
    assert len(kept) == stats["written"] and kept == sorted(set(kept)), kept
    assert kept[:capacity] == list(range(capacity)), kept[:capacity]


def test_close_waits_a_bounded_time_for_a_blocked_writer(tmp_path) -> None:
    fifo = tmp_path / "events.fifo"
    r, filled = _stalled_fifo(fifo)
    rd = RunDir(tmp_path, events_path=fifo, capacity=10)
    for i in range(30):
        rd.event(_ev(i))
    stats = rd.close(timeout_s=0.2)
    assert stats["drained"] is False and stats["written"] == 0, stats
    assert stats["pending"] + stats["in_writer"] + stats["dropped"] == 30 and stats["pending"] > 0, stats
    # Once the file is read again, the writer left behind writes nothing more, closes the file and ends.
    received = bytearray()
    drain(r, received).join(GENEROUS_S)
    assert len(received) - filled <= len(json.dumps({"t": 0.0}).encode()) * 10, "at most the line it was writing"


def test_events_jsonl_keeps_its_format(tmp_path) -> None:
    rd = RunDir(tmp_path, name="run")
    rd.event(SafetyEvent(100.1234567, "transition", "PASSIVE -> STAND: operator", Mode.STAND))
    rd.event(SafetyEvent(101.5, "estop", "operator e-stop", Mode.DAMPING, tick_late_s=0.001))
    stats = rd.close()
    assert stats["written"] == 2 and stats["drained"], stats
    assert (tmp_path / "run" / "events.jsonl").read_text() == (
        '{"t": 100.123457, "kind": "transition", "reason": "PASSIVE -> STAND: operator", "mode": "STAND"}\n'
        '{"t": 101.5, "kind": "estop", "reason": "operator e-stop", "mode": "DAMPING"}\n'
    )


def test_a_dry_run_with_a_stuck_stderr_finishes_and_applies_its_estop(tmp_path) -> None:
    """Lockstep dry run (-v logging, a log line every tick) with file descriptor 2 on an unread full pipe.

    Needs ``run_session`` to run inside :func:`~masq_deploy.runtime.logqueue.nonblocking_logging`; without it the
    first log line blocks the loop and the subprocess never finishes.
    """
    result = tmp_path / "result.json"
    runs = tmp_path / "runs"
    try:
        proc = subprocess.run(
            [sys.executable, str(HERE / "stuck_stderr.py"), "session", str(result), str(runs)],
            timeout=120,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    except subprocess.TimeoutExpired as exc:
        events = [p.read_text() for p in runs.glob("*/events.jsonl")]
        raise AssertionError(f"the run blocked on its stuck stderr; events so far: {events}") from exc
    out = json.loads(result.read_text())
    assert proc.returncode == 0 and "error" not in out, out
    assert out["stderr_unread"] == out["stderr_filled"], "nothing can have reached the stuck stderr"
    seen = out["seen"]
    assert out["final_mode"] == "DAMPING" and out["exit_code"] == 1, out
    assert out["counts"]["estop"] == 1 and seen["damped"] == seen["sent"] + 1, out
    assert out["ticks"] == seen["ticks"] and seen["ticks"] > seen["sent"] > 1000, out
    events = [json.loads(line) for line in (Path(out["run_dir"]) / "events.jsonl").read_text().splitlines()]
    estop = [e for e in events if e["kind"] == "estop"]
    assert len(estop) == 1 and estop[0]["mode"] == "DAMPING", events
    summary = json.loads((Path(out["run_dir"]) / "summary.json").read_text())
    assert summary["final_mode"] == "DAMPING", summary
    # Counted: every record meant for stderr was dropped or is stuck; the run log, on its own writer, has them.
    log_io = summary["io"]["log"]
    stderr = log_io["outputs"]["<stderr>"]
    assert stderr["written"] == 0 and stderr["dropped"] > 0, log_io
    run_log = log_io["outputs"]["run.log"]
    assert run_log["written"] > seen["ticks"] // 2 and run_log["write_errors"] == 0, log_io
    assert summary["io"]["events"]["written"] == len(events) and summary["io"]["events"]["dropped"] == 0, summary
    assert "test e-stop under a stuck stderr" in (Path(out["run_dir"]) / "run.log").read_text()
