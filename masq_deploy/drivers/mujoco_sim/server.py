"""``masq-deploy sim``: the fake Go2 as a DDS peer, in real time, on the robot's own topics.

Every 2 ms: take the LowCmd frames that arrived (CRC checked; bad frames are ignored and counted, as the
robot does), hand the newest valid one to the motors, advance the physics, publish rt/lowstate (with CRC
and tick) and, more slowly, rt/sportmodestate with ground truth (for evaluation only). A tick the host ran late
takes the newest frame written by its deadline instead, so the ticks that catch up on a stall act on the
frames written during it, as a robot that had run on time would have. The
motion_switcher service is answered as on the robot: sport mode is active after boot, low-level commands
are ignored until it is released.

Faults can be scheduled at given times (``--fault``) or injected through :class:`SimServer`'s methods.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import os
import random
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from masq_deploy.config import RobotConfig
from masq_deploy.drivers.go2.codec import FrameFilter, LowCmdBuffer, LowStateBuffer, SportModeStateBuffer
from masq_deploy.drivers.mujoco_sim.latency import CommandLog
from masq_deploy.drivers.mujoco_sim.physics import Go2Sim, SimFaults
from masq_deploy.errors import ConfigError
from masq_deploy.runtime.clock import CLOCKS, LOCKSTEP_ANSWER_TIMEOUT_S

log = logging.getLogger(__name__)

NUM_JOINTS = 12
MODE_FOC = 0x01
#: A tick that starts this much after its deadline (s) is recorded as a stall of the fake robot.
STALL_S = 0.005
#: A stall explains a state-watchdog trip only if it lasted at least this share of the watchdog's limit.
STALL_SHARE = 0.75
#: How many of the latest stalls are kept.
STALLS_KEPT = 64
#: Most LowCmd frames kept waiting for the ticks that catch up on a stall: a controller's 128 ms at 500 Hz, past
#: the 100 ms after which :meth:`SimServer.run` skips the missed ticks instead.
CMD_BACKLOG = 64
#: Two times of the simulator (s) this close are the same instant: its time is a float sum of physics steps (2250
#: ticks make 4.499999999999726 s), so a fault at 4.5 s must fire on the tick that reads that.
TIME_SLACK_S = 1e-7
#: In lockstep, before the first answer, how often (wall-clock s) the first LowState and clock sample go out again
#: for a controller that is still starting (a DDS reader misses what was published before it matched).
IDLE_REPUBLISH_S = 0.02


@dataclasses.dataclass(frozen=True)
class ScheduledFault:
    """A fault that starts at a given simulation time.

    Kinds and their arguments:

    - ``stop_state``: stop publishing rt/lowstate (for ``duration`` s, or for good when 0).
    - ``push``: force (fx, fy, fz) in N on the trunk, world frame, for ``duration`` s.
    - ``dead_motor``: motor index that stops responding (for ``duration`` s, or for good when 0).
    - ``drop``: drop this fraction of LowStates (for ``duration`` s, or for good when 0).
    - ``latency``: add this many seconds of delay to every LowState.
    - ``noise``: sensor noise std (see SimFaults).
    - ``stall``: the whole fake robot (physics and publishing) stops for ``duration`` s, then catches up: what
      a host that does not run the process on time does to it.
    - ``freeze_tick``: every LowState goes on carrying the ``tick`` of the fault's instant (valid CRC, fresh
      joints), for ``duration`` s or for good: a robot whose clock froze.
    - ``rewind_tick``: the ``tick`` reads this many seconds less from the fault's instant on (it jumps back once,
      then advances again), for ``duration`` s or for good: a recorded stream replayed, or a second robot's.
    - ``nan_joint``: this motor's position reads NaN in every LowState (valid CRC), as a failed encoder would.
    - ``nan_imu``: the gyroscope and accelerometer read NaN.
    - ``zero_quat``: the IMU quaternion reads (0, 0, 0, 0).
    """

    t: float
    kind: str
    args: tuple[float, ...] = ()
    duration: float = 0.0

    KINDS = {"stop_state": 0, "push": 3, "dead_motor": 1, "drop": 1, "latency": 1, "noise": 1, "stall": 0,
             "freeze_tick": 0, "rewind_tick": 1, "nan_joint": 1, "nan_imu": 0, "zero_quat": 0}

    @classmethod
    def parse(cls, text: str) -> ScheduledFault:
        """Parse ``T:KIND[:A,B,C][:DURATION]``, e.g. ``3.0:push:0,60,0:0.2`` or ``5:stop_state``."""
        parts = text.split(":")
        try:
            t = float(parts[0])
            kind = parts[1]
        except (ValueError, IndexError):
            raise ConfigError(
                f"--fault {text!r}: expected T:KIND[:ARGS][:DURATION], e.g. 3.0:push:0,60,0:0.2"
            ) from None
        if kind not in cls.KINDS:
            raise ConfigError(f"--fault {text!r}: unknown kind {kind!r}; known: {', '.join(cls.KINDS)}")
        n = cls.KINDS[kind]
        rest = parts[2:]
        try:
            args = tuple(float(v) for v in rest[0].split(",")) if n else ()
            duration = float(rest[1 if n else 0]) if len(rest) > (1 if n else 0) else 0.0
        except (ValueError, IndexError):
            raise ConfigError(f"--fault {text!r}: {kind} takes {n} number(s) then an optional duration") from None
        if len(args) != n:
            raise ConfigError(f"--fault {text!r}: {kind} takes {n} number(s), got {len(args)}")
        if kind in ("dead_motor", "nan_joint") and args[0] not in range(NUM_JOINTS):
            raise ConfigError(f"--fault {text!r}: {kind} takes a motor index 0..{NUM_JOINTS - 1}, got {args[0]:g}")
        return cls(t=t, kind=kind, args=args, duration=duration)


class SimServer:
    """The fake robot: physics, DDS endpoints and the motion_switcher service.

    Args:
        robot: Robot config (topics, joint names, limits).
        domain: DDS domain id.
        interface: Network interface for DDS.
        model_path: Another Go2 MJCF, or None for the bundled one.
        faults: Faults active from the start.
        schedule: Faults that start later.
        sport_mode_active: Start with sport mode owning the motors (as a robot after boot).
        pose: Start pose, "lying" or "standing".
        seed: Seed for noise and drops.
        sportstate_hz: Rate of rt/sportmodestate (Hz).
        encoder_offset: Constant error added to some motors' reported q (rad), SDK index -> offset: a
            miscalibrated encoder, or a joint that reads outside its limits.
        command_log: Keep the :attr:`command_log`.
        clock: "wall" to serve in real time; "sim" to own a simulated clock and step once the controller has
            answered each tick (lockstep, see :mod:`~masq_deploy.drivers.mujoco_sim.simtime`).
        answer_timeout_s: With ``clock="sim"``: wall-clock seconds to wait for the controller's answer to a tick,
            once it has answered one, before the tick goes ahead without it.
        trace: Keep the :attr:`trace` (the ground truth of every tick), to compare two runs.
    """

    def __init__(
        self,
        robot: RobotConfig,
        *,
        domain: int,
        interface: str = "lo",
        model_path: str | Path | None = None,
        faults: SimFaults | None = None,
        schedule: list[ScheduledFault] | None = None,
        sport_mode_active: bool = True,
        pose: str = "lying",
        seed: int = 0,
        sportstate_hz: float = 100.0,
        encoder_offset: dict[int, float] | None = None,
        command_log: bool = False,
        clock: str = "wall",
        answer_timeout_s: float = LOCKSTEP_ANSWER_TIMEOUT_S,
        trace: bool = False,
    ) -> None:
        if clock not in CLOCKS:
            raise ConfigError(f"clock {clock!r}: expected one of {', '.join(CLOCKS)}")
        if not answer_timeout_s > 0:
            raise ConfigError(f"answer timeout {answer_timeout_s!r}: expected a number of seconds > 0")
        self.clock, self.answer_timeout_s = clock, float(answer_timeout_s)
        self.robot = robot
        self.sim = Go2Sim(robot, model_path, faults=faults, seed=seed)
        self.sim.reset(pose)
        self.domain, self.interface = domain, interface
        self.schedule = sorted(schedule or [], key=lambda f: f.t)
        self.sport_mode = "normal" if sport_mode_active else ""
        self.period = 1.0 / robot.rates.command_hz
        self.substeps = max(1, round(self.period / self.sim.physics_dt))
        self.sport_every = max(1, round(robot.rates.command_hz / sportstate_hz))
        self.encoder_offset = np.zeros(NUM_JOINTS)
        for i, off in (encoder_offset or {}).items():
            self.encoder_offset[i] = off
        self.stats: collections.Counter[str] = collections.Counter()
        self._rng = random.Random(seed)
        self._stop = threading.Event()
        self._state_stopped_until: float | None = None
        self._dead_until: float | None = None
        self._drop_until: float | None = None
        #: The tick every LowState carries while ``freeze_tick`` lasts, and until when; the ms ``rewind_tick``
        #: takes off the tick, and until when.
        self._tick_frozen: int | None = None
        self._tick_frozen_until: float | None = None
        self._tick_back_ms = 0
        self._tick_back_until: float | None = None
        self._delayed: collections.deque[tuple[float, bytes, int]] = collections.deque()
        #: Sensor faults in force (nan_joint, nan_imu, zero_quat) and the simulator time each lasts until.
        self._sensor_faults: dict[str, float] = {}
        self._nan_joint = 0
        #: ``tick`` of the newest LowState published (ms); -1 before the first. The simulated clock carries it.
        self.state_tick_sent = -1
        #: LowCmd frames taken from DDS and not yet fed to the motors, oldest first (see :meth:`_take_commands`).
        self._backlog: collections.deque[tuple[bytes, int]] = collections.deque(maxlen=CMD_BACKLOG)
        #: The deadline (monotonic s) of the tick :meth:`run` is in; None outside it.
        self._deadline: float | None = None
        # The robot ignores frames with a bad CRC; so does the fake, and it counts them.
        self._cmds = FrameFilter(
            LowCmdBuffer, self.stats, ("lowcmd_received", "lowcmd_bad_frame", "lowcmd_bad_crc", "lowcmd_valid")
        )
        self._rx = self._cmds.latest
        self._tx = LowStateBuffer()
        self._sport = SportModeStateBuffer()
        self._tx.head[:] = (0xFE, 0xEF)
        self._tx.level_flag = 0xFF
        self._tx.power_v = 28.8
        self._tx.bms_soc = 100
        self._q = np.zeros(NUM_JOINTS)
        self._zeros = np.zeros(NUM_JOINTS)
        self._on_step: list[Callable[[SimServer], None]] = []
        #: The latest stalls, ``[monotonic start (s), length (s)]``; see :meth:`run`.
        self.stalls: collections.deque[list[float]] = collections.deque(maxlen=STALLS_KEPT)
        self.stall_max_s = 0.0
        #: Each scheduled fault as it fired: ``[kind, monotonic time (s), simulator time (s)]``, so a test or an
        #: evaluator can put the controller's reaction on the same clock as the fault.
        self.fired: list[list] = []
        #: In lockstep, the simulator times (ms) of the first ticks that went ahead without the controller's answer:
        #: after it has gone, or where the host held it up past the answer timeout (then the run was not lockstep).
        self.answer_timeouts_ms: list[int] = []
        #: With ``command_log``: the LowCmds that reached the motors, from which a controller that kept what it
        #: sent gets its command latency (:mod:`~masq_deploy.drivers.mujoco_sim.latency`). None when off.
        self.command_log: CommandLog | None = CommandLog() if command_log else None
        #: With ``trace``: per tick, ``(simulator time (s), qpos, qvel)`` after its physics step. None when off.
        self.trace: list[tuple[float, np.ndarray, np.ndarray]] | None = [] if trace else None

    # ---- DDS --------------------------------------------------------------------------------------
    def open(self) -> None:
        """Create the participant, endpoints and RPC services."""
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.qos import Policy, Qos
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        from masq_deploy.drivers.go2 import rpc
        from masq_deploy.drivers.go2.msgs import LowCmd_, LowState_, SportModeState_
        from masq_deploy.drivers.go2.transport import configure_cyclonedds

        configure_cyclonedds(self.interface)
        dds = self.robot.dds
        self._dp = dp = DomainParticipant(self.domain)
        backlog = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(CMD_BACKLOG))
        self._cmd_reader = DataReader(dp, Topic(dp, dds.lowcmd_topic, LowCmd_), qos=backlog)
        self._state_writer = DataWriter(dp, Topic(dp, dds.lowstate_topic, LowState_), qos=rpc.WRITER_QOS)
        self._sport_writer = DataWriter(dp, Topic(dp, dds.sportstate_topic, SportModeState_), qos=rpc.WRITER_QOS)
        if self.clock == "sim":
            from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState, WaitSet

            from masq_deploy.drivers.mujoco_sim.simtime import CLOCK_TOPIC, SimClock_

            self._clock_writer = DataWriter(dp, Topic(dp, CLOCK_TOPIC, SimClock_), qos=rpc.WRITER_QOS)
            self._cmd_waitset = WaitSet(dp)
            mask = SampleState.Any | ViewState.Any | InstanceState.Any
            self._cmd_waitset.attach(ReadCondition(self._cmd_reader, mask))
        self._servers = [
            rpc.RpcServer(
                dp,
                dds.motion_switcher_service,
                {
                    rpc.API_CHECK_MODE: self._check_mode,
                    rpc.API_SELECT_MODE: self._select_mode,
                    rpc.API_RELEASE_MODE: self._release_mode,
                },
            ),
            rpc.RpcServer(
                dp,
                rpc.SPORT,
                {
                    rpc.API_SPORT_DAMP: lambda p: (0, ""),
                    rpc.API_SPORT_STAND_DOWN: lambda p: (0, ""),
                    rpc.API_SPORT_STAND_UP: lambda p: (0, ""),
                },
            ),
        ]

    def _check_mode(self, parameter: str) -> tuple[int, str]:
        return 0, json.dumps({"form": "0", "name": self.sport_mode})

    def _select_mode(self, parameter: str) -> tuple[int, str]:
        try:
            self.sport_mode = str(json.loads(parameter or "{}").get("name", "normal"))
        except (ValueError, AttributeError):
            return 3102, ""
        return 0, ""

    def _release_mode(self, parameter: str) -> tuple[int, str]:
        if self.sport_mode:
            log.info("sport mode %r released", self.sport_mode)
        self.sport_mode = ""
        self.sim.clear_command()
        return 0, ""

    @property
    def sim_ms(self) -> int:
        """The simulator time in whole ms: the clock of the LowState tick and of the command log."""
        return round(self.sim.time * 1000.0)

    # ---- faults -----------------------------------------------------------------------------------
    def stop_state(self, duration: float = 0.0) -> None:
        """Stop publishing LowState, for ``duration`` s (0: for good)."""
        self._state_stopped_until = float("inf") if duration <= 0 else self.sim.time + duration

    def kill_motor(self, index: int, duration: float = 0.0) -> None:
        """Make one motor stop responding."""
        self.sim.faults.dead_motor = int(index)
        self._dead_until = float("inf") if duration <= 0 else self.sim.time + duration

    def _apply_fault(self, f: ScheduledFault) -> None:
        log.warning("fault at %.3f s: %s %s for %s s", self.sim.time, f.kind, f.args, f.duration or "ever")
        self.stats[f"fault_{f.kind}"] += 1
        if f.kind == "stop_state":
            self.stop_state(f.duration)
        elif f.kind == "push":
            self.sim.push(f.args, f.duration or 0.1)
        elif f.kind == "dead_motor":
            self.kill_motor(int(f.args[0]), f.duration)
        elif f.kind == "drop":
            self.sim.faults.state_drop_rate = f.args[0]
            self._drop_until = float("inf") if f.duration <= 0 else self.sim.time + f.duration
        elif f.kind == "latency":
            self.sim.faults.latency_s = f.args[0]
        elif f.kind == "noise":
            self.sim.faults.sensor_noise_std = f.args[0]
        elif f.kind == "stall":
            time.sleep(f.duration)
        elif f.kind == "freeze_tick":
            self._tick_frozen = max(self.sim_ms - self._tick_back_ms, 0)
            self._tick_frozen_until = float("inf") if f.duration <= 0 else self.sim.time + f.duration
        elif f.kind in ("nan_joint", "nan_imu", "zero_quat"):
            if f.kind == "nan_joint":
                self._nan_joint = int(f.args[0])
            self._sensor_faults[f.kind] = float("inf") if f.duration <= 0 else self.sim.time + f.duration
        elif f.kind == "rewind_tick":
            self._tick_back_ms = round(f.args[0] * 1000.0)
            self._tick_back_until = float("inf") if f.duration <= 0 else self.sim.time + f.duration

    # ---- one tick ---------------------------------------------------------------------------------
    def _take_commands(self) -> None:
        """Feed the motors the newest frame that has arrived; in a tick that started a period or more late, the
        newest one written by the tick's deadline.

        Such a tick is the host's doing (it held the fake robot up, and the ticks after run back to back to catch
        up). The controller went on writing through the stall, so each tick that catches up acts on the frame that
        was newest at its deadline, as a robot that ran on time would have, and keeps the later ones for the ticks
        after it: a stall of the fake robot loses no policy step's targets, and adds no latency. The check is made
        here, after any ``stall`` fault of this tick has slept.
        """
        from masq_deploy.drivers.go2.codec import take_raw_stamped

        backlog = self._backlog
        backlog.extend(take_raw_stamped(self._cmd_reader, CMD_BACKLOG))
        due = len(backlog)
        if self._deadline is not None and backlog:
            late_ns = time.monotonic_ns() - round(self._deadline * 1e9)
            if late_ns >= self.period * 1e9:
                # The deadline on the writers' clock (this host's real-time clock, where the controller runs).
                cutoff = time.time_ns() - late_ns
                due = next((i for i, (_, stamp) in enumerate(backlog) if stamp > cutoff), due)
        if due < len(backlog):
            self.stats["lowcmd_held_ticks"] += 1
        valid = self._cmds.feed([backlog.popleft()[0] for _ in range(due)])
        if not valid:
            return
        if self.sport_mode:
            # The sport service owns the motors: low-level commands are not followed.
            self.stats["lowcmd_ignored_sport_mode"] += 1
            return
        rx = self._rx
        active = rx.mode[:NUM_JOINTS] == MODE_FOC
        z = self._zeros
        self.sim.set_command(
            np.where(active, rx.q[:NUM_JOINTS], z),
            np.where(active, rx.dq[:NUM_JOINTS], z),
            np.where(active, rx.kp[:NUM_JOINTS], z),
            np.where(active, rx.kd[:NUM_JOINTS], z),
            np.where(active, rx.tau[:NUM_JOINTS], z),
        )
        self.stats["lowcmd_applied"] += 1
        if self.command_log is not None:
            # It acts from the physics step that follows, which starts at the current simulator time.
            self.command_log.add(int(rx.crc), self.sim_ms)

    def _publish_state(self, now: float) -> None:
        s = self.sim.state()
        tx = self._tx
        tx.q[:NUM_JOINTS] = s.q + self.encoder_offset
        tx.dq[:NUM_JOINTS] = s.dq
        tx.ddq[:NUM_JOINTS] = s.ddq
        tx.tau_est[:NUM_JOINTS] = s.tau_est
        tx.mode[:NUM_JOINTS] = MODE_FOC
        tx.temperature[:NUM_JOINTS] = 35
        tx.quaternion[:] = s.imu_quat
        tx.gyroscope[:] = s.gyro
        tx.accelerometer[:] = s.acc
        tx.rpy[:] = s.rpy
        np.clip(np.rint(s.foot_force), -32768, 32767, out=s.foot_force)
        tx.foot_force[:] = s.foot_force
        tx.foot_force_est[:] = s.foot_force
        if self._sensor_faults:
            self._corrupt_sensors(tx)
        tick = max(s.tick_ms - self._tick_back_ms, 0) if self._tick_frozen is None else self._tick_frozen
        tx.tick = tick & 0xFFFFFFFF
        frame = tx.encode()
        t = self.sim.time
        if self._state_stopped_until is not None:
            if t < self._state_stopped_until - TIME_SLACK_S:
                self.stats["lowstate_withheld"] += 1
                return
            self._state_stopped_until = None
        faults = self.sim.faults
        dropped = bool(faults.state_drop_rate) and self._rng.random() < faults.state_drop_rate
        if dropped:
            self.stats["lowstate_dropped"] += 1
        if faults.latency_s > 0 or self._delayed:
            if not dropped:
                self._delayed.append((now + faults.latency_s, bytes(frame), tx.tick))
            # The states that are due go out on this tick whether or not its own state was dropped.
            while self._delayed and self._delayed[0][0] <= now + TIME_SLACK_S:
                _, late, tick = self._delayed.popleft()
                self._send_state(late, tick)
        elif not dropped:
            self._send_state(frame, tx.tick)

    def _corrupt_sensors(self, tx: LowStateBuffer) -> None:
        t = self.sim.time
        for kind, until in list(self._sensor_faults.items()):
            if t >= until - TIME_SLACK_S:
                del self._sensor_faults[kind]
            elif kind == "nan_joint":
                tx.q[self._nan_joint] = np.nan
            elif kind == "nan_imu":
                tx.gyroscope[:] = np.nan
                tx.accelerometer[:] = np.nan
            else:
                tx.quaternion[:] = 0.0

    def _send_state(self, frame: bytes | memoryview, tick: int) -> None:
        from masq_deploy.drivers.go2.codec import write_raw

        write_raw(self._state_writer, frame)
        self.state_tick_sent = tick
        self.stats["lowstate_sent"] += 1

    def _publish_sport(self) -> None:
        from masq_deploy.drivers.go2.codec import write_raw

        gt = self.sim.ground_truth()
        sp = self._sport
        t = self.sim.time
        sp.stamp_sec = int(t)
        sp.stamp_nanosec = int((t % 1.0) * 1e9)
        sp.position[:] = gt.base_pos
        sp.velocity[:] = gt.lin_vel_world
        sp.yaw_speed = float(gt.ang_vel_body[2])
        sp.body_height = float(gt.base_pos[2])
        sp.quaternion[:] = gt.base_quat
        sp.gyroscope[:] = gt.ang_vel_body
        write_raw(self._sport_writer, sp.encode())

    def _expire_faults(self) -> None:
        t = self.sim.time + TIME_SLACK_S
        if self._dead_until is not None and t >= self._dead_until:
            self.sim.faults.dead_motor = None
            self._dead_until = None
        if self._drop_until is not None and t >= self._drop_until:
            self.sim.faults.state_drop_rate = 0.0
            self._drop_until = None
        if self._tick_frozen_until is not None and t >= self._tick_frozen_until:
            self._tick_frozen = self._tick_frozen_until = None
        if self._tick_back_until is not None and t >= self._tick_back_until:
            self._tick_back_ms, self._tick_back_until = 0, None

    def step(self, now: float, k: int) -> None:
        """One 2 ms tick: commands in, physics, state out."""
        while self.schedule and self.schedule[0].t <= self.sim.time + TIME_SLACK_S:
            f = self.schedule.pop(0)
            self.fired.append([f.kind, round(now, 4), round(self.sim.time, 4)])
            self._apply_fault(f)
        self._expire_faults()
        self._take_commands()
        self.sim.step(self.substeps)
        if self.trace is not None:
            d = self.sim.data
            self.trace.append((self.sim.time, d.qpos.copy(), d.qvel.copy()))
        self._publish_state(now)
        if k % self.sport_every == 0:
            self._publish_sport()
        for fn in self._on_step:
            fn(self)

    # ---- real-time loop ----------------------------------------------------------------------------
    def run(self, duration: float | None = None) -> None:
        """Serve until :meth:`stop` (or for ``duration`` s of wall time), on the server's clock."""
        if self.clock == "sim":
            self._run_lockstep(duration)
        else:
            self._run_realtime(duration)

    def _run_lockstep(self, duration: float | None) -> None:
        """Serve on a simulated clock: publish a tick's LowState and clock sample, wait for the controller's
        answer, step; before the first answer, publish the first instant again and again without stepping.

        ``duration`` bounds the wall time, as in real time: a process that stops by itself.
        """
        wall0 = time.monotonic()
        k = 0
        answered_once = False
        self._publish_state(self.sim.time)
        self._publish_sport()
        self._send_clock()
        while not self._stop.is_set() and (duration is None or time.monotonic() - wall0 < duration):
            t_ns = round(self.sim.time * 1e9)
            if not answered_once:
                if not self._await_answer(t_ns, IDLE_REPUBLISH_S):
                    # The same instant again, past the faults (no random draw depends on how long a start took).
                    self._send_state(self._tx.encode(), self._tx.tick)
                    self._send_clock()
                    continue
                answered_once = True
            elif not self._await_answer(t_ns, self.answer_timeout_s):
                self.stats["answer_timeouts"] += 1
                if len(self.answer_timeouts_ms) < STALLS_KEPT:
                    self.answer_timeouts_ms.append(self.sim_ms)
            self.step(self.sim.time, k)
            k += 1
            self._send_clock()
        self.stats["ticks"] += k

    def _send_clock(self) -> None:
        from masq_deploy.drivers.go2.codec import write_raw
        from masq_deploy.drivers.mujoco_sim.simtime import encode_clock

        write_raw(self._clock_writer, encode_clock(round(self.sim.time * 1e9), self.state_tick_sent))
        self.stats["clock_sent"] += 1

    def _await_answer(self, t_ns: int, timeout_s: float) -> bool:
        """Take LowCmd frames into the backlog until one answers the instant ``t_ns`` (its source timestamp is that
        instant) or ``timeout_s`` of wall time has passed; returns whether one did."""
        from cyclonedds.util import duration

        from masq_deploy.drivers.go2.codec import take_raw_stamped

        backlog = self._backlog
        give_up = time.monotonic() + timeout_s
        while True:
            frames = take_raw_stamped(self._cmd_reader, CMD_BACKLOG)
            backlog.extend(frames)
            # Exactly this instant: the controller stamps the instant it answers, and no clock but this one can
            # produce it (a controller in real time stamps the time of day, which answers nothing).
            if any(stamp == t_ns for _, stamp in frames):
                return True
            left = give_up - time.monotonic()
            if left <= 0 or self._stop.is_set():
                return False
            self._cmd_waitset.wait(duration(seconds=min(left, 0.05)))

    def _run_realtime(self, duration: float | None) -> None:
        """Serve in real time until :meth:`stop` (or for ``duration`` s of wall time).

        Each tick's start is checked against its deadline. A tick that starts more than ``STALL_S`` late is a
        stall of the fake robot itself (the host did not run it: a busy or virtual machine), and it is kept in
        :attr:`stalls`, because the controller sees it as a robot that went silent.
        """
        period = self.period
        start = time.monotonic()
        k = 0
        late = 0
        stalled = False
        while True:
            now = time.monotonic()
            stalled = self._track_stall(now, now - (start + k * period), stalled)
            # Checked after the stall bookkeeping, so a stall that ends in a stop request is still recorded.
            if self._stop.is_set() or (duration is not None and now - start >= duration):
                break
            self._deadline = start + k * period
            self.step(now, k)
            k += 1
            deadline = start + k * period
            now = time.monotonic()
            delay = deadline - now
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:
                # Far behind (a stall): recorded at its whole length, then skipped instead of caught up in a burst
                # (the next tick then starts on time, and so ends the stall).
                stalled = self._track_stall(now, -delay, stalled)
                late += 1
                start += -delay
        self._deadline = None
        if stalled:
            self._end_stall()
        self.stats["ticks"] += k
        self.stats["resyncs"] += late

    def _track_stall(self, now: float, lag: float, stalled: bool) -> bool:
        """Book a tick that starts ``lag`` s after its deadline at monotonic time ``now``; returns whether the fake
        robot is in a stall now. One stall lasts however many late ticks it takes to catch up; its length is the
        largest lag."""
        if lag > STALL_S:
            if not stalled:
                self.stalls.append([now - lag, lag])
                self.stats["stalls"] += 1
            elif lag > self.stalls[-1][1]:
                self.stalls[-1][1] = lag
            return True
        if stalled:
            self._end_stall()
        return False

    def _end_stall(self) -> None:
        lag = self.stalls[-1][1]
        self.stall_max_s = max(self.stall_max_s, lag)
        if lag > self.robot.safety.state_timeout_s:
            self.stats["stalls_over_state_timeout"] += 1
            log.warning(
                "the fake robot was held up %.1f ms (longer than the %.0f ms state watchdog): the host did not "
                "run it on time",
                lag * 1e3,
                self.robot.safety.state_timeout_s * 1e3,
            )

    def timing_report(self) -> dict:
        """The stall record, for the summary line: count, largest (ms) and the latest stalls as
        ``[monotonic start (s), length (ms)]``; and the faults that fired, as :attr:`fired`."""
        return {
            "stall_max_ms": round(self.stall_max_s * 1e3, 2),
            "stalls": [[round(t, 4), round(lag * 1e3, 2)] for t, lag in self.stalls],
            "faults_fired": list(self.fired),
            "answer_timeouts_ms": list(self.answer_timeouts_ms),
        }

    def stop(self) -> None:
        """Ask :meth:`run` to return (thread- and signal-safe)."""
        self._stop.set()

    def watch_parent(self, pid: int, period_s: float = 0.5) -> None:
        """Stop when process ``pid`` is gone, so a fake robot never outlives the run that started it."""

        def watch() -> None:
            while not self._stop.wait(period_s):
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    log.warning("parent process %d is gone: stopping", pid)
                    self.stop()
                except PermissionError:
                    pass

        threading.Thread(target=watch, name="parent-watch", daemon=True).start()

    def close(self) -> None:
        """Stop RPC services and drop DDS entities."""
        for s in getattr(self, "_servers", []):
            s.close()
        self._servers = []
        self._dp = None
        self.sim.close()


def save_trace(path: str | Path, trace: list[tuple[float, np.ndarray, np.ndarray]]) -> int:
    """Write a :attr:`SimServer.trace` as ``t`` (n,), ``qpos`` (n, nq) and ``qvel`` (n, nv) arrays; returns n."""
    n = len(trace)
    np.savez(
        path,
        t=np.array([t for t, _, _ in trace]),
        qpos=np.array([q for _, q, _ in trace]).reshape(n, -1),
        qvel=np.array([v for _, _, v in trace]).reshape(n, -1),
    )
    return n


def stall_behind(summary: dict, t: float, state_timeout_s: float) -> tuple[float, float] | None:
    """The fake robot's own stall that explains a state-watchdog trip at monotonic time ``t``, if there is one.

    Args:
        summary: The fake robot's summary (its "stopped" line): ``stalls`` as ``[start (s), length (ms)]``.
        t: When the watchdog tripped (the loop's clock; the same host's monotonic clock).
        state_timeout_s: The watchdog's limit (s).

    Returns:
        ``(start, length_ms)`` of a stall that began before ``t``, overlapped the watchdog's window and lasted
        at least :data:`STALL_SHARE` of it (a shorter one leaves the rest of the silence to another cause, the
        controller's own host among them), or None.
    """
    for start, ms in reversed(summary.get("stalls", [])):
        long_enough = ms / 1e3 >= STALL_SHARE * state_timeout_s
        if long_enough and start <= t and start + ms / 1e3 >= t - state_timeout_s:
            return float(start), float(ms)
    return None


def host_stall_behind(fault: object, summary: dict, state_timeout_s: float) -> tuple[str, float] | None:
    """Which side the host held up when a state-watchdog trip ended a HIL run, if either.

    Args:
        fault: The event that latched DAMPING (:class:`~masq_deploy.safety.supervisor.SafetyEvent`), or None.
        summary: The fake robot's summary, with its stalls.
        state_timeout_s: The watchdog's limit (s).

    Returns:
        ``("the fake robot", ms)`` when its own stall covered the watchdog's window (:func:`stall_behind`),
        ``("the control loop", ms)`` when the tick that tripped started at least :data:`STALL_SHARE` of the
        limit late, or None: the trip had another cause.
    """
    if fault is None or getattr(fault, "kind", None) != "state_timeout":
        return None
    stall = stall_behind(summary, fault.t, state_timeout_s)
    if stall is not None:
        return "the fake robot", stall[1]
    late = float(getattr(fault, "tick_late_s", 0.0))
    if late >= STALL_SHARE * state_timeout_s:
        return "the control loop", late * 1e3
    return None
