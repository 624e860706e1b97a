"""Run with file descriptor 2 on a pipe that is full and never read: a stderr nobody drains.

A terminal paused with Ctrl-S, a frozen ssh session and a full pipe all look like this to the process: the next
write to stderr blocks for ever. Used by the tests in subprocesses, so the blocked writes stay in a process the test
can throw away::

    python stuck_stderr.py lastresort RESULT.json
    python stuck_stderr.py session RESULT.json RUNS_DIR

``lastresort``: nothing configures logging (records reach stderr through ``logging.lastResort``); a thread logs
warnings and issues Python warnings inside :func:`~masq_deploy.runtime.logqueue.nonblocking_logging`.

``session``: ``-v``'s logging set-up, then a lockstep dry run (SimDriver, fake clock, the bundled policy) through
:func:`~masq_deploy.runtime.session.run_session` that logs on every tick and is e-stopped while walking.

Each writes what it saw to RESULT.json and leaves with ``os._exit``: a normal exit would flush stderr and wait on it.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import warnings
from pathlib import Path

from pipe_helpers import fill, unread


def stick_stderr() -> int:
    """Put a full pipe nobody reads on file descriptor 2; return the number of bytes it holds."""
    r, w = os.pipe()
    filled = fill(w)
    os.dup2(w, 2)
    os.close(w)
    # The read end stays open and unread: a write blocks instead of failing with EPIPE.
    stick_stderr.read_end = r  # type: ignore[attr-defined]
    return filled


def last_resort(result: Path) -> dict:
    from masq_deploy.runtime.logqueue import nonblocking_logging

    n_logs, n_warnings = 2000, 50
    done = threading.Event()

    def produce() -> None:
        log = logging.getLogger("stuck.producer")
        for i in range(n_logs):
            log.warning("record %d", i)
        for i in range(n_warnings):
            warnings.warn(f"warning {i}", RuntimeWarning, stacklevel=1)
        done.set()

    with nonblocking_logging(None, capacity=200, flush_timeout_s=0.5) as stats:
        t = threading.Thread(target=produce, name="producer", daemon=True)
        t.start()
        t.join(60.0)
        finished = done.is_set()
    return {"finished": finished, "emitted": n_logs + n_warnings, "stats": stats.as_dict()}


def session(result: Path, runs: Path) -> dict:
    from masq_deploy.config import load_robot_config
    from masq_deploy.drivers.mujoco_sim.driver import SimDriver
    from masq_deploy.runtime.clock import FakeClock
    from masq_deploy.runtime.operator import OperatorInput
    from masq_deploy.runtime.session import RunOptions, run_session

    # What ``masq-deploy dry-run -v`` sets up.
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    robot = load_robot_config("go2")
    clock = FakeClock(100.0)
    op = OperatorInput()
    seen: dict = {"ticks": 0}
    chatter = logging.getLogger("stuck.tick")

    def on_tick(loop) -> None:
        seen["ticks"] += 1
        for i in range(4):
            chatter.info("tick %d mode %s (%d)", loop.tick_count, loop.sup.mode.value, i)
        if loop.sup.mode.value == "POLICY":
            seen["policy_ticks"] = seen.get("policy_ticks", 0) + 1
            if seen["policy_ticks"] == 200:
                op.estop("test e-stop under a stuck stderr")
                seen["sent"] = loop.tick_count
        elif "sent" in seen and "damped" not in seen and loop.sup.mode.value == "DAMPING":
            seen["damped"] = loop.tick_count

    opts = RunOptions(auto=True, duration=20.0, run_root=runs, realtime=False, keyboard=False)
    res = run_session(
        opts, driver=SimDriver(robot, clock=clock.now), clock=clock, install_signals=False, operator=op,
        on_tick=on_tick,
    )
    return {
        "exit_code": res.exit_code,
        "final_mode": res.final_mode,
        "reason": res.reason,
        "counts": res.counts,
        "ticks": res.timing.get("ticks"),
        "run_dir": str(res.run_dir),
        "seen": seen,
    }


def main() -> None:
    mode, result = sys.argv[1], Path(sys.argv[2])
    filled = stick_stderr()
    try:
        out = last_resort(result) if mode == "lastresort" else session(result, Path(sys.argv[3]))
    except BaseException:
        # The traceback would go to the stuck stderr, and wait there for ever.
        import traceback

        out = {"error": traceback.format_exc()}
    out["stderr_filled"] = filled
    out["stderr_unread"] = unread(stick_stderr.read_end)  # type: ignore[attr-defined]
    result.write_text(json.dumps(out, default=str))
    os._exit(0)


if __name__ == "__main__":
    main()
