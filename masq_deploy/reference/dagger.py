"""DAgger data collection on the deployed control loop.

Everything here runs the loop a robot runs: :class:`~masq_deploy.runtime.loop.ControlLoop` with its
:class:`~masq_deploy.safety.supervisor.Supervisor` (joint clamps, the per-tick rate limit, the torque clamp),
:class:`~masq_deploy.runtime.estimator.StateEstimator`, :class:`~masq_deploy.runtime.observation.ObservationBuilder`
and :class:`~masq_deploy.runtime.observation.ActionDecoder`, on the MuJoCo fake robot in lockstep
(:class:`~masq_deploy.drivers.mujoco_sim.driver.SimDriver` at 500 Hz, a :class:`~masq_deploy.runtime.clock.FakeClock`).
The student therefore observes in training exactly what it observes when deployed, and body velocity always
comes from the estimator.

- Collection: :class:`DaggerAgent` stands in the loop's policy slot. Every policy step it runs the expert
  (:class:`~masq_deploy.reference.gait_controller.GaitController`, on the same inputs the observation was built
  from) and the student, labels the step with the expert's normalized action, and hands the loop one of the two
  actions: the expert's with probability ``beta`` per control segment, the student's otherwise.
- Evaluation (:mod:`masq_deploy.reference.scoring`, :mod:`masq_deploy.reference.hil`) runs the same loop and
  rig with the exported policy in the slot.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from masq_deploy.config import REST_POSES, RobotConfig
from masq_deploy.contract import PolicyContract
from masq_deploy.drivers.base import JointCommand
from masq_deploy.drivers.mujoco_sim.driver import SimDriver
from masq_deploy.drivers.mujoco_sim.physics import Go2Sim, SimFaults, quat_to_rpy
from masq_deploy.reference.evaluate import Push, is_down
from masq_deploy.runtime.clock import FakeClock
from masq_deploy.runtime.estimator import StateEstimator
from masq_deploy.runtime.loop import ControlLoop
from masq_deploy.runtime.observation import ActionDecoder
from masq_deploy.runtime.operator import OperatorInput
from masq_deploy.safety.supervisor import Mode, Supervisor

#: Gaits of the contract's table and how often an episode walks each. Trot carries most of the evaluation. The
#: bound, the gait with the least margin at 0.3 m/s, gets a quarter; the pronk, with the most, 15 %. With a fifth
#: each and vx to 1.0 m/s a student fell in bound_0.3 (lockstep and HIL).
GAIT_WEIGHTS = {"trot": 0.4, "pace": 0.2, "bound": 0.25, "pronk": 0.15}

#: Seconds of an episode dropped before a fall: the expert's labels there come from states it cannot recover.
FALL_TRIM_S = 0.5


@dataclasses.dataclass(kw_only=True)
class CommandRanges:
    """Velocity commands of the collection episodes, resampled within an episode.

    The ranges are the expert's trotting envelope on the deployed loop, measured with 8 s constant commands: one
    axis at a time it walks vx -0.5..0.8 m/s, vy +-0.3 m/s and wz +-1.0 rad/s, and a fall teaches the student
    nothing. With its trot's stance bound it also trots 1.0 m/s (at 0.9 m/s, with the motors 0-3 ticks behind):
    ``vx`` past ``base_vx`` is drawn only by a trot straight ahead. Commands on several axes at once are
    drawn from the base ranges times ``combined_scale``: forward with a turn falls at (0.5, 0.2, 0.5) and
    survives at half of the ranges. The other gaits get a fraction of the base ranges (``gait_scale``): pace
    walks 0.32 m/s, bound 0.3 (0.35 with its own command ramp, ``GaitControllerConfig.gait_overrides``), pronk
    0.4 m/s forward; bound and pronk fall at 0.1-0.15 m/s sideways, and none of the three follows a yaw command
    (pace follows it at about half the rate), so their draws past those points end in trimmed falls.
    """

    #: Forward velocity range (m/s): the policy's, drawn in full by a trot straight ahead.
    vx: tuple[float, float] = (-0.5, 1.0)
    #: The cap on the forward velocity (m/s) of every other draw: commands on several axes, and the other gaits
    #: before their ``gait_scale``. Those draw from its overlap with ``vx`` (:attr:`held_vx`).
    base_vx: tuple[float, float] = (-0.5, 0.8)
    #: Lateral velocity range (m/s).
    vy: tuple[float, float] = (-0.3, 0.3)
    #: Yaw rate range (rad/s).
    wz: tuple[float, float] = (-1.0, 1.0)
    #: Factor on the three ranges for a command that moves along more than one axis.
    combined_scale: float = 0.5
    #: How long one command holds (s), uniform in this range.
    hold_s: tuple[float, float] = (2.0, 5.0)
    #: Chance that a command is zero: standing in place is a scenario of its own.
    zero_prob: float = 0.15
    #: Chance that a command moves along one axis only, as the evaluation's commands do; then the axis is vx,
    #: vy or wz with these chances.
    single_axis_prob: float = 0.45
    axis_probs: tuple[float, float, float] = (0.55, 0.15, 0.3)
    #: Per gait, a factor on the three ranges; the evaluation asks the other gaits for 0.3 m/s.
    gait_scale: dict[str, float] = dataclasses.field(
        default_factory=lambda: {"trot": 1.0, "pace": 0.4, "bound": 0.35, "pronk": 0.5})
    #: Chance that a command of the other gaits (not trot) is straight ahead in ``cruise_vx``, where the
    #: evaluation walks them (0.3 m/s from standing). Drawn from the ranges alone, a bound got such a command in
    #: about 1 of 20 draws, and a student distilled so fell at the start of its 0.3 m/s bound and pace. Two
    #: students distilled with the expert's stance bound in trot and 0.25 here fell in bound_0.3 after 2.3 s.
    cruise_prob: float = 0.4
    cruise_vx: tuple[float, float] = (0.2, 0.3)
    #: Chance that the first command of such an episode is a cruise command; None: ``cruise_prob``. Each episode
    #: has one start, and the evaluation's falls of the other gaits come at theirs: a student bounding 0.3 m/s
    #: on a heavy robot falls 2-3 s after POLICY entry, where the teacher walks on. With 0.8 here and the
    #: bound's payload from 0.3-1.0 kg (``Randomization.payload_kg_by_gait``), two seeds' students passed 27
    #: and 19 of 30 randomized bound_0.3 trials, against 24 and 14 without, and 26 and 30 of 30 trot_1.0
    #: trials, against 30 and 27 (the policy README, "How it was made"): not the default.
    start_cruise_prob: float | None = None
    #: Chance that a trot command is an edge command: along one axis (``edge_axis_probs``), at one end of its
    #: range, ``edge_span`` of the way out. A uniform draw reaches the last quarter of the yaw range in about 3
    #: of 100 trot commands, and students distilled so turned 51-74 % of a 1 rad/s command that the expert
    #: turns 88-93 % of.
    edge_prob: float = 0.2
    edge_span: tuple[float, float] = (0.75, 1.0)
    edge_axis_probs: tuple[float, float, float] = (0.4, 0.2, 0.4)
    #: Chance that a trot command (not an edge command) is straight ahead at the top of the forward range:
    #: uniform in ``fast_span`` times the top of ``vx``. Without them about 3 in 100 trot commands asked 0.9 m/s
    #: or more, and a student distilled so trotted 1.0 m/s in lockstep, but fell in 4 of 20 lockstep runs with
    #: the episodes' randomization (sensor noise, latency, friction, payload) that the expert walked 20 of 20,
    #: and in about one HIL run in four. With them a student passed 20 of 20.
    fast_prob: float = 0.15
    fast_span: tuple[float, float] = (0.85, 1.0)

    def __post_init__(self) -> None:
        if not 0.0 < self.combined_scale <= 1.0:
            raise ValueError(f"CommandRanges.combined_scale must be in (0, 1], got {self.combined_scale}")
        lo, hi = self.held_vx
        if lo > hi:
            raise ValueError(f"CommandRanges.base_vx {self.base_vx} must overlap vx {self.vx}")
        if not 0.0 < self.fast_span[0] <= self.fast_span[1] <= 1.0:
            raise ValueError(f"CommandRanges.fast_span {self.fast_span} must be fractions 0 < lo <= hi <= 1")
        if self.start_cruise_prob is not None and not 0.0 <= self.start_cruise_prob <= 1.0:
            raise ValueError(f"CommandRanges.start_cruise_prob must be in [0, 1] or None, got {self.start_cruise_prob}")

    @property
    def held_vx(self) -> tuple[float, float]:
        """The forward range (m/s) of every draw but a trot straight ahead: ``vx`` within ``base_vx``."""
        return max(self.vx[0], self.base_vx[0]), min(self.vx[1], self.base_vx[1])


@dataclasses.dataclass(kw_only=True)
class Randomization:
    """Domain randomization of the collection episodes, drawn once per episode."""

    #: Chance that an episode has sensor noise; its std is then uniform in [0, noise_std_max] (SimFaults units).
    noise_prob: float = 0.7
    noise_std_max: float = 0.01
    #: Chance of a short command latency (transport, driver), 1..latency_ticks_max command ticks.
    latency_prob: float = 0.35
    latency_ticks_max: int = 3
    #: Chance that the motors act one whole policy step late. Off by default: the expert falls within a second
    #: of trotting with 20 ms of latency, and the student cannot learn what its teacher cannot do.
    step_latency_prob: float = 0.0
    #: Chance that an episode has random pushes; magnitudes (N) and durations (s) uniform in the ranges.
    push_prob: float = 0.5
    push_n: tuple[float, float] = (15.0, 45.0)
    push_s: tuple[float, float] = (0.05, 0.15)
    #: Mean time between pushes (s).
    push_every_s: float = 4.0
    #: Scale of the feet's sliding friction (the feet's friction wins over the floor's), uniform in this range.
    friction_scale: tuple[float, float] = (0.8, 1.2)
    #: Mass added to the trunk (kg), uniform in this range.
    payload_kg: tuple[float, float] = (-0.3, 1.0)
    #: Per gait, a payload range (kg) in place of ``payload_kg`` for that gait's episodes. Of 20,000 episodes
    #: drawn with the bound's at 0.3-1.0 kg and ``CommandRanges.start_cruise_prob`` 0.8, 2.6 % are bound starts
    #: at 0.27 m/s or more with 0.7 kg or more (about 18 in a run of 680 episodes); with the defaults, 0.66 %.
    payload_kg_by_gait: dict[str, tuple[float, float]] = dataclasses.field(default_factory=dict)
    #: Chance that an episode starts lying and stands up through the supervisor's STAND, as a session on the
    #: robot does, instead of starting in the standing pose. The feet grip the floor as the legs unfold, so such
    #: a stand ends with the hips about 0.07 rad narrower than the default pose and the thighs 0.06-0.10 rad off
    #: it; a student that only ever started standing has not seen that stance, and one distilled so trotted
    #: 1.0 m/s in lockstep but tipped over in HIL (whose fake robot starts lying) in four runs of five.
    lying_prob: float = 0.5

    def __post_init__(self) -> None:
        for gait, (lo, hi) in self.payload_kg_by_gait.items():
            if gait not in GAIT_WEIGHTS:
                raise ValueError(f"Randomization.payload_kg_by_gait: unknown gait {gait!r}, expected one of "
                                 f"{', '.join(sorted(GAIT_WEIGHTS))}")
            if lo > hi:
                raise ValueError(f"Randomization.payload_kg_by_gait[{gait!r}] {(lo, hi)} must be a range lo <= hi")

    @classmethod
    def none(cls) -> Randomization:
        """No randomization at all: the nominal robot, started standing."""
        return cls(noise_prob=0.0, latency_prob=0.0, step_latency_prob=0.0, push_prob=0.0, friction_scale=(1.0, 1.0),
                   payload_kg=(0.0, 0.0), payload_kg_by_gait={}, lying_prob=0.0)


@dataclasses.dataclass(kw_only=True)
class EpisodeSpec:
    """One collection episode, fully drawn from its seed before it runs."""

    seed: int
    gait: str
    #: Walking time (s).
    duration_s: float
    #: (start time (s), (vx, vy, wz)) in order; the first starts at 0.
    commands: list[tuple[float, tuple[float, float, float]]]
    pushes: list[Push]
    sensor_noise_std: float = 0.0
    #: Command ticks between the loop sending a command and the motors acting on it.
    delay_ticks: int = 0
    friction_scale: float = 1.0
    payload_kg: float = 0.0
    #: Chance per control segment that the expert's action is the one executed.
    beta: float = 1.0
    #: The fake robot's pose before STAND: "standing" or "lying".
    start_pose: str = "standing"


def _command(rng: np.random.Generator, c: CommandRanges, gait: str) -> tuple[float, float, float]:
    u = rng.random()
    k = c.gait_scale.get(gait, 1.0)
    ranges = tuple((k * lo, k * hi) for lo, hi in (c.held_vx, c.vy, c.wz))
    if u < c.zero_prob:
        return (0.0, 0.0, 0.0)
    if u < c.zero_prob + c.single_axis_prob:
        axis = int(rng.choice(3, p=np.asarray(c.axis_probs) / sum(c.axis_probs)))
        out = [0.0, 0.0, 0.0]
        lo, hi = (k * c.vx[0], k * c.vx[1]) if axis == 0 and gait == "trot" else ranges[axis]
        out[axis] = float(rng.uniform(lo, hi))
        return tuple(out)
    k = c.combined_scale
    return tuple(float(rng.uniform(k * lo, k * hi)) for lo, hi in ranges)


def _edge_command(rng: np.random.Generator, c: CommandRanges) -> tuple[float, float, float]:
    axis = int(rng.choice(3, p=np.asarray(c.edge_axis_probs) / sum(c.edge_axis_probs)))
    lo, hi = (c.vx, c.vy, c.wz)[axis]
    end = hi if rng.random() < 0.5 else lo
    out = [0.0, 0.0, 0.0]
    out[axis] = float(end * rng.uniform(*c.edge_span))
    return tuple(out)


def sample_episode(seed: int, *, duration_s: float, beta: float, commands: CommandRanges | None = None,
                   randomization: Randomization | None = None, decimation: int = 10,
                   gaits: dict[str, float] | None = None) -> EpisodeSpec:
    """Draw one episode: gait, command schedule, pushes and the robot's randomized properties.

    Args:
        seed: The episode's seed; the same seed gives the same episode.
        duration_s: Walking time (s).
        beta: Chance per control segment that the expert acts.
        commands: Command ranges; the defaults when None.
        randomization: Domain randomization; the defaults when None.
        decimation: Command ticks per policy step (a whole policy step of latency is this many ticks).
        gaits: Gait name -> weight; :data:`GAIT_WEIGHTS` when None.

    Returns:
        The episode.
    """
    rng = np.random.default_rng(seed)
    c = commands if commands is not None else CommandRanges()
    r = randomization if randomization is not None else Randomization()
    weights = gaits if gaits is not None else GAIT_WEIGHTS
    names = sorted(weights)
    p = np.array([weights[n] for n in names], dtype=np.float64)
    gait = names[int(rng.choice(len(names), p=p / p.sum()))]
    schedule, t = [], 0.0
    while t < duration_s:
        cruise = c.cruise_prob if schedule or c.start_cruise_prob is None else c.start_cruise_prob
        if gait != "trot" and rng.random() < cruise:
            schedule.append((t, (float(rng.uniform(*c.cruise_vx)), 0.0, 0.0)))
        elif gait == "trot" and rng.random() < c.edge_prob:
            schedule.append((t, _edge_command(rng, c)))
        elif gait == "trot" and c.fast_prob > 0.0 and rng.random() < c.fast_prob:
            lo, hi = c.fast_span
            schedule.append((t, (float(rng.uniform(lo * c.vx[1], hi * c.vx[1])), 0.0, 0.0)))
        else:
            schedule.append((t, _command(rng, c, gait)))
        t += float(rng.uniform(*c.hold_s))
    pushes = []
    if rng.random() < r.push_prob:
        t = float(rng.exponential(r.push_every_s))
        while t < duration_s:
            ang = rng.uniform(0.0, 2.0 * math.pi)
            mag = rng.uniform(*r.push_n)
            pushes.append(Push(at_s=t, force=(mag * math.cos(ang), mag * math.sin(ang), 0.0),
                               duration_s=float(rng.uniform(*r.push_s))))
            t += float(rng.exponential(r.push_every_s))
    rig = draw_rig(rng, r, decimation, gait=gait)
    # Drawn last, so that the draws before it are those of a seed without it.
    pose = "lying" if rng.random() < r.lying_prob else "standing"
    return EpisodeSpec(seed=seed, gait=gait, duration_s=duration_s, commands=schedule, pushes=pushes,
                       sensor_noise_std=rig.sensor_noise_std, delay_ticks=rig.delay_ticks,
                       friction_scale=rig.friction_scale, payload_kg=rig.payload_kg, beta=beta, start_pose=pose)


@dataclasses.dataclass(kw_only=True, frozen=True)
class RigDraw:
    """The randomized properties of one lockstep rig (:class:`LockstepRig`'s arguments of the same names)."""

    sensor_noise_std: float = 0.0
    delay_ticks: int = 0
    friction_scale: float = 1.0
    payload_kg: float = 0.0

    def describe(self) -> str:
        """One line, e.g. ``noise 0.0040, latency 1 tick, friction x1.16, payload +0.99 kg``."""
        ticks = "tick" if self.delay_ticks == 1 else "ticks"
        return (f"noise {self.sensor_noise_std:.4f}, latency {self.delay_ticks} {ticks}, "
                f"friction x{self.friction_scale:.2f}, payload {self.payload_kg:+.2f} kg")


def draw_rig(rng: np.random.Generator, randomization: Randomization, decimation: int = 10, *,
             gait: str | None = None) -> RigDraw:
    """Draw a rig's sensor noise, command latency, friction and payload from a :class:`Randomization`.

    Args:
        rng: The draws' generator (advanced by four to six draws).
        randomization: The chances and ranges.
        decimation: Command ticks per policy step (a whole policy step of latency is this many ticks).
        gait: The episode's gait, for ``payload_kg_by_gait``; None draws from ``payload_kg``.
    """
    r = randomization
    noise = float(rng.uniform(0.0, r.noise_std_max)) if rng.random() < r.noise_prob else 0.0
    u = rng.random()
    if u < r.step_latency_prob:
        delay = decimation
    elif u < r.step_latency_prob + r.latency_prob:
        delay = int(rng.integers(1, r.latency_ticks_max + 1))
    else:
        delay = 0
    friction = float(rng.uniform(*r.friction_scale))
    payload = float(rng.uniform(*r.payload_kg_by_gait.get(gait, r.payload_kg)))
    return RigDraw(sensor_noise_std=noise, delay_ticks=delay, friction_scale=friction, payload_kg=payload)


class DelayedSimDriver(SimDriver):
    """A lockstep :class:`SimDriver` whose motors act on the command sent ``delay_ticks`` ticks earlier.

    Args:
        robot: Robot config.
        sim: The physics.
        clock: State stamps (s).
        delay_ticks: Command ticks of latency; 0 behaves as SimDriver.
    """

    name = "sim_delayed"

    def __init__(self, robot: RobotConfig, sim: Go2Sim, *, clock: Callable[[], float], delay_ticks: int) -> None:
        super().__init__(robot, sim, clock=clock, pose=None)
        self.delay_ticks = int(delay_ticks)
        self._queue: deque[JointCommand] = deque()

    def _write(self, cmd: JointCommand) -> JointCommand:
        if self.delay_ticks <= 0:
            return super()._write(cmd)
        sent = JointCommand()
        sent.copy_from(cmd)
        self._queue.append(sent)
        # Until the pipe is full the motors keep acting on the oldest command: the one activate() sent.
        late = self._queue.popleft() if len(self._queue) > self.delay_ticks else self._queue[0]
        super()._write(late)
        return sent


def _jitter(sim: Go2Sim, friction_scale: float, payload_kg: float) -> None:
    """Scale the feet's sliding friction and add a payload to the trunk (before the sim settles)."""
    m = sim.model
    if friction_scale != 1.0:
        m.geom_friction[sim.map.foot_geoms, 0] *= friction_scale
    if payload_kg != 0.0:
        trunk = sim.map.trunk_body
        scale = (m.body_mass[trunk] + payload_kg) / m.body_mass[trunk]
        m.body_mass[trunk] *= scale
        m.body_inertia[trunk] *= scale
        mujoco.mj_setConst(m, sim.data)


@contextlib.contextmanager
def quiet_supervisor() -> Iterator[None]:
    """Keep the supervisor's event warnings (rate limits, clamps, faults) off stderr while a rig or a scenario runs.

    They are still counted and kept in the run's events; printed, they would bury the progress and the table
    (a lockstep run logs one per fake second, several per wall second).
    """
    logger = logging.getLogger("masq_deploy.safety.supervisor")
    old = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(old)


class LockstepRig:
    """The deployed control loop on the lockstep fake robot, started standing (or lying, as a robot is powered on).

    Args:
        robot: Robot config (gains, limits, safety, estimator).
        policy: What the loop runs: an :class:`~masq_deploy.runtime.onnx_policy.OnnxPolicy` or any object with
            ``contract``, ``reset()`` and ``step(obs)``; one with a ``bind(loop)`` is bound to the rig's loop.
        sensor_noise_std: Sensor noise (SimFaults units).
        delay_ticks: Command latency (ticks).
        friction_scale: Scale of the feet's sliding friction.
        payload_kg: Mass added to the trunk (kg).
        seed: Seed of the sensor noise.
        pose: The fake robot's pose at rest before :meth:`start_policy`'s STAND, one of
            :data:`~masq_deploy.config.REST_POSES`.
        model: Another Go2 MJCF for the fake robot (:class:`Go2Sim`'s ``model_path``); the bundled one when None.

    Raises:
        ValueError: An unknown pose.
        ConfigError: ``model`` cannot be loaded as a Go2.
    """

    def __init__(self, robot: RobotConfig, policy: Any, *, sensor_noise_std: float = 0.0, delay_ticks: int = 0,
                 friction_scale: float = 1.0, payload_kg: float = 0.0, seed: int = 0, pose: str = "standing",
                 model: str | Path | None = None) -> None:
        if pose not in REST_POSES:
            raise ValueError(f"LockstepRig: pose must be one of {', '.join(REST_POSES)}, got {pose!r}")
        self.robot = robot
        self.period = 1.0 / robot.rates.command_hz
        self.sim = Go2Sim(robot, model, faults=SimFaults(sensor_noise_std=sensor_noise_std), seed=seed)
        _jitter(self.sim, friction_scale, payload_kg)
        self.sim.reset(pose)
        self.clock = FakeClock(0.0)
        self.driver = DelayedSimDriver(robot, self.sim, clock=self.clock.now, delay_ticks=delay_ticks)
        self.driver.configure()
        self.driver.activate()
        decoder = ActionDecoder(policy.contract, robot)
        self.sup = Supervisor(robot, policy_kp=decoder.kp, policy_kd=decoder.kd)
        est = StateEstimator(robot, dt=self.period, config=robot.estimator_config())
        self.op = OperatorInput()
        self.loop = ControlLoop(self.driver, robot, self.sup, est, policy=policy, operator=self.op, clock=self.clock)
        # A policy that reads the loop's own state (the expert) is told which loop it runs in.
        bind = getattr(policy, "bind", None)
        if bind is not None:
            bind(self.loop)
        self.ticks = 0

    def tick(self) -> None:
        """One 2 ms command tick on the fake clock, as :meth:`ControlLoop.run` schedules it."""
        deadline = self.ticks * self.period
        self.clock.sleep_until(deadline)
        self.loop.tick(deadline)
        self.ticks += 1

    def start_policy(self, gait: str, command: Sequence[float], timeout_s: float = 10.0) -> None:
        """Stand, then enter POLICY with a gait and a velocity command; the first policy step has run on return.

        Raises:
            RuntimeError: STAND did not finish or POLICY was refused within ``timeout_s`` of fake time.
        """
        self.op.set_gait(gait)
        self.op.set_velocity(*command)
        self.op.request("stand", "rig: stand up")
        limit = self.ticks + round(timeout_s / self.period)
        while not (self.sup.mode is Mode.STAND and self.sup.interpolation_done()):
            self.tick()
            if self.ticks > limit:
                raise RuntimeError(f"rig: STAND did not finish in {timeout_s} s (mode {self.sup.mode.value})")
        self.op.request("policy", "rig: stood up")
        self.tick()
        if self.sup.mode is not Mode.POLICY:
            raise RuntimeError(f"rig: POLICY refused (mode {self.sup.mode.value})")

    def fallen(self) -> bool:
        """The evaluator's fall test on the ground truth, or the supervisor latched DAMPING."""
        gt = self.sim.ground_truth()
        return bool(is_down(gt.base_pos[2], quat_to_rpy(gt.base_quat)) or self.sup.mode is Mode.DAMPING)

    def close(self) -> None:
        """Shut the driver down (damping command)."""
        self.driver.shutdown()


# ---- collection ---------------------------------------------------------------------------------------------------

@dataclasses.dataclass(kw_only=True)
class EpisodeData:
    """What one collection episode recorded, one row per policy step."""

    spec: EpisodeSpec
    #: (T, 4, obs_dim) float32 observations, exactly as the loop built them (before a fall, the last
    #: :data:`FALL_TRIM_S` are left out).
    obs: np.ndarray
    #: (T, 4, 3) float32 the expert's normalized actions (the labels).
    labels: np.ndarray
    #: (T,) bool: whether the expert's action was the one executed.
    expert_acted: np.ndarray
    #: Whether the episode ended in a fall.
    fell: bool
    #: Policy steps the episode ran, including those left out before a fall.
    steps: int
    #: Mean |true planar velocity - command| over the episode (m/s), scored on the ground truth.
    tracking_err: float
    #: Wall-clock seconds the episode took.
    wall_s: float


#: Observation terms whose y component (index 1) changes sign in the left-right mirror image.
_MIRROR_Y_TERMS = ("projected_gravity", "base_lin_vel")
#: Commands that change sign in the mirror image: sideways velocity, yaw rate, body roll.
_MIRROR_COMMANDS = ("lin_vel_y", "ang_vel_yaw", "body_roll")
#: Own-leg terms (hip, thigh, calf per leg): the hip, an abduction joint, changes sign.
_MIRROR_HIP_TERMS = ("dof_pos", "dof_vel", "last_action", "last_last_action")


def mirror_episode(obs: np.ndarray, labels: np.ndarray, contract: PolicyContract) -> tuple[np.ndarray, np.ndarray]:
    """The left-right mirror image of one episode's observations and labels (multi-agent layout).

    The Go2 and every gait of the table are left-right symmetric, so the mirror image of a recorded episode is an
    episode the robot could have walked: each leg does what its mirror leg did, with the hip (abduction)
    angles, sideways velocity, yaw rate and roll reversed. Each leg's director value moves with it: a trot or
    a pace mirrored is the same gait half a cycle later, a bound or a pronk is unchanged. Agent ids stay with
    the leg position. Training on both halves leaves the student no preferred turning direction, which it cannot
    correct by itself: the 35-value layout observes no yaw rate.

    Args:
        obs: (T, 4, obs_dim) observations, agents in the contract's leg order.
        labels: (T, 4, 3) normalized actions (hip, thigh, calf).
        contract: The layout (term slices, leg order, command names).

    Returns:
        New (obs, labels) arrays.
    """
    legs = list(contract.policy.leg_order)
    swap = {"FL": "FR", "FR": "FL", "RL": "RR", "RR": "RL"}
    perm = [legs.index(swap[leg]) for leg in legs]
    out = obs[:, perm].copy()
    lab = labels[:, perm].copy()
    lab[..., 0] *= -1.0
    slices = contract.term_slices()
    for term in _MIRROR_HIP_TERMS:
        if term in slices:
            out[..., slices[term].start] *= -1.0
    for term in _MIRROR_Y_TERMS:
        if term in slices:
            out[..., slices[term].start + 1] *= -1.0
    if "base_ang_vel" in slices:
        # Roll and yaw rates reverse; pitch rate does not.
        sl = slices["base_ang_vel"]
        out[..., sl.start] *= -1.0
        out[..., sl.start + 2] *= -1.0
    if "commands" in slices:
        names = contract.commands.names
        for name in _MIRROR_COMMANDS:
            if name in names:
                out[..., slices["commands"].start + names.index(name)] *= -1.0
    if "agent_id" in slices:
        out[..., slices["agent_id"]] = obs[..., slices["agent_id"]]
    return out, lab


class DaggerAgent:
    """The collection loop's policy: the expert and the student side by side, one of them in control.

    Args:
        contract: The reference policy's contract.
        expert: The expert, built for that contract.
        student: A :class:`~masq_deploy.export.actor.RecurrentActor` (eval mode), or None to run the expert only.
        beta: Chance per control segment that the expert's action is executed.
        segment_steps: Policy steps per control segment.
        seed: Seed of the segment draws.
        record: Keep each step's observation, label and who acted (collection); off to evaluate the expert alone.

    With no student it is the expert alone in the policy slot (:func:`expert_policy`): the gait controller
    deployed as the students are, on the same rig, scored by the same table.
    """

    def __init__(self, contract: PolicyContract, expert: Any, student: Any = None, *, beta: float = 1.0,
                 segment_steps: int = 25, seed: int = 0, record: bool = True) -> None:
        self.contract = contract
        self.expert = expert
        self.student = student
        self.beta = beta
        self.segment_steps = segment_steps
        self.record = record
        self.rng = np.random.default_rng(seed)
        #: The loop this agent runs in (its inputs are the expert's inputs); :class:`LockstepRig` binds it.
        self.loop: ControlLoop | None = None
        self._steps = 0
        self.obs: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []
        self.expert_acted: list[bool] = []
        self._h: Any = None
        self._expert_in_control = True

    @property
    def name(self) -> str:
        """How a report names it."""
        return "expert (gait controller)" if self.student is None else "DAgger agent (expert and student)"

    def bind(self, loop: ControlLoop) -> None:
        """Run in ``loop``: the expert reads its inputs, its gait phases and its commands."""
        self.loop = loop

    def reset(self) -> None:
        """Entry into POLICY: the expert's plan and the student's GRU state start over."""
        self.expert.reset()
        if self.student is not None:
            import torch

            self._h = torch.zeros(self.student.recurrent_n, self.contract.num_agents, self.student.rnn_hidden)

    def step(self, obs: np.ndarray) -> np.ndarray:
        """One policy step: label with the expert, act with the expert or the student.

        Args:
            obs: The observation the loop built, float32 [4, obs_dim].

        Returns:
            The executed action, float32 [4, 3].
        """
        loop = self.loop
        if loop is None:
            raise RuntimeError("DaggerAgent.step: not bound to a loop (bind() it to the loop it runs in)")
        x, gait = loop.inputs, loop.gait
        q_des = self.expert.act(x.q, x.dq, x.projected_gravity, x.base_ang_vel, x.base_lin_vel,
                                loop.commands.velocity(), gait.phases(), gait.duration, gait.frequency)
        label = self.expert.to_action(q_des).astype(np.float32)
        action = label
        if self.student is not None:
            import torch

            with torch.inference_mode():
                out, self._h = self.student.step(torch.from_numpy(obs), self._h)
            if self._steps % self.segment_steps == 0:
                self._expert_in_control = bool(self.rng.random() < self.beta)
            if not self._expert_in_control:
                action = out.numpy().astype(np.float32)
        self._steps += 1
        if self.record:
            self.obs.append(obs.copy())
            self.labels.append(label)
            self.expert_acted.append(action is label)
        return action


def expert_policy(robot: RobotConfig, contract: PolicyContract, config: Any = None) -> DaggerAgent:
    """The gait controller in the policy slot of a lockstep rig, as a student would be evaluated there.

    Args:
        robot: Robot config.
        contract: The reference policy's contract (gains, gait table, command ranges).
        config: A :class:`~masq_deploy.reference.gait_controller.GaitControllerConfig`; the default when None.
    """
    from masq_deploy.reference.gait_controller import GaitController

    return DaggerAgent(contract, GaitController(robot, contract, config), record=False)


def run_episode(spec: EpisodeSpec, robot: RobotConfig, contract: PolicyContract, *, expert_factory: Callable,
                student: Any = None, standing_stand_s: float | None = None) -> EpisodeData:
    """Run one collection episode on the lockstep rig.

    Args:
        spec: The episode.
        robot: Robot config of the rig.
        contract: The reference policy's contract.
        expert_factory: ``(robot, contract) -> expert``.
        student: The student network, or None for the expert alone (then ``spec.beta`` is ignored).
        standing_stand_s: STAND time (s) of an episode that starts standing, where the joints already are at the
            default pose; None keeps the robot config's. An episode that starts lying always stands up in the
            config's time, as the robot does.

    Returns:
        The recorded steps and the episode's score.
    """
    wall0 = time.perf_counter()
    if spec.start_pose == "standing" and standing_stand_s is not None:
        robot = dataclasses.replace(robot, safety=dataclasses.replace(robot.safety, stand_duration_s=standing_stand_s))
    agent = DaggerAgent(contract, expert_factory(robot, contract), student, beta=spec.beta, seed=spec.seed + 7)
    rig = LockstepRig(robot, agent, sensor_noise_std=spec.sensor_noise_std, delay_ticks=spec.delay_ticks,
                      friction_scale=spec.friction_scale, payload_kg=spec.payload_kg, seed=spec.seed,
                      pose=spec.start_pose)
    decimation = rig.loop.decimation
    n_steps = round(spec.duration_s / contract.policy.dt)
    commands = deque(spec.commands)
    pushes = deque(sorted(spec.pushes, key=lambda p: p.at_s))
    err_sum, fell = 0.0, False
    command = commands.popleft()[1]
    with quiet_supervisor():
        rig.start_policy(spec.gait, command)
        for step in range(1, n_steps):
            t = step * contract.policy.dt
            while commands and commands[0][0] <= t:
                command = commands.popleft()[1]
                rig.op.set_velocity(*command)
            while pushes and pushes[0].at_s <= t:
                p = pushes.popleft()
                rig.sim.push(p.force, p.duration_s)
            for _ in range(decimation):
                rig.tick()
            gt = rig.sim.ground_truth()
            err_sum += math.hypot(gt.lin_vel_body[0] - command[0], gt.lin_vel_body[1] - command[1])
            if rig.fallen():
                fell = True
                break
        rig.close()
    n = len(agent.obs)
    keep = max(0, n - round(FALL_TRIM_S / contract.policy.dt)) if fell else n
    obs = np.stack(agent.obs)[:keep]
    return EpisodeData(spec=spec, obs=obs, labels=np.stack(agent.labels)[:keep],
                       expert_acted=np.array(agent.expert_acted[:keep], dtype=bool), fell=fell, steps=n,
                       tracking_err=err_sum / max(1, n - 1), wall_s=time.perf_counter() - wall0)
