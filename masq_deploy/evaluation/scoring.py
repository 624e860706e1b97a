"""Recording and scoring a scenario run on the deployed loop, and the report of a table of them.

A :class:`TraceRecorder` takes what the robot side measured each tick (the estimated velocity, contacts from the
LowState foot forces, the stance the gait clock asked for) beside the simulator's ground truth, and gives the
scenario's :class:`~masq_deploy.evaluation.scenarios.Trace`; :func:`score_rows` scores it. The lockstep table
(:mod:`masq_deploy.evaluation.lockstep`) and the one over DDS (:mod:`masq_deploy.evaluation.hil`) both report
through :class:`EvalReport`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from masq_deploy.config import RobotConfig
from masq_deploy.contract import PolicyContract
from masq_deploy.drivers.mujoco_sim.command_latency import CommandLatency
from masq_deploy.drivers.mujoco_sim.physics import CONTACT_FORCE_N, quat_to_rpy
from masq_deploy.evaluation.scenarios import SCHEDULE_WARMUP_S, Row, Scenario, Trace, format_table, score_scenario
from masq_deploy.joints import JointMap
from masq_deploy.runtime.loop import ControlLoop
from masq_deploy.safety.supervisor import Mode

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
        """The scenario's :class:`Trace` over ``duration_s`` of POLICY, at the ground truth's samples.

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
                     expected_stance=np.stack([self._ticks[i][3] for i in idx]), wall_s=wall_s)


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
    #: (:class:`~masq_deploy.drivers.mujoco_sim.command_latency.CommandLatency`; HIL only).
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


def score_rows(sc: Scenario, trace: Trace | None, extra: dict[str, float]) -> list[Row]:
    """The scenario's metric rows (failed rows when there is no trace), then the estimator and push rows.

    Args:
        sc: The scenario.
        trace: Its recorded trace; None when POLICY never started.
        extra: ``push_at_s``, the push's measured start after POLICY entry, where the run measured it (HIL).
    """
    if trace is None:
        return [Row(scenario=sc.name, metric=m, value=float("nan"), target="no POLICY phase recorded", passed=False)
                for m in sc.metrics]
    rows = score_scenario(trace, sc)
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
