"""One deployment run, start to finish: the path ``masq-deploy run`` and ``masq-deploy dry-run`` share.

Order: load and check the policy and config -> open the run directory -> configure the driver (first
valid LowState) -> startup checks -> activate (no other commander, sport mode released) -> control loop
(stand, policy, sit) -> deactivate (damping) -> timing summary and run files. Every exit path ends with
the driver's damping command.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import signal
import threading
from pathlib import Path
from typing import Any

from masq_deploy.config import PACKAGED_CONFIG, RobotConfig, departures, load_robot_config
from masq_deploy.drivers.base import Driver
from masq_deploy.errors import PolicyLoadError, SafetyError
from masq_deploy.runtime.autopilot import AutoPilot, load_profile
from masq_deploy.runtime.clock import Clock, quiet_gc, realtime
from masq_deploy.runtime.logqueue import nonblocking_logging
from masq_deploy.runtime.loop import ControlLoop
from masq_deploy.runtime.operator import OperatorInput
from masq_deploy.runtime.rundir import RunDir
from masq_deploy.safety import checks
from masq_deploy.safety.supervisor import Mode, Supervisor

log = logging.getLogger(__name__)

#: The policy ``dry-run`` and ``run`` use without --policy.
DEFAULT_POLICY = Path(__file__).resolve().parent.parent / "assets" / "policies" / "default.onnx"


#: Signals that stop a run the way Ctrl-C does (sit, then exit; the second one damps). SIGHUP is an ssh session
#: that dropped or a terminal that closed; SIGQUIT is Ctrl-\. Left to their defaults, each kills the process
#: with the motors holding the last stiff command.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)


class _Cleanup:
    """Runs cleanup steps so that none can skip the next: each failure is logged with the step's name."""

    def __init__(self) -> None:
        self.failed: list[str] = []

    def step(self, what: str, fn: Any, *args: Any) -> None:
        self.value(what, fn, None, *args)

    def value(self, what: str, fn: Any, default: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except Exception as exc:  # noqa: BLE001 - every step must run; the failure is reported, not lost
            self.failed.append(what)
            log.error("cleanup: could not %s: %s: %s", what, type(exc).__name__, exc)
            return default


@dataclasses.dataclass(kw_only=True)
class RunOptions:
    """What a run was asked to do (the CLI's flags)."""

    robot: str = "go2"
    policy: Path | None = None
    interface: str | None = None
    domain: int | None = None
    auto: bool = False
    gait: str | None = None
    command: tuple[float, float, float] = (0.0, 0.0, 0.0)
    duration: float | None = None
    profile: Path | None = None
    run_root: Path = Path("runs")
    realtime: bool = True
    cpu: int | None = None
    keyboard: bool = True
    use_remote: bool = True
    #: Give up waiting for SIT to finish after Ctrl-C, then damp (s).
    sit_timeout_s: float = 6.0
    #: Heading hold on or off for this run; None keeps the robot config's [heading] hold.
    heading_hold: bool | None = None
    #: Whose clock the loop runs on: "wall" (the robot's only one), or "sim", the fake robot's simulated clock
    #: (lockstep over the same DDS link; see :mod:`~masq_deploy.drivers.mujoco_sim.simtime`).
    clock: str = "wall"


@dataclasses.dataclass
class RunResult:
    """How a run ended."""

    exit_code: int
    reason: str
    run_dir: Path
    timing: dict
    counts: dict
    final_mode: str
    #: The event that latched DAMPING (its time on the loop's clock, kind and reason), or None.
    fault: Any = None


def load_policy(path: Path | None) -> Any:
    """Load an ONNX policy (the bundled default when ``path`` is None)."""
    from masq_deploy.runtime.onnx_policy import OnnxPolicy

    path = path or DEFAULT_POLICY
    if not path.exists() and path == DEFAULT_POLICY:
        raise PolicyLoadError(f"{path}: the bundled default policy is missing; pass --policy FILE.onnx")
    return OnnxPolicy.load(path)


@dataclasses.dataclass(frozen=True)
class Preflight:
    """A run's inputs, loaded and checked before anything starts: config, policy, command profile."""

    robot: RobotConfig
    policy: Any
    profile: Any = None


def preflight(opts: RunOptions, *, robot: RobotConfig | None = None, policy: Any = None) -> Preflight:
    """Load and check what a run reads: every bad input ends here, before a robot link opens.

    Args:
        opts: The run's options.
        robot: The robot config; loaded from ``opts.robot`` when None.
        policy: A loaded policy, instead of loading ``opts.policy``.

    Returns:
        The checked inputs (the robot config with the options' heading hold applied).

    Raises:
        ConfigError, PolicyLoadError, SafetyError: one line naming the file, the field and what was expected.
    """
    robot = robot or load_robot_config(opts.robot)
    if opts.heading_hold is not None:
        robot = robot.with_heading_hold(opts.heading_hold)
    policy = policy if policy is not None else load_policy(opts.policy)
    checks.check_contract(policy.contract, robot)
    profile = load_profile(opts.profile) if opts.profile else None
    gaits = set(policy.contract.gait.table)
    asked = [("--gait", opts.gait)] if opts.gait else []
    asked += [(f"{opts.profile}: a segment's gait", g) for g in sorted(profile.gaits() if profile else [])]
    for where, g in asked:
        if g not in gaits:
            raise SafetyError(f"{where} {g!r} is not in the policy's gait table ({', '.join(sorted(gaits))})")
    return Preflight(robot=robot, policy=policy, profile=profile)


def run_session(
    opts: RunOptions,
    *,
    driver: Driver | None = None,
    robot: RobotConfig | None = None,
    clock: Clock | None = None,
    estimator: Any = None,
    operator: OperatorInput | None = None,
    sinks: list[Any] | None = None,
    install_signals: bool = True,
    on_tick: Any = None,
    policy: Any = None,
    checked: Preflight | None = None,
) -> RunResult:
    """Run one deployment.

    Args:
        opts: The run's options.
        driver: The robot link; a :class:`~masq_deploy.drivers.go2.go2.Go2Driver` on the options' interface
            and domain when None (on the fake robot's simulated clock with ``opts.clock == "sim"``; tests pass a
            lockstep SimDriver).
        robot: The robot config; loaded from ``opts.robot`` when None.
        clock: The loop's clock; the real monotonic clock when None.
        estimator: The state estimator; the Go2 estimator when None.
        operator: Operator input; a new one when None (keyboard input feeds it when interactive).
        sinks: Telemetry sink factories, each called as ``factory(run_dir, robot, contract)`` and returning a
            :class:`~masq_deploy.telemetry.tap.Sink`; they run on the telemetry thread behind a
            :class:`~masq_deploy.telemetry.tap.TelemetryTap`.
        install_signals: Handle SIGINT, SIGTERM, SIGHUP and SIGQUIT (halt, sit, then exit; a second one: damping).
            Only from the main thread.
        on_tick: Called with the loop after every tick (tests inject faults here).
        policy: A loaded policy, instead of loading ``opts.policy``.
        checked: The inputs :func:`preflight` already loaded (then ``robot`` and ``policy`` are not used).

    Returns:
        A :class:`RunResult`; exit code 0 after a clean sit, 1 after a fault, 130 after an interrupt.
    """
    from masq_deploy.runtime.estimator import StateEstimator

    checked = checked or preflight(opts, robot=robot, policy=policy)
    robot, policy, profile = checked.robot, checked.policy, checked.profile

    departed = departures(robot)
    if departed:
        # Every value that is not the packaged one, where the person starting the run sees it.
        print(f"robot config departs from the packaged {PACKAGED_CONFIG.name} in {len(departed)} value(s):", flush=True)
        for line in departed:
            print(f"  {line}", flush=True)
    rundir = RunDir(opts.run_root)
    rundir.write_json("config.json", robot.to_dict())
    rundir.write_json("departures.json", departed)
    rundir.write_json("contract.json", policy.contract.to_dict())
    rundir.write_json("options.json", dataclasses.asdict(opts))
    telemetry = None
    if driver is None and opts.clock == "sim":
        from masq_deploy.drivers.mujoco_sim.simtime import sim_time_driver

        driver, clock = sim_time_driver(robot, interface=opts.interface, domain=opts.domain)
    elif driver is None:
        from masq_deploy.drivers.go2.go2 import Go2Driver

        driver = Go2Driver(robot, interface=opts.interface, domain=opts.domain)
    op = operator or OperatorInput()
    op.set_velocity(*opts.command)
    if opts.gait:
        op.set_gait(opts.gait)
    events_seen: list[Any] = []

    def on_event(ev: Any) -> None:
        rundir.event(ev)
        events_seen.append(ev)
        if telemetry is not None:
            telemetry.event(ev)

    from masq_deploy.runtime.observation import ActionDecoder

    decoder = ActionDecoder(policy.contract, robot)
    sup = Supervisor(robot, policy_kp=decoder.kp, policy_kd=decoder.kd, on_event=on_event)
    reason, code = "finished", 0
    fault = None
    loop: ControlLoop | None = None
    keyboard = None
    stop_requests = {"n": 0}
    previous_handlers: dict[signal.Signals, Any] = {}
    stack = contextlib.ExitStack()
    # Logs leave the control thread through bounded queues from here to the run's last line. Entered before the
    # real-time block, so the writer threads do not inherit the control thread's priority.
    logs = contextlib.ExitStack()
    log_io = logs.enter_context(nonblocking_logging(rundir.path))
    try:
        if sinks:
            # Built inside the try, so a sink that fails to start still closes the run directory; and before
            # the real-time block, so the telemetry thread does not inherit the control thread's priority.
            from masq_deploy.joints import JointMap
            from masq_deploy.telemetry.tap import TelemetryTap

            built = [make(rundir.path, robot, policy.contract) for make in sinks]
            leg_map = JointMap.build(robot, policy.contract).leg_policy_to_sdk
            telemetry = TelemetryTap(built, leg_policy_to_sdk=leg_map)
        if opts.realtime and clock is None:
            # Before the driver opens DDS: the threads CycloneDDS starts inherit the priority, so received
            # states reach the reader on time even when the machine is busy.
            for w in stack.enter_context(realtime(cpu=opts.cpu)):
                print(f"warning: {w}", flush=True)
        driver.configure()
        stats = getattr(driver, "stats", {})
        checks.check_state(
            driver.read(), robot, crc_errors=stats.get("crc_errors", 0), states_valid=stats.get("states_valid", 1)
        )
        # Everything the loop needs is built before activation, so its first tick follows activation's command at
        # once: on the robot the passive command holds no longer than it must, and on simulated time the fake robot
        # is not left waiting (past its answer timeout) while the host builds the loop.
        est = estimator or StateEstimator(robot, dt=1.0 / robot.rates.command_hz, config=robot.estimator_config())
        loop = ControlLoop(
            driver,
            robot,
            sup,
            est,
            policy=policy,
            operator=op,
            clock=clock,
            telemetry=telemetry.offer if telemetry is not None else None,
            use_remote=opts.use_remote,
            on_tick=on_tick,
        )
        pilot = (
            AutoPilot(op, sup, duration_s=opts.duration, velocity=opts.command, gait=opts.gait, profile=profile)
            if opts.auto
            else None
        )
        quiet_gc()
        driver.activate()
        if opts.keyboard and not opts.auto:
            from masq_deploy.runtime.keyboard import HELP, KeyboardThread

            if KeyboardThread.available():
                print("keys:" + HELP, flush=True)
                keyboard = KeyboardThread(op, clock=loop.clock.now)
                keyboard.start()
        if install_signals and threading.current_thread() is threading.main_thread():

            def _interrupt(signum: int, frame: object) -> None:
                # Runs on the control thread between two of its bytecodes: it only sets flags and queues.
                stop_requests["n"] += 1
                name = signal.Signals(signum).name
                if stop_requests["n"] == 1:
                    loop.soft_stop(f"{name}: stopping, then sitting down")
                else:
                    # Latched on the next tick; the run then ends (until() sees DAMPING). Stopping the loop here
                    # instead could end it within this tick, before the e-stop was applied.
                    op.estop(f"{name} again: damping")

            for sig in STOP_SIGNALS:
                previous_handlers[sig] = signal.signal(sig, _interrupt)
        t_sit: list[float] = []

        def until() -> bool:
            now = loop.clock.now()
            if pilot is not None and not loop.stopping:
                pilot.step(now)
                if pilot.done:
                    return True
            if opts.duration is not None and pilot is None and now - t0[0] >= opts.duration:
                loop.soft_stop("duration reached: stopping, then sitting down")
            if loop.stopping:
                if not t_sit:
                    t_sit.append(now)
                if sup.mode in (Mode.PASSIVE, Mode.DAMPING):
                    return True
                if now - t_sit[0] > loop.halt_s + opts.sit_timeout_s:
                    op.estop("sit did not finish in time")
            return False

        t0 = [loop.clock.now()]
        loop.run(until=until)
        if stop_requests["n"]:
            reason, code = "interrupted", 130
        if sup.mode is Mode.DAMPING:
            fault = sup.latched
            reason, code = f"damping: {fault.kind}: {fault.reason}" if fault else "damping", 1
    except BaseException as exc:
        reason, code = f"error: {exc.__class__.__name__}: {exc}", 1
        raise
    finally:
        # Each step runs whatever the one before it did: the motors are damped first, and a failing step (a
        # keyboard thread that will not stop, a full disk) is logged and skips nothing after it.
        cleanup = _Cleanup()
        if keyboard is not None:
            cleanup.step("stop the keyboard", keyboard.stop)
        cleanup.step("damp and close the robot link", driver.shutdown)
        cleanup.step("leave real-time priority", stack.close)
        if cleanup.failed:
            # The motors may not have received the damping command: a run that cannot say they did has failed.
            reason, code = f"{reason}; cleanup failed: {', '.join(cleanup.failed)}", 1
        timing: dict = {}
        if loop is not None:
            timing = cleanup.value("summarise timing", loop.timing.summary, {})
            e = loop.estimator
            timing["states"] = {"used": e.updates, "late": e.late, "unseen": e.unseen, "imu_skipped": e.skipped}
        cleanup.step("write timing.json", rundir.write_json, "timing.json", timing)
        counts = dict(sup.counts)
        summary = {
            "reason": reason,
            "exit_code": code,
            "final_mode": sup.mode.value,
            "events": counts,
            "driver": dict(getattr(driver, "stats", {})),
            "operator": op.stats(),
        }
        events_io = cleanup.value("close the run directory", rundir.close, {})
        summary["io"] = {"log": log_io.as_dict(), "events": events_io}
        cleanup.step("write summary.json", rundir.write_json, "summary.json", summary)
        if telemetry is not None:
            tel = cleanup.value("close telemetry", telemetry.close, {}, {**timing, "events": dict(sup.counts)})
            cleanup.step("write telemetry.json", rundir.write_json, "telemetry.json", tel.get("telemetry", {}))
        for sig, handler in previous_handlers.items():
            cleanup.step(f"restore the {sig.name} handler", signal.signal, sig, handler)
        log.info("run %s: %s", rundir.path, json.dumps(counts))
        cleanup.step("flush the log queues", logs.close)
    return RunResult(
        exit_code=code,
        reason=reason,
        run_dir=rundir.path,
        timing=timing,
        counts=counts,
        final_mode=sup.mode.value,
        fault=fault,
    )
