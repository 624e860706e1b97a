"""Simulated time over DDS: the fake robot owns the clock, and the controller runs on it (lockstep).

As ROS 2's ``use_sim_time`` with its ``/clock``, and Gazebo in lockstep: the fake robot publishes a clock sample on
a topic of its own (:data:`CLOCK_TOPIC`) after each tick's LowState, then waits for the controller's answer before
it steps the physics again. Every byte of the robot's own traffic is unchanged: the same LowState and LowCmd types,
CRC, RPC and codec, through the same :class:`~masq_deploy.drivers.go2.go2.Go2Driver`.

The handshake, tick by tick:

1. The fake robot publishes LowState (tick = simulator ms) and then a clock sample ``(time_ns, state_tick)``:
   the simulator time, and the tick of the newest LowState it has published so far (a withheld or dropped state
   leaves it unchanged; a delayed one counts when it goes out).
2. The controller's :meth:`SimClock.sleep_until` returns once the clock has reached the deadline, this clock
   sample has not been answered yet, and the LowState it names has arrived. :meth:`SimClock.now` is that time,
   and stays so until the next ``sleep_until``: a tick sees one instant, and the driver's reads see only the
   states of instants up to it.
3. The controller's LowCmd goes out with that time as its DDS source timestamp (sample metadata, not a field of
   the message): that is the answer. The fake robot applies the newest valid frame and steps one command tick.

A controller that does not answer (not started yet, hung, gone) is waited for up to a wall-clock timeout per tick,
so its faults still play out in simulated time; before the first answer the fake robot does not advance at all,
so a run's simulated time starts at its controller's first command, whatever the host did before it.
"""

# No ``from __future__ import annotations`` here: cyclonedds resolves the wire type's field annotations as objects.
import struct
import time
from collections import Counter
from dataclasses import dataclass

import cyclonedds.idl.annotations as annotate
import cyclonedds.idl.types as types
from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState, WaitSet
from cyclonedds.idl import IdlStruct
from cyclonedds.qos import Policy, Qos
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from masq_deploy.config import RobotConfig
from masq_deploy.drivers.go2.cdr_layout import LOWSTATE_CDR_DTYPE
from masq_deploy.drivers.go2.codec import FrameError
from masq_deploy.drivers.go2.dds_raw import take_raw, write_raw
from masq_deploy.drivers.go2.go2 import Go2Driver
from masq_deploy.drivers.go2.transport import DdsTransport
from masq_deploy.errors import DriverTimeoutError

#: The topic of the fake robot's clock. Only the fake robot publishes it; the robot has no such topic, and nothing
#: on the robot's path waits for it.
CLOCK_TOPIC = "rt/masq_sim/clock"
#: A clock that reaches a deadline to within this much has reached it (ns): deadlines are sums of float periods.
DEADLINE_SLACK_NS = 1000
#: A LowState's tick (ms) belongs to an instant up to this much (ns) after the clock's: both round one float time.
STATE_SLACK_NS = 500_000
#: The LowState ``tick`` field's byte offset in a serialized frame.
_TICK_AT = LOWSTATE_CDR_DTYPE.fields["tick"][1]


@dataclass
@annotate.final
@annotate.autoid("sequential")
class SimClock_(IdlStruct, typename="masq_deploy::sim::dds_::SimClock_"):  # noqa: N801 - the wire type name
    """One tick of the fake robot's clock."""

    time_ns: types.uint64 = 0
    """Simulator time (ns)."""
    state_tick: types.int64 = -1
    """``tick`` of the newest LowState published so far (ms); -1 before the first."""


#: A serialized :class:`SimClock_`: encapsulation header (plain little-endian CDR), then the two 8-byte fields.
_CLOCK_FRAME = struct.Struct("<4sQq")
_CDR_LE_HEADER = b"\x00\x01\x00\x00"


def encode_clock(time_ns: int, state_tick: int) -> bytes:
    """A serialized :class:`SimClock_` sample."""
    return _CLOCK_FRAME.pack(_CDR_LE_HEADER, time_ns, state_tick)


def decode_clock(frame: bytes) -> tuple[int, int]:
    """``(time_ns, state_tick)`` of a serialized :class:`SimClock_` sample.

    Raises:
        FrameError: the frame is not one: wrong length or encapsulation header.
    """
    if len(frame) != _CLOCK_FRAME.size or frame[:4] != _CDR_LE_HEADER:
        raise FrameError(
            f"{CLOCK_TOPIC} frame: expected {_CLOCK_FRAME.size} bytes with header 00 01 00 00, got {len(frame)} bytes "
            f"starting {bytes(frame[:4]).hex(' ')}"
        )
    _, time_ns, state_tick = _CLOCK_FRAME.unpack(frame)
    return time_ns, state_tick


def state_tick(frame: bytes) -> int:
    """The ``tick`` of a serialized LowState (ms), read in place; -1 for a frame too short to hold it."""
    if len(frame) < _TICK_AT + 4:
        return -1
    return int.from_bytes(frame[_TICK_AT : _TICK_AT + 4], "little")


class SimTimeTransport(DdsTransport):
    """The Go2 transport, on a fake robot's simulated clock.

    The LowState reader and LowCmd writer are :class:`~masq_deploy.drivers.go2.transport.DdsTransport`'s own; this
    adds a reader of :data:`CLOCK_TOPIC` on the same participant, holds back the LowStates it takes while it waits,
    and stamps each LowCmd with the simulator time it answers. :attr:`clock` is the loop's clock.

    Args:
        clock_timeout_s: Wall-clock seconds without a clock sample after which the fake robot is gone
            (:meth:`SimClock.sleep_until` raises). A fake robot paused by its host, or by a ``stall`` fault, is
            waited for up to this long.
        state_wait_s: Wall-clock seconds to wait for a LowState the clock says was published (the two topics may
            arrive in either order) before the tick goes ahead without it; each such give-up is counted.
        **kwargs: :class:`~masq_deploy.drivers.go2.transport.DdsTransport`'s arguments.
    """

    def __init__(self, *, clock_timeout_s: float = 2.0, state_wait_s: float = 2.0, **kwargs: object) -> None:
        super().__init__(**kwargs)
        self.description += f", simulated time on {CLOCK_TOPIC}"
        self.clock_timeout_s, self.state_wait_s = clock_timeout_s, state_wait_s
        self.clock = SimClock(self)
        #: The instant the loop is on (ns): the newest clock sample's, as of the last :meth:`wait_until` (before the
        #: first command, as of the last take); -1 before the first sample.
        self.time_ns = -1
        #: Simulator time of the newest clock sample taken (ns).
        self._latest_ns = -1
        #: The newest clock sample's ``state_tick``, and the newest LowState tick taken here.
        self._announced = -1
        self._seen = -1
        #: Simulator time that the last LowCmd answered (ns).
        self._answered_ns = -1
        self._pending: list[bytes] = []
        #: Whether the last wait's pump brought in the announced LowState, with nothing taken since.
        self._complete = False
        self._last_clock_wall = time.monotonic()
        #: Counts: clock samples, LowStates waited for in vain, bad clock frames.
        self.sim_stats: Counter[str] = Counter()

    def open(self) -> None:
        """The Go2 endpoints, plus the clock reader and a waitset over it and the LowState reader."""
        super().open()
        qos = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(16))
        self._clock_reader = DataReader(self._dp, Topic(self._dp, CLOCK_TOPIC, SimClock_), qos=qos)
        self._waitset = WaitSet(self._dp)
        mask = SampleState.Any | ViewState.Any | InstanceState.Any
        for reader in (self._clock_reader, self._state_reader):
            self._waitset.attach(ReadCondition(reader, mask))
        self._last_clock_wall = time.monotonic()

    # ---- the Go2 transport's methods --------------------------------------------------------------
    def take_lowstate(self) -> list[bytes]:
        """The LowStates of instants up to the loop's (taken while waiting for the clock, then any newer ones);
        never blocks.

        A state of a later instant (the fake robot steps as soon as the loop has answered) waits for the loop to
        reach it, so what a read sees never depends on how fast the two processes ran: a read between ticks, such
        as the driver's on the way out, sees the same states as the tick before it.

        The first read after a wait that found the announced state takes nothing new from DDS: every state of that
        instant is already here, and a later one would wait.
        """
        if self._complete:
            self._complete = False
        else:
            self._pump()
        # Tick (ms) and clock (ns) are roundings of one simulator time: half a tick of slack covers both.
        now_ms = (self.time_ns + STATE_SLACK_NS) // 1_000_000
        frames = [f for f in self._pending if state_tick(f) <= now_ms]
        if len(frames) < len(self._pending):
            self._pending = [f for f in self._pending if state_tick(f) > now_ms]
        else:
            self._pending = []
        return frames

    def write_lowcmd(self, frame: memoryview | bytes) -> None:
        """Publish one LowCmd with the simulator time it answers as its source timestamp."""
        t = max(self.time_ns, 0)
        write_raw(self._cmd_writer, frame, timestamp_ns=t)
        self._answered_ns = t

    #: Time is the fake robot's: nothing passes while the controller is silent, so the driver keeps no watchdog.
    wall_clock = False

    def next_instant(self) -> None:
        """Wait for the first instant after the one the last LowCmd answered (for writes outside the loop, such as
        the driver's damping on the way out). A fake robot that is gone is not waited for: the write goes out
        regardless."""
        if self.sim_stats["next_instant_timed_out"]:
            return
        try:
            self.wait_until((max(self._answered_ns, 0) + 1 + DEADLINE_SLACK_NS) * 1e-9)
        except DriverTimeoutError:
            self.sim_stats["next_instant_timed_out"] += 1

    # ---- the clock --------------------------------------------------------------------------------
    def _pump(self) -> None:
        for frame in take_raw(self._clock_reader, 16):
            try:
                t, announced = decode_clock(frame)
            except FrameError:
                self.sim_stats["clock_bad_frame"] += 1
                continue
            self.sim_stats["clock_samples"] += 1
            self._last_clock_wall = time.monotonic()
            if t >= self._latest_ns:
                self._latest_ns, self._announced = t, max(self._announced, announced)
        if self._answered_ns < 0:
            # Before the first command the clock stands at its first instant: reads during start-up see it.
            self.time_ns = self._latest_ns
        frames = take_raw(self._state_reader, 32)
        if frames:
            self._pending.extend(frames)
            self._seen = max(self._seen, *(state_tick(f) for f in frames))

    def wait_until(self, deadline_s: float) -> None:
        """Block until the clock reaches ``deadline_s``, on a clock sample not yet answered, with its LowState here.

        Raises:
            DriverTimeoutError: no clock sample for :attr:`clock_timeout_s` of wall time: the fake robot is gone.
        """
        target = round(deadline_s * 1e9) - DEADLINE_SLACK_NS
        reached_at: float | None = None
        while True:
            self._pump()
            wall = time.monotonic()
            if self._latest_ns >= target and self._latest_ns > self._answered_ns:
                self.time_ns = self._latest_ns
                if self._seen >= self._announced:
                    self._complete = True
                    return
                if reached_at is None:
                    reached_at = wall
                elif wall - reached_at > self.state_wait_s:
                    # Lost on the way (a full socket buffer): go on with the state that is here, as the robot would.
                    self.sim_stats["state_waits_timed_out"] += 1
                    self._seen = self._announced
                    return
            elif wall - self._last_clock_wall > self.clock_timeout_s:
                raise DriverTimeoutError(
                    f"no {CLOCK_TOPIC} sample for {self.clock_timeout_s:g} s on {self.description}: the fake robot "
                    "stopped or was stopped"
                )
            self._waitset.wait(duration(milliseconds=5))


class SimClock:
    """The loop's clock on a fake robot's simulated time (see the module's docstring).

    :meth:`now` moves only in :meth:`sleep_until`, so every reading within a tick gives that tick's instant.
    """

    def __init__(self, transport: "SimTimeTransport") -> None:
        self._transport = transport

    def now(self) -> float:
        """Simulator time of the clock sample the loop is on (s); 0 before the first."""
        return max(self._transport.time_ns, 0) * 1e-9

    def sleep_until(self, deadline: float) -> None:
        """Return once the fake robot's clock reaches ``deadline`` (see :meth:`SimTimeTransport.wait_until`)."""
        self._transport.wait_until(deadline)


def sim_time_driver(robot: RobotConfig, *, interface: str | None = None, domain: int | None = None
                    ) -> tuple[Go2Driver, "SimClock"]:
    """The Go2 driver on a fake robot's simulated clock, and that clock for the loop.

    Args:
        robot: The robot config (topics, RPC timeout, DDS defaults).
        interface: Network interface; the config's when None.
        domain: DDS domain id; the config's when None.
    """
    dds = robot.dds
    transport = SimTimeTransport(
        interface=interface or dds.interface,
        domain=dds.domain if domain is None else domain,
        lowstate_topic=dds.lowstate_topic,
        lowcmd_topic=dds.lowcmd_topic,
        motion_switcher=dds.motion_switcher_service,
        rpc_timeout_s=dds.rpc_timeout_s,
    )
    clock = transport.clock
    return Go2Driver(robot, transport=transport, clock=clock.now), clock
