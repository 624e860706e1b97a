"""What the rerun telemetry costs the control loop: p99 period error with telemetry on and off, in one run.

Runs the real loop at 500 Hz against the fake robot over DDS on loopback, the robot trotting in place under the example
policy, and alternates segments with the telemetry tap and the rerun sink (recording to a file) attached and
detached, so both see the same machine load. Reports the period error (tick start minus its deadline) and
overruns of each, and what the sink wrote.

    python benchmarks/telemetry_overhead.py [--seconds 1.5] [--rounds 12] [--live] [--null-sink]

The ratio is the median over the rounds of p99 (on) / p99 (off) within each round, segments in ABBA order:
a burst of load from elsewhere on the machine spoils one round, not the figure. The pooled p99 of each side
is printed too. Last line: ``telemetry_p99_ratio <on/off> x ratio <on/off>`` (target: ratio <= 1.2).
"""

from __future__ import annotations

import argparse
import os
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
from masq_deploy.joints import JointMap  # noqa: E402
from masq_deploy.runtime.clock import MonotonicClock, quiet_gc, set_realtime  # noqa: E402
from masq_deploy.runtime.estimator import StateEstimator  # noqa: E402
from masq_deploy.runtime.loop import ControlLoop  # noqa: E402
from masq_deploy.runtime.onnx_policy import OnnxPolicy  # noqa: E402
from masq_deploy.runtime.operator import OperatorInput  # noqa: E402
from masq_deploy.safety.supervisor import Mode, Supervisor  # noqa: E402
from masq_deploy.telemetry.recording import Recording  # noqa: E402
from masq_deploy.telemetry.rerun_sink import RerunSink  # noqa: E402
from masq_deploy.telemetry.tap import TelemetryTap  # noqa: E402


class _Null:
    def handle(self, snap) -> None:
        pass

    def event(self, ev) -> None:
        pass

    def close(self, summary) -> None:
        pass


class _Realtime(_Null):
    """Moves the telemetry thread to SCHED_FIFO below the control thread, on its first tick."""

    done = False

    def handle(self, snap) -> None:
        if not self.done:
            self.done = True
            set_realtime(priority=20)


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) a process has used so far."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def export_example(out: Path) -> Path:
    from masq_deploy.export.onnx_export import export_policy

    ex = ROOT / "examples" / "masq_example"
    export_policy(ex / "actor.pt", ex / "spec.toml", out)
    return out


def segment(loop: ControlLoop, seconds: float) -> tuple[np.ndarray, int]:
    """Run ``seconds`` on a fresh schedule; returns the period errors (s) and the overrun count."""
    loop.timing = type(loop.timing)(loop.period)
    loop.run(duration_s=seconds)
    n = min(loop.timing.ticks, loop.timing.capacity)
    return np.abs(loop.timing.period_error[:n]).copy(), loop.timing.overruns


def stats(err: np.ndarray) -> dict:
    p50, p99, p999 = np.percentile(err, [50, 99, 99.9]) * 1e6
    return {"p50": p50, "p99": p99, "p999": p999, "max": err.max() * 1e6, "n": len(err)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.5, help="seconds per segment")
    parser.add_argument("--rounds", type=int, default=12, help="on/off segment pairs")
    parser.add_argument("--live", action="store_true", help="also serve the recording over gRPC on 127.0.0.1")
    parser.add_argument("--null-sink", action="store_true", help="a sink that does nothing: the tap's own cost")
    parser.add_argument("--rt-telemetry", action="store_true",
                        help="run the telemetry thread SCHED_FIFO (below the control thread)")
    args = parser.parse_args()
    loopback_dds()
    robot = load_robot_config("go2")
    for w in set_realtime():
        print(f"note: {w}")
    with tempfile.TemporaryDirectory() as tmp:
        policy = OnnxPolicy.load(export_example(Path(tmp) / "example.onnx"))
        run_dir = Path(tmp) / "run"
        run_dir.mkdir()
        total = 2 * args.rounds * args.seconds + 30
        domain = free_domain()
        with FakeRobotProcess(domain, duration=total + 30, extra=["--no-sport-mode"]):
            driver = Go2Driver(robot, interface="lo", domain=domain, release_sport_mode=False)
            with driver:
                driver.activate()
                sink = RerunSink(run_dir, robot, policy.contract, live=f"grpc:{20000 + domain}" if args.live else None)
                sinks = [_Null()] if args.null_sink else [sink]
                if args.rt_telemetry:
                    sinks.insert(0, _Realtime())
                legs = JointMap.build(robot, policy.contract).leg_policy_to_sdk
                tap = TelemetryTap(sinks, leg_policy_to_sdk=legs)
                sup = Supervisor(robot)
                op = OperatorInput()
                op.set_velocity(0.0, 0.0, 0.0)  # in place: walking at 0.4 m/s the example policy fell within a minute
                loop = ControlLoop(driver, robot, sup, StateEstimator(robot), policy=policy, operator=op,
                                   clock=MonotonicClock(), telemetry=tap.offer)
                sup.request("stand")
                loop.run(duration_s=2.5)
                sup.request("policy")
                loop.run(duration_s=1.0)
                quiet_gc()
                on, off, over = [], [], {"on": 0, "off": 0}
                t_on = 0.0
                cpu0 = _cpu_s(sink.writer_pid)
                for r in range(args.rounds):
                    # ABBA order: a slow drift of the machine's load weighs on both sides alike.
                    for name in (("on", "off") if r % 2 == 0 else ("off", "on")):
                        loop.telemetry = tap.offer if name == "on" else None
                        t = time.monotonic()
                        err, n_over = segment(loop, args.seconds)
                        if name == "on":
                            t_on += time.monotonic() - t
                        (on if name == "on" else off).append(err)
                        over[name] += n_over
                writer_cpu = (_cpu_s(sink.writer_pid) - cpu0) / max(t_on, 1e-9)
                mode = sup.mode
                summary = tap.close(loop.timing.summary())
                if args.null_sink:
                    sink.close(summary)
        size = (run_dir / "telemetry.rrd").stat().st_size
        rec = Recording.load(run_dir / "telemetry.rrd")
        force = rec.series("robot/legs/FL/foot_force")
        rows = len(force.t) if force is not None else 0
    if mode is not Mode.POLICY:
        print(f"warning: the robot ended in {mode.value}, not POLICY")
    s_on, s_off = stats(np.concatenate(on)), stats(np.concatenate(off))
    print(f"{'telemetry':10s} {'ticks':>7s} {'p50':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>9s} {'overruns':>9s}")
    for name, s in (("on", s_on), ("off", s_off)):
        print(f"{name:10s} {s['n']:7d} {s['p50']:6.1f}us {s['p99']:6.1f}us {s['p999']:6.1f}us {s['max']:7.0f}us "
              f"{over[name]:9d}")
    per_round = [stats(a)["p99"] / max(stats(b)["p99"], 1e-3) for a, b in zip(on, off, strict=True)]
    print("p99 per round (us), on/off: " + "  ".join(
        f"{stats(a)['p99']:.0f}/{stats(b)['p99']:.0f}" for a, b in zip(on, off, strict=True)))
    tel = summary["telemetry"]
    print(f"sink: {tel['delivered']} ticks delivered, {tel['dropped']} dropped, {tel['sink_errors']} errors; "
          f"FL foot force rows {rows}; file {size / 1e6:.1f} MB, {size / 1e3 / max(t_on, 1e-9):.0f} kB per "
          f"recorded second; writer process {100 * writer_cpu:.1f} % of a core while recording")
    pooled = s_on["p99"] / max(s_off["p99"], 1e-3)
    ratio = float(np.median(per_round))
    print(f"p99 on/off: pooled over all rounds {pooled:.2f}, median of the {len(per_round)} paired rounds {ratio:.2f}")
    print(f"target: ratio <= 1.2: {'met' if ratio <= 1.2 else 'MISSED'}")
    print(f"telemetry_p99_ratio {ratio:.2f} x ratio {ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
