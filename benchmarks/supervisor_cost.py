"""Cost of one Supervisor.tick against the same checks and limits written plainly with numpy, on recorded states.

Records a few seconds of Go2Sim states, standing and then trotting open-loop with policy-like targets (joint
targets from foot trajectories, held for each 20 ms policy step), with the health readings a real robot sends
(motor temperatures, lost-frame counters, error words, battery charge and voltage). Then times, one call at a time
over that sequence, with the default config's health monitors on:

- ``Supervisor.tick`` in POLICY, the policy's target given every tick;
- ``Supervisor.tick`` in STAND (after the stand-up, holding the default pose);
- the baseline: the POLICY tick's work done plainly, one numpy call per field and check: ``np.isfinite(...).all()``
  of each state field, ``np.linalg.norm`` of the quaternion, roll and pitch with ``np.arctan2`` / ``np.arcsin``,
  the health thresholds compared as arrays, and ``np.clip`` for the position, rate and torque limits. It returns the
  same command (checked here on every recorded state before timing).

The supervisor runs every 2 ms command tick beside the estimator, the policy and the DDS I/O, so its share of the
150 us tick is small. The last line printed is the headline:
``supervisor_tick_us <POLICY median> us ratio <baseline median / POLICY median>``.

Run: ``python benchmarks/supervisor_cost.py [--iters N] [--seconds S]``.
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Callable

import numpy as np
from open_loop_trot import trot_feet

from masq_deploy.config import RobotConfig, load_robot_config
from masq_deploy.drivers.base import JointCommand, RobotState
from masq_deploy.drivers.mujoco_sim import Go2Sim
from masq_deploy.runtime.kinematics import Go2Kinematics
from masq_deploy.safety.supervisor import Mode, Supervisor

DT = 0.002
#: Ticks per policy step (50 Hz): the policy's target is held in between, as the loop does.
DECIMATION = 10
#: Events that would mean the recorded run is not the quiet path this benchmark times.
FAULTS = ("bad_state", "state_timeout", "tilt", "joint_velocity", "policy_nan", "health_warn", "health_sit",
          "health_damping")


def record(stand_s: float, step_s: float, seed: int = 0) -> tuple[list[RobotState], list[np.ndarray]]:
    """States of Go2Sim standing for ``stand_s`` and then trotting for ``step_s``, one per 2 ms physics step, and
    the joint targets of each tick (the default pose while standing)."""
    robot = load_robot_config("go2")
    rng = np.random.default_rng(seed)
    sim = Go2Sim(robot)
    sim.reset("standing")
    kin = Go2Kinematics(legs=robot.robot.legs)
    default = np.asarray(robot.joints.default_pos, dtype=np.float64)
    feet0 = kin.forward(default)
    kp, kd, zero = np.full(12, robot.gains.kp), np.full(12, robot.gains.kd), np.zeros(12)
    lost = rng.integers(0, 40, 12).astype(np.uint32)
    states, targets = [], []
    target = default.copy()
    n_stand = round(stand_s / sim.physics_dt)
    for i in range(n_stand + round(step_s / sim.physics_dt)):
        if i >= n_stand and (i - n_stand) % DECIMATION == 0:
            feet = trot_feet(feet0, (i - n_stand) * sim.physics_dt)
            target = kin.inverse(feet).reshape(12)
        sim.set_command(target, zero, kp, kd, zero)
        sim.step(1)
        s = sim.state()
        st = RobotState(stamp=i * DT, tick=s.tick_ms, q=s.q, dq=s.dq, tau_est=s.tau_est, quat=s.imu_quat,
                        gyro=s.gyro, acc=s.acc, rpy=s.rpy, foot_force=s.foot_force, seq=i + 1)
        st.motor_temp[:] = 38.0 + rng.integers(0, 6, 12)
        st.motor_lost[:] = lost
        st.battery_soc = 86.0
        st.power_v = 31.2 + 0.3 * float(rng.standard_normal())
        states.append(st)
        targets.append(target.copy())
    return states, targets


class PlainSafety:
    """The baseline: the POLICY tick's checks and limits, one plain numpy call per field and check."""

    def __init__(self, robot: RobotConfig) -> None:
        j, s, h = robot.joints, robot.safety, robot.health
        self.pos_lo = np.array(j.pos_min) + s.joint_margin
        self.pos_hi = np.array(j.pos_max) - s.joint_margin
        self.vel_max = np.array(j.vel_max) * s.velocity_limit_factor
        self.tau_max = np.array(j.tau_max)
        self.step, self.tilt, self.timeout = s.max_target_step, s.tilt_limit, s.state_timeout_s
        self.temp_warn, self.soc_warn, self.v_warn = h.motor_temp_warn_c, h.battery_soc_warn_pct, h.battery_v_warn
        self.kp, self.kd = np.full(12, robot.gains.kp), np.full(12, robot.gains.kd)
        self.cmd = JointCommand()
        self.q_prev: np.ndarray | None = None
        self.prev_lost: np.ndarray | None = None
        self.flags = 0

    def reset(self, q_prev: np.ndarray) -> None:
        self.q_prev = q_prev.copy()

    def tick(self, state: RobotState, state_age: float, q_policy: np.ndarray) -> JointCommand:
        for name in ("q", "dq", "quat", "gyro", "acc"):
            if not np.isfinite(getattr(state, name)).all():
                return self.cmd.set_damping(3.0)
        if abs(float(np.linalg.norm(state.quat)) - 1.0) > 0.1 or state_age > self.timeout:
            return self.cmd.set_damping(3.0)
        # Health: a hot motor, a lost-frame counter that rose, an error word, a low battery.
        hot = np.any(state.motor_temp >= self.temp_warn)
        lost = self.prev_lost is not None and np.any(state.motor_lost != self.prev_lost)
        self.prev_lost = state.motor_lost.copy()
        err = np.any(state.motor_error != 0)
        low = state.power_v > 0 and (state.battery_soc <= self.soc_warn or state.power_v <= self.v_warn)
        if hot or lost or err or low:
            self.flags += 1
        w, x, y, z = state.quat
        roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
        if max(abs(roll), abs(pitch)) > self.tilt or np.any(np.abs(state.dq) > self.vel_max):
            return self.cmd.set_damping(3.0)
        if not np.isfinite(q_policy).all():
            return self.cmd.set_damping(3.0)
        cmd = self.cmd
        cmd.q[:] = q_policy
        cmd.kp[:], cmd.kd[:] = self.kp, self.kd
        cmd.dq[:] = 0.0
        cmd.tau[:] = 0.0
        self.flags += int(np.any((cmd.q < self.pos_lo) | (cmd.q > self.pos_hi)))
        np.clip(cmd.q, self.pos_lo, self.pos_hi, out=cmd.q)
        if self.q_prev is not None:
            d = cmd.q - self.q_prev
            self.flags += int(np.any(np.abs(d) > self.step))
            cmd.q[:] = self.q_prev + np.clip(d, -self.step, self.step)
        tau = cmd.kp * (cmd.q - state.q) - cmd.kd * state.dq
        over = np.abs(tau) > self.tau_max
        if over.any():
            stiff = over & (cmd.kp > 0)
            tau_c = np.clip(tau, -self.tau_max, self.tau_max)
            cmd.q[stiff] = state.q[stiff] + (tau_c[stiff] + cmd.kd[stiff] * state.dq[stiff]) / cmd.kp[stiff]
        self.q_prev = cmd.q.copy()
        return cmd


class Clock:
    """The loop time handed to the supervisor: one command tick per call."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        self.t += DT
        return self.t


#: One timed case: called with the loop time, the state and the policy's target.
Case = Callable[[float, RobotState, np.ndarray], object]


def stand_up(sup: Supervisor, clock: Clock, state: RobotState, *, policy: bool) -> np.ndarray:
    """Bring a supervisor from PASSIVE to STAND at the default pose, and on into POLICY when ``policy``. Returns
    the last command's targets."""
    sup.request("stand")
    while True:
        cmd = sup.tick(clock(), state, state_age=0.0005)
        if sup.interpolation_done():
            break
    if policy:
        sup.request("policy")
        cmd = sup.tick(clock(), state, state_age=0.0005, q_policy=np.asarray(sup.default_pos))
    assert sup.mode is (Mode.POLICY if policy else Mode.STAND), sup.mode
    return cmd.q.copy()


class Feed:
    """What the loop hands a case each tick: one state and one target array, refilled in place from the recording
    (as the driver and the policy do), and the loop time, one tick later each call."""

    def __init__(self, states: list[RobotState], targets: list[np.ndarray], clock: Clock) -> None:
        self.states, self.targets, self.clock = states, targets, clock
        self.state, self.target = RobotState(), np.zeros(12)
        self.i = 0

    def next(self) -> tuple[float, RobotState, np.ndarray]:
        j = self.i % len(self.states)
        self.i += 1
        self.state.copy_from(self.states[j])
        self.target[:] = self.targets[j]
        return self.clock(), self.state, self.target


def time_calls(fn: Case, feed: Feed, iters: int, warmup: int = 200) -> np.ndarray:
    """Wall time (us) of each of ``iters`` calls on the next recorded states (filling them in is not timed)."""
    for _ in range(warmup):
        fn(*feed.next())
    out = np.empty(iters)
    clock = time.perf_counter_ns
    for k in range(iters):
        now, state, target = feed.next()
        t0 = clock()
        fn(now, state, target)
        out[k] = clock() - t0
    return out / 1e3


def check_baseline(robot: RobotConfig, states: list[RobotState], targets: list[np.ndarray]) -> None:
    """The baseline sends the supervisor's command on every recorded state (else it would time other work)."""
    sup, clock, plain = Supervisor(robot), Clock(), PlainSafety(robot)
    plain.reset(stand_up(sup, clock, states[0], policy=True))
    for i, (s, q_des) in enumerate(zip(states, targets, strict=True)):
        a = sup.tick(clock(), s, state_age=0.0005, q_policy=q_des)
        b = plain.tick(s, 0.0005, q_des)
        for name in ("q", "dq", "kp", "kd", "tau"):
            if not np.array_equal(getattr(a, name), getattr(b, name)):
                raise AssertionError(f"baseline command differs from the supervisor's at state {i}: {name}")


def _row(name: str, us: np.ndarray) -> None:
    print(f"{name:<34s} median {np.median(us):7.2f} us   p99 {np.percentile(us, 99):7.2f} us   n={us.size}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iters", type=int, default=30000, help="timed calls of each case")
    parser.add_argument("--seconds", type=float, default=3.0, help="seconds of trot to record (after 1 s standing)")
    args = parser.parse_args()

    robot = load_robot_config("go2")
    states, targets = record(1.0, args.seconds)
    check_baseline(robot, states, targets)
    print(f"python {platform.python_version()} numpy {np.__version__} on {platform.machine()}; "
          f"{len(states)} recorded states")

    policy_sup, policy_clock = Supervisor(robot), Clock()
    q_prev = stand_up(policy_sup, policy_clock, states[0], policy=True)
    stand_sup, stand_clock = Supervisor(robot), Clock()
    stand_up(stand_sup, stand_clock, states[0], policy=False)
    plain = PlainSafety(robot)
    plain.reset(q_prev)
    cases: dict[str, tuple[Case, Feed]] = {
        "Supervisor.tick POLICY": (lambda now, s, q: policy_sup.tick(now, s, state_age=0.0005, q_policy=q),
                                   Feed(states, targets, policy_clock)),
        "Supervisor.tick STAND": (lambda now, s, q: stand_sup.tick(now, s, state_age=0.0005),
                                  Feed(states, targets, stand_clock)),
        "plain numpy POLICY (baseline)": (lambda now, s, q: plain.tick(s, 0.0005, q), Feed(states, targets, Clock())),
    }
    # Interleave the cases, so a noisy neighbour on a shared machine hits them alike.
    times: dict[str, list[np.ndarray]] = {name: [] for name in cases}
    chunk = max(args.iters // 10, 1)
    for _ in range(10):
        for name, (fn, feed) in cases.items():
            times[name].append(time_calls(fn, feed, chunk))
    for sup in (policy_sup, stand_sup):
        faults = {kind: sup.counts[kind] for kind in FAULTS if sup.counts[kind]}
        if faults or sup.mode not in (Mode.POLICY, Mode.STAND):
            raise AssertionError(f"the timed run left the quiet path: {sup.mode}, {faults}")
    merged = {name: np.concatenate(parts) for name, parts in times.items()}
    for name, us in merged.items():
        _row(name, us)
    med = float(np.median(merged["Supervisor.tick POLICY"]))
    base = float(np.median(merged["plain numpy POLICY (baseline)"]))
    print(f"supervisor_tick_us {med:.2f} us ratio {base / med:.2f}")


if __name__ == "__main__":
    main()
