"""The control tick's compute cost, section by section, against the fake robot over DDS.

Runs the real run path (``run_session``: driver, estimator, policy, supervisor, health monitors, the telemetry tap
with its rerun recording, the autopilot) against ``masq-deploy sim`` in its own process on loopback, in lockstep on
the fake robot's simulated clock, walking a trot at 0.5 m/s. Each section's cost is measured on the wall clock by the
loop itself (``LoopTiming``). The figures are over the ticks spent walking (POLICY); every tick of the run is in the
"all ticks" row.

In the same run, the baseline does the same work with the driver's I/O in the robot vendor's own Python style
(generic cyclonedds serialization, per-field Python: ``vendor_style.py``) against a fresh fake robot.

    python benchmarks/tick_cost.py [--seconds 10] [--repeats 1] [--idle-states] [--out docs/results/tick_cost.md]

As ``run`` does on the robot, the benchmark holds the CPUs out of their idle states for its runs
(:func:`~masq_deploy.runtime.clock.wake_latency`, where permitted); ``--idle-states`` leaves them alone.

The budget: p50 <= 150 us and p99 <= 400 us for the whole tick on this machine. The last line printed is the
headline: ``tick_p50_us <ours> us ratio <baseline p50 / ours>`` (``--headline p99``: the same for p99;
``--headline policy-p99``: the p99 of the ticks that carry policy work).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

from results import provenance, publish  # noqa: E402
from vendor_style import vendor_style_sim_driver  # noqa: E402

from masq_deploy.config import load_robot_config  # noqa: E402
from masq_deploy.drivers.go2 import compiled  # noqa: E402
from masq_deploy.drivers.go2.codec import FrameFilter, LowStateBuffer  # noqa: E402
from masq_deploy.drivers.mujoco_sim.process import SimProcess, claim_domain  # noqa: E402
from masq_deploy.drivers.mujoco_sim.simtime import sim_time_driver  # noqa: E402
from masq_deploy.runtime.clock import wake_latency  # noqa: E402
from masq_deploy.runtime.estimator import describe_update  # noqa: E402
from masq_deploy.runtime.preflight import RunOptions  # noqa: E402
from masq_deploy.runtime.session import run_session  # noqa: E402
from masq_deploy.runtime.timing import SECTIONS  # noqa: E402
from masq_deploy.safety.limits import describe_limits  # noqa: E402
from masq_deploy.safety.supervisor import Mode  # noqa: E402
from masq_deploy.telemetry.rerun_sink import rerun_sink_factory  # noqa: E402

BUDGET_P50_US = 150.0
BUDGET_P99_US = 400.0
VARIANTS = {"masq-deploy": sim_time_driver, "vendor-style": vendor_style_sim_driver}


def _stats(us: np.ndarray) -> tuple[float, float]:
    if us.size == 0:
        return float("nan"), float("nan")
    p50, p99 = np.percentile(us, [50, 99])
    return float(p50), float(p99)


def _pin(cpus: set[int] | None) -> None:
    """Run the calling thread on ``cpus`` (threads and processes it starts from here inherit it); None: leave it."""
    if cpus is not None:
        os.sched_setaffinity(0, cpus)


def measure(variant: str, seconds: float, work: Path, *, pin: bool) -> dict:
    """One run of ``variant`` against a fresh fake robot: per-section samples (us) over the walking ticks and all.

    With ``pin``, the control thread runs alone on CPU 0 and everything else (the fake robot, CycloneDDS's threads,
    the telemetry thread and its writer) on the other CPUs, as ``run --cpu 0`` on an isolated core would have it.
    """
    robot = load_robot_config("go2")
    everyone = os.sched_getaffinity(0)
    _pin(everyone - {0} if pin else None)
    domain, claim = claim_domain()
    sim = SimProcess(domain, interface="lo", args=["--clock=sim"], duration=seconds + 60.0)
    walking = np.zeros(1 << 17, dtype=bool)
    # The ticks that carry policy work: inline, the step itself; with the policy thread, the hand-over of the
    # observation and the tick its actions are taken and decoded on.
    policy_work = np.zeros(1 << 17, dtype=bool)
    held = []
    was_pending = [False]

    def note(loop) -> None:
        if not held:
            held.append(loop)
            _pin({0} if pin else None)
        k = loop.tick_count
        walking[k] = loop.sup.mode is Mode.POLICY
        pending = bool(getattr(loop, "worker", None) is not None and loop.worker.pending)
        policy_work[k] = loop.stepped or (pending and not was_pending[0])
        was_pending[0] = pending

    try:
        sim.start()
        driver, clock = VARIANTS[variant](robot, interface="lo", domain=domain)
        opts = RunOptions(auto=True, command=(0.5, 0.0, 0.0), duration=seconds, run_root=work / variant,
                          realtime=False, keyboard=False, clock="sim", interface="lo", domain=domain)
        result = run_session(opts, driver=driver, clock=clock, sinks=[rerun_sink_factory(record=True)],
                             install_signals=False, on_tick=note)
    finally:
        _pin(everyone if pin else None)
        sim.stop()
        claim.close()
    if result.exit_code != 0:
        raise SystemExit(f"{variant}: the run ended {result.reason}")
    # The loop's own per-tick samples (the run directory keeps only their percentiles).
    timing = held[0].timing
    n = min(timing.ticks, timing.capacity)
    mask = walking[:n]
    out = {"ticks": n, "walking_ticks": int(mask.sum()), "policy_run": result.timing.get("policy", {})}
    for name in (*SECTIONS, "compute"):
        arr = (timing.compute if name == "compute" else timing.sections[name])[:n] * 1e6
        out[name] = arr[mask]
        out[f"{name}_all"] = arr
    out["compute_policy_work"] = out["compute_all"][mask & policy_work[:n]]
    out["compute_other"] = out["compute_all"][mask & ~policy_work[:n]]
    return out


def host_cold_factor(pin: bool, n: int = 1000) -> tuple[float, float]:
    """The driver's check of one LowState frame (length, header, CRC), timed back to back and 2 ms apart (us, p50).

    A tick runs once per 2 ms, and a virtual machine's CPU caches and predictors do not keep its code warm in between:
    this says how much slower the same code runs here when it runs at the loop's rate.
    """
    src = LowStateBuffer()
    src.quaternion[:] = (1.0, 0.0, 0.0, 0.0)
    frame = bytes(src.encode())
    frames = FrameFilter(LowStateBuffer, Counter(), ("received", "bad_frame", "bad_crc", "valid"))
    everyone = os.sched_getaffinity(0)
    _pin({0} if pin else None)
    out = {}
    try:
        for pause in (0.0, 0.002):
            samples = np.empty(n)
            for i in range(n):
                if pause:
                    time.sleep(pause)
                t0 = time.perf_counter()
                frames.feed([frame])
                samples[i] = time.perf_counter() - t0
            out[pause] = float(np.median(samples) * 1e6)
    finally:
        _pin(everyone if pin else None)
    return out[0.0], out[0.002]


def table(runs: dict[str, list[dict]]) -> list[str]:
    """Markdown rows: each section's p50 and p99 for each variant, and the baseline's p50 over ours."""
    names = list(runs)
    head = "| section | " + " | ".join(f"{v} p50 | {v} p99" for v in names) + " | p50 ratio |"
    rows = [head, "|" + "---|" * (2 + 2 * len(names))]
    for name in (*SECTIONS, "compute", "compute_policy_work", "compute_other", "compute_all"):
        cells, p50s = [], []
        for v in names:
            p50, p99 = _stats(np.concatenate([r[name] for r in runs[v]]))
            cells.append(f"{p50:.1f} | {p99:.1f}")
            p50s.append(p50)
        label = {"compute": "**whole tick (walking)**", "compute_all": "whole tick (all ticks)",
                 "compute_policy_work": "whole tick (walking, ticks with policy work)",
                 "compute_other": "whole tick (walking, the other ticks)"}.get(name, name)
        ratio = p50s[-1] / p50s[0] if p50s[0] > 0 else float("nan")
        rows.append(f"| {label} | " + " | ".join(cells) + f" | {ratio:.2f} |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="walking time per run (s)")
    parser.add_argument("--repeats", type=int, default=1, help="runs of each variant, alternating")
    parser.add_argument("--out", type=Path, help="write the results file here (default: print it)")
    parser.add_argument("--no-pin", action="store_true",
                        help="leave every thread on every CPU (default: the control thread alone on CPU 0)")
    parser.add_argument("--idle-states", action="store_true",
                        help="let idle CPUs halt (default: hold them out of idle states, as run does on the robot)")
    parser.add_argument("--headline", choices=("p50", "p99", "policy-p99"), default="p50",
                        help="what the last line gives (for ab_commits.py): the whole tick's p50 or p99, or the p99 "
                        "of the ticks with policy work")
    args = parser.parse_args()
    if args.seconds <= 0 or args.repeats < 1:
        parser.error("--seconds must be > 0 and --repeats >= 1")

    with contextlib.nullcontext([]) if args.idle_states else wake_latency() as refused:
        runs, hot, cold = _measure_all(args)
    idle = ("Idle CPUs were left to halt (`--idle-states`). " if args.idle_states else
            "Idle CPUs were not held out of their idle states (no write access to the PM QoS device). " if refused else
            "Idle CPUs were held out of their idle states (polling), as `run` does on the robot. ")
    report(args, runs, hot, cold, idle)


def _measure_all(args: argparse.Namespace) -> tuple[dict[str, list[dict]], float, float]:
    """Every run of both variants, alternating, then the host's cold factor."""
    with tempfile.TemporaryDirectory(prefix="masq-tick-cost-") as tmp:
        work = Path(tmp)
        for xdg in ("XDG_CACHE_HOME", "XDG_DATA_HOME", "XDG_CONFIG_HOME", "XDG_STATE_HOME"):
            os.environ[xdg] = str(work / xdg.lower())
        os.environ["MASQ_DEPLOY_NO_OVERRIDES"] = "1"
        runs: dict[str, list[dict]] = {v: [] for v in VARIANTS}
        for _ in range(args.repeats):
            for variant in VARIANTS:
                runs[variant].append(measure(variant, args.seconds, work, pin=not args.no_pin))
                r = runs[variant][-1]
                p50, p99 = _stats(r["compute"])
                print(f"{variant}: {r['walking_ticks']} walking ticks, whole tick p50 {p50:.1f} us p99 {p99:.1f} us",
                      flush=True)

    hot, cold = host_cold_factor(pin=not args.no_pin)
    return runs, hot, cold


def report(args: argparse.Namespace, runs: dict[str, list[dict]], hot: float, cold: float, idle: str) -> None:
    """Print (or write) the results file and the headline line."""
    ours = np.concatenate([r["compute"] for r in runs["masq-deploy"]])
    base = np.concatenate([r["compute"] for r in runs["vendor-style"]])
    (p50, p99), (b50, b99) = _stats(ours), _stats(base)
    met = p50 <= BUDGET_P50_US and p99 <= BUDGET_P99_US
    po = [r["policy_run"] for r in runs["masq-deploy"]]
    if all(p.get("thread") for p in po):
        # Off the control thread, but the figure a slower computer must fit in a tick: a step on its own thread.
        step = "; ".join("p50 {p50:.0f}, p99 {p99:.0f}, max {max:.0f}".format(**p["thread_step_us"]) for p in po)
        thread_line = ("The policy ran on its own thread (the run path's default): the control thread's policy "
                       "section is the observation handed over on a policy tick and the actions decoded on the tick "
                       f"after. A step on that thread took {step} us (per run); on the wall clock one longer than a "
                       "tick (2000 us) would be late, and lockstep waits for it outside the measured tick.")
    else:
        thread_line = "The policy ran inline, on the control thread."
    cmd = "python benchmarks/tick_cost.py" + (f" --seconds {args.seconds:g}" if args.seconds != 10 else "") + (
        f" --repeats {args.repeats}" if args.repeats != 1 else "") + (" --no-pin" if args.no_pin else "") + (
        " --idle-states" if args.idle_states else "")
    lines = [
        "# Control tick cost",
        "",
        provenance(cmd),
        "",
        f"The real run path against the fake robot over DDS on loopback, in lockstep, trotting at 0.5 m/s for "
        f"{args.seconds:g} s per run, {args.repeats} run(s) per variant. Microseconds of wall time per 2 ms tick, "
        "over the walking ticks. " + ("The control thread runs alone on CPU 0, everything else on the other CPUs. "
                                      if not args.no_pin else "Every thread may run on every CPU. ")
        + idle + f"The Go2 wire codec: {compiled.describe()}. In both variants the estimator update: "
        f"{describe_update()}; the supervisor's limits: {describe_limits()}. The baseline is the same loop with the "
        "driver's I/O in the robot vendor's Python style (generic cyclonedds serialization, per-field Python): "
        "`benchmarks/vendor_style.py`.",
        "",
        *table(runs),
        "",
        thread_line,
        "",
        f"Budget: whole tick p50 <= {BUDGET_P50_US:g} us and p99 <= {BUDGET_P99_US:g} us: "
        + ("met" if met else "NOT met") + f" (p50 {p50:.1f} us, p99 {p99:.1f} us).",
        "",
        f"This host at the loop's rate: the driver's check of one LowState frame (length, header, CRC) costs "
        f"{hot:.1f} us back to back and {cold:.1f} us when 2 ms apart ({cold / hot:.1f} x), the same code on the "
        "same CPU.",
        "",
    ]
    publish("\n".join(lines), args.out)
    if args.headline == "policy-p99":
        _, w99 = _stats(np.concatenate([r["compute_policy_work"] for r in runs["masq-deploy"]]))
        _, v99 = _stats(np.concatenate([r["compute_policy_work"] for r in runs["vendor-style"]]))
        print(f"policy_tick_p99_us {w99:.1f} us ratio {v99 / w99:.2f}")
    elif args.headline == "p99":
        print(f"tick_p99_us {p99:.1f} us ratio {b99 / p99:.2f}")
    else:
        print(f"tick_p50_us {p50:.1f} us ratio {b50 / p50:.2f}")


if __name__ == "__main__":
    main()
