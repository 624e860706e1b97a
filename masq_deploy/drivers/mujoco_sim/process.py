"""``masq-deploy sim`` as a child process: started, waited for until it is ready, stopped, its summary file read.

The dry run, the HIL evaluator and the tests all run the fake robot this way, as a separate process on its own
DDS participant, so the run path talks to it exactly as it talks to a robot.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import IO

from masq_deploy.drivers.mujoco_sim.sim_summary import SimSummary
from masq_deploy.errors import DriverError

#: DDS domain ids a dry run, an evaluation or a test may claim for a fake robot on loopback.
DOMAINS = range(100, 230)


def claim_domain(directory: str | Path | None = None) -> tuple[int, IO[str]]:
    """A DDS domain id that no other run on this host holds, and the open lock file that holds it.

    Two fake robots on one domain would each take the other's controller for their own (a foreign LowCmd answers a
    tick, a foreign LowState is a state): each run claims its domain with an exclusive lock on a file per id, held
    until the returned file is closed or the process ends.

    Args:
        directory: Where the lock files live; a folder under the system's temporary directory when None.

    Raises:
        DriverError: Every id in :data:`DOMAINS` is held.
    """
    folder = Path(directory) if directory is not None else Path(tempfile.gettempdir()) / "masq-deploy-domains"
    folder.mkdir(parents=True, exist_ok=True)
    ids = list(DOMAINS)
    random.Random(os.getpid() ^ time.time_ns()).shuffle(ids)
    for domain in ids:
        lock = open(folder / f"{domain}.lock", "w")  # held open for the whole run
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.close()
            continue
        return domain, lock
    raise DriverError(f"every DDS domain id {DOMAINS.start}-{DOMAINS.stop - 1} is held by another run on this host "
                      f"(locks in {folder}); pass --domain")


class SimProcess:
    """One fake robot in its own process.

    Args:
        domain: DDS domain id.
        robot: Robot config name or path.
        interface: Network interface (loopback unless told otherwise).
        args: More flags for ``masq-deploy sim`` (``--fault``, ``--no-sport-mode``...).
        duration: Seconds after which it exits by itself, or None to run until stopped.
        parent_pid: It exits when this process is gone (so it never outlives the run that started it).
        own_session: Start it in a session of its own, so a Ctrl-C meant for the parent does not reach it.
        cwd: Working directory of the child.
    """

    def __init__(
        self,
        domain: int,
        *,
        robot: str = "go2",
        interface: str = "lo",
        args: list[str] | tuple[str, ...] = (),
        duration: float | None = None,
        parent_pid: int | None = None,
        own_session: bool = False,
        cwd: str | Path | None = None,
    ) -> None:
        self.domain = domain
        self.cmd = [
            sys.executable,
            "-m",
            "masq_deploy.cli",
            "sim",
            "--robot",
            str(robot),
            "--iface",
            interface,
            "--domain",
            str(domain),
            "--quiet",
        ]
        if duration is not None:
            self.cmd += ["--duration", str(duration)]
        if parent_pid is not None:
            self.cmd += ["--parent-pid", str(parent_pid)]
        self.cmd += list(args)
        self._own_session, self._cwd = own_session, cwd
        self.proc: subprocess.Popen | None = None
        #: The line it printed when ready.
        self.ready_line = ""
        #: Its summary (counters and stall record) once stopped; None before, or if it wrote none.
        self.summary: SimSummary | None = None
        #: What it wrote to stderr, once stopped.
        self.stderr = ""
        self.returncode: int | None = None
        self._err = None
        self._summary_dir: tempfile.TemporaryDirectory | None = None

    @property
    def summary_line(self) -> str:
        """The summary as the line the fake robot printed at exit; empty without a summary."""
        return self.summary.line() if self.summary is not None else ""

    def start(self) -> SimProcess:
        """Start it and wait for its ready line.

        Raises:
            DriverError: It exited or printed something else first; the message carries its last error line.
        """
        # Its log goes to a file: a pipe that nobody reads while the run lasts could fill up and block it.
        self._err = tempfile.TemporaryFile(mode="w+")
        self._summary_dir = tempfile.TemporaryDirectory(prefix="masq-sim-")
        self.proc = subprocess.Popen(
            [*self.cmd, "--summary", str(self._summary_path)],
            stdout=subprocess.PIPE,
            stderr=self._err,
            text=True,
            start_new_session=self._own_session,
            cwd=self._cwd,
        )
        self.ready_line = self.proc.stdout.readline().strip()
        if "ready" not in self.ready_line:
            self.stop()
            lines = self.stderr.strip().splitlines()
            raise DriverError(f"the fake robot did not start: {lines[-1] if lines else self.ready_line or 'no output'}")
        return self

    @property
    def _summary_path(self) -> Path:
        return Path(self._summary_dir.name) / "summary.json"

    def stop(self, timeout: float = 10.0) -> SimSummary | None:
        """SIGTERM, wait (SIGKILL after ``timeout`` s), and return its summary (None if it wrote none). Idempotent."""
        if self.proc is None or self.returncode is not None:
            return self.summary
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
        self.returncode = self.proc.returncode
        if self._summary_path.is_file():
            # A summary that cannot be read is none: the run's other records still say what happened.
            with contextlib.suppress(OSError, ValueError, TypeError):
                self.summary = SimSummary.read(self._summary_path)
        self._summary_dir.cleanup()
        self._err.seek(0)
        self.stderr = self._err.read()
        self._err.close()
        return self.summary

    @property
    def failed(self) -> bool:
        """It ended otherwise than by being stopped or by its own ``--duration``."""
        return self.returncode not in (None, 0, -15)

    def __enter__(self) -> SimProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
