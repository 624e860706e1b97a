"""Helpers for tests that talk DDS on loopback: free domain ids and a fake robot in its own process."""

from __future__ import annotations

import os
import random
import time
from pathlib import Path

from masq_deploy.drivers.go2.transport import configure_cyclonedds
from masq_deploy.drivers.mujoco_sim.process import SimProcess

REPO_ROOT = Path(__file__).resolve().parent.parent


def loopback_dds() -> None:
    """Bind this test process's CycloneDDS to loopback with unicast discovery."""
    configure_cyclonedds("lo")


def free_domain() -> int:
    """A DDS domain id unlikely to be used by another test running at the same time."""
    return random.Random(os.getpid() ^ time.time_ns()).randrange(100, 230)


class FakeRobotProcess(SimProcess):
    """``masq-deploy sim`` in a separate process on loopback, started at once; stops by itself after ``duration`` s.

    Args:
        domain: DDS domain id.
        duration: Seconds after which the fake robot exits on its own (a bound for every test).
        extra: More command-line flags.
    """

    def __init__(self, domain: int, *, duration: float = 30.0, extra: list[str] | None = None) -> None:
        super().__init__(domain, args=extra or [], duration=duration, cwd=REPO_ROOT)
        self.start()

    @property
    def stats(self) -> dict:
        """The fake robot's summary (counters and stall record) once stopped."""
        return self.summary

    def __enter__(self) -> FakeRobotProcess:
        return self
