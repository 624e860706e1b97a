"""The Go2 driver: LowState in, LowCmd out, wire-compatible with the robot's own SDK.

Every LowState's CRC is checked; bad frames are dropped and counted, never used. Every LowCmd carries
head FE EF, level_flag 0xFF, mode 0x01 on the 12 leg motors, PosStopF/VelStopF with zero gains on the
unused motor slots, and its CRC. Reads never block: the DDS receive thread (CycloneDDS's own, outside
Python) queues frames in the reader, and :meth:`Go2Driver.read` takes the newest valid one.
"""

from __future__ import annotations

import time
from collections import Counter

import numpy as np

from masq_deploy.config import RobotConfig
from masq_deploy.drivers.base import NUM_JOINTS, Driver, JointCommand, RobotState
from masq_deploy.drivers.go2.codec import FrameFilter, LowCmdBuffer, LowStateBuffer
from masq_deploy.drivers.go2.transport import DdsTransport, Transport
from masq_deploy.errors import DriverError, DriverTimeoutError

#: Motor mode that enables a leg motor's PD loop.
MODE_FOC = 0x01


class Go2Driver(Driver):
    """A Unitree Go2 over DDS (or anything that speaks its topics, such as ``masq-deploy sim``).

    Args:
        robot: The robot config (joint names, limits, gains, DDS defaults).
        interface: Network interface; defaults to the config's ``dds.interface``.
        domain: DDS domain id; defaults to the config's ``dds.domain``.
        transport: The network seam; a :class:`DdsTransport` on ``interface``/``domain`` when None.
        release_sport_mode: Release sport mode through motion_switcher in :meth:`activate`.
        clock: Time source (s) used to stamp states: the loop's clock (a simulated one in lockstep). The wait for
            the first state in :meth:`configure` is always on the wall clock.
    """

    name = "go2"

    def __init__(
        self,
        robot: RobotConfig,
        *,
        interface: str | None = None,
        domain: int | None = None,
        transport: Transport | None = None,
        release_sport_mode: bool = True,
        clock=time.monotonic,
    ) -> None:
        super().__init__()
        self.robot = robot
        self.joint_names = tuple(robot.robot.joint_names)
        dds = robot.dds
        self.interface = interface or dds.interface
        self.domain = dds.domain if domain is None else domain
        self.transport = transport or DdsTransport(
            interface=self.interface,
            domain=self.domain,
            lowstate_topic=dds.lowstate_topic,
            lowcmd_topic=dds.lowcmd_topic,
            motion_switcher=dds.motion_switcher_service,
            rpc_timeout_s=dds.rpc_timeout_s,
        )
        self.release_sport_mode = release_sport_mode
        self.clock = clock
        #: Counts: states received/valid, crc_errors, frame_errors, commands sent.
        self.stats: Counter[str] = Counter()
        #: Sport modes released by activate(), for the run log.
        self.released_modes: list[str] = []
        self._filter = FrameFilter(
            LowStateBuffer, self.stats, ("states_received", "frame_errors", "crc_errors", "states_valid")
        )
        self._rx = self._filter.latest
        self._state = RobotState()
        self._tx = LowCmdBuffer()
        self._tx.set_low_level_header()
        self._tx.set_motors_stopped()
        self._tx.mode[:] = 0
        self._tx.mode[:NUM_JOINTS] = MODE_FOC
        self._sent = JointCommand()
        #: CRC of the last LowCmd published (it identifies the frame on the wire); 0 before the first.
        self.last_crc = 0
        self._tau_max = np.array(robot.joints.tau_max)

    # ---- lifecycle hooks --------------------------------------------------------------------------
    def _on_configure(self) -> None:
        self.transport.open()
        timeout = self.robot.dds.state_timeout_s
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._poll()
            if self._state.seq:
                return
            time.sleep(0.001)
        bad = f"; {self.stats['crc_errors']} frames with a bad CRC were dropped" if self.stats["crc_errors"] else ""
        raise DriverTimeoutError(
            f"no valid LowState within {timeout:.1f} s on {self.transport.description}{bad}. Usual causes: the robot "
            "is off or on another network interface (--iface), the domain id differs (--domain; the robot uses 0), "
            "the Ethernet cable, or a simulator that is not running"
        )

    def _on_activate(self) -> None:
        # Listen long enough to hear any publisher at 50 Hz or faster.
        others = self.transport.foreign_lowcmds(window_s=0.1)
        if others:
            raise DriverError(
                f"another process already publishes {self.robot.dds.lowcmd_topic} on {self.transport.description} "
                f"({others} commands in 0.1 s): stop it before taking control of the motors"
            )
        if self.release_sport_mode:
            self.released_modes = self.transport.release_sport_mode(timeout_s=10.0)
        self._poll()
        # The first command holds nothing: zero stiffness at the measured pose.
        self._write(JointCommand.damping(self.robot.gains.passive_kd))

    def _on_deactivate(self) -> None:
        self._poll()
        damp = JointCommand.damping(self.robot.gains.damping_kd)
        for _ in range(3):
            self._write(damp)

    def _on_shutdown(self) -> None:
        self.transport.close()

    # ---- I/O --------------------------------------------------------------------------------------
    def _poll(self) -> None:
        # Every frame is checked so each bad one is counted; only the newest valid one becomes the state.
        valid = self._filter.feed(self.transport.take_lowstate())
        if valid:
            self._publish_state(valid)
            self._state.stamp = self.clock()

    def _publish_state(self, valid: int) -> None:
        # seq counts every valid frame, so a reader that sees it jump knows how many samples it did not see.
        rx, st = self._rx, self._state
        st.tick = int(rx.tick)
        st.q[:] = rx.q[:NUM_JOINTS]
        st.dq[:] = rx.dq[:NUM_JOINTS]
        st.tau_est[:] = rx.tau_est[:NUM_JOINTS]
        st.quat[:] = rx.quaternion
        st.gyro[:] = rx.gyroscope
        st.acc[:] = rx.accelerometer
        st.rpy[:] = rx.rpy
        st.foot_force[:] = rx.foot_force
        st.wireless_remote[:] = rx.wireless_remote
        st.seq += valid

    def _read(self) -> RobotState:
        self._poll()
        return self._state

    def _write(self, cmd: JointCommand) -> JointCommand:
        if not cmd.is_finite():
            raise DriverError("refusing to send a LowCmd with NaN or Inf in it (the supervisor should have damped)")
        tx, sent = self._tx, self._sent
        sent.copy_from(cmd)
        np.clip(sent.tau, -self._tau_max, self._tau_max, out=sent.tau)
        tx.q[:NUM_JOINTS] = sent.q
        tx.dq[:NUM_JOINTS] = sent.dq
        tx.kp[:NUM_JOINTS] = sent.kp
        tx.kd[:NUM_JOINTS] = sent.kd
        tx.tau[:NUM_JOINTS] = sent.tau
        self.transport.write_lowcmd(tx.encode())
        self.last_crc = int(tx.crc)
        self.stats["commands_sent"] += 1
        return sent
