"""Scoring a policy on the scenario table: the trace of one scenario, its rows, and the lockstep table.

The scenarios and metrics are those of :mod:`masq_deploy.reference.evaluate`. Here they are scored on a trace
recorded while an exported policy runs on the deployed loop: in lockstep (:func:`evaluate_lockstep`), or in
real time over DDS (:func:`masq_deploy.reference.hil.evaluate_hil`). Ground truth comes from the simulator;
the robot side (estimated velocity, contacts from the LowState foot forces) from the loop.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from masq_deploy.config import RobotConfig, load_robot_config
from masq_deploy.contract import PolicyContract
from masq_deploy.drivers.mujoco_sim.physics import CONTACT_FORCE_N, quat_to_rpy
from masq_deploy.joints import JointMap
from masq_deploy.reference.dagger import LockstepRig, RigDraw, quiet_supervisor
from masq_deploy.reference.evaluate import (
    SCENARIOS,
    SCHEDULE_WARMUP_S,
    LockstepEvaluator,
    Row,
    Scenario,
    Trace,
    format_table,
)
from masq_deploy.runtime.loop import ControlLoop
from masq_deploy.safety.supervisor import Mode

if TYPE_CHECKING:
    from masq_deploy.drivers.mujoco_sim.latency import CommandLatency

#: Seconds after a push's start over which the estimator's error counts as "while pushed".
PUSH_WINDOW_S = 1.0


def body_velocity(quat: np.ndarray, v_world: np.ndarray) -> np.ndarray:
    """World-frame vectors in the body frame: ``R(q)^T v`` row by row.

    Args:
        quat: (N, 4) orientations (w, x, y, z).
        v_world: (N, 3) vectors in the world frame.

    Returns:
        (N, 3) the vectors in the body frame.
    """
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, u = q[:, :1], -q[:, 1:]
    v = np.asarray(v_world, dtype=np.float64)
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


class TraceRecorder:
    """Records one scenario's POLICY phase: what the robot side measured each tick, and the ground truth.

    The robot side comes from the loop (``on_tick``): the estimator's velocity, the LowState foot forces (contact
    above :data:`~masq_deploy.drivers.mujoco_sim.physics.CONTACT_FORCE_N`, as the simulator's own contact test)
    and the stance the gait clock asked for at the policy step that set the current targets. Ground truth
    arrives separately (:meth:`truth`), timed on the simulator's clock, as LowState ticks are.

    Args:
        robot: Robot config (leg order of the foot forces).
        contract: The policy's contract (leg order, gait table, policy dt).
    """

    def __init__(self, robot: RobotConfig, contract: PolicyContract) -> None:
        self.contract = contract
        self.leg_sdk = JointMap.build(robot, contract).leg_policy_to_sdk
        self._default = np.asarray(robot.joints.default_pos, dtype=np.float64)
        #: Simulator time (s) of the state the first policy step used; None until POLICY.
        self.t_start: float | None = None
        #: (12,) joint positions less the default pose (rad, SDK order) in that state: where STAND left the legs.
        self.entry_offset: np.ndarray | None = None
        self._ticks: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []
        self._truth: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []
        self.modes: list[str] = []

    def on_tick(self, loop: ControlLoop) -> None:
        """Call after every loop tick."""
        if loop.sup.mode is not Mode.POLICY or loop.state is None:
            return
        st = loop.state
        t = st.tick / 1000.0
        if self.t_start is None:
            self.t_start = t
            self.entry_offset = np.asarray(st.q, dtype=np.float64) - self._default
        g = loop.gait
        # The clock advanced after the step that set the current targets: step back to its phases.
        clock = (g.clock - self.contract.policy.dt * g.frequency) % 1.0
        phases = (clock + np.asarray(self.contract.leg_phase_offsets(g.gait))) % 1.0
        contact = np.asarray(st.foot_force, dtype=np.float64)[self.leg_sdk] > CONTACT_FORCE_N
        self._ticks.append((t, loop.estimate.base_lin_vel.copy(), contact, phases < g.duration))

    def truth(self, t: float, pos: np.ndarray, quat: np.ndarray, vel_world: np.ndarray) -> None:
        """One ground-truth sample at simulator time ``t`` (s): trunk position, orientation, world velocity."""
        self._truth.append((t, np.array(pos, dtype=np.float64), np.array(quat, dtype=np.float64),
                            np.array(vel_world, dtype=np.float64)))

    def trace(self, duration_s: float, wall_s: float) -> Trace | None:
        """The evaluator's :class:`Trace` over ``duration_s`` of POLICY, at the ground truth's samples.

        Returns:
            None when POLICY never started or no ground truth arrived during it.
        """
        if self.t_start is None or not self._ticks:
            return None
        t0 = self.t_start
        truth = [s for s in self._truth if t0 <= s[0] <= t0 + duration_s + 1e-9]
        if not truth:
            return None
        tick_t = np.array([s[0] for s in self._ticks])
        gt_t = np.array([s[0] for s in truth])
        # Each ground-truth sample takes the newest tick at or before it.
        idx = np.clip(np.searchsorted(tick_t, gt_t + 1e-6, side="right") - 1, 0, len(tick_t) - 1)
        quat = np.stack([s[2] for s in truth])
        rpy = np.stack([quat_to_rpy(q) for q in quat])
        rpy[:, 2] = np.unwrap(rpy[:, 2])
        return Trace(time=gt_t - t0, base_pos=np.stack([s[1] for s in truth]), rpy=rpy,
                     est_lin_vel=np.stack([self._ticks[i][1] for i in idx]),
                     true_lin_vel=body_velocity(quat, np.stack([s[3] for s in truth])),
                     contact=np.stack([self._ticks[i][2] for i in idx]),
                     expected_stance=np.stack([self._ticks[i][3] for i in idx]),
                     foot_pos=np.full((len(truth), 4, 3), np.nan), wall_s=wall_s)


def velocity_rms(trace: Trace, t_from: float, t_to: float) -> float:
    """RMS of the estimator's planar velocity error against the ground truth over a time window (m/s)."""
    keep = (trace.time >= t_from) & (trace.time <= t_to)
    if not keep.any():
        return float("nan")
    err = trace.est_lin_vel[keep, :2] - trace.true_lin_vel[keep, :2]
    return float(np.sqrt((err ** 2).sum(axis=1).mean()))


def entry_note(start_pose: str, offsets: Sequence[np.ndarray]) -> str:
    """The notes' line on where the scenarios started and where STAND left the joints at POLICY entry.

    Args:
        start_pose: The fake robot's pose before STAND.
        offsets: Per scenario, :attr:`TraceRecorder.entry_offset` (12 values, SDK order: hip, thigh, calf per leg).
    """
    head = f"start pose: {start_pose}"
    if not offsets:
        return head
    # Per scenario the largest |offset| of each joint kind, then the median over the scenarios.
    worst = np.median(np.stack([np.abs(np.asarray(o).reshape(4, 3)).max(axis=0) for o in offsets]), axis=0)
    kinds = ", ".join(f"{k} {v:.3f}" for k, v in zip(("hip", "thigh", "calf"), worst, strict=True))
    return f"{head}; at POLICY entry the joints were off the default pose by up to {kinds} rad (median of scenarios)"


def model_note(model: str | Path) -> str:
    """The notes' line naming the Go2 model the fake robot ran, when it is not the bundled one."""
    return f"fake robot model: {model}"


def _info(scenario: str, metric: str, value: float, what: str) -> Row:
    return Row(scenario=scenario, metric=metric, value=value, target=f"(info) {what}", passed=True)


@dataclasses.dataclass(kw_only=True)
class EvalReport:
    """An evaluation of a policy over the scenario table."""

    #: "lockstep" or "hil".
    mode: str
    rows: list[Row]
    #: Scenario -> wall-clock seconds.
    walls: dict[str, float]
    #: The policy file evaluated.
    policy: str
    #: Scenario -> its recorded trace (absent when POLICY never started).
    traces: dict[str, Trace] = dataclasses.field(default_factory=dict)
    #: Lines printed under the table (e.g. the command latency measured over DDS).
    notes: list[str] = dataclasses.field(default_factory=list)
    #: Scenario -> how late its targets reached the motors
    #: (:class:`~masq_deploy.drivers.mujoco_sim.latency.CommandLatency`; HIL only).
    latency: dict[str, CommandLatency] = dataclasses.field(default_factory=dict)
    #: Scenario -> :attr:`TraceRecorder.entry_offset`: where STAND left the joints (absent when POLICY never started).
    entry_offsets: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    #: Scenario -> the longest the host held up the fake robot (its own stall record) or the control loop (its
    #: latest tick start), in ms, in the run scored (HIL only): a silence the policy walked through blind.
    host_stall_ms: dict[str, float] = dataclasses.field(default_factory=dict)

    @property
    def passed(self) -> bool:
        """Every row passed."""
        return all(r.passed for r in self.rows)

    def table(self) -> str:
        """The table, then a one-line summary."""
        failed = sum(not r.passed for r in self.rows)
        head = f"{self.mode} evaluation of {self.policy}"
        notes = "".join(f"\n{n}" for n in self.notes)
        return (f"{head}\n{format_table(self.rows, self.walls)}\n{notes}\n{len(self.rows) - failed}/{len(self.rows)} "
                f"rows pass; {sum(self.walls.values()):.1f} s wall in all")


def _score(robot: RobotConfig, contract: PolicyContract, sc: Scenario, trace: Trace | None,
           extra: dict[str, float]) -> list[Row]:
    """The scenario's metric rows (failed rows when there is no trace), then the estimator and push rows."""
    if trace is None:
        return [Row(scenario=sc.name, metric=m, value=float("nan"), target="no POLICY phase recorded", passed=False)
                for m in sc.metrics]
    rows = LockstepEvaluator(robot, contract).score(trace, sc)
    if sc.pushes:
        at = extra.get("push_at_s", sc.pushes[0].at_s)
        if "push_at_s" in extra:
            rows.append(_info(sc.name, "push_at_s", at, "push start after POLICY entry (s)"))
        rows.append(_info(sc.name, "vel_rms_push", velocity_rms(trace, at, at + PUSH_WINDOW_S),
                          f"estimator RMS planar velocity error, {PUSH_WINDOW_S:g} s from the push (m/s)"))
    elif any(sc.command):
        rows.append(_info(sc.name, "vel_rms_walk", velocity_rms(trace, SCHEDULE_WARMUP_S, sc.duration_s),
                          "estimator RMS planar velocity error while walking (m/s)"))
    return rows


def run_lockstep_scenario(policy: Any, sc: Scenario, *, robot: RobotConfig, start_pose: str = "lying",
                          draw: RigDraw | None = None, seed: int = 0,
                          model: str | Path | None = None) -> tuple[Trace | None, TraceRecorder, float]:
    """Run one scenario with a loaded policy on the lockstep rig: STAND from ``start_pose``, then ``duration_s``
    of POLICY.

    Args:
        policy: An :class:`~masq_deploy.runtime.onnx_policy.OnnxPolicy` (or an object with its interface).
        sc: The scenario; its latency (``delay_ticks``), when it has one, replaces the draw's.
        robot: Robot config.
        start_pose: The fake robot's pose before STAND.
        draw: The rig's sensor noise, latency, friction and payload; the nominal robot when None.
        seed: Seed of the sensor noise.
        model: Another Go2 MJCF for the fake robot; the bundled one when None.

    Returns:
        The trace (None when POLICY never started), the recorder, and the run's wall-clock seconds.
    """
    wall0 = time.perf_counter()
    d = draw if draw is not None else RigDraw()
    rig = LockstepRig(robot, policy, sensor_noise_std=d.sensor_noise_std, delay_ticks=sc.delay_ticks or d.delay_ticks,
                      friction_scale=d.friction_scale, payload_kg=d.payload_kg, seed=seed, pose=start_pose,
                      model=model)
    rec = TraceRecorder(robot, policy.contract)
    pushes = deque(sorted(sc.pushes, key=lambda p: p.at_s))
    with quiet_supervisor():
        rig.start_policy(sc.gait, sc.command)
        t0 = rig.sim.time
        n_ticks = round(sc.duration_s / rig.period)
        for k in range(n_ticks):
            if k:
                rig.tick()
            while pushes and pushes[0].at_s <= rig.sim.time - t0 + 1e-9:
                p = pushes.popleft()
                rig.sim.push(p.force, p.duration_s)
            rec.on_tick(rig.loop)
            gt = rig.sim.ground_truth()
            rec.truth(gt.time_s, gt.base_pos, gt.base_quat, gt.lin_vel_world)
        rig.close()
    wall = time.perf_counter() - wall0
    return rec.trace(sc.duration_s, wall), rec, wall


def load_policy(policy: str | Path | Any) -> tuple[Any, str]:
    """A policy for the lockstep rig and the name a report gives it.

    Args:
        policy: An ``.onnx`` path, loaded through :class:`~masq_deploy.runtime.onnx_policy.OnnxPolicy`, or a
            policy object (``contract``, ``reset()``, ``step(obs)``, such as
            :func:`~masq_deploy.reference.dagger.expert_policy`), used as it is and named by its ``name``.
    """
    if isinstance(policy, (str, Path)):
        from masq_deploy.runtime.onnx_policy import OnnxPolicy

        return OnnxPolicy.load(policy), str(policy)
    return policy, str(getattr(policy, "name", type(policy).__name__))


def evaluate_lockstep(policy_path: str | Path | Any, scenarios: Sequence[Scenario] = SCENARIOS, *,
                      robot: RobotConfig | None = None, progress: Callable[[str], None] | None = None,
                      start_pose: str = "lying", model: str | Path | None = None) -> EvalReport:
    """The scenario table with an exported policy on the deployed loop, in lockstep.

    Each scenario starts the fake robot at rest in ``start_pose`` and stands it up through the supervisor's STAND,
    as a session stands up a robot, then enters POLICY. From lying the feet grip the floor as the legs unfold, so
    STAND leaves the joints off the default pose; from standing they start at it.

    Args:
        policy_path: The ``.onnx`` file, or a policy object (:func:`load_policy`).
        scenarios: Which scenarios; the evaluator's table by default.
        robot: Robot config; "go2" when None.
        progress: Called with each finished scenario's name.
        start_pose: "lying" (as the robot is powered on, and as the HIL table's fake robot starts) or "standing".
        model: Another Go2 MJCF for the fake robot (joints matched by name, see
            :mod:`~masq_deploy.drivers.mujoco_sim.model_map`); the bundled one when None.

    Returns:
        The report; its notes give the start pose, the joints' offsets at POLICY entry and the model, when one
        is given.

    Raises:
        ConfigError: ``model`` cannot be loaded as a Go2.
    """
    robot = robot if robot is not None else load_robot_config("go2")
    policy, name = load_policy(policy_path)
    rows: list[Row] = []
    walls: dict[str, float] = {}
    traces: dict[str, Trace] = {}
    offsets: dict[str, np.ndarray] = {}
    for sc in scenarios:
        trace, rec, walls[sc.name] = run_lockstep_scenario(policy, sc, robot=robot, start_pose=start_pose,
                                                           model=model)
        if trace is not None:
            traces[sc.name] = trace
        if rec.entry_offset is not None:
            offsets[sc.name] = rec.entry_offset
        rows.extend(_score(robot, policy.contract, sc, trace, {}))
        if progress is not None:
            progress(sc.name)
    notes = [entry_note(start_pose, list(offsets.values()))]
    if model is not None:
        notes.append(model_note(model))
    return EvalReport(mode="lockstep", rows=rows, walls=walls, policy=name, traces=traces, notes=notes,
                      entry_offsets=offsets)
