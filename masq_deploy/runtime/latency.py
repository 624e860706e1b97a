"""How late this host wakes a real-time process: the figure that bounds every deadline the loop can keep.

One process per CPU, pinned to it at SCHED_FIFO, sleeps ``period_s`` again and again and records how late
each wake-up is. On a PREEMPT_RT robot computer the worst case is tens of microseconds; on a desktop a
millisecond or two; on a virtual machine the hypervisor can take a virtual CPU away for tens of milliseconds,
which no priority inside the guest can prevent. The steal time the kernel counts over the same window
(``/proc/stat``) shows that case.

Separate processes, not threads: a thread's wake-up would include waiting for the interpreter lock.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import time

import numpy as np

#: Wake-ups later than these (s) are counted.
THRESHOLDS_S = (0.001, 0.005, 0.020)


@dataclasses.dataclass(frozen=True)
class CpuLatency:
    """One CPU's wake-up lateness over the probe.

    Attributes:
        cpu: The CPU the probe ran on.
        samples: Wake-ups measured.
        p50_us, p99_us, p999_us, max_us: Lateness percentiles and worst case (us).
        over: Wake-ups later than each of :data:`THRESHOLDS_S`, keyed by the threshold in ms.
        worst: The five latest wake-ups, ``(seconds into the probe, lateness in ms)``.
        steal_ms: Time the hypervisor ran something else on this CPU during the probe (ms), or None where
            the kernel does not say.
        realtime: Whether SCHED_FIFO was granted (without it the figures include ordinary scheduling).
    """

    cpu: int
    samples: int
    p50_us: float
    p99_us: float
    p999_us: float
    max_us: float
    over: dict[str, int]
    worst: list[tuple[float, float]]
    steal_ms: float | None
    realtime: bool


def _steal() -> dict[int, int]:
    """Steal time per CPU from /proc/stat, in clock ticks; empty where there is none."""
    out = {}
    try:
        with open("/proc/stat") as f:
            for line in f:
                name, *fields = line.split()
                if name.startswith("cpu") and name != "cpu" and len(fields) >= 8:
                    out[int(name[3:])] = int(fields[7])
    except (OSError, ValueError):
        return {}
    return out


def _probe(cpu: int, seconds: float, period_s: float, priority: int, conn: object) -> None:
    realtime = True
    try:
        os.sched_setaffinity(0, {cpu})
    except (AttributeError, OSError):
        pass
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError):
        realtime = False
    n = max(1, int(seconds / period_s))
    late = np.empty(n)
    at = np.empty(n)
    t_start = time.monotonic()
    for i in range(n):
        t = time.monotonic()
        time.sleep(period_s)
        late[i] = time.monotonic() - t - period_s
        at[i] = t - t_start
    conn.send((late, at, realtime))
    conn.close()


def measure(
    seconds: float = 10.0, *, period_s: float = 0.001, cpus: list[int] | None = None, priority: int = 80
) -> list[CpuLatency]:
    """Probe every allowed CPU (or ``cpus``) at once for ``seconds``.

    Args:
        seconds: Length of the probe (s).
        period_s: Sleep requested each time (s).
        cpus: CPUs to probe; those this process may run on when None.
        priority: SCHED_FIFO priority of the probes (above the control loop's 50, so the figure is the host's
            and not the loop's).

    Returns:
        One :class:`CpuLatency` per CPU, in CPU order.
    """
    if seconds <= 0 or period_s <= 0:
        raise ValueError(f"latency probe: seconds and period_s must be > 0, got {seconds} and {period_s}")
    cpus = sorted(cpus if cpus is not None else os.sched_getaffinity(0))
    ctx = multiprocessing.get_context("spawn")
    steal0 = _steal()
    probes = []
    for cpu in cpus:
        parent, child = ctx.Pipe(duplex=False)
        p = ctx.Process(target=_probe, args=(cpu, seconds, period_s, priority, child), daemon=True)
        p.start()
        child.close()
        probes.append((cpu, p, parent))
    results = []
    for cpu, p, conn in probes:
        late, at, realtime = conn.recv()
        p.join(timeout=5)
        results.append((cpu, late, at, realtime))
    steal1 = _steal()
    tick_ms = 1000.0 / os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 10.0
    out = []
    for cpu, late, at, realtime in results:
        worst = np.argsort(late)[-5:][::-1]
        steal = (steal1[cpu] - steal0[cpu]) * tick_ms if cpu in steal0 and cpu in steal1 else None
        out.append(
            CpuLatency(
                cpu=cpu,
                samples=len(late),
                p50_us=float(np.percentile(late, 50) * 1e6),
                p99_us=float(np.percentile(late, 99) * 1e6),
                p999_us=float(np.percentile(late, 99.9) * 1e6),
                max_us=float(late.max() * 1e6),
                over={f"{th * 1e3:g}": int((late > th).sum()) for th in THRESHOLDS_S},
                worst=[(round(float(at[i]), 3), round(float(late[i] * 1e3), 2)) for i in worst],
                steal_ms=steal,
                realtime=realtime,
            )
        )
    return out


def verdict(results: list[CpuLatency], *, period_s: float, state_timeout_s: float) -> tuple[bool, str]:
    """Whether this host holds the control loop's deadlines, and why, in one line.

    Fails when some wake-up came later than the state watchdog: a fake robot on this host can go silent for
    longer than the watchdog allows (a dry run ends in DAMPING), and on a robot computer the commands would
    stop for that long.
    """
    worst = max(results, key=lambda r: r.max_us)
    late_ms = worst.max_us / 1e3
    steal = sum(r.steal_ms or 0.0 for r in results)
    why = f"; the hypervisor took {steal:.0f} ms of CPU time (steal)" if steal > 0 else ""
    if late_ms >= state_timeout_s * 1e3:
        return False, (
            f"a wake-up came {late_ms:.1f} ms late on cpu{worst.cpu}, beyond the {state_timeout_s * 1e3:.0f} ms "
            f"state watchdog{why}: this host cannot keep a {1 / period_s:.0f} Hz loop's deadlines"
        )
    if late_ms >= period_s * 1e3:
        n = sum(r.over["1"] for r in results)
        return True, (
            f"worst wake-up {late_ms:.1f} ms late on cpu{worst.cpu}, longer than the {period_s * 1e3:.0f} ms "
            f"command period ({n} wake-ups over 1 ms){why}: expect occasional overruns"
        )
    return True, f"worst wake-up {late_ms * 1e3:.0f} us late: within the {period_s * 1e3:.0f} ms command period"
