"""The seam between the Go2 driver and the network: raw LowState frames in, raw LowCmd frames out.

:class:`DdsTransport` is the real one (CycloneDDS on a named interface and domain). Unit tests pass a
fake with the same methods; the end-to-end tests use the real one against the fake robot.
"""

from __future__ import annotations

import os
import threading
import time
import uuid
from typing import Protocol

from cyclonedds._clayer import ddspy_take
from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsParticipant
from cyclonedds.core import DDSException, InstanceState, Qos, SampleState, ViewState
from cyclonedds.domain import DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from masq_deploy.drivers.go2.dds_config import cyclonedds_xml
from masq_deploy.drivers.go2.dds_raw import take_raw, write_raw
from masq_deploy.drivers.go2.msgs import LowCmd_, LowState_
from masq_deploy.drivers.go2.rpc import READER_QOS, WRITER_QOS, MotionSwitcherClient

#: Samples of other processes' LowCmd kept between two takes (the reader's history depth).
_FOREIGN_KEPT = 64
#: Most participants read from discovery when naming another commander.
_PARTICIPANTS_READ = 1024
_ANY_SAMPLE = SampleState.Any | ViewState.Any | InstanceState.Any

#: Guards the process-wide CycloneDDS configuration (it is read once, at the first participant).
_CONFIG_LOCK = threading.Lock()
_configured: str | None = None


def configure_cyclonedds(interface: str, peers: list[str] | None = None) -> str:
    """Bind this process's CycloneDDS to ``interface`` (before any participant exists).

    Returns:
        The XML in force. A second call with another interface raises: CycloneDDS reads its
        configuration once per process.
    """
    global _configured
    xml = cyclonedds_xml(interface, peers)
    with _CONFIG_LOCK:
        if _configured is None:
            os.environ["CYCLONEDDS_URI"] = xml
            _configured = xml
        elif _configured != xml:
            raise RuntimeError(
                f"CycloneDDS in this process is already bound to another configuration; cannot switch to {interface!r}"
            )
    return xml


class Transport(Protocol):
    """What the Go2 driver needs from the network."""

    #: Human-readable description for error messages: interface, domain, topics.
    description: str
    #: Whether the robot on the other end runs on the wall clock (the driver's watchdog thread runs only then).
    #: Optional: a transport without it counts as not on the wall clock.
    wall_clock: bool

    def open(self) -> None:
        """Create the participant, the LowState reader and the LowCmd writer."""

    def take_lowstate(self) -> list[bytes]:
        """Serialized LowState samples received since the last call, oldest first; never blocks."""

    def write_lowcmd(self, frame: memoryview | bytes) -> None:
        """Publish one serialized LowCmd."""

    def foreign_lowcmds(self, window_s: float) -> int:
        """How many LowCmd samples other processes published during the next ``window_s`` seconds."""

    def take_foreign_lowcmds(self) -> list[int]:
        """The publication handles of the LowCmd samples other participants published since the last call, oldest
        first; never blocks. Optional: a transport without it is not watched for another commander while active."""

    def describe_lowcmd_publisher(self, handle: int) -> str:
        """Who publishes LowCmd through the writer ``handle`` names (from :meth:`take_foreign_lowcmds`), in words."""

    def release_sport_mode(self, timeout_s: float) -> list[str]:
        """Make sure no sport mode owns the motors; returns the modes that were released."""

    def close(self) -> None:
        """Delete every DDS entity; idempotent."""


class DdsTransport:
    """CycloneDDS on one interface and domain, with the Go2's topics.

    Args:
        interface: Network interface name (``eth0``, ``lo``...).
        domain: DDS domain id.
        lowstate_topic, lowcmd_topic: Topic names.
        motion_switcher: RPC service name of the motion switcher.
        rpc_timeout_s: Seconds to wait for one RPC answer.
    """

    def __init__(
        self,
        *,
        interface: str,
        domain: int,
        lowstate_topic: str = "rt/lowstate",
        lowcmd_topic: str = "rt/lowcmd",
        motion_switcher: str = "motion_switcher",
        rpc_timeout_s: float = 1.0,
    ) -> None:
        self.interface, self.domain = interface, domain
        self.lowstate_topic, self.lowcmd_topic = lowstate_topic, lowcmd_topic
        self.motion_switcher, self.rpc_timeout_s = motion_switcher, rpc_timeout_s
        self.description = f"interface {interface}, domain {domain}, topic {lowstate_topic}"
        self._dp = None
        self._participants = None

    @property
    def wall_clock(self) -> bool:
        """True: the robot serves in real time. A subclass that brings a clock of its own (``clock``, as
        :class:`~masq_deploy.drivers.mujoco_sim.simtime.SimTimeTransport`'s simulated one) is not on the wall
        clock."""
        return getattr(self, "clock", None) is None

    def open(self) -> None:
        """Create the participant and endpoints (the interface is checked first)."""
        configure_cyclonedds(self.interface)
        self._dp = DomainParticipant(self.domain)
        self._state_reader = DataReader(self._dp, Topic(self._dp, self.lowstate_topic, LowState_), qos=READER_QOS)
        cmd_topic = Topic(self._dp, self.lowcmd_topic, LowCmd_)
        self._cmd_writer = DataWriter(self._dp, cmd_topic, qos=WRITER_QOS)
        # A reader of our own command topic (blind to this participant's samples) reveals other
        # processes that also command the motors.
        blind = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(_FOREIGN_KEPT),
                    Policy.IgnoreLocal.Participant)
        self._cmd_reader = DataReader(self._dp, cmd_topic, qos=blind)

    def take_lowstate(self) -> list[bytes]:
        """Raw LowState frames since the last call."""
        return take_raw(self._state_reader, 32)

    def write_lowcmd(self, frame: memoryview | bytes) -> None:
        """Publish one raw LowCmd frame."""
        write_raw(self._cmd_writer, frame)

    def foreign_lowcmds(self, window_s: float) -> int:
        """LowCmd samples from other participants seen in a short listening window."""
        count = len(self.take_foreign_lowcmds())
        deadline = time.monotonic() + window_s
        while time.monotonic() < deadline:
            time.sleep(0.01)
            count += len(self.take_foreign_lowcmds())
        return count

    def take_foreign_lowcmds(self) -> list[int]:
        """Publication handles of the LowCmd samples other participants published since the last call (this
        participant's own are never seen), oldest first; never blocks. A take of the empty reader costs well under
        a microsecond, so the driver calls it on every read while active."""
        ret = ddspy_take(self._cmd_reader._ref, _ANY_SAMPLE, _FOREIGN_KEPT)
        if isinstance(ret, int):
            raise DDSException(ret, f"while taking from the reader of other processes' {self.lowcmd_topic}")
        if not ret:
            return ret
        # A writer that goes away leaves a sample without data: it commands nothing.
        return [info.publication_handle for _, info in ret if info.valid_data]

    def describe_lowcmd_publisher(self, handle: int) -> str:
        """The writer ``handle`` names, as DDS discovery knows it: its participant's GUID and what CycloneDDS
        announces about that participant (host name, process id and name, network addresses).

        Only on the fault path: the first call creates a reader of the built-in participant topic.
        """
        ep = self._cmd_reader.get_matched_publication_data(handle)
        if ep is None:
            return f"writer handle {handle:#x}, gone before it could be named"
        parts = [f"participant {ep.participant_key}"]
        props = self._participant_properties(ep.participant_key)
        if props is None:
            return parts[0] + ", not in this participant's discovery data"
        host, pid = props.get("__Hostname"), props.get("__Pid")
        if host:
            parts.append(f"host {host}")
        if pid:
            parts.append(f"pid {pid}" + (" (this process)" if pid == str(os.getpid()) else ""))
        if props.get("__ProcessName"):
            parts.append(f"process {props['__ProcessName']}")
        if props.get("__NetworkAddresses"):
            parts.append(f"addresses {props['__NetworkAddresses'][:80]}")
        if len(parts) == 1:
            parts.append("announcing no host or process")
        return ", ".join(parts)

    def _participant_properties(self, key: uuid.UUID) -> dict[str, str] | None:
        if self._participants is None:
            self._participants = BuiltinDataReader(self._dp, BuiltinTopicDcpsParticipant)
        for sample in self._participants.read(N=_PARTICIPANTS_READ):
            if sample.key == key:
                return {p.key: p.value for p in sample.qos if isinstance(p, Policy.Property)}
        return None

    def release_sport_mode(self, timeout_s: float) -> list[str]:
        """Release sport mode through the motion_switcher RPC."""
        client = MotionSwitcherClient(self._dp, timeout_s=self.rpc_timeout_s, service=self.motion_switcher)
        return client.ensure_released(timeout_s=timeout_s)

    def close(self) -> None:
        """Drop the participant (which deletes its endpoints)."""
        self._participants = None
        self._dp = None
