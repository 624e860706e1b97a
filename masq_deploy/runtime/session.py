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
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

from masq_deploy.config import PACKAGED_CONFIG, RobotConfig, departures
from masq_deploy.drivers.base import Driver
from masq_deploy.drivers.shadow import ShadowDriver
from masq_deploy.joints import JointMap
from masq_deploy.runtime.autopilot import AutoPilot
from masq_deploy.runtime.clock import Clock, quiet_gc, realtime
from masq_deploy.runtime.console import DETAIL_KINDS, STATUS, ConsoleHandler
from masq_deploy.runtime.estimator import Estimator, StateEstimator
from masq_deploy.runtime.gains import describe as describe_gains
from masq_deploy.runtime.keyboard import HELP, KeyboardThread
from masq_deploy.runtime.logqueue import nonblocking_logging
from masq_deploy.runtime.loop import ControlLoop, Policy
from masq_deploy.runtime.observation import ActionDecoder
from masq_deploy.runtime.operator import OperatorInput
from masq_deploy.runtime.policy_thread import POLICY_PRIORITY, PolicyThread

# Re-exported: the CLI, the evaluation and the tests start runs through this module.
from masq_deploy.runtime.preflight import DEFAULT_POLICY as DEFAULT_POLICY
from masq_deploy.runtime.preflight import Preflight as Preflight
from masq_deploy.runtime.preflight import RunOptions as RunOptions
from masq_deploy.runtime.preflight import load_policy as load_policy
from masq_deploy.runtime.preflight import preflight as preflight
from masq_deploy.runtime.rundir import RunDir
from masq_deploy.safety import checks
from masq_deploy.safety.supervisor import Mode, SafetyEvent, Supervisor
from masq_deploy.telemetry.tap import Sink, TelemetryTap

log = logging.getLogger(__name__)



#: Signals that stop a run the way Ctrl-C does (sit, then exit; the second one damps). SIGHUP is an ssh session
#: that dropped or a terminal that closed; SIGQUIT is Ctrl-\. Left to their defaults, each kills the process
#: with the motors holding the last stiff command.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)


class _Cleanup:
    """Runs cleanup steps so that none can skip the next: each failure is logged with the step's name."""

    def __init__(self) -> None:
        self.failed: list[str] = []

    def step(self, what: str, fn: Callable[..., Any], *args: Any) -> None:
        self.value(what, fn, None, *args)

    def value(self, what: str, fn: Callable[..., Any], default: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except Exception as exc:  # noqa: BLE001 - every step must run; the failure is reported, not lost
            self.failed.append(what)
            log.error("cleanup: could not %s: %s: %s", what, type(exc).__name__, exc)
            return default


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
    fault: SafetyEvent | None = None


#: A sink factory: called as ``factory(run_dir, robot, contract)`` before the run starts.
SinkFactory = Callable[..., Sink]

#: How often the live status line is redrawn (s of loop time).
STATUS_PERIOD_S = 0.5


class Session:
    """One run, in the order it happens: :meth:`set_up`, :meth:`activate`, :meth:`run`, :meth:`stop`,
    :meth:`write`. :meth:`execute` calls them and makes sure the last two run whatever the first three did.

    The arguments are those of :func:`run_session`.
    """

    def __init__(
        self,
        opts: RunOptions,
        checked: Preflight,
        *,
        driver: Driver | None = None,
        clock: Clock | None = None,
        estimator: Estimator | None = None,
        operator: OperatorInput | None = None,
        sinks: list[SinkFactory] | None = None,
        install_signals: bool = True,
        on_tick: Callable[[ControlLoop], None] | None = None,
    ) -> None:
        self.opts = opts
        self.robot, self.policy, self.profile = checked.robot, checked.policy, checked.profile
        self.gains = checked.gains
        self.driver = driver
        self.clock = clock
        self.estimator = estimator
        self.op = operator or OperatorInput()
        self.sink_factories = sinks or []
        self.install_signals = install_signals
        self.on_tick = on_tick
        self.reason, self.code = "finished", 0
        self.fault: SafetyEvent | None = None
        self.rundir: RunDir | None = None
        self.sup: Supervisor | None = None
        self.telemetry: TelemetryTap | None = None
        self.loop: ControlLoop | None = None
        self.pilot: AutoPilot | None = None
        self.keyboard: KeyboardThread | None = None
        self.timing: dict = {}
        self.policy_thread: PolicyThread | None = None
        self.counts: dict = {}
        self.stop_requests = 0
        self.previous_handlers: dict[signal.Signals, Any] = {}
        # Real-time priority, left in stop(); the log queues, flushed last in write().
        self.rt = contextlib.ExitStack()
        self.logs = contextlib.ExitStack()
        self.log_io: Any = None
        self.cleanup = _Cleanup()
        self._t0 = 0.0
        self._t_sit: float | None = None
        self._next_status = 0.0
        self._live_status = False

    # ---- the run, top to bottom -----------------------------------------------------------------------
    def execute(self) -> RunResult:
        """Run every step; the motors are damped and the run files written on every exit path."""
        self.open()
        try:
            self.set_up()
            self.activate()
            self.run()
        except BaseException as exc:
            self.reason, self.code = f"error: {exc.__class__.__name__}: {exc}", 1
            raise
        finally:
            self.stop()
            self.write()
        return self.result()

    def open(self) -> None:
        """Say how the config departs from the packaged one, open the run directory, build the driver and the
        supervisor, and put logging behind its queues."""
        opts, robot = self.opts, self.robot
        departed = departures(robot)
        if departed:
            # Every value that is not the packaged one, where the person starting the run sees it.
            print(f"robot config departs from the packaged {PACKAGED_CONFIG.name} in {len(departed)} value(s):",
                  flush=True)
            for line in departed:
                print(f"  {line}", flush=True)
        self.rundir = rundir = RunDir(opts.run_root)
        rundir.write_json("config.json", robot.to_dict())
        rundir.write_json("departures.json", departed)
        rundir.write_json("contract.json", self.policy.contract.to_dict())
        rundir.write_json("options.json", dataclasses.asdict(opts))
        if self.gains is not None:
            rundir.write_json("gains.json", self.gains)
            if "flag" in self.gains["kp"] or "flag" in self.gains["kd"]:
                print(describe_gains(self.gains), flush=True)
        if self.driver is None and opts.clock == "sim":
            from masq_deploy.drivers.mujoco_sim.simtime import sim_time_driver  # the fake robot's DDS types

            self.driver, self.clock = sim_time_driver(robot, interface=opts.interface, domain=opts.domain)
        elif self.driver is None:
            from masq_deploy.drivers.go2.go2 import Go2Driver  # cyclonedds

            self.driver = Go2Driver(robot, interface=opts.interface, domain=opts.domain)
        if opts.shadow:
            self.driver = ShadowDriver(self.driver)
            print("shadow run: no LowCmd is ever sent and sport mode is left as it is", flush=True)
        self.op.set_velocity(*opts.command)
        if opts.gait:
            self.op.set_gait(opts.gait)
        decoder = ActionDecoder(self.policy.contract, robot)
        self.sup = Supervisor(robot, policy_kp=decoder.kp, policy_kd=decoder.kd, on_event=self._on_event)
        self._live_status = any(isinstance(h, ConsoleHandler) and h.live for h in logging.getLogger().handlers)
        # Logs leave the control thread through bounded queues from here to the run's last line. Entered before the
        # real-time block, so the writer threads do not inherit the control thread's priority.
        self.log_io = self.logs.enter_context(nonblocking_logging(rundir.path))

    def set_up(self) -> None:
        """Telemetry, real-time priority, the driver's first valid state and the startup checks, then the loop."""
        opts, robot, driver = self.opts, self.robot, self.driver
        if self.install_signals and threading.current_thread() is threading.main_thread():
            # From here a stop signal is a stop request, whenever it comes: one during start-up (waiting for the
            # robot's first state, for sport mode's release) is acted on as the loop starts, in PASSIVE.
            for sig in STOP_SIGNALS:
                self.previous_handlers[sig] = signal.signal(sig, self._interrupt)
        if self.sink_factories:
            # Before the real-time block, so the telemetry thread does not inherit the control thread's priority.
            built = [make(self.rundir.path, robot, self.policy.contract) for make in self.sink_factories]
            leg_map = JointMap.build(robot, self.policy.contract).leg_policy_to_sdk
            self.telemetry = TelemetryTap(built, leg_policy_to_sdk=leg_map)
        rt = opts.realtime and self.clock is None
        if opts.policy_thread:
            # Before the real-time block too, so it does not inherit the control thread's CPU: on the robot's clock
            # it asks for a real-time priority of its own, one below the control thread's.
            self.policy_thread = PolicyThread(self.policy, priority=POLICY_PRIORITY if rt else None).start()
        if rt:
            # Before the driver opens DDS: the threads CycloneDDS starts inherit the priority, so received
            # states reach the reader on time even when the machine is busy.
            for w in self.rt.enter_context(realtime(cpu=opts.cpu)):
                print(f"warning: {w}", flush=True)
        driver.configure()
        stats = getattr(driver, "stats", {})
        checks.check_state(
            driver.read(), robot, crc_errors=stats.get("crc_errors", 0), states_valid=stats.get("states_valid", 1)
        )
        # Everything the loop needs is built before activation, so its first tick follows activation's command at
        # once: on the robot the passive command holds no longer than it must, and on simulated time the fake robot
        # is not left waiting (past its answer timeout) while the host builds the loop.
        est = self.estimator or StateEstimator(robot, dt=1.0 / robot.rates.command_hz, config=robot.estimator)
        self.loop = ControlLoop(
            driver,
            robot,
            self.sup,
            est,
            policy=self.policy,
            operator=self.op,
            clock=self.clock,
            telemetry=self.telemetry.offer if self.telemetry is not None else None,
            use_remote=opts.use_remote,
            on_tick=self.on_tick,
            policy_thread=self.policy_thread,
        )
        if opts.auto:
            self.pilot = AutoPilot(self.op, self.sup, duration_s=opts.duration, velocity=opts.command,
                                   gait=opts.gait, profile=self.profile)
        quiet_gc()

    def activate(self) -> None:
        """Take the motors (no other commander, sport mode released), then the keyboard and the stop signals."""
        self.driver.activate()
        if self.opts.keyboard and not self.opts.auto:
            if KeyboardThread.available():
                print("keys:" + HELP, flush=True)
                self.keyboard = KeyboardThread(self.op, clock=self.loop.clock.now)
                self.keyboard.start()

    def run(self) -> None:
        """The control loop, from PASSIVE to the end: the autopilot's script, the duration, a stop signal or a
        fault."""
        loop = self.loop
        self._t0 = self._next_status = loop.clock.now()
        if self.stop_requests:
            loop.soft_stop("stop signal during start-up: stopping")
        loop.run(until=self._until)
        if self.stop_requests:
            self.reason, self.code = "interrupted", 130
        if self.sup.mode is Mode.DAMPING:
            self.fault = fault = self.sup.latched
            self.reason, self.code = f"damping: {fault.kind}: {fault.reason}" if fault else "damping", 1

    def stop(self) -> None:
        """Damp the motors and leave real time: each step runs whatever the one before it did."""
        # A failing step (a keyboard thread that will not stop) is logged and skips nothing after it.
        cleanup = self.cleanup
        if self.keyboard is not None:
            cleanup.step("stop the keyboard", self.keyboard.stop)
        if self.driver is not None:
            cleanup.step("damp and close the robot link", self.driver.shutdown)
        cleanup.step("leave real-time priority", self.rt.close)
        if self.policy_thread is not None:
            cleanup.step("stop the policy thread", self.policy_thread.close)
        if cleanup.failed:
            # The motors may not have received the damping command: a run that cannot say they did has failed.
            self.reason, self.code = f"{self.reason}; cleanup failed: {', '.join(cleanup.failed)}", 1

    def write(self) -> None:
        """The run files (timing, summary, telemetry), the signal handlers put back, the log queues flushed; a
        failing step (a full disk) is logged and skips nothing after it."""
        cleanup, sup, rundir = self.cleanup, self.sup, self.rundir
        if self.loop is not None:
            self.timing = cleanup.value("summarise timing", self.loop.timing.summary, {})
            e = self.loop.estimator
            self.timing["states"] = {"used": e.updates, "late": e.late, "unseen": e.unseen, "imu_skipped": e.skipped}
            self.timing["policy"] = po = {"steps": self.loop.policy_steps, "thread": self.policy_thread is not None,
                                          "late_steps": self.loop.policy_late_steps,
                                          "late_ticks": self.loop.policy_late_ticks,
                                          "skipped_steps": self.loop.policy_skipped_steps}
            if self.policy_thread is not None and self.policy_thread.steps:
                po["thread_step_us"] = self.policy_thread.step_stats()
            if (codec := getattr(self.driver, "wire_codec", None)) is not None:
                self.timing["wire_codec"] = codec
            if (describe := getattr(e, "describe", None)) is not None:
                self.timing["estimator_update"] = describe()
            self.timing["safety_limits"] = self.loop.sup.limits.describe()
        cleanup.step("write timing.json", rundir.write_json, "timing.json", self.timing)
        self.counts = dict(sup.counts)
        summary = {
            "reason": self.reason,
            "exit_code": self.code,
            "final_mode": sup.mode.value,
            "events": self.counts,
            "driver": dict(getattr(self.driver, "stats", {})),
            "operator": self.op.stats(),
        }
        events_io = cleanup.value("close the run directory", rundir.close, {})
        summary["io"] = {"log": self.log_io.as_dict(), "events": events_io}
        cleanup.step("write summary.json", rundir.write_json, "summary.json", summary)
        if self.telemetry is not None:
            tel = cleanup.value("close telemetry", self.telemetry.close, {}, {**self.timing, "events": self.counts})
            cleanup.step("write telemetry.json", rundir.write_json, "telemetry.json", tel.get("telemetry", {}))
        for sig, handler in self.previous_handlers.items():
            cleanup.step(f"restore the {sig.name} handler", signal.signal, sig, handler)
        log.info("run %s: %s", rundir.path, json.dumps(self.counts))
        cleanup.step("flush the log queues", self.logs.close)

    def result(self) -> RunResult:
        """How the run ended."""
        return RunResult(
            exit_code=self.code,
            reason=self.reason,
            run_dir=self.rundir.path,
            timing=self.timing,
            counts=self.counts,
            final_mode=self.sup.mode.value,
            fault=self.fault,
        )

    # ---- on the control thread ------------------------------------------------------------------------
    def _on_event(self, ev: SafetyEvent) -> None:
        self.rundir.event(ev)
        if self.telemetry is not None:
            self.telemetry.event(ev)

    def _interrupt(self, signum: int, frame: FrameType | None) -> None:
        # Runs on the control thread between two of its bytecodes: it only sets flags and queues.
        self.stop_requests += 1
        name = signal.Signals(signum).name
        if self.stop_requests == 1:
            if self.loop is not None:
                self.loop.soft_stop(f"{name}: stopping, then sitting down")
        else:
            # Latched on the next tick; the run then ends (_until sees DAMPING). Stopping the loop here instead
            # could end it within this tick, before the e-stop was applied.
            self.op.estop(f"{name} again: damping")

    def _until(self) -> bool:
        """After every tick: whether the run is over (and the autopilot's, the duration's and the sit's timing)."""
        loop, pilot, sup = self.loop, self.pilot, self.sup
        now = loop.clock.now()
        if self._live_status and now >= self._next_status:
            self._next_status = now + STATUS_PERIOD_S
            self._status(now)
        if pilot is not None and not loop.stopping:
            pilot.step(now)
            if pilot.done:
                return True
        if self.opts.duration is not None and pilot is None and now - self._t0 >= self.opts.duration:
            loop.soft_stop("duration reached: stopping, then sitting down")
        if loop.stopping:
            if self._t_sit is None:
                self._t_sit = now
            if sup.mode in (Mode.PASSIVE, Mode.DAMPING):
                return True
            if now - self._t_sit > loop.halt_s + self.opts.sit_timeout_s:
                self.op.estop("sit did not finish in time")
        return False

    def _status(self, now: float) -> None:
        """The live status line (under 80 columns): mode, time, gait and velocity command, detail events so far."""
        loop, counts = self.loop, self.sup.counts
        walk = ""
        if self.sup.mode is Mode.POLICY:
            vx, vy, wz = loop.commands.velocity()
            walk = f"  {loop.gait.gait} {vx:+.2f} {vy:+.2f} {wz:+.2f}"
        detail = sum(counts[k] for k in DETAIL_KINDS)
        log.info("%-7s %6.1f s%s  limits/overruns %d", self.sup.mode.value, now - self._t0, walk, detail, extra=STATUS)


def run_session(
    opts: RunOptions,
    *,
    driver: Driver | None = None,
    robot: RobotConfig | None = None,
    clock: Clock | None = None,
    estimator: Estimator | None = None,
    operator: OperatorInput | None = None,
    sinks: list[SinkFactory] | None = None,
    install_signals: bool = True,
    on_tick: Callable[[ControlLoop], None] | None = None,
    policy: Policy | None = None,
    checked: Preflight | None = None,
) -> RunResult:
    """Run one deployment (a :class:`Session`).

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
    checked = checked or preflight(opts, robot=robot, policy=policy)
    return Session(
        opts,
        checked,
        driver=driver,
        clock=clock,
        estimator=estimator,
        operator=operator,
        sinks=sinks,
        install_signals=install_signals,
        on_tick=on_tick,
    ).execute()
