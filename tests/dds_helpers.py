"""Helpers for tests that talk DDS on loopback: free domain ids and a fake robot in its own process."""

from __future__ import annotations

import dataclasses
import os
import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import pytest

from masq_deploy.config import CONFIG_DIR, RobotConfig, load_robot_config
from masq_deploy.drivers.go2.transport import configure_cyclonedds
from masq_deploy.drivers.mujoco_sim.process import SimProcess

REPO_ROOT = Path(__file__).resolve().parent.parent

_GO2 = load_robot_config("go2")
#: The state watchdog's limit (s) for real-time tests of anything but that watchdog's 20 ms. The test machines are
#: shared virtual machines whose host takes the CPU away for 20-50 ms at times, and once for 101 ms in a CI run;
#: that must not read as a lost robot in a test about walking, standing or recording.
PATIENT_STATE_TIMEOUT_S = 0.25


def go2_with_state_timeout(state_timeout_s: float) -> RobotConfig:
    """The Go2 config with its state watchdog at ``state_timeout_s`` (s)."""
    return dataclasses.replace(_GO2, safety=dataclasses.replace(_GO2.safety, state_timeout_s=state_timeout_s))


#: The Go2 config with that watchdog.
PATIENT = go2_with_state_timeout(PATIENT_STATE_TIMEOUT_S)

T = TypeVar("T")


def walked_blind(failed: bool, host_stall_ms: float) -> str | None:
    """For :func:`on_a_quiet_host` around a walk over DDS with the :data:`PATIENT` watchdog: a failed walk through
    a stall of the fake robot or the loop longer than the Go2's own state watchdog measured the host. On the robot
    that stall would have damped the run; here the policy walked on for that long without a fresh state (falls
    were seen beside four CPU hogs, after stalls of 60-70 ms)."""
    limit_ms = _GO2.safety.state_timeout_s * 1e3
    if failed and host_stall_ms > limit_ms:
        return (f"the host held the fake robot or the loop up {host_stall_ms:.0f} ms, past the Go2's {limit_ms:.0f} "
                "ms watchdog")
    return None


def lost_steps_allowed(steps: int) -> int:
    """Most of ``steps`` policy steps over DDS whose targets may never reach the fake robot's motors in a test.

    A step's targets go out ten times over 20 ms. The fake robot acts, even in the ticks it catches up on after a
    stall of its own, on the frame that was newest at each tick's deadline, so only a host that holds up the loop,
    or the delivery of its frames, for about that long loses one. The shared test hosts do: 24 of 327 steps (7 %)
    in one CI run, whose command latency was a median 3 ticks against 1 on a quiet host; 7 of 342 here with eight
    CPU hogs beside the run. A fault of the link (a codec, CRC or topic that does not match) loses them all.
    """
    return max(2, steps // 5)


def on_a_quiet_host(attempt: Callable[[int], T], spoiled: Callable[[T], str | None], attempts: int = 3) -> T:
    """Run a real-time ``attempt(i)`` until ``spoiled`` finds no sign that the host held it up; return that run.

    ``spoiled`` looks at the run's own timing record (the fake robot's stalls and fault times, the loop's late
    ticks) and says what the host did, or returns None. Only such a run is repeated, at most ``attempts``
    times in all; a run that failed for another reason is returned to the test's assertions at once.
    """
    why = []
    for i in range(attempts):
        run = attempt(i)
        reason = spoiled(run)
        if reason is None:
            return run
        why.append(reason)
    pytest.fail(f"the host held up all {attempts} attempts: " + "; ".join(why))


def patient_config_file(directory: Path, state_timeout_s: float = PATIENT_STATE_TIMEOUT_S) -> Path:
    """The Go2's firmware config as a file in ``directory`` with its state watchdog at ``state_timeout_s``, for
    ``--robot`` on the command line (the run path and the fake robot both read it)."""
    text = (CONFIG_DIR / "go2.toml").read_text()
    line = f"state_timeout_s = {_GO2.safety.state_timeout_s:g}\n"
    start = text.index("\n[safety]\n")
    at = text.index(line, start)
    path = directory / "go2_patient.toml"
    path.write_text(text[:at] + f"state_timeout_s = {state_timeout_s:g}\n" + text[at + len(line):])
    assert load_robot_config(path).safety.state_timeout_s == state_timeout_s
    return path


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
