"""Clocks for the control loop: the real monotonic clock with sleep-then-spin deadlines, and a fake one.

Deadlines are absolute (t0 + k * period), so a late tick never shifts the ones after it: no drift.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import struct
import time
from collections.abc import Iterator
from typing import Protocol

log = logging.getLogger(__name__)

#: Whose clock a run against the fake robot is on: "sim", the fake robot's simulated clock (lockstep over DDS, see
#: :mod:`~masq_deploy.drivers.mujoco_sim.simtime`), or "wall", real time (the robot's only one).
CLOCKS = ("sim", "wall")
#: In lockstep, how long (wall-clock s) the fake robot waits for the answer to a tick from a controller that has
#: answered before: longer than any stall a busy host inflicts on a live controller (beside a CPU hog per core, a
#: quarter second was once not enough), short enough that a hung one still sees time pass.
LOCKSTEP_ANSWER_TIMEOUT_S = 1.0


class Clock(Protocol):
    """Time for the control loop (s, monotonic).

    A clock with a true ``wall`` attribute is the wall clock, on which the loop never waits for anything but its
    deadline; any other clock is simulated (lockstep, a test's), and the loop may wait on it for its own threads.
    """

    def now(self) -> float:
        """Current time (s)."""

    def sleep_until(self, deadline: float) -> None:
        """Return at ``deadline`` (or at once if it has passed)."""


class MonotonicClock:
    """``time.monotonic`` with a sleep to just before the deadline, then a short spin.

    Args:
        spin_s: How long before the deadline to stop sleeping and spin (s). The kernel's sleep overshoots
            by tens of microseconds; spinning the last part hits the deadline within a few.
    """

    #: The wall clock: see :class:`Clock`.
    wall = True

    def __init__(self, spin_s: float = 0.0003) -> None:
        self.spin_s = spin_s

    def now(self) -> float:
        """``time.monotonic()``."""
        return time.monotonic()

    def sleep_until(self, deadline: float) -> None:
        """Sleep, then spin, until ``deadline``."""
        left = deadline - time.monotonic()
        if left > self.spin_s:
            time.sleep(left - self.spin_s)
        while time.monotonic() < deadline:
            pass


class FakeClock:
    """A clock that only moves when told to; ``sleep_until`` jumps to the deadline."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def now(self) -> float:
        """The fake time."""
        return self.t

    def sleep_until(self, deadline: float) -> None:
        """Jump forward to ``deadline``."""
        self.t = max(self.t, deadline)

    def advance(self, dt: float) -> None:
        """Move time forward by ``dt``."""
        self.t += dt


def quiet_gc() -> None:
    """Collect once, then move every object that exists now out of the collector's view.

    What the set-up allocated (modules, models, buffers) is never garbage; freezing it keeps the periodic
    collections that a long run still triggers short, so none of them stalls a 2 ms tick.
    """
    gc.collect()
    gc.freeze()


#: The control thread's SCHED_FIFO priority (1-99); the threads that must never run ahead of it take less.
CONTROL_PRIORITY = 50


def set_realtime(priority: int | None = CONTROL_PRIORITY, cpu: int | None = None) -> list[str]:
    """Ask for SCHED_FIFO and CPU affinity for the calling thread.

    Args:
        priority: SCHED_FIFO priority (1-99), or None to keep the normal scheduler.
        cpu: CPU to pin to, or None to leave affinity alone.

    Returns:
        One-line warnings for what was not permitted (also logged).
    """
    warnings = []
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (AttributeError, PermissionError, OSError) as exc:
            warnings.append(f"real-time priority not permitted ({exc.__class__.__name__}: {exc}); timing may jitter")
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except (AttributeError, PermissionError, OSError) as exc:
            warnings.append(f"CPU affinity to core {cpu} not permitted ({exc}); continuing unpinned")
    for w in warnings:
        log.warning(w)
    return warnings


#: The kernel's CPU wake-up latency request (PM QoS): while a process keeps it open with a value written, no CPU
#: enters an idle state that takes longer than that (us) to leave.
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


@contextlib.contextmanager
def wake_latency(us: int = 0, device: str = CPU_LATENCY_DEVICE) -> Iterator[list[str]]:
    """Hold every CPU out of idle states slower than ``us`` to leave, for the block (released on exit).

    A CPU that goes idle between two ticks and halts comes back late and with its caches cold: on a virtual
    machine a halted CPU is handed back to the hypervisor, which runs other work on the core; a Jetson's deeper idle
    states power parts of the core down. With 0 an idle CPU polls instead, so the next tick starts at once and its
    code runs warmer. The price is power: no core sleeps while the block runs. The request is the system's, not the
    thread's; it needs root (``cyclictest`` holds the same one).

    Args:
        us: Longest exit latency allowed (us); 0 keeps idle CPUs polling.
        device: The PM QoS device (a test's file stands in for it).

    Yields:
        One-line warnings for what was not permitted (also logged); empty when the request is held.
    """
    warnings = []
    fd = None
    try:
        fd = os.open(device, os.O_WRONLY)
        os.write(fd, struct.pack("i", us))
    except OSError as exc:
        if fd is not None:
            os.close(fd)
            fd = None
        warnings.append(f"CPU idle states not held ({device}: {exc.strerror or exc}); ticks may start later and "
                        "run slower")
    for w in warnings:
        log.warning(w)
    try:
        yield warnings
    finally:
        if fd is not None:
            os.close(fd)


@contextlib.contextmanager
def realtime(priority: int | None = CONTROL_PRIORITY, cpu: int | None = None,
             wake_latency_us: int | None = 0) -> Iterator[list[str]]:
    """:func:`set_realtime` for the calling thread, and :func:`wake_latency` for every CPU, put back as they were
    on exit.

    Threads started inside the block (CycloneDDS's receive threads among them) inherit the priority.

    Args:
        priority, cpu: As :func:`set_realtime`.
        wake_latency_us: As :func:`wake_latency`'s ``us``; None leaves the CPUs' idle states alone.

    Yields:
        The warnings for what was not permitted.
    """
    policy = os.sched_getscheduler(0)
    param = os.sched_getparam(0)
    affinity = os.sched_getaffinity(0)
    try:
        with contextlib.ExitStack() as idle:
            warnings = set_realtime(priority, cpu)
            if wake_latency_us is not None:
                warnings += idle.enter_context(wake_latency(wake_latency_us))
            yield warnings
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, policy, param)
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, affinity)
