"""``masq-deploy run`` (the robot) and ``masq-deploy dry-run`` (the same path against the fake robot)."""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from masq_deploy.cli import argtypes, command
from masq_deploy.cli.remote_cmd import add_robot_link_arguments, robot_link_from_args
from masq_deploy.config import load_robot_config
from masq_deploy.errors import ConfigError, MasqDeployError
from masq_deploy.runtime.clock import CLOCKS
from masq_deploy.runtime.console import DETAIL_KINDS, end_status, use_console
from masq_deploy.runtime.timing import LoopTiming
from masq_deploy.telemetry.rerun_sink import GroundTruth, rerun_sink_factory


def _velocity(text: str) -> tuple[float, float, float]:
    try:
        vx, vy, wz = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected VX,VY,WZ (m/s, m/s, rad/s), got {text!r}") from None
    if not all(math.isfinite(v) for v in (vx, vy, wz)):
        raise argparse.ArgumentTypeError(f"expected three finite numbers VX,VY,WZ, got {text!r}")
    return vx, vy, wz


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default="go2", help="robot config name or .toml path")
    p.add_argument("--policy", type=Path, default=None, help="exported policy (.onnx); default: the bundled one")
    p.add_argument("--domain", type=argtypes.dds_domain, default=None, help="DDS domain id (0 to 232)")
    p.add_argument("--auto", action="store_true", help="stand up and enter POLICY without operator input")
    p.add_argument("--gait", default=None, help="gait to walk with: trot, pace, bound, pronk (the policy's table)")
    p.add_argument(
        "--command",
        type=_velocity,
        default=(0.0, 0.0, 0.0),
        metavar="VX,VY,WZ",
        help="constant velocity command (m/s, m/s, rad/s)",
    )
    p.add_argument(
        "--duration",
        type=argtypes.seconds,
        default=None,
        help="run this long (s, > 0), then stop walking for 1 s, SIT and exit 0",
    )
    p.add_argument(
        "--no-heading-hold",
        dest="heading_hold",
        action="store_const",
        const=False,
        default=None,
        help="pass the yaw-rate command to the policy unchanged (default: the config's [heading] hold)",
    )
    p.add_argument(
        "--velocity-hold",
        type=argtypes.switch,
        default=None,
        metavar="on|off",
        help="the velocity hold on or off (default: the config's [velocity] hold)",
    )
    p.add_argument(
        "--commands",
        type=Path,
        default=None,
        dest="profile",
        metavar="PROFILE",
        help="a TOML file of timed command and gait segments",
    )
    p.add_argument("--runs", type=Path, default=Path("runs"), help="where run directories go (default runs/)")
    p.add_argument("--no-rt", action="store_true", help="do not ask for real-time priority")
    p.add_argument("--cpu", type=argtypes.cpu, default=None, help="pin the control thread to this CPU")
    p.add_argument(
        "--policy-inline",
        action="store_true",
        help="step the policy on the control thread, its actions out the same tick (default: on a thread of its "
        "own, one tick later, so the control tick does not carry the network)",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="print every logged event (run.log has them all)")
    p.add_argument(
        "--view",
        nargs="?",
        const="grpc",
        default=None,
        metavar="LIVE",
        help="serve live telemetry on 127.0.0.1: grpc[:PORT] (the default), web[:PORT] or spawn",
    )
    p.add_argument("--no-record", action="store_true", help="do not record telemetry.rrd in the run directory")
    p.add_argument(
        "--shadow",
        action="store_true",
        help="run everything on live LowState but never send a LowCmd nor release sport mode: compare what the "
        "policy would command with what the robot does under its own controller (report: targets against joints, "
        "estimate against the robot's rt/sportmodestate, contacts against the gait)",
    )
    for key, unit in (("kp", "N m/rad"), ("kd", "N m s/rad")):
        p.add_argument(
            f"--{key}",
            type=functools.partial(_gain, key),
            default=None,
            metavar="V|HIP,THIGH,CALF|xS",
            help=f"motor {key} ({unit}) over the policy's: one value, three (hip,thigh,calf), or a scale of the "
            "policy's own (x0.8); held to the robot config's bounds and kept in the run directory",
        )
    add_robot_link_arguments(p)


def _sweep_point(text: str) -> Any:
    from masq_deploy.cli.gain_sweep import parse_point

    return parse_point(text)


def _gain(key: str, text: str) -> Any:
    from masq_deploy.runtime.gains import GainSetting

    try:
        return GainSetting.parse(key, text)
    except MasqDeployError as exc:
        raise argparse.ArgumentTypeError(str(exc).split(": ", 1)[-1]) from None


def _add_run(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--iface", default=None, help="network interface to the robot (default: the config's)")
    p.add_argument(
        "--wait-remote",
        action="store_true",
        help="before taking the motors, wait for the robot and then for L2+start pressed and let go on its wireless "
        "remote, sending nothing and leaving sport mode alone until then (how the 'service' unit starts at boot)",
    )


def _add_dry(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--iface", default="lo", help="interface for the fake robot link (default lo)")
    p.add_argument(
        "--clock",
        choices=CLOCKS,
        default="sim",
        help="sim (default): the fake robot owns the clock and the loop runs on it, in lockstep over the same DDS "
        "link, so no host stall reads as a robot fault; wall: both sides in real time, as on the robot (with "
        "'check --latency', whether this host can run it)",
    )
    p.add_argument(
        "--sim-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="extra argument for 'masq-deploy sim' (repeatable), e.g. --sim-arg=--fault=3:push:0,60,0:0.2",
    )
    p.add_argument(
        "--gain-sweep",
        type=_sweep_point,
        action="append",
        default=[],
        metavar="KP/KD",
        help="run once per setting (repeatable; --kp/--kd syntax, either side may be empty: x0.8/, 25/0.6) against "
        "the same fake robot, then compare tracking and shaking in a table kept beside the run directories",
    )
    p.add_argument(
        "--dynamics",
        default=None,
        metavar="NAME|FILE",
        help="run the fake robot as another robot: a named one (nominal, or a held-out robot of 'evaluate "
        "--gauntlet') or one a gauntlet drew (DIR/draws/<robot>.json); the run directory keeps it as dynamics.json",
    )


def _options(args: argparse.Namespace, *, interface: str | None, domain: int | None, clock: str = "wall") -> Any:
    """The run's options from the flags (and the log level from -v)."""
    from masq_deploy.runtime.session import RunOptions  # the run's modules load only when a run starts

    use_console(verbose=args.verbose)
    return RunOptions(
        robot=args.robot,
        policy=args.policy,
        interface=interface,
        domain=domain,
        auto=args.auto,
        gait=args.gait,
        command=args.command,
        duration=args.duration,
        profile=args.profile,
        run_root=args.runs,
        realtime=not args.no_rt,
        cpu=args.cpu,
        heading_hold=args.heading_hold,
        velocity_hold=args.velocity_hold,
        clock=clock,
        shadow=args.shadow,
        kp=args.kp,
        kd=args.kd,
        policy_thread=not args.policy_inline,
    )


def _session(args: argparse.Namespace, opts: Any, checked: Any, *, truth: bool = False,
             on_tick: Callable[[Any], None] | None = None) -> Any:
    """Run the session on inputs :func:`~masq_deploy.runtime.session.preflight` checked, and print how it ended.

    ``on_tick`` is called after every loop tick, after the zenoh link's own."""
    from masq_deploy.runtime.session import run_session  # the run's modules load only when a run starts

    domain, interface = opts.domain, opts.interface
    on_sim_time = {}
    link_clock = time.monotonic
    if opts.clock == "sim":
        from masq_deploy.drivers.mujoco_sim.simtime import sim_time_driver  # cyclonedds and mujoco

        # Built here rather than in the session, so the zenoh link times its operators on the same clock.
        driver, clock = sim_time_driver(checked.robot, interface=interface, domain=domain)
        on_sim_time, link_clock = {"driver": driver, "clock": clock}, clock.now
    link = robot_link_from_args(args, clock=link_clock)
    remote = {} if link is None else {"operator": link.operator, "sinks": [link.sink], "on_tick": link.on_tick}
    if on_tick is not None:
        remote["on_tick"] = _both(remote["on_tick"], on_tick) if "on_tick" in remote else on_tick
    with link if link is not None else contextlib.nullcontext():
        sinks = remote.pop("sinks", [])
        if args.view is not None or not args.no_record:
            dds = checked.robot.dds
            gt = GroundTruth(dds.domain if domain is None else domain, interface or dds.interface,
                             same_clock=bool(on_sim_time)) if truth else None
            sinks.insert(0, rerun_sink_factory(live=args.view, record=not args.no_record, ground_truth=gt))
        result = run_session(opts, sinks=sinks, checked=checked, **remote, **on_sim_time)
    end_status()
    print(f"run directory: {result.run_dir}")
    print("timing summary:")
    print(LoopTiming.format_dict(result.timing))
    print(f"events: {_event_counts(result.counts)}")
    print(f"ended: {result.reason} (mode {result.final_mode})")
    if link is not None:
        print(f"zenoh link: {link.stats()}")
    return result


def _event_counts(counts: dict[str, int]) -> str:
    """The supervisor's event counts, news first, then the detail that events.jsonl and run.log hold line by line."""
    news = [f"{k} {v}" for k, v in sorted(counts.items()) if k not in DETAIL_KINDS]
    detail = [f"{k} {v}" for k, v in sorted(counts.items()) if k in DETAIL_KINDS]
    text = ", ".join(news) or "none"
    if detail:
        text += f"; limits and overruns (each in events.jsonl): {', '.join(detail)}"
    return text


def _both(first: Callable[[Any], None], second: Callable[[Any], None]) -> Callable[[Any], None]:
    def call(loop: Any) -> None:
        first(loop)
        second(loop)

    return call


@command("run", help="run a policy on the robot over DDS", add_arguments=_add_run)
def run(args: argparse.Namespace) -> int:
    """The robot."""
    from masq_deploy.runtime.session import preflight  # the run's modules load only when a run starts

    opts = _options(args, interface=args.iface, domain=args.domain)
    # A bad config, policy or profile ends here, before the robot link or the zenoh link opens.
    checked = preflight(opts)
    if args.wait_remote:
        from masq_deploy.runtime.remote_gate import wait_on_robot  # cyclonedds

        wait_on_robot(checked.robot, interface=opts.interface, domain=opts.domain)
    # A shadow run records the robot's own rt/sportmodestate beside the estimate, as a dry run records the truth.
    return _session(args, opts, checked, truth=args.shadow).exit_code


def _asked_command_log(sim_args: list[str]) -> Path | None:
    """The ``--command-log`` file given to the fake robot among ``--sim-arg`` values, if one is."""
    for i, arg in enumerate(sim_args):
        if arg.startswith("--command-log="):
            return Path(arg.partition("=")[2])
        if arg == "--command-log" and i + 1 < len(sim_args):
            return Path(sim_args[i + 1])
    return None


@command(
    "dry-run", help="the run path against the fake robot, started here over DDS on loopback", add_arguments=_add_dry
)
def dry_run(args: argparse.Namespace) -> int:
    """Start ``masq-deploy sim`` as a separate process, run against it, and stop it on every exit path."""
    # The fake robot's modules (mujoco) and the run's load only when a dry run starts.
    from masq_deploy.drivers.mujoco_sim.command_latency import SentCommands
    from masq_deploy.drivers.mujoco_sim.process import SimProcess, claim_domain
    from masq_deploy.runtime.session import preflight

    if args.gain_sweep:
        from masq_deploy.cli.gain_sweep import check_sweep

        check_sweep(args)
    if args.shadow and args.clock == "sim":
        raise ConfigError("--shadow: needs --clock wall: on simulated time the fake robot steps only when a LowCmd "
                          "answers it, and a shadow run sends none")
    domain, claim = (args.domain, None) if args.domain is not None else claim_domain()
    opts = _options(args, interface=args.iface, domain=domain, clock=args.clock)
    # A bad config, policy or profile ends here, before the fake robot starts.
    checked = preflight(opts)
    # The fake robot logs the commands that reached its motors, and the loop what it sent: the command latency.
    dynamics = None
    if args.dynamics is not None:
        from masq_deploy.evaluation.gauntlet import resolve_dynamics

        dynamics = resolve_dynamics(args.dynamics)
    logs = tempfile.TemporaryDirectory(prefix="masq-dry-run-")
    # A log asked for with --sim-arg is the one read, and it stays; else one in a directory that goes at the end.
    command_log = _asked_command_log(args.sim_arg)
    sim_args = [f"--clock={args.clock}", *args.sim_arg]
    if command_log is None:
        command_log = Path(logs.name) / "commands.npz"
        sim_args.append(f"--command-log={command_log}")
    if dynamics is not None:
        (Path(logs.name) / "dynamics.json").write_text(json.dumps(dynamics.to_dict(), indent=2) + "\n")
        sim_args.append(f"--dynamics={Path(logs.name) / 'dynamics.json'}")
    sent = SentCommands()
    # The fake robot gets no Ctrl-C of its own (its own session): this process stops it.
    sim = SimProcess(
        domain,
        robot=args.robot,
        interface=args.iface,
        args=sim_args,
        parent_pid=os.getpid(),
        own_session=True,
    )
    result = None
    try:
        print(sim.start().ready_line, flush=True)
        # A shadow run sends nothing: no command latency to measure.
        on_tick = None if args.shadow else sent.on_tick
        if args.gain_sweep:
            result = _sweep(args, opts, on_tick)
        else:
            result = _session(args, opts, checked, truth=True, on_tick=on_tick)
        return result.exit_code
    finally:
        sim.stop()
        if sim.summary_line:
            print(sim.summary_line)
        if result is not None and sim.summary is not None:
            # Beside the run's own summary: what the fake robot counted, as a record a script can read.
            sim.summary.write(result.run_dir / "sim_summary.json")
        if result is not None and dynamics is not None:
            # The robot it ran as, so the run can be repeated exactly: `dry-run --dynamics RUN_DIR/dynamics.json`.
            shutil.copyfile(Path(logs.name) / "dynamics.json", result.run_dir / "dynamics.json")
        try:
            latency = None if args.shadow else sent.latency(command_log, 1.0 / checked.robot.rates.command_hz)
        except MasqDeployError as exc:
            latency = None
            print(f"command latency: {exc}", file=sys.stderr)
        if latency is not None:
            lockstep = "1 in lockstep with the policy thread, 0 inline"
            print(f"command latency (LowState tick to motors, in ticks; {lockstep}): {latency.summary()}")
        logs.cleanup()
        if claim is not None:
            claim.close()
        if sim.failed and sim.stderr.strip():
            print(f"fake robot: {sim.stderr.strip().splitlines()[-1]}", file=sys.stderr)
        if result is not None and args.clock == "wall":
            _explain(args, result, sim.summary)


def _sweep(args: argparse.Namespace, opts: Any, on_tick: Callable[[Any], None]) -> Any:
    """Each ``--gain-sweep`` setting as a run of its own against the fake robot already running, then the table;
    the result of the worst run (the first that did not exit 0, else the last)."""
    import dataclasses

    from masq_deploy.cli.gain_sweep import sweep_table
    from masq_deploy.runtime.session import preflight

    results = []
    for k, point in enumerate(args.gain_sweep, start=1):
        print(f"gain sweep {k}/{len(args.gain_sweep)}: {point.text}", flush=True)
        swept = dataclasses.replace(opts, kp=point.kp, kd=point.kd)
        results.append(_session(args, swept, preflight(swept), truth=True, on_tick=on_tick))
    table = sweep_table(args.gain_sweep, [r.run_dir for r in results], [r.reason for r in results])
    out = args.runs / f"gain-sweep-{results[0].run_dir.name}.md"
    out.write_text(f"# Gain sweep\n\n{table}")
    print(f"gain sweep:\n{table}kept in {out}")
    return next((r for r in results if r.exit_code != 0), results[-1])


def _explain(args: argparse.Namespace, result: Any, summary: dict) -> None:
    """Say so when the host, holding up the fake robot or this loop, caused a state-watchdog trip (real time only:
    on the simulated clock a stall of either side stops time for both)."""
    from masq_deploy.drivers.mujoco_sim.sim_summary import host_stall_behind  # mujoco

    limit = load_robot_config(args.robot).safety.state_timeout_s
    found = host_stall_behind(result.fault, summary, limit)
    if found is None:
        return
    who, ms = found
    print(
        f"note: {who} itself was held up {ms:.1f} ms when the watchdog tripped: this host did not run it on time "
        "(a busy or virtual machine). `masq-deploy check --latency` measures the host",
        file=sys.stderr,
    )
