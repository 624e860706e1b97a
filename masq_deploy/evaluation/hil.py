"""The scenario table over DDS: ``masq-deploy sim`` in its own process, the run path here, on the fake robot's
simulated clock (lockstep, the default) or in real time.

Each scenario starts a fresh fake robot, runs :func:`~masq_deploy.runtime.session.run_session` against it with
the scenario as a command profile, and records what the loop measured beside the ground truth the fake robot
publishes on rt/sportmodestate.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from cyclonedds.domain import DomainParticipant
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from masq_deploy.config import REST_POSES, RobotConfig, load_robot_config
from masq_deploy.drivers.go2.codec import FrameError, SportModeStateBuffer
from masq_deploy.drivers.go2.dds_raw import take_raw
from masq_deploy.drivers.go2.msgs import SportModeState_
from masq_deploy.drivers.go2.rpc import READER_QOS
from masq_deploy.drivers.go2.transport import configure_cyclonedds
from masq_deploy.drivers.mujoco_sim.command_latency import CommandLatency, SentCommands
from masq_deploy.drivers.mujoco_sim.process import SimProcess, claim_domain
from masq_deploy.drivers.mujoco_sim.sim_summary import SimSummary, host_stall_behind
from masq_deploy.errors import MasqDeployError
from masq_deploy.evaluation.rig import quiet_supervisor
from masq_deploy.evaluation.scenarios import HIL_SCENARIOS, START_POSE, Row, Scenario, Trace
from masq_deploy.evaluation.scoring import EvalReport, TraceRecorder, entry_note, score_rows
from masq_deploy.runtime.clock import CLOCKS
from masq_deploy.runtime.clock import realtime as realtime_priority
from masq_deploy.runtime.loop import ControlLoop
from masq_deploy.runtime.onnx_policy import OnnxPolicy
from masq_deploy.runtime.session import RunOptions, run_session


def _profile_toml(sc: Scenario) -> str:
    vx, vy, wz = (float(v) for v in sc.command)
    return f'[[segment]]\nduration = {float(sc.duration_s)}\ngait = "{sc.gait}"\nvelocity = [{vx}, {vy}, {wz}]\n'


class _SportStateReader:
    """rt/sportmodestate on one DDS domain, decoded without the generic deserializer into a recorder."""

    def __init__(self, robot: RobotConfig, domain: int, rec: TraceRecorder) -> None:
        self._dp = DomainParticipant(domain)
        self._reader = DataReader(self._dp, Topic(self._dp, robot.dds.sportstate_topic, SportModeState_),
                                  qos=READER_QOS)
        self._buf = SportModeStateBuffer()
        self._rec = rec

    def poll(self) -> None:
        """Take what arrived (never blocks)."""
        for frame in take_raw(self._reader, 32):
            try:
                sp = self._buf.update(frame)
            except FrameError:
                continue
            self._rec.truth(sp.stamp_sec + sp.stamp_nanosec * 1e-9, sp.position, sp.quaternion, sp.velocity)

    def close(self) -> None:
        self._reader = None
        self._dp = None


@dataclasses.dataclass
class _Attempt:
    """One scenario run against one fake robot."""

    exit_code: int
    reason: str
    rec: TraceRecorder
    wall_s: float
    #: The fault that latched DAMPING (None after a clean run).
    fault: Any = None
    #: The fake robot's summary (counters and stalls), or None when it wrote none.
    sim_summary: SimSummary | None = None
    #: How late the policy's targets reached the motors (None when POLICY never ran or the log is missing).
    latency: Any = None
    #: How late the loop's latest tick started (ms): the longest the host held the loop up.
    loop_late_ms: float = 0.0


def _run_scenario(sc: Scenario, *, robot: RobotConfig, robot_name: str, contract: Any, policy_path: Path,
                  entry: float, realtime: bool, root: Path, tmp: Path, start_pose: str, clock: str,
                  model: Path | None, extra_sim_args: Sequence[str] = (), policy_thread: bool = True) -> _Attempt:
    wall0 = time.perf_counter()
    domain, claim = claim_domain()
    profile = tmp / f"{sc.name}.toml"
    profile.write_text(_profile_toml(sc))
    faults = [f"--fault={entry + p.at_s:.3f}:push:{p.force[0]},{p.force[1]},{p.force[2]}:{p.duration_s}"
              for p in sc.pushes]
    command_log = tmp / f"{sc.name}.commands.npz"
    command_log.unlink(missing_ok=True)
    sim_args = [f"--clock={clock}", *faults, f"--command-log={command_log}", f"--pose={start_pose}"]
    if model is not None:
        sim_args.append(f"--model={model}")
    sim_args.extend(extra_sim_args)
    # A bound on the fake robot's wall time: a lockstep run on a slow host takes longer than its simulated time.
    sim = SimProcess(domain, robot=robot_name, args=sim_args, duration=3 * sc.duration_s + 60.0,
                     parent_pid=os.getpid())
    rec = TraceRecorder(robot, contract)
    attempt = _Attempt(exit_code=1, reason="not started", rec=rec, wall_s=0.0)
    reader = None
    sent = SentCommands()
    stack = contextlib.ExitStack()
    try:
        sim.start()
        # Real-time priority from before the first participant on this domain: CycloneDDS's receive
        # threads start with it and inherit it, so the states reach the loop on time. On simulated time the host's
        # timing changes nothing.
        if realtime and clock == "wall":
            stack.enter_context(realtime_priority())
        reader = _SportStateReader(robot, domain, rec)

        def on_tick(loop: ControlLoop, rd: _SportStateReader = reader, r: TraceRecorder = rec) -> None:
            rd.poll()
            r.on_tick(loop)
            sent.on_tick(loop)

        opts = RunOptions(robot=robot_name, policy=policy_path, interface="lo", domain=domain, auto=True,
                          profile=profile, run_root=root, realtime=realtime and clock == "wall", keyboard=False,
                          use_remote=False, clock=clock, policy_thread=policy_thread)
        with quiet_supervisor():
            result = run_session(opts, robot=robot, install_signals=False, on_tick=on_tick)
        attempt.exit_code, attempt.reason, attempt.fault = result.exit_code, result.reason, result.fault
        attempt.loop_late_ms = result.timing.get("period_error", {}).get("max_us", 0.0) / 1e3
    except MasqDeployError as exc:
        # One scenario that cannot run (no fake robot, a refused start) fails its rows; the rest still run.
        attempt.reason = f"{type(exc).__name__}: {exc}"
    finally:
        if reader is not None:
            reader.close()
        stack.close()
        attempt.sim_summary = sim.stop()
        claim.close()
    try:
        attempt.latency = sent.latency(command_log, 1.0 / robot.rates.command_hz)
    except MasqDeployError:
        pass  # a fake robot killed while writing its log: the scenario has no latency row
    attempt.wall_s = time.perf_counter() - wall0
    return attempt


def _clip(reason: str, limit: int = 160) -> str:
    """A session's reason for the table: whole where it fits (a watchdog trip names how late the loop's own tick
    started at its end), else cut with an ellipsis."""
    return reason if len(reason) <= limit else reason[:limit - 3] + "..."


def host_stall(attempt: _Attempt, state_timeout_s: float) -> float | None:
    """Length (ms) of the host stall (of the fake robot or of the loop) that ended this attempt through the state
    watchdog, or None."""
    found = host_stall_behind(attempt.fault, attempt.sim_summary, state_timeout_s)
    return None if found is None else found[1]


def refuse_lockstep_latency(scenarios: Sequence[Scenario]) -> None:
    """Raise ValueError naming the scenarios that add a latency (``Scenario.delay_ticks``): that is a lockstep
    row, and over DDS the link has a latency of its own."""
    lagged = [sc.name for sc in scenarios if sc.delay_ticks]
    if lagged:
        verb = "adds" if len(lagged) == 1 else "add"
        raise ValueError(f"{', '.join(lagged)} {verb} a latency in lockstep only; over DDS (--hil) the link has "
                         "its own")


def evaluate_hil(policy_path: str | Path, scenarios: Sequence[Scenario] = HIL_SCENARIOS, *, robot_name: str = "go2",
                 robot: RobotConfig | None = None, realtime: bool = True, run_root: Path | None = None,
                 stall_reruns: int = 1, progress: Callable[[str], None] | None = None,
                 start_pose: str = START_POSE, clock: str = "sim", model: str | Path | None = None,
                 sim_args: Sequence[str] = (), policy_thread: bool = True) -> EvalReport:
    """The scenario table over DDS: ``masq-deploy sim`` in its own process, the run path here.

    Per scenario: start the fake robot on a fresh loopback domain (a push scenario schedules its push there, at
    the simulator time POLICY is expected to start plus the push's ``at_s``), run
    :func:`~masq_deploy.runtime.session.run_session` with the autopilot and a one-segment command profile
    (stand, walk ``duration_s``, sit), and record the ground truth the fake robot publishes on
    rt/sportmodestate beside what the loop measured.

    On the fake robot's simulated clock (``clock="sim"``) the host's timing changes nothing: two runs of a scenario
    are the same run. In real time (``clock="wall"``), a scenario whose run the state watchdog ended while the host
    held up the fake robot (its own record shows a stall covering the watchdog's window) or the control loop (the
    tripping tick started that late) says nothing about the policy; it is run again, up to ``stall_reruns`` times,
    and the table says so in a ``host_stall_rerun`` row.

    Args:
        policy_path: The ``.onnx`` file.
        scenarios: Which scenarios; the standard table by default, less the lockstep-only ones (an added
            latency, ``Scenario.delay_ticks``), which raise ValueError here.
        robot_name: Robot config of both sides.
        robot: The control side's config, when it differs from ``robot_name``'s (the fake robot still loads
            ``robot_name``): e.g. with the heading hold switched off.
        realtime: With ``clock="wall"``: ask for real-time priority for the control loop.
        run_root: Where the run directories go; a temporary directory when None.
        stall_reruns: With ``clock="wall"``: how many times a scenario ended by a host stall is run again.
        progress: Called with each finished scenario's name.
        start_pose: The fake robot's pose at rest before the session stands it up (``masq-deploy sim --pose``).
        clock: "sim", the fake robot's simulated clock (lockstep), or "wall", real time.
        model: Another Go2 MJCF for the fake robot (``masq-deploy sim --model``), or None for the bundled one.
        sim_args: More flags for every scenario's fake robot (``masq-deploy sim``), e.g. ``--foot-sensor=go2``.
        policy_thread: Step the policy on its own thread, as ``run`` does (False: inline, ``--policy-inline``).

    Returns:
        The report. A push scenario adds the push's measured start after POLICY entry (``push_at_s``). Each
        scenario adds its command latency (``cmd_latency``: how many ticks after the LowState a policy step was
        computed from its targets reached the motors, from the fake robot's command log), and the notes give it
        over the whole table, as they give the start pose and the joints' offsets from the default pose at POLICY
        entry.

    Raises:
        ValueError: A lockstep-only scenario, or an unknown start pose.
    """
    refuse_lockstep_latency(scenarios)
    if start_pose not in REST_POSES:
        raise ValueError(f"start pose must be one of {', '.join(REST_POSES)}, got {start_pose!r}")
    if clock not in CLOCKS:
        raise ValueError(f"clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
    model = Path(model).resolve() if model is not None else None
    configure_cyclonedds("lo")
    robot = robot if robot is not None else load_robot_config(robot_name)
    policy_path = Path(policy_path)
    contract = OnnxPolicy.load(policy_path).contract
    rows: list[Row] = []
    walls: dict[str, float] = {}
    traces: dict[str, Trace] = {}
    entries: list[float] = []
    latency: dict[str, CommandLatency] = {}
    offsets: dict[str, np.ndarray] = {}
    host_stalls: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="masq-hil-") as tmp:
        root = run_root if run_root is not None else Path(tmp)
        for sc in scenarios:
            # POLICY starts after sport-mode release and STAND, so a push is timed from the entries seen so far (on
            # simulated time the first scenario's entry is every scenario's; in real time the fake robot's clock
            # starts with its process, and discovery takes a host-dependent while).
            entry = float(np.median(entries)) if entries else 3.0
            stalls: list[float] = []
            wall = 0.0
            while True:
                att = _run_scenario(sc, robot=robot, robot_name=robot_name, contract=contract,
                                    policy_path=policy_path, entry=entry, realtime=realtime, root=root,
                                    tmp=Path(tmp), start_pose=start_pose, clock=clock, model=model,
                                    extra_sim_args=sim_args, policy_thread=policy_thread)
                wall += att.wall_s
                stall = host_stall(att, robot.safety.state_timeout_s) if clock == "wall" else None
                if stall is None or len(stalls) >= stall_reruns:
                    break
                stalls.append(stall)
            walls[sc.name] = wall
            if clock == "wall":
                sim_stall = att.sim_summary.stall_max_ms if att.sim_summary is not None else 0.0
                host_stalls[sc.name] = max(sim_stall, att.loop_late_ms)
            rec = att.rec
            extra = {}
            if rec.t_start is not None:
                entries.append(rec.t_start)
                offsets[sc.name] = rec.entry_offset
                if sc.pushes:
                    extra["push_at_s"] = entry + sc.pushes[0].at_s - rec.t_start
            trace = rec.trace(sc.duration_s, wall)
            if trace is not None:
                traces[sc.name] = trace
            rows.extend(score_rows(sc, trace, extra))
            lat = att.latency
            if lat is not None and len(lat.ticks):
                latency[sc.name] = lat
                p50, p95, worst = lat.stats()
                rows.append(Row(scenario=sc.name, metric="cmd_latency", value=p50,
                                target=f"(info) median ticks; p95 {p95:g}, max {worst:g}", passed=True))
            for ms in stalls:
                rows.append(Row(scenario=sc.name, metric="host_stall_rerun", value=ms,
                                target=f"(info) an earlier run ended by a {ms:.0f} ms host stall: rerun",
                                passed=True))
            if att.exit_code != 0:
                # A run that ended otherwise than by its profile (a fault, a lost link) is a failure of its own, and
                # its reason belongs in the table.
                rows.append(Row(scenario=sc.name, metric="session", value=float(att.exit_code),
                                target=f"exit 0 ({_clip(att.reason)})", passed=False))
            if progress is not None:
                progress(sc.name)
    notes = [entry_note(start_pose, list(offsets.values()))]
    if latency:
        every = CommandLatency(ticks=np.concatenate([lat.ticks for lat in latency.values()]),
                               unmatched=sum(lat.unmatched for lat in latency.values()))
        notes.append(f"command latency over DDS (state tick to motors, {1e3 / robot.rates.command_hz:g} ms ticks; "
                     f"lockstep is 1 with the policy thread, 0 inline): {every.summary()}")
    return EvalReport(mode="hil", rows=rows, walls=walls, policy=str(policy_path), traces=traces, notes=notes,
                      latency=latency, entry_offsets=offsets, host_stall_ms=host_stalls)
