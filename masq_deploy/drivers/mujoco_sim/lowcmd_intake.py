"""The fake robot's LowCmd intake: frames from DDS, CRC checked, the one each tick acts on chosen.

A tick the host ran late takes the newest frame written by its deadline instead of the newest of all, so the
ticks that catch up on a stall act on the frames written during it, as a robot that had run on time would have.
In lockstep the intake also waits for the controller's answer to an instant.
"""

from __future__ import annotations

import collections
import threading
import time

from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState, WaitSet
from cyclonedds.domain import DomainParticipant
from cyclonedds.qos import Policy, Qos
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from masq_deploy.drivers.go2.codec import FrameFilter, LowCmdBuffer
from masq_deploy.drivers.go2.dds_raw import take_raw_stamped
from masq_deploy.drivers.go2.msgs import LowCmd_

#: Most LowCmd frames kept waiting for the ticks that catch up on a stall: a controller's 128 ms at 500 Hz, past
#: the 100 ms after which :meth:`~masq_deploy.drivers.mujoco_sim.server.SimServer.run` skips the missed ticks.
CMD_BACKLOG = 64


class LowCmdIntake:
    """LowCmd frames taken from DDS and not yet fed to the motors, and the newest valid one.

    The robot ignores frames with a bad CRC; so does the fake, and it counts them.

    Args:
        stats: The fake robot's counters (``lowcmd_received``, ``lowcmd_bad_frame``, ``lowcmd_bad_crc``,
            ``lowcmd_valid``, ``lowcmd_held_ticks``).
        period: The tick period (s).
    """

    def __init__(self, stats: collections.Counter[str], period: float) -> None:
        self.stats, self.period = stats, period
        self._filter = FrameFilter(
            LowCmdBuffer, stats, ("lowcmd_received", "lowcmd_bad_frame", "lowcmd_bad_crc", "lowcmd_valid")
        )
        #: The newest valid frame.
        self.latest: LowCmdBuffer = self._filter.latest
        #: Frames taken and not yet fed, oldest first, each with its source timestamp (ns).
        self.backlog: collections.deque[tuple[bytes, int]] = collections.deque(maxlen=CMD_BACKLOG)
        self._reader: DataReader | None = None
        self._waitset: WaitSet | None = None

    def open(self, dp: DomainParticipant, topic: str, *, lockstep: bool) -> None:
        """The reader of ``topic`` (and, in lockstep, a waitset to wait for the controller's answer on)."""
        qos = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(CMD_BACKLOG))
        self._reader = DataReader(dp, Topic(dp, topic, LowCmd_), qos=qos)
        if lockstep:
            self._waitset = WaitSet(dp)
            mask = SampleState.Any | ViewState.Any | InstanceState.Any
            self._waitset.attach(ReadCondition(self._reader, mask))

    def take(self, deadline: float | None) -> int:
        """Feed the filter the frames due for a tick whose deadline was ``deadline`` (monotonic s; None: every
        frame that has arrived); returns how many were valid (:attr:`latest` holds the newest of them).

        A tick that starts a period or more late is the host's doing (it held the fake robot up, and the ticks
        after run back to back to catch up). The controller went on writing through the stall, so each such tick
        takes the frames written by its deadline and keeps the later ones for the ticks after it: a stall of the
        fake robot loses no policy step's targets, and adds no latency.
        """
        backlog = self.backlog
        backlog.extend(take_raw_stamped(self._reader, CMD_BACKLOG))
        due = len(backlog)
        if deadline is not None and backlog:
            late_ns = time.monotonic_ns() - round(deadline * 1e9)
            if late_ns >= self.period * 1e9:
                # The deadline on the writers' clock (this host's real-time clock, where the controller runs).
                cutoff = time.time_ns() - late_ns
                due = next((i for i, (_, stamp) in enumerate(backlog) if stamp > cutoff), due)
        if due < len(backlog):
            self.stats["lowcmd_held_ticks"] += 1
        return self._filter.feed([backlog.popleft()[0] for _ in range(due)])

    def await_answer(self, t_ns: int, timeout_s: float, stop: threading.Event) -> bool:
        """Take frames into the backlog until one answers the instant ``t_ns`` (its source timestamp is that
        instant), ``timeout_s`` of wall time has passed or ``stop`` is set; returns whether one did."""
        backlog = self.backlog
        give_up = time.monotonic() + timeout_s
        while True:
            frames = take_raw_stamped(self._reader, CMD_BACKLOG)
            backlog.extend(frames)
            # Exactly this instant: the controller stamps the instant it answers, and no clock but this one can
            # produce it (a controller in real time stamps the time of day, which answers nothing).
            if any(stamp == t_ns for _, stamp in frames):
                return True
            left = give_up - time.monotonic()
            if left <= 0 or stop.is_set():
                return False
            self._waitset.wait(duration(seconds=min(left, 0.05)))
