"""Control-loop timing at 500 Hz against the fake robot over DDS on this machine.

Runs the real loop (read, estimate, policy, safety, write) with the robot standing under the example policy,
first scheduled on absolute deadlines (sleep, then spin), then with a naive ``time.sleep(dt)`` schedule as the
baseline, in the same run and against the same fake robot process. Reports the period error (tick start minus
its ideal time on a fixed schedule), the interval jitter (|interval - dt|) and overruns.

    python benchmarks/loop_jitter.py [--seconds 60]

Last line: ``loop_p99_period_error_us <ours> us ratio <naive p99 / ours p99>``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from dds_helpers import FakeRobotProcess, free_domain, loopback_dds  # noqa: E402

from masq_deploy.config import load_robot_config  # noqa: E402
from masq_deploy.drivers.go2.go2 import Go2Driver  # noqa: E402
from masq_deploy.runtime.clock import MonotonicClock, set_realtime  # noqa: E402
from masq_deploy.runtime.estimator import StateEstimator  # noqa: E402
from masq_deploy.runtime.loop import ControlLoop  # noqa: E402
from masq_deploy.runtime.onnx_policy import OnnxPolicy  # noqa: E402
from masq_deploy.safety.supervisor import Mode, Supervisor  # noqa: E402


class NaiveClock(MonotonicClock):
    """The baseline: sleep one period after each tick, whatever the schedule says."""

    def __init__(self, period: float) -> None:
        super().__init__()
        self.period = period
        self._first = True

    def sleep_until(self, deadline: float) -> None:
        if self._first:
            self._first = False
            return
        time.sleep(self.period)


def export_example(out: Path) -> Path:
    from masq_deploy.export.onnx_export import export_policy

    ex = ROOT / "examples" / "masq_example"
    export_policy(ex / "actor.pt", ex / "spec.toml", out)
    return out


def measure(driver, robot, policy, clock, seconds: float) -> dict:
    sup = Supervisor(robot)
    sup.request("stand")
    starts = []
    loop = ControlLoop(driver, robot, sup, StateEstimator(robot), policy=policy, clock=clock,
                       on_tick=lambda lp: starts.append(lp.timing.period_error[lp.timing._i]))
    # stand first (not measured), then enter POLICY and measure
    loop.run(duration_s=2.5)
    sup.request("policy")
    loop.timing = type(loop.timing)(loop.period)
    t_begin = time.monotonic()
    loop.run(duration_s=seconds)
    wall = time.monotonic() - t_begin
    s = loop.timing.summary()
    n = min(loop.timing.ticks, loop.timing.capacity)
    err = loop.timing.period_error[:n]
    interval = np.abs(np.diff(err))  # start_k+1 - start_k - dt, since deadlines are dt apart
    s["interval_jitter"] = {"p50_us": float(np.percentile(interval, 50) * 1e6),
                            "p99_us": float(np.percentile(interval, 99) * 1e6),
                            "max_us": float(interval.max() * 1e6)}
    s["achieved_hz"] = loop.timing.ticks / wall
    s["mode"] = sup.mode.value
    return s


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="measured seconds per schedule")
    args = parser.parse_args()
    loopback_dds()
    robot = load_robot_config("go2")
    warnings = set_realtime()
    for w in warnings:
        print(f"note: {w}")
    with tempfile.TemporaryDirectory() as tmp:
        policy = OnnxPolicy.load(export_example(Path(tmp) / "example.onnx"))
        domain = free_domain()
        results = {}
        with FakeRobotProcess(domain, duration=2 * args.seconds + 60, extra=["--no-sport-mode"]):
            for name, clock in (("deadline", MonotonicClock()), ("naive", NaiveClock(1.0 / robot.rates.command_hz))):
                driver = Go2Driver(robot, interface="lo", domain=domain, release_sport_mode=False)
                with driver:
                    driver.activate()
                    results[name] = measure(driver, robot, policy, clock, args.seconds)
                    if results[name]["mode"] == Mode.DAMPING.value:
                        print(f"warning: {name} run ended in DAMPING")
    print(f"{'schedule':10s} {'Hz':>7s} {'err p50':>9s} {'err p99':>9s} {'err max':>10s} {'jit p99':>9s} "
          f"{'overruns':>9s} {'compute p99':>12s}")
    for name, s in results.items():
        pe, ij = s["period_error"], s["interval_jitter"]
        print(f"{name:10s} {s['achieved_hz']:7.1f} {pe['p50_us']:7.1f}us {pe['p99_us']:7.1f}us {pe['max_us']:8.1f}us "
              f"{ij['p99_us']:7.1f}us {s['overruns']:5d} ({s['overrun_pct']:.2f}%) {s['compute']['p99_us']:9.1f}us")
    ours, naive = results["deadline"], results["naive"]
    print("sections (deadline schedule): " + ", ".join(
        f"{k} p50 {v['p50_us']:.0f}/p99 {v['p99_us']:.0f} us" for k, v in ours["sections"].items()))
    print(f"targets: p99 period error <= 300 us: {'met' if ours['period_error']['p99_us'] <= 300 else 'MISSED'}; "
          f"overruns <= 0.1 %: {'met' if ours['overrun_pct'] <= 0.1 else 'MISSED'}")
    ratio = naive["period_error"]["p99_us"] / max(ours["period_error"]["p99_us"], 1e-3)
    print(f"loop_p99_period_error_us {ours['period_error']['p99_us']:.1f} us ratio {ratio:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
