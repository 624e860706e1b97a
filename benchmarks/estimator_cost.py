"""Cost of one StateEstimator.update() against plain leg odometry, on states recorded from the MuJoCo fake.

Records a few seconds of Go2Sim states while the robot trots open-loop (so contacts, touchdowns and lift-offs
all occur), then times, one call at a time over that sequence:

- ``StateEstimator.update`` (kinematics, contact hysteresis, stance weighting, leg odometry, Kalman filter) as
  the run builds it (the Go2 config's ``[estimator]``, ``foot_sensors = "auto"``) and bound as the control loop
  binds it, to a stand-in for the loop (:class:`LoopStandIn`: supervisor in POLICY, a trotting gait clock). So the
  path timed is the real loop's: the dead-sensor watch counts every tick and compares the readings with the gait
  schedule every ``WATCH_EVERY`` ticks (the recorded sensors are alive, so contacts stay the sensors');
- the baseline: plain leg odometry, the average of ``-(J dq + omega x p)`` over the legs whose force is above
  the contact threshold, no hysteresis, no filter (same kinematics code);
- ``Go2Kinematics.update`` alone, for reference;
- the same update in its Python form (``compiled=False``), where the run's default is the compiled one.

The update runs every 2 ms command tick, so its budget is well under 100 us. The last line printed is the
headline: ``estimator_update_us <median> us ratio <median / baseline median>``.

Run: ``python benchmarks/estimator_cost.py [--iters N] [--seconds S]``.
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Callable

import numpy as np
from open_loop_trot import trot_feet

from masq_deploy.config import RobotConfig, load_robot_config
from masq_deploy.drivers.base import RobotState
from masq_deploy.drivers.mujoco_sim import Go2Sim
from masq_deploy.runtime.estimator import StateEstimator
from masq_deploy.runtime.gait import GaitClock
from masq_deploy.runtime.kinematics import Go2Kinematics
from masq_deploy.runtime.onnx_policy import OnnxPolicy
from masq_deploy.runtime.preflight import DEFAULT_POLICY
from masq_deploy.safety.supervisor import Mode


def _record(seconds: float) -> list[RobotState]:
    """States of an open-loop trot in Go2Sim, one per 2 ms physics step."""
    robot = load_robot_config("go2")
    sim = Go2Sim(robot)
    sim.reset("standing")
    kin = Go2Kinematics(legs=robot.robot.legs)
    feet0 = kin.forward(np.asarray(robot.joints.default_pos))
    kp, kd, zero = np.full(12, 80.0), np.full(12, 2.0), np.zeros(12)
    states = []
    for i in range(round(seconds / sim.physics_dt)):
        feet = trot_feet(feet0, i * sim.physics_dt)
        sim.set_command(kin.inverse(feet).reshape(12), zero, kp, kd, zero)
        sim.step(1)
        s = sim.state()
        st = RobotState(q=s.q, dq=s.dq, quat=s.imu_quat, gyro=s.gyro, acc=s.acc, foot_force=s.foot_force)
        states.append(st)
    return states


class _Supervisor:
    """The supervisor as the estimator sees it: walking (POLICY), and a place for its events."""

    mode = Mode.POLICY

    def note(self, kind: str, reason: str, *, throttle: bool = False) -> None:
        print(f"event {kind}: {reason}")


class LoopStandIn:
    """What :meth:`StateEstimator.bind` reads of a control loop: the robot, the default policy's contract, a
    trotting gait clock and the supervisor."""

    def __init__(self, robot: RobotConfig) -> None:
        self.robot = robot
        self.policy = OnnxPolicy.load(DEFAULT_POLICY)
        self.contract = self.policy.contract
        self.gait = GaitClock(self.contract, "trot")
        self.sup = _Supervisor()


class PlainLegOdometry:
    """The baseline: stance legs by a single force threshold, their velocity readings averaged, nothing else."""

    def __init__(self, threshold: float) -> None:
        self.kin = Go2Kinematics()
        self.threshold = threshold
        self.stance = np.zeros(4)
        self.sums = np.zeros(6)
        self.vel = np.zeros(3)

    def update(self, state: RobotState) -> np.ndarray:
        self.kin.update(state.q, state.dq)
        np.greater(state.foot_force, self.threshold, out=self.stance, casting="unsafe")
        n = float(self.stance.sum())
        if n > 0.0:
            np.matmul(self.stance, self.kin.leg_state[:, :6], out=self.sums)
            px, py, pz, fx, fy, fz = self.sums.tolist()
            wx, wy, wz = state.gyro.tolist()
            self.vel[:] = (-(fx + wy * pz - wz * py) / n, -(fy + wz * px - wx * pz) / n, -(fz + wx * py - wy * px) / n)
        return self.vel


def _time(fn: Callable[[RobotState], object], states: list[RobotState], iters: int, warmup: int = 500) -> np.ndarray:
    """Wall time (us) of each of ``iters`` calls, cycling through the recorded states."""
    n = len(states)
    for i in range(warmup):
        fn(states[i % n])
    out = np.empty(iters)
    clock = time.perf_counter_ns
    for i in range(iters):
        s = states[i % n]
        t0 = clock()
        fn(s)
        out[i] = clock() - t0
    return out / 1e3


def _row(name: str, us: np.ndarray) -> None:
    print(f"{name:<34s} median {np.median(us):7.2f} us   p99 {np.percentile(us, 99):7.2f} us   n={us.size}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iters", type=int, default=20000, help="timed calls of each case")
    parser.add_argument("--seconds", type=float, default=3.0, help="seconds of trot to record")
    args = parser.parse_args()

    states = _record(args.seconds)
    robot = load_robot_config("go2")
    est = StateEstimator(robot, config=robot.estimator)
    loop = LoopStandIn(robot)
    est.bind(loop)
    assert est.schedule is not None and robot.estimator.foot_sensors == "auto"
    ref = StateEstimator(robot, config=robot.estimator, compiled=False) if est.compiled else None
    if ref is not None:
        ref.bind(loop)
    plain = PlainLegOdometry(est.config.contact_on_n)
    kin = Go2Kinematics()
    stance_share = np.mean([(s.foot_force > est.config.contact_on_n).mean() for s in states])
    print(f"python {platform.python_version()} numpy {np.__version__} on {platform.machine()}; "
          f"{len(states)} recorded states, {stance_share:.0%} of foot samples in stance; the update: {est.describe()}")

    # Interleave the cases, so a noisy neighbour on a shared machine hits them alike.
    est_us, plain_us, kin_us, ref_us = [], [], [], []
    chunk = max(args.iters // 10, 1)
    for _ in range(10):
        est_us.append(_time(est.update, states, chunk))
        plain_us.append(_time(plain.update, states, chunk))
        kin_us.append(_time(lambda s: kin.update(s.q, s.dq), states, chunk))
        if ref is not None:
            ref_us.append(_time(ref.update, states, chunk))
    est_all, plain_all, kin_all = (np.concatenate(x) for x in (est_us, plain_us, kin_us))
    _row("Go2Kinematics.update", kin_all)
    _row("plain leg odometry (baseline)", plain_all)
    if ref is not None:
        _row("StateEstimator.update, Python form", np.concatenate(ref_us))
    _row("StateEstimator.update", est_all)
    med = float(np.median(est_all))
    print(f"estimator_update_us {med:.2f} us ratio {med / float(np.median(plain_all)):.2f}")


if __name__ == "__main__":
    main()
