"""The fake robot's ground truth (its rt/sportmodestate), read in the rerun writer process and put on the loop's
clock."""

from __future__ import annotations

import time

import numpy as np
from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from masq_deploy.drivers.go2.codec import SportModeStateBuffer
from masq_deploy.drivers.go2.dds_raw import take_raw
from masq_deploy.drivers.go2.msgs import SportModeState_
from masq_deploy.drivers.go2.transport import configure_cyclonedds

#: The truth reader's QoS: reliable, and 10 s of 100 Hz samples deep. It is polled from the rerun writer process
#: between the snapshots it writes, which on a loaded host falls behind the run by more than the 10 samples of the
#: driver's reader QoS: the samples it missed were gone from the recording. It runs in no process of the loop.
TRUTH_QOS = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(1000))


class TruthReader:
    """A reader of the fake robot's rt/sportmodestate on a participant of its own.

    The samples carry the fake robot's clock. On simulated time that is the loop's clock too (``same_clock``);
    in real time they are placed on the loop's clock (``time.monotonic``, which all processes of the machine share)
    by the smallest arrival-minus-stamp offset seen so far: the clock offset plus the smallest delivery latency.
    """

    def __init__(self, topic: str, domain: int, interface: str, *, same_clock: bool = False) -> None:
        configure_cyclonedds(interface)
        self._dp = DomainParticipant(domain)
        self._reader = DataReader(self._dp, Topic(self._dp, topic, SportModeState_), qos=TRUTH_QOS)
        self._buf = SportModeStateBuffer()
        self._offset = 0.0 if same_clock else float("inf")
        self._same_clock = same_clock

    def poll(self) -> list[tuple[float, np.ndarray, np.ndarray, np.ndarray]]:
        """Samples since the last call: ``(loop time, position (3,), world velocity (3,), quat wxyz (4,))``."""
        out = []
        now = time.monotonic()
        for raw in take_raw(self._reader, max_samples=1000):
            try:
                b = self._buf.update(raw)
            except ValueError:
                continue
            stamp = b.stamp_sec + 1e-9 * b.stamp_nanosec
            if not self._same_clock:
                self._offset = min(self._offset, now - stamp)
            out.append((stamp + self._offset, b.position.copy(), b.velocity.copy(), b.quaternion.copy()))
        return out

    def close(self) -> None:
        """Drop the participant (which deletes its reader)."""
        self._reader = None
        self._dp = None
