"""``masq-deploy check``: will this policy run on this robot? Contract, joints, rates, observation sources."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

from masq_deploy.cli import argtypes, command
from masq_deploy.errors import ConfigError

#: Where each observation term comes from on the robot: every term must have a deployable source.
SOURCES = {
    "dof_pos": "LowState motor q, minus the contract's default pose",
    "dof_vel": "LowState motor dq",
    "last_action": "the policy's own previous output",
    "last_last_action": "the policy's own output two steps back",
    "director": "the gait clock (contract gait table)",
    "projected_gravity": "the IMU quaternion",
    "base_ang_vel": "the IMU gyroscope",
    "base_lin_vel": "the state estimator (leg odometry + IMU); the robot does not measure it",
    "commands": "the operator (velocity) and the gait table (gait commands)",
    "agent_id": "the contract's agent ids",
}


#: ``--amplitude``: the joint check's bound (masq_deploy.runtime.joint_check.MAX_AMPLITUDE_RAD; a test keeps the two
#: the same), named here so that the help imports nothing of the check.
_amplitude = argtypes.number(above=0.0, at_most=0.25, unit="rad")


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", type=Path, default=None, help="exported policy (.onnx); default: the bundled one")
    p.add_argument("--robot", default="go2", help="robot config name or .toml path")
    p.add_argument(
        "--latency",
        type=argtypes.seconds,
        nargs="?",
        const=10.0,
        default=None,
        metavar="SECONDS",
        help="also measure how late this host wakes a real-time process, on every CPU (default 10 s); "
        "exit 1 when a wake-up is later than the state watchdog",
    )
    p.add_argument("--joints", action="store_true",
                   help="with the robot hung, feet clear of the ground: move each joint a little in turn under low "
                        "gains, and exit 1 naming any command that moves another joint or moves its own the wrong way")
    p.add_argument("--hil", action="store_true",
                   help="with --joints: against the fake robot, started here hung on loopback, on its clock (lockstep)")
    p.add_argument("--iface", default=None,
                   help="with --joints: network interface to the robot (default: the config's; lo with --hil)")
    p.add_argument("--domain", type=argtypes.dds_domain, default=None, help="with --joints: DDS domain id (0 to 232)")
    p.add_argument("--amplitude", type=_amplitude, default=0.15, metavar="RAD",
                   help="with --joints: how far each joint is moved (rad, default 0.15, at most 0.25)")
    p.add_argument("--sim-arg", action="append", default=[], metavar="ARG",
                   help="with --hil: extra argument for 'masq-deploy sim' (repeatable), e.g. "
                        "--sim-arg=--miswire=flip:RR_calf")


@command("check", help="check that a policy fits a robot, and where each observation comes from", add_arguments=_add)
def run(args: argparse.Namespace) -> int:
    """Load both, run the startup checks that need no robot, print the observation's sources."""
    # Imported when the verb runs: `masq-deploy --help` imports every verb's module.
    from masq_deploy.config import load_robot_config
    from masq_deploy.joints import JointMap
    from masq_deploy.runtime.gait import VELOCITY_COMMANDS
    from masq_deploy.runtime.heading import gaits_unknown, observes_yaw_command
    from masq_deploy.runtime.session import load_policy
    from masq_deploy.safety.checks import check_contract

    if (args.hil or args.sim_arg) and not args.joints or args.sim_arg and not args.hil:
        raise ConfigError("--hil goes with --joints, and --sim-arg with --joints --hil")
    robot = load_robot_config(args.robot)
    policy = load_policy(args.policy)
    c = policy.contract
    check_contract(c, robot)
    jm = JointMap.build(robot, c)
    print(f"policy {policy.path} ({c.policy.name}, {c.policy.kind}) fits robot {robot.robot.name}")
    print_departures(robot)
    print(
        f"  rates: policy every {c.policy.ticks_per_step(robot.rates.command_hz)} command ticks "
        f"({1 / c.policy.dt:.0f} Hz of {robot.rates.command_hz} Hz)"
    )
    print(
        "  joints (policy -> motor): "
        + ", ".join(
            f"{n.removesuffix('_joint')}->{int(i)}"
            for n, i in zip(c.policy_joint_names(), jm.policy_to_sdk, strict=True)
        )
    )
    print("  observation sources:")
    for term, sl in zip(c.observation, c.term_slices().values(), strict=True):
        frames = ""
        if term.history > 1:
            fill = "the first frame" if term.history_fill == "first" else "zeros"
            frames = f" ({term.history} policy steps, {term.history_order.replace('_', ' ')}; after a reset {fill})"
        print(f"    [{sl.start:2d}:{sl.stop:2d}] {term.term:18s} {SOURCES[term.term]}{frames}")
    cs = c.commands
    velocity = [(n, u) for n, u in zip(VELOCITY_COMMANDS, ("m/s", "m/s", "rad/s"), strict=True) if n in cs.names]
    if velocity:
        spans = ", ".join(f"{n} {cs.min[cs.names.index(n)]:g}..{cs.max[cs.names.index(n)]:g} {u}" for n, u in velocity)
        print(f"  velocity commands: {spans} (the loop clips to these)")
    h = robot.heading
    if not observes_yaw_command(c):
        print("  heading hold: nothing to act on (the policy observes no yaw-rate command)")
    elif h.hold:
        print(f"  heading hold: on in {', '.join(h.gaits) or 'no gait'}; the yaw-rate command carries up to "
              f"{h.max_correction:g} rad/s toward the reference heading "
              f"(IMU yaw, gain {h.gain:g}, leash {h.leash:g} rad)")
        if warning := gaits_unknown(h, c.gait.table):
            print(f"  warning: {warning}")
    else:
        print("  heading hold: off; the operator's yaw rate goes to the policy unchanged")
    v = robot.velocity
    if v.hold:
        print(f"  velocity hold: on in {', '.join(v.gaits) or 'no gait'} up to {v.max_speed:g} m/s; vx and vy carry "
              f"up to {v.max_correction:g} m/s toward the estimated velocity's shortfall (gain {v.gain:g}/s, lag "
              f"{v.lag_s:g} s, leak {v.leak:g}/s)")
    else:
        print("  velocity hold: off; the operator's vx and vy go to the policy unchanged")
    code = 0 if args.latency is None else _latency(args.latency, robot)
    if args.joints:
        code = max(code, _joints(args, robot))
    return code


def print_departures(robot: object) -> None:
    """Print each value of the robot config that departs from the packaged go2.toml (or that there is none)."""
    from masq_deploy.config import PACKAGED_CONFIG, departures  # as in run(): only when the verb runs

    found = departures(robot)
    if not found:
        print(f"  robot config: the packaged {PACKAGED_CONFIG.name}, unchanged")
        return
    print(f"  robot config departs from the packaged {PACKAGED_CONFIG.name} in {len(found)} value(s):")
    for line in found:
        print(f"    {line}")


def _latency(seconds: float, robot: object) -> int:
    from masq_deploy.drivers.go2 import compiled  # as in run(): only when the verb runs
    from masq_deploy.runtime import latency
    from masq_deploy.runtime.clock import wake_latency
    from masq_deploy.runtime.estimator import describe_update
    from masq_deploy.safety.limits import describe_limits

    period = 1.0 / robot.rates.command_hz
    print(f"host wake-up latency: a SCHED_FIFO process per CPU sleeping 1 ms, {seconds:g} s")
    # Under the idle-state hold that run's real-time block takes, so the figures are the ones a run would see.
    with wake_latency() as refused:
        print("  CPU idle states: " + ("not held, as a run without root would have them" if refused
                                       else "held out (polling), as run holds them"))
        results = latency.measure(seconds)
    print(f"  Go2 wire codec: {compiled.describe()}")
    print(f"  estimator update: {describe_update()}")
    print(f"  supervisor limits: {describe_limits()}")
    print("  cpu  samples   p50 us   p99 us  p99.9 us    max ms  >1ms  >5ms >20ms  steal ms  worst (s, ms)")
    for r in results:
        steal = "-" if r.steal_ms is None else f"{r.steal_ms:.0f}"
        worst = ", ".join(f"{t:.1f}:{ms:.1f}" for t, ms in r.worst[:3])
        rt = "" if r.realtime else "  (no SCHED_FIFO: ordinary scheduling)"
        print(
            f"  {r.cpu:3d} {r.samples:8d} {r.p50_us:8.0f} {r.p99_us:8.0f} {r.p999_us:9.0f} {r.max_us / 1e3:9.2f} "
            f"{r.over['1']:5d} {r.over['5']:5d} {r.over['20']:5d} {steal:>9s}  {worst}{rt}"
        )
    ok, why = latency.verdict(results, period_s=period, state_timeout_s=robot.safety.state_timeout_s)
    print(("ok: " if ok else "FAIL: ") + why)
    return 0 if ok else 1


def _joints(args: argparse.Namespace, robot: object) -> int:
    """``--joints``: the joint check on the robot, or (``--hil``) on a fake robot started here, hung, in lockstep."""
    from masq_deploy.runtime.clock import realtime  # as in run(): only when the verb runs
    from masq_deploy.runtime.console import use_console
    from masq_deploy.runtime.joint_check import JointCheck, table
    from masq_deploy.runtime.logqueue import nonblocking_logging

    print(f"joint check: each joint moved {args.amplitude:g} rad in turn; the robot must hang with its feet clear "
          "of the ground (Ctrl-C damps)", flush=True)
    sim = claim = None
    if args.hil:
        from masq_deploy.drivers.mujoco_sim.process import SimProcess, claim_domain
        from masq_deploy.drivers.mujoco_sim.simtime import sim_time_driver

        domain, claim = (args.domain, None) if args.domain is not None else claim_domain()
        iface = args.iface or "lo"
        # Hung for as long as any check lasts; the fake robot gets no Ctrl-C of its own: this process stops it.
        sim = SimProcess(domain, robot=args.robot, interface=iface, args=["--clock=sim", "--harness=3600",
                                                                          *args.sim_arg],
                         parent_pid=os.getpid(), own_session=True)
        driver, clock = sim_time_driver(robot, interface=iface, domain=domain)
    else:
        from masq_deploy.drivers.go2.go2 import Go2Driver  # cyclonedds
        from masq_deploy.runtime.clock import MonotonicClock

        driver, clock = Go2Driver(robot, interface=args.iface, domain=args.domain), MonotonicClock()
    use_console()
    try:
        with contextlib.ExitStack() as rt:
            if sim is not None:
                print(sim.start().ready_line, flush=True)
            # Each joint's name goes to the console as it moves, through the log's queues: never from the loop itself.
            rt.enter_context(nonblocking_logging())
            if sim is None:
                # Before the driver opens DDS, as a run does: CycloneDDS's threads inherit the priority.
                for w in rt.enter_context(realtime()):
                    print(f"warning: {w}", flush=True)
            result = JointCheck(driver, robot, clock=clock, amplitude=args.amplitude).run()
    finally:
        if sim is not None:
            sim.stop()
            if sim.failed and sim.stderr.strip():
                print(f"fake robot: {sim.stderr.strip().splitlines()[-1]}", file=sys.stderr)
        if claim is not None:
            claim.close()
    for line in table(result.findings, robot.robot.joint_names):
        print(line)
    if any(result.clamps.values()):
        print("  ticks whose target a limit clamped: " + ", ".join(f"{k} {v}" for k, v in result.clamps.items() if v))
    print(("ok: " if result.ok else "FAIL: ") + result.line, flush=True)
    return result.exit_code
