"""Lockstep evaluation of a walking controller on the MuJoCo fake Go2, through the deployed policy's interface.

Each scenario starts from the standing pose, holds the default pose for a settle second, then runs the
controller at the policy rate (50 Hz) while the motors run PD at the command rate (500 Hz) on the held targets.
The controller sees only what a deployed policy sees: joint q/dq, the :class:`StateEstimator`'s projected
gravity, angular velocity and estimated linear velocity, the velocity command and the :class:`GaitClock`'s
phases. The ground truth (:meth:`Go2Sim.ground_truth`) is used only to score.

A controller is any object with the :meth:`GaitController.act` signature, or a callable with that signature;
its motor gains come from its ``kp``/``kd`` attributes ((12,) SDK order) when it has them, else from the
contract's ``action.kp``/``action.kd``.

Run ``python -m masq_deploy.reference.evaluate --controller expert`` to print the scenario table.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import math
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from masq_deploy.config import RobotConfig, load_robot_config
from masq_deploy.contract import PolicyContract
from masq_deploy.drivers.base import JointCommand, RobotState
from masq_deploy.drivers.mujoco_sim.physics import Go2Sim, SimFaults, quat_to_rpy
from masq_deploy.joints import JointMap
from masq_deploy.runtime.estimator import StateEstimator
from masq_deploy.runtime.gait import GaitClock

#: Trunk height (m) below which the robot counts as fallen.
FALL_HEIGHT_M = 0.18
#: |roll| or |pitch| (rad) beyond which the robot counts as fallen.
FALL_TILT_RAD = 0.6
#: Seconds at the default pose before the controller starts.
SETTLE_S = 1.0
#: Seconds of walking left out of the contact-schedule score: the first steps from a standstill.
SCHEDULE_WARMUP_S = 1.0


@dataclasses.dataclass(kw_only=True)
class Push:
    """A push on the trunk during a scenario."""

    #: Time after the controller starts (s).
    at_s: float
    #: Force in the world frame (N).
    force: tuple[float, float, float]
    #: How long it acts (s).
    duration_s: float


@dataclasses.dataclass(kw_only=True)
class Scenario:
    """One evaluation run and the metrics it is scored on."""

    name: str
    #: Gait name in the contract's gait table.
    gait: str = "trot"
    #: (vx, vy, wz) command (m/s, m/s, rad/s), body frame.
    command: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: Walking time after the settle (s).
    duration_s: float = 10.0
    pushes: tuple[Push, ...] = ()
    #: Metric names scored for this scenario, each a key of :data:`METRICS`.
    metrics: tuple[str, ...] = ("min_height", "max_tilt")
    #: Command ticks between the loop sending a command and the motors acting on it, in lockstep. Over DDS the
    #: link has a latency of its own, so the HIL table leaves such scenarios out.
    delay_ticks: int = 0


@dataclasses.dataclass(kw_only=True)
class EvalOptions:
    """Disturbances for robustness runs (the DAgger phase); the defaults disturb nothing."""

    #: Std of the sensor noise, as :attr:`SimFaults.sensor_noise_std` (scaled per sensor).
    sensor_noise_std: float = 0.0
    #: Delay between a state and the estimator seeing it (s), rounded to command ticks.
    latency_s: float = 0.0
    #: Magnitude of random horizontal pushes (N); 0 disables them.
    random_push_n: float = 0.0
    #: Mean time between random pushes (s).
    random_push_every_s: float = 2.0
    #: Duration of each random push (s).
    random_push_s: float = 0.1
    #: Seed of the noise and of the random pushes.
    seed: int = 0


@dataclasses.dataclass(kw_only=True)
class Row:
    """One scored metric of one scenario."""

    scenario: str
    metric: str
    value: float
    #: The target as text, e.g. ">= 4.0".
    target: str
    passed: bool


@dataclasses.dataclass(kw_only=True)
class Trace:
    """What one run recorded, one row per command tick after the settle."""

    #: (T,) time since the controller started (s).
    time: np.ndarray
    #: (T, 3) trunk position (m), world frame.
    base_pos: np.ndarray
    #: (T, 3) roll, pitch and unwrapped yaw (rad).
    rpy: np.ndarray
    #: (T, 3) estimated body velocity (m/s), body frame, as the controller saw it.
    est_lin_vel: np.ndarray
    #: (T, 3) true body velocity (m/s), body frame.
    true_lin_vel: np.ndarray
    #: (T, 4) bool true foot contacts, the contract's leg order.
    contact: np.ndarray
    #: (T, 4) bool stance the gait clock expects, the contract's leg order.
    expected_stance: np.ndarray
    #: (T, 4, 3) foot sphere centres (m), world frame, the contract's leg order.
    foot_pos: np.ndarray
    #: Wall-clock seconds the run took, settle included.
    wall_s: float


Metric = Callable[[Trace, Scenario], tuple[float, str, bool]]
#: Metric name -> function (trace, scenario) -> (value, target text, passed).
METRICS: dict[str, Metric] = {}


def _metric(name: str) -> Callable[[Metric], Metric]:
    def deco(fn: Metric) -> Metric:
        METRICS[name] = fn
        return fn

    return deco


def is_down(height: Any, rpy: Any) -> Any:
    """The fall test: the trunk down to :data:`FALL_HEIGHT_M` or tilted to :data:`FALL_TILT_RAD` (roll or pitch).

    Args:
        height: Trunk height (m): one sample, or an array of them.
        rpy: Roll, pitch, yaw (rad): shape (3,), or (..., 3) beside ``height``.

    Returns:
        A bool per sample (a numpy bool for one sample).
    """
    tilt = np.abs(np.asarray(rpy, dtype=np.float64)[..., :2]).max(axis=-1)
    return (np.asarray(height) <= FALL_HEIGHT_M) | (tilt >= FALL_TILT_RAD)


def fall_time(trace: Trace) -> float | None:
    """Time (s) of the first sample that :func:`is_down`; None when none was."""
    hits = np.flatnonzero(is_down(trace.base_pos[:, 2], trace.rpy))
    return float(trace.time[hits[0]]) if len(hits) else None


def fell(trace: Trace) -> bool:
    """Whether the trunk ever got down to :data:`FALL_HEIGHT_M` or tilted to :data:`FALL_TILT_RAD` (roll or pitch)."""
    return fall_time(trace) is not None


@_metric("min_height")
def _min_height(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    low = float(trace.base_pos[:, 2].min())
    return low, f"> {FALL_HEIGHT_M} m (trunk, lowest)", low > FALL_HEIGHT_M


@_metric("max_tilt")
def _max_tilt(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    tilt = float(np.abs(trace.rpy[:, :2]).max())
    return tilt, f"< {FALL_TILT_RAD} rad (|roll|, |pitch|, largest)", tilt < FALL_TILT_RAD


def _displacement_body0(trace: Trace) -> np.ndarray:
    """(2,) trunk displacement over the run in the start heading's frame (forward, left) (m)."""
    d = trace.base_pos[-1, :2] - trace.base_pos[0, :2]
    yaw = trace.rpy[0, 2]
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


@_metric("forward_4m")
def _forward(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    fwd = float(_displacement_body0(trace)[0])
    return fwd, ">= 4.0 m", fwd >= 4.0 and not fell(trace)


@_metric("lateral_drift")
def _lateral(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    lat = float(abs(_displacement_body0(trace)[1]))
    return lat, "<= 0.5 m", lat <= 0.5


@_metric("drift")
def _drift(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    d = float(np.linalg.norm(trace.base_pos[-1, :2] - trace.base_pos[0, :2]))
    return d, "<= 0.2 m", d <= 0.2 and not fell(trace)


@_metric("heading")
def _heading(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    want = scenario.command[2] * scenario.duration_s
    got = float(trace.rpy[-1, 2] - trace.rpy[0, 2])
    lo, hi = sorted((0.75 * want, 1.25 * want))
    return got, f"{want:.2f} rad +- 25 %", lo <= got <= hi and not fell(trace)


@_metric("forward_info")
def _forward_info(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    fwd = float(_displacement_body0(trace)[0])
    want = scenario.command[0] * scenario.duration_s
    return fwd, f"> 0 m (commanded {want:.1f})", fwd > 0.0


@_metric("tracking")
def _tracking(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    """Distance along the one commanded axis (forward or left, start heading's frame) against the commanded."""
    axis = 0 if scenario.command[0] else 1
    got = float(_displacement_body0(trace)[axis])
    want = scenario.command[axis] * scenario.duration_s
    name = (("backward", "forward"), ("right", "left"))[axis][want > 0]
    passed = got * want > 0 and abs(got) >= 0.5 * abs(want) and not fell(trace)
    return got, f"{name} >= 50 % of {abs(want):.1f} m", passed


@_metric("schedule")
def _schedule(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    keep = trace.time >= SCHEDULE_WARMUP_S
    agree = float((trace.contact[keep] == trace.expected_stance[keep]).mean())
    return agree, ">= 0.80", agree >= 0.80


@_metric("vel_estimate")
def _velocity_error(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    keep = trace.time >= SCHEDULE_WARMUP_S
    err = float(np.abs(trace.est_lin_vel[keep, :2] - trace.true_lin_vel[keep, :2]).mean())
    return err, "<= 0.1 m/s (mean |estimate - truth|, x and y)", err <= 0.1


#: The standard scenario table.
_FALL = ("min_height", "max_tilt")
SCENARIOS: tuple[Scenario, ...] = (
    Scenario(name="trot_0.5", gait="trot", command=(0.5, 0.0, 0.0),
             metrics=("forward_4m", "lateral_drift", *_FALL, "vel_estimate")),
    Scenario(name="zero", gait="trot", command=(0.0, 0.0, 0.0), metrics=("drift", *_FALL)),
    Scenario(name="yaw_0.5", gait="trot", command=(0.0, 0.0, 0.5), metrics=("heading", *_FALL)),
    Scenario(name="trot_0.3", gait="trot", command=(0.3, 0.0, 0.0), metrics=(*_FALL, "schedule", "forward_info")),
    Scenario(name="pace_0.3", gait="pace", command=(0.3, 0.0, 0.0), metrics=(*_FALL, "forward_info")),
    Scenario(name="bound_0.3", gait="bound", command=(0.3, 0.0, 0.0), metrics=(*_FALL, "forward_info")),
    Scenario(name="pronk_0.3", gait="pronk", command=(0.3, 0.0, 0.0), metrics=(*_FALL, "forward_info")),
    Scenario(name="push_30N", gait="trot", command=(0.5, 0.0, 0.0),
             pushes=(Push(at_s=4.0, force=(0.0, 30.0, 0.0), duration_s=0.1),), metrics=(*_FALL, "lateral_drift")),
    # The edges of the trained command ranges, one axis at a time.
    Scenario(name="trot_0.8", gait="trot", command=(0.8, 0.0, 0.0), metrics=("tracking", *_FALL)),
    Scenario(name="trot_1.0", gait="trot", command=(1.0, 0.0, 0.0), metrics=("tracking", *_FALL)),
    Scenario(name="back_0.5", gait="trot", command=(-0.5, 0.0, 0.0), metrics=("tracking", *_FALL)),
    Scenario(name="left_0.3", gait="trot", command=(0.0, 0.3, 0.0), metrics=("tracking", *_FALL)),
    Scenario(name="right_0.3", gait="trot", command=(0.0, -0.3, 0.0), metrics=("tracking", *_FALL)),
    Scenario(name="yaw_1.0", gait="trot", command=(0.0, 0.0, 1.0), metrics=("heading", *_FALL)),
    Scenario(name="yaw_-1.0", gait="trot", command=(0.0, 0.0, -1.0), metrics=("heading", *_FALL)),
    # A fast trot with the motors 3 ticks (6 ms) behind, the most the training draws: a student that
    # walked trot_0.8 in lockstep but fell there with 2 ticks of latency fell in HIL as well.
    Scenario(name="trot_0.8_lag", gait="trot", command=(0.8, 0.0, 0.0), delay_ticks=3, metrics=("tracking", *_FALL)),
)
#: The scenarios the HIL table runs: those without an added latency.
HIL_SCENARIOS: tuple[Scenario, ...] = tuple(sc for sc in SCENARIOS if not sc.delay_ticks)


class _Adapter:
    """Calls a controller object's ``act`` or a bare callable, with the same keyword arguments."""

    def __init__(self, controller: Any) -> None:
        self.fn = controller.act if hasattr(controller, "act") else controller
        self.reset = getattr(controller, "reset", lambda: None)
        if not callable(self.fn):
            raise TypeError(f"a controller needs an act() method or must be callable, got {type(controller).__name__}")


class LockstepEvaluator:
    """Runs scenarios on a lockstep :class:`Go2Sim` and scores them.

    Args:
        robot: Robot config; "go2" when None.
        contract: Policy contract (gait table, leg order, policy dt, default gains); the default one when None.
        options: Disturbances; none when None.
    """

    def __init__(self, robot: RobotConfig | None = None, contract: PolicyContract | None = None,
                 options: EvalOptions | None = None) -> None:
        self.robot = robot if robot is not None else load_robot_config("go2")
        self.contract = contract if contract is not None else PolicyContract()
        self.options = options if options is not None else EvalOptions()
        self.joints = JointMap.build(self.robot, self.contract)
        self.decimation = self.contract.policy.ticks_per_step(self.robot.rates.command_hz)

    def _gains(self, controller: Any) -> tuple[np.ndarray, np.ndarray]:
        kp, kd = getattr(controller, "kp", None), getattr(controller, "kd", None)
        if kp is None:
            kp = self.joints.to_sdk(np.asarray(self.contract.joint_values("kp"), dtype=np.float64))
        if kd is None:
            kd = self.joints.to_sdk(np.asarray(self.contract.joint_values("kd"), dtype=np.float64))
        return np.asarray(kp, dtype=np.float64).reshape(12), np.asarray(kd, dtype=np.float64).reshape(12)

    def run(self, controller: Any, scenario: Scenario,
            recorder: Callable[[dict[str, Any]], None] | None = None) -> Trace:
        """Run one scenario.

        Args:
            controller: An object with ``act(...)`` (see :meth:`GaitController.act`) or such a callable.
            scenario: What to run.
            recorder: Called once per policy step with a dict of copies: the controller's inputs (the keyword
                arguments of ``act``), ``time`` (s since the controller started) and its output ``q_des``. To label
                a student's run with the expert, call the expert's ``act(**inputs)`` on every step's dict (the
                expert keeps a plan from step to step, so it must see every step).

        Returns:
            The run's :class:`Trace`.
        """
        opts = self.options
        wall0 = time.perf_counter()
        ctl = _Adapter(controller)
        kp, kd = self._gains(controller)
        faults = SimFaults(sensor_noise_std=opts.sensor_noise_std)
        sim = Go2Sim(self.robot, faults=faults, seed=opts.seed)
        sim.reset("standing")
        from masq_deploy.reference.dagger import DelayedSimDriver

        driver = DelayedSimDriver(self.robot, sim, clock=lambda: sim.time, delay_ticks=scenario.delay_ticks)
        # The driver goes passive on every way out, a controller's exception included.
        try:
            driver.configure()
            driver.activate()
            tick_dt = 1.0 / self.robot.rates.command_hz
            est = StateEstimator(self.robot, dt=tick_dt)
            delay = round(opts.latency_s / tick_dt)
            history: collections.deque[RobotState] = collections.deque(maxlen=delay + 1)
            rng = np.random.default_rng(opts.seed + 1)

            cmd = JointCommand(q=np.asarray(self.robot.joints.default_pos, dtype=np.float64).copy(), kp=kp, kd=kd)

            def tick() -> None:
                driver.write(cmd)
                history.append(driver.read().copy())
                est.update(history[0])

            for _ in range(round(SETTLE_S / tick_dt)):
                tick()

            clock = GaitClock(self.contract, scenario.gait)
            clock.reset()
            ctl.reset()
            leg_sdk = self.joints.leg_policy_to_sdk
            n_steps = round(scenario.duration_s / self.contract.policy.dt)
            n_ticks = n_steps * self.decimation
            rec_t = np.empty(n_ticks)
            rec_pos = np.empty((n_ticks, 3))
            rec_rpy = np.empty((n_ticks, 3))
            rec_est = np.empty((n_ticks, 3))
            rec_true = np.empty((n_ticks, 3))
            rec_contact = np.empty((n_ticks, 4), dtype=bool)
            rec_expect = np.empty((n_ticks, 4), dtype=bool)
            rec_feet = np.empty((n_ticks, 4, 3))
            foot_geoms = np.asarray(sim.map.foot_geoms)[leg_sdk]
            pushes = sorted(scenario.pushes, key=lambda p: p.at_s)
            next_random = rng.exponential(opts.random_push_every_s) if opts.random_push_n > 0.0 else math.inf
            yaw_prev, yaw_turns = None, 0.0
            command = tuple(float(c) for c in scenario.command)
            spec = self.contract.gait.table[scenario.gait]
            k = 0
            for step in range(n_steps):
                t = step * self.contract.policy.dt
                while pushes and pushes[0].at_s <= t:
                    p = pushes.pop(0)
                    sim.push(p.force, p.duration_s)
                if t >= next_random:
                    ang = rng.uniform(0.0, 2.0 * math.pi)
                    sim.push((opts.random_push_n * math.cos(ang), opts.random_push_n * math.sin(ang), 0.0),
                             opts.random_push_s)
                    next_random = t + rng.exponential(opts.random_push_every_s)
                state = history[0]
                e = est.estimate
                inputs = {
                    "q": state.q.copy(), "dq": state.dq.copy(), "projected_gravity": e.projected_gravity.copy(),
                    "base_ang_vel": e.base_ang_vel.copy(), "base_lin_vel": e.base_lin_vel.copy(), "command": command,
                    "phases": clock.phases(), "duration": spec.duration, "frequency": spec.frequency,
                }
                q_des = np.asarray(ctl.fn(**inputs), dtype=np.float64)
                if recorder is not None:
                    recorder({**inputs, "time": t, "q_des": q_des.copy()})
                cmd.q[:] = q_des
                expected = clock.expected_stance()
                for _ in range(self.decimation):
                    tick()
                    gt = sim.ground_truth()
                    rpy = quat_to_rpy(gt.base_quat)
                    if yaw_prev is not None:
                        jump = rpy[2] - yaw_prev
                        yaw_turns -= 2.0 * math.pi * round(jump / (2.0 * math.pi))
                    yaw_prev = rpy[2]
                    rpy[2] += yaw_turns
                    rec_t[k] = t + (k % self.decimation + 1) * tick_dt
                    rec_pos[k] = gt.base_pos
                    rec_rpy[k] = rpy
                    rec_est[k] = est.estimate.base_lin_vel
                    rec_true[k] = gt.lin_vel_body
                    rec_contact[k] = gt.foot_contact[leg_sdk]
                    rec_expect[k] = expected
                    rec_feet[k] = sim.data.geom_xpos[foot_geoms]
                    k += 1
                clock.advance()
        finally:
            driver.shutdown()
        return Trace(time=rec_t, base_pos=rec_pos, rpy=rec_rpy, est_lin_vel=rec_est, true_lin_vel=rec_true,
                     contact=rec_contact, expected_stance=rec_expect, foot_pos=rec_feet,
                     wall_s=time.perf_counter() - wall0)

    def score(self, trace: Trace, scenario: Scenario) -> list[Row]:
        """Score a trace on the scenario's metrics."""
        rows = []
        for name in scenario.metrics:
            if name not in METRICS:
                raise ValueError(f"unknown metric {name!r}; known: {', '.join(sorted(METRICS))}")
            value, target, passed = METRICS[name](trace, scenario)
            rows.append(Row(scenario=scenario.name, metric=name, value=value, target=target, passed=passed))
        return rows

    def evaluate(self, controller: Any, scenarios: Sequence[Scenario] = SCENARIOS,
                 verbose: bool = False) -> tuple[list[Row], dict[str, float]]:
        """Run and score scenarios.

        Args:
            controller: See :meth:`run`.
            scenarios: Which scenarios; the standard table by default.
            verbose: Print each scenario's rows as it finishes.

        Returns:
            The rows of every scenario, and each scenario's wall-clock time (s).
        """
        rows: list[Row] = []
        walls: dict[str, float] = {}
        for sc in scenarios:
            trace = self.run(controller, sc)
            got = self.score(trace, sc)
            walls[sc.name] = trace.wall_s
            rows.extend(got)
            if verbose:
                print(format_table(got, {sc.name: trace.wall_s}), flush=True)
        return rows, walls


def format_table(rows: Sequence[Row], walls: dict[str, float] | None = None) -> str:
    """The rows as a fixed-width text table; a wall-time column when ``walls`` is given."""
    head = f"{'scenario':<11} {'metric':<15} {'value':>9}  {'target':<46} {'pass':<4}"
    if walls is not None:
        head += "  wall s"
    lines = [head, "-" * len(head)]
    last = None
    for r in rows:
        line = f"{r.scenario:<11} {r.metric:<15} {r.value:>9.3f}  {r.target:<46} {'yes' if r.passed else 'NO':<4}"
        if walls is not None:
            line += f"  {walls.get(r.scenario, float('nan')):6.2f}" if r.scenario != last else ""
        last = r.scenario
        lines.append(line)
    return "\n".join(lines)


#: Controller name -> factory (robot, contract) -> controller, for the command line.
CONTROLLERS: dict[str, Callable[[RobotConfig, PolicyContract], Any]] = {}


def register_controller(name: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Register a controller factory under a command-line name."""

    def deco(factory: Callable[..., Any]) -> Callable[..., Any]:
        CONTROLLERS[name] = factory
        return factory

    return deco


@register_controller("expert")
def _expert(robot: RobotConfig, contract: PolicyContract) -> Any:
    from masq_deploy.reference.gait_controller import GaitController

    return GaitController(robot, contract)


@register_controller("stand")
def _stand(robot: RobotConfig, contract: PolicyContract) -> Any:
    default = np.asarray(robot.joints.default_pos, dtype=np.float64)
    return lambda **_: default


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: run the scenario table for a named controller and print it; non-zero if a row fails."""
    parser = argparse.ArgumentParser(prog="python -m masq_deploy.reference.evaluate",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--controller", default="expert", help=f"one of {', '.join(sorted(CONTROLLERS))}")
    parser.add_argument("--scenario", action="append", help="run only these scenarios (repeatable)")
    parser.add_argument("--noise", type=float, default=0.0, help="sensor noise std (SimFaults units)")
    parser.add_argument("--latency", type=float, default=0.0, help="state latency (s)")
    parser.add_argument("--random-push", type=float, default=0.0, help="random horizontal push magnitude (N)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.controller not in CONTROLLERS:
        print(f"unknown controller {args.controller!r}; known: {', '.join(sorted(CONTROLLERS))}", file=sys.stderr)
        return 2
    table = {sc.name: sc for sc in SCENARIOS}
    names = args.scenario or list(table)
    unknown = [n for n in names if n not in table]
    if unknown:
        print(f"unknown scenario(s) {unknown}; known: {', '.join(table)}", file=sys.stderr)
        return 2
    robot = load_robot_config("go2")
    contract = PolicyContract()
    opts = EvalOptions(sensor_noise_std=args.noise, latency_s=args.latency, random_push_n=args.random_push,
                       seed=args.seed)
    evaluator = LockstepEvaluator(robot, contract, opts)
    controller = CONTROLLERS[args.controller](robot, contract)
    rows, walls = evaluator.evaluate(controller, [table[n] for n in names])
    print(format_table(rows, walls))
    failed = sum(not r.passed for r in rows)
    print(f"\n{len(rows) - failed}/{len(rows)} rows pass; {sum(walls.values()):.1f} s wall in all")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
