"""The fixed-rate control loop: one object owns timing, from LowState in to LowCmd out.

Per tick (500 Hz on absolute deadlines): read -> estimate -> policy (every ``decimation`` ticks, in
POLICY) -> safety -> write -> telemetry. Each section is timed; a summary is printed on exit.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

from masq_deploy.config import RobotConfig
from masq_deploy.contract import PolicyContract
from masq_deploy.drivers.base import Driver, JointCommand, RobotState
from masq_deploy.errors import DriverError
from masq_deploy.runtime.clock import Clock, MonotonicClock
from masq_deploy.runtime.estimator import BodyEstimate, Estimator
from masq_deploy.runtime.gait import VELOCITY_COMMANDS, Commands, GaitClock
from masq_deploy.runtime.heading import HeadingHold, gaits_unknown, observes_yaw_command
from masq_deploy.runtime.observation import ActionDecoder, ObservationBuilder, ObsInputs
from masq_deploy.runtime.operator import OperatorInput, RemoteMapper
from masq_deploy.runtime.policy_thread import PolicyThread
from masq_deploy.runtime.timing import LoopTiming
from masq_deploy.runtime.velocity_hold import VelocityHold
from masq_deploy.safety.supervisor import Mode, Supervisor
from masq_deploy.telemetry.tap import TickRecord

log = logging.getLogger(__name__)
#: On a simulated clock, the longest a tick waits for the policy thread's step (wall s) before it counts as late.
POLICY_WAIT_S = 5.0


class Policy(Protocol):
    """What the loop runs (:class:`~masq_deploy.runtime.onnx_policy.OnnxPolicy`, or a test's stand-in)."""

    contract: PolicyContract

    def reset(self) -> None:
        """Forget the hidden state: the next step starts a new episode."""

    def step(self, obs: np.ndarray) -> np.ndarray:
        """Actions (num_agents, act_dim) for observations (num_agents, obs_dim)."""


class ControlLoop:
    """Runs a policy on a robot through the supervisor.

    Args:
        driver: A configured and activated driver.
        robot: The robot config.
        supervisor: The safety state machine (its policy gains should come from the contract).
        estimator: Turns each new state into what the policy observes of the trunk.
        policy: The policy, or None to only stand and sit.
        operator: Operator input shared with input threads.
        clock: Time source; a :class:`MonotonicClock` when None. Deadlines, watchdogs, the gait clock and telemetry
            run on it (a simulated clock in lockstep); each section's compute cost is measured on the wall clock.
        telemetry: Called with a :class:`~masq_deploy.telemetry.tap.TickRecord` per tick (the same object, refilled
            each tick); must not block.
        use_remote: Decode the Go2's wireless remote from LowState into operator input.
        on_tick: Called after each tick with the loop (for the autopilot and tests).
        halt_s: After :meth:`soft_stop` in POLICY, how long the policy walks at zero velocity before SIT (s).
        policy_thread: Step the policy on this started :class:`~masq_deploy.runtime.policy_thread.PolicyThread`
            (over ``policy``): its actions go out one tick after the observation (the first step after entering
            POLICY runs inline, so the supervisor has a target at once). None: inline, the same tick.
    """

    def __init__(
        self,
        driver: Driver,
        robot: RobotConfig,
        supervisor: Supervisor,
        estimator: Estimator,
        *,
        policy: Policy | None = None,
        operator: OperatorInput | None = None,
        clock: Clock | None = None,
        telemetry: Callable[[TickRecord], None] | None = None,
        use_remote: bool = False,
        on_tick: Callable[[ControlLoop], None] | None = None,
        halt_s: float = 1.0,
        policy_thread: PolicyThread | None = None,
    ) -> None:
        self.driver, self.robot, self.sup, self.estimator = driver, robot, supervisor, estimator
        self.policy = policy
        if policy_thread is not None and policy_thread.policy is not policy:
            raise ValueError("policy_thread must step the loop's own policy")
        self.worker = policy_thread
        #: Policy steps whose actions were not back on the tick after their observation, the ticks they were late
        #: by in all, and the steps not taken because the one before was still out (wall clock only: on a
        #: simulated clock the loop waits for them).
        self.policy_late_steps = 0
        self.policy_late_ticks = 0
        self.policy_skipped_steps = 0
        self._handed_at = 0.0
        self.operator = operator or OperatorInput()
        self.clock = clock or MonotonicClock()
        # Only a wall clock's loop must never wait for the policy thread; a simulated clock's waits (lockstep).
        self._wall = bool(getattr(self.clock, "wall", False))
        self.telemetry = telemetry
        self.on_tick = on_tick
        self.remote = RemoteMapper(self.operator) if use_remote else None
        self.period = 1.0 / robot.rates.command_hz
        self.timing = LoopTiming(self.period)
        self.tick_count = 0
        self.stop_event = threading.Event()
        self.state: RobotState | None = None
        self.estimate: BodyEstimate | None = None
        self.q_policy: np.ndarray | None = None
        #: Policy steps that produced targets, over the whole run.
        self.policy_steps = 0
        #: Whether this tick's policy step produced the targets it sends (for :attr:`on_tick`).
        self.stepped = False
        #: The LowState ``tick`` the newest applied step observed (with a policy thread, a tick before it went out).
        self.step_state_tick = -1
        self._obs_tick = -1
        self.operator_lost = False
        if policy is not None:
            c = policy.contract
            self.contract = c
            self.decimation = c.policy.ticks_per_step(robot.rates.command_hz)
            self.builder = ObservationBuilder(c, robot)
            self.decoder = ActionDecoder(c, robot)
            self.inputs = ObsInputs.zeros(c)
            self.gait = GaitClock(c)
            self.commands = Commands(c)
            self.commands.apply_gait(self.gait.gait)
            self.heading = HeadingHold(robot.heading, c.policy.dt)
            (x_lo, x_hi), (y_lo, y_hi) = (self.commands.bounds(n) for n in VELOCITY_COMMANDS[:2])
            self.velocity_hold = VelocityHold(robot.velocity, c.policy.dt, low=(x_lo, y_lo), high=(x_hi, y_hi))
            if observes_yaw_command(c) and (warning := gaits_unknown(robot.heading, c.gait.table)):
                log.warning(warning)
            self._actions = np.zeros((c.num_agents, c.act_dim), dtype=np.float32)
        self._epoch = 0
        self._policy_phase = 0
        self._last_seq = -1
        self._policy_ok = True
        self._late = False
        self._beyond: set[str] = set()
        self.halt_s = halt_s
        #: Why :meth:`soft_stop` was called (None: not stopping), and when the halt at zero velocity began.
        self.stop_reason: str | None = None
        self._halt_t0: float | None = None
        self._sit_asked = False
        self._prev_start: float | None = None
        self._record = TickRecord()
        # An estimator that follows the gait schedule (contacts without foot sensors) is told which loop it runs in.
        if (bind := getattr(estimator, "bind", None)) is not None:
            bind(self)

    # ---- policy -----------------------------------------------------------------------------------
    def _enter_policy(self, tick: int) -> None:
        """Fresh hidden state, zero action history, empty observation history, gait clock at 0, first step on this
        tick."""
        if self.worker is not None:
            self.worker.discard()
        if self.worker is None or not self.worker.busy:  # a busy thread's step is skipped, or faults as a stall
            self.policy.reset()
        self.builder.reset()
        self.inputs.last_action[:] = 0.0
        self.inputs.last_last_action[:] = 0.0
        self.gait.reset()
        self.heading.reset()
        self.velocity_hold.reset()
        self._policy_phase = tick % self.decimation
        self.q_policy = None
        log.info("policy started (hidden state reset)")

    def _policy_step(self, now: float) -> None:
        w = self.worker
        if w is not None and w.busy:
            # The step before is still out (within the state timeout, or it would have faulted): this one is not
            # taken, and the previous targets hold until that one is back.
            self.policy_skipped_steps += 1
            return
        obs = self._observe()
        if obs is None:
            return
        if w is None or self.q_policy is None:
            self._act(self.policy.step(obs))
        else:
            w.submit(obs)
            self._handed_at = now

    def _take_actions(self, now: float) -> None:
        """A policy thread's actions, on the first tick they are back (wall clock) or the tick after the hand-over
        (simulated clock, which waited for them). A step out for longer than the state timeout is a stalled policy:
        the robot would walk on targets older than the loop allows its states to be."""
        w = self.worker
        if self.sup.mode is not Mode.POLICY:
            w.discard()
        elif (actions := w.poll()) is not None:
            self._act(actions)
        else:
            self.policy_late_ticks += 1
            if not self._late:
                self._late = True
                self.policy_late_steps += 1
                self.sup.note("policy_late", "the policy's actions were not back on the tick after their "
                              "observation: the previous targets hold", throttle=True)
            # A microsecond of slack: the clock's instants are sums of float periods.
            if (age := now - self._handed_at) > self.robot.safety.state_timeout_s + 1e-6:
                self._policy_ok = False
                self.sup.fault("policy_stall", f"the policy step handed over {age * 1e3:.1f} ms ago has not "
                               f"returned (limit {self.robot.safety.state_timeout_s * 1e3:.0f} ms)", self.state.q)

    def _observe(self) -> np.ndarray | None:
        """This policy step's observation, or None (``_policy_ok`` false) when it holds NaN or Inf."""
        x, est, st = self.inputs, self.estimate, self.state
        snap = self.operator.snapshot()
        if snap.gait and snap.gait != self.gait.gait:
            try:
                self.gait.set_gait(snap.gait)
                self.commands.apply_gait(snap.gait)
            except ValueError as exc:
                log.warning("%s", exc)
                self.operator.set_gait(self.gait.gait)
        halted = self.operator_lost or self.stop_reason is not None
        vx, vy, wz = (0.0, 0.0, 0.0) if halted else (snap.vx, snap.vy, snap.wz)
        beyond = self.commands.beyond_range(vx, vy, wz)
        if beyond.keys() != self._beyond:
            # Once each time the operator's command leaves the policy's ranges (the heading hold's own
            # correction is clipped too, but is not the operator's doing).
            for name in beyond.keys() - self._beyond:
                v, lo, hi = beyond[name]
                log.warning("command %s %.2f is beyond the policy's range [%g, %g]: clipped to %g", name, v, lo, hi,
                            min(max(v, lo), hi))
            self._beyond = set(beyond)
        if halted:
            self.velocity_hold.reset()  # a halt is the operator's zero, no correction on it
        else:
            v = est.base_lin_vel
            vx, vy = self.velocity_hold.update(vx, vy, (float(v[0]), float(v[1])), self.gait.gait)
        self.commands.set_velocity(vx, vy, self.heading.update(float(st.rpy[2]), wz, self.gait.gait))
        x.q[:] = st.q
        x.dq[:] = st.dq
        x.projected_gravity[:] = est.projected_gravity
        x.base_ang_vel[:] = est.base_ang_vel
        x.base_lin_vel[:] = est.base_lin_vel
        x.commands[:] = self.commands.values
        x.director[:] = self.gait.director()
        obs = self.builder.build(x)
        # A sum in float64 is NaN or Inf exactly when an element is (float32 values cannot overflow it).
        if not math.isfinite(obs.sum(dtype=np.float64)):
            self._policy_ok = False
            return None
        self._late = False
        self._obs_tick = st.tick
        return obs

    def _act(self, actions: np.ndarray) -> None:
        """Targets from one step's actions; the action history and the gait clock move on."""
        x = self.inputs
        if not math.isfinite(actions.sum(dtype=np.float64)):
            self._policy_ok = False
            return
        self._policy_ok = True
        self.stepped = True
        self.step_state_tick = self._obs_tick
        self.policy_steps += 1
        self._actions[:] = actions
        self.q_policy = self.decoder.decode(self._actions)  # clips self._actions, which is then fed back
        # The previous action becomes the one before it by swapping the two arrays (nothing keeps either).
        x.last_last_action, x.last_action = x.last_action, x.last_last_action
        x.last_action[:] = self._actions
        self.gait.advance()

    # ---- one tick ---------------------------------------------------------------------------------
    def tick(self, deadline: float) -> None:
        """Run one tick whose nominal start is ``deadline``."""
        clk, wall = self.clock, time.perf_counter
        if self.worker is not None and not self._wall and self.worker.busy:
            # Lockstep: the actions are taken on the tick after their observation, whatever the host's speed.
            self.worker.wait(POLICY_WAIT_S)
        start = clk.now()
        w0 = wall()
        k = self.tick_count

        self.state = st = self.driver.read()
        link_fault = self.driver.fault()
        t1 = wall()

        if st.seq != self._last_seq:
            self.estimate = self.estimator.update(st)
            self._last_seq = st.seq
            if self.remote is not None:
                self.remote.update(st.wireless_remote, start)
        t2 = wall()

        for reason in self.operator.pop_estops():
            self.sup.estop(reason)
        for action, reason in self.operator.pop_requests(start):
            self.sup.request(action, reason)
        self.sup.apply_requests(start, st)
        if link_fault is not None:
            self.sup.fault("driver_fault", link_fault, st.q)
        # The state's age is measured after a fresh read, so a tick that hung (a flood, a slow graph, a blocked
        # call) would pass for a fresh one: the gap since the previous tick began is judged too.
        if self._prev_start is not None and start - self._prev_start > self.robot.safety.state_timeout_s:
            self.sup.fault(
                "loop_stall",
                f"{(start - self._prev_start) * 1e3:.1f} ms since the previous tick began "
                f"(limit {self.robot.safety.state_timeout_s * 1e3:.0f} ms)",
                st.q,
            )
        self._prev_start = start
        self._check_operator(start)
        if self.stop_reason is None and (why := self.sup.health_stop) is not None:
            self.soft_stop(why)
        if self.stop_reason is not None:
            self._advance_stop(start)

        self.stepped = False
        if self.worker is not None and self.worker.pending:
            self._take_actions(start)
        if self.policy is not None:
            if self.sup.policy_epoch != self._epoch:
                self._epoch = self.sup.policy_epoch
                self._enter_policy(k)
            if self.sup.mode is Mode.POLICY and (k - self._policy_phase) % self.decimation == 0:
                self._policy_step(start)
        t3 = wall()

        cmd = self.sup.tick(
            start,
            st,
            state_age=start - st.stamp,
            q_policy=self.q_policy,
            policy_ok=self._policy_ok,
            tick_late_s=start - deadline,
        )
        if self.sup.mode is not Mode.POLICY:
            self._policy_ok = True
        t4 = wall()

        sent = self.driver.write(cmd)
        t5 = wall()

        if self.telemetry is not None:
            self.telemetry(self._fill_record(start, sent))
        if self.on_tick is not None:
            self.on_tick(self)
        end = wall()
        # Sections in LoopTiming's order: read, estimate, policy, safety, write, telemetry.
        if self.timing.record(deadline, start, clk.now(), end - w0, (t1 - w0, t2 - t1, t3 - t2, t4 - t3, t5 - t4,
                                                                      end - t5)):
            self.sup.note("overrun", f"tick {k} took {(end - w0) * 1e3:.2f} ms", throttle=True)
        self.tick_count += 1

    # ---- stopping -------------------------------------------------------------------------------
    def soft_stop(self, reason: str) -> None:
        """Stop the way a person would: out of POLICY the velocity command goes to zero and the policy walks
        to a halt for ``halt_s``, then SIT; from STAND straight to SIT. Faults still latch DAMPING at once.

        Call from the control thread (``until``, ``on_tick``) or a signal handler of its thread; repeated calls
        keep the first reason.
        """
        if self.stop_reason is None:
            self.stop_reason = reason

    @property
    def stopping(self) -> bool:
        """True once :meth:`soft_stop` was called."""
        return self.stop_reason is not None

    def _advance_stop(self, now: float) -> None:
        mode = self.sup.mode
        if self._sit_asked or mode in (Mode.SIT, Mode.PASSIVE, Mode.DAMPING):
            return
        if mode is Mode.POLICY:
            if self._halt_t0 is None:
                self._halt_t0 = now
                self.sup.note("stopping", f"{self.stop_reason}: velocity command zero for {self.halt_s:g} s, then SIT")
            if now - self._halt_t0 < self.halt_s:
                return
        self.sup.request("sit", self.stop_reason)
        self._sit_asked = True

    def _check_operator(self, now: float) -> None:
        if not self.operator.streaming:
            return
        heard = self.operator.snapshot().last_heard
        lost = heard is None or now - heard > self.robot.safety.operator_timeout_s
        if lost and not self.operator_lost and self.sup.mode is Mode.POLICY:
            self.sup.note(
                "operator_lost",
                f"no operator input for more than {self.robot.safety.operator_timeout_s} s: "
                "velocity command set to zero",
            )
        self.operator_lost = lost

    def _fill_record(self, now: float, sent: JointCommand) -> TickRecord:
        rec = self._record
        rec.t, rec.tick, rec.mode = now, self.tick_count, self.sup.mode.value
        rec.state, rec.estimate, rec.cmd = self.state, self.estimate, sent
        rec.health_level = int(self.sup.health.level)
        if self.policy is not None:
            rec.velocity = self.commands.velocity()
            rec.gait = self.gait.gait
            rec.expected_stance = self.gait.stance_now
            rec.phases = self.gait.phases_now
        return rec

    # ---- the loop ---------------------------------------------------------------------------------
    def run(self, *, duration_s: float | None = None, until: Callable[[], bool] | None = None) -> None:
        """Tick on absolute deadlines until :meth:`stop`, ``until()`` is true, or ``duration_s`` has passed.

        A driver error damps (through the supervisor's fault path, then the driver's deactivate) and is
        raised again.
        """
        clk = self.clock
        # The schedule starts at the first instant the clock lets the loop act: at once on a wall clock; on a
        # simulated one, the first tick the loop has not answered yet (activation's command answered the current one).
        clk.sleep_until(clk.now())
        t0 = clk.now()
        k = 0
        try:
            while not self.stop_event.is_set():
                deadline = t0 + k * self.period
                if duration_s is not None and deadline - t0 >= duration_s:
                    break
                clk.sleep_until(deadline)
                self.tick(deadline)
                k += 1
                if until is not None and until():
                    break
                # After a long stall (a debugger, a swapped-out process), start a new schedule rather
                # than firing a burst of late ticks.
                if clk.now() - (t0 + k * self.period) > 50 * self.period:
                    t0 = clk.now() - k * self.period
                    self.sup.note("resync", "loop fell more than 50 ticks behind; schedule restarted")
        except DriverError as exc:
            log.error("driver failed: %s", exc)
            q = self.state.q if self.state is not None else np.zeros(12)
            self.sup.fault("driver_error", str(exc), q)
            raise

    def stop(self) -> None:
        """End :meth:`run` after the current tick (any thread, or a signal handler)."""
        self.stop_event.set()
