"""Helpers for tests that talk DDS on loopback: free domain ids and a fake robot in its own process."""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

from masq_deploy.drivers.go2.transport import configure_cyclonedds

REPO_ROOT = Path(__file__).resolve().parent.parent


def loopback_dds() -> None:
    """Bind this test process's CycloneDDS to loopback with unicast discovery."""
    configure_cyclonedds("lo")


def free_domain() -> int:
    """A DDS domain id unlikely to be used by another test running at the same time."""
    return random.Random(os.getpid() ^ time.time_ns()).randrange(100, 230)


class FakeRobotProcess:
    """``masq-deploy sim`` in a separate process on loopback; stops by itself after ``duration`` s.

    Args:
        domain: DDS domain id.
        duration: Seconds after which the fake robot exits on its own (a bound for every test).
        extra: More command-line flags.
    """

    def __init__(self, domain: int, *, duration: float = 30.0, extra: list[str] | None = None) -> None:
        self.domain = domain
        cmd = [
            sys.executable,
            "-m",
            "masq_deploy.cli",
            "sim",
            "--iface",
            "lo",
            "--domain",
            str(domain),
            "--quiet",
            "--duration",
            str(duration),
            *(extra or []),
        ]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO_ROOT)
        self.ready_line = self.proc.stdout.readline().strip()
        if "ready" not in self.ready_line:
            out, err = self.proc.communicate(timeout=10)
            raise RuntimeError(f"fake robot did not start: {self.ready_line} {out} {err}")
        self.stats: dict[str, int] = {}

    def stop(self, timeout: float = 10.0) -> dict[str, int]:
        """SIGTERM, wait, and return the fake robot's counters."""
        if self.proc.poll() is None:
            self.proc.terminate()
        out, err = self.proc.communicate(timeout=timeout)
        for line in out.splitlines():
            if line.startswith("masq-deploy sim: stopped "):
                self.stats = json.loads(line.split("stopped ", 1)[1])
        self.stderr = err
        return self.stats

    def __enter__(self) -> FakeRobotProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
