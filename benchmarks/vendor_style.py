"""The baseline of ``tick_cost.py``: the Go2 driver's I/O written the way the robot vendor's Python SDK does it.

Unitree's Python SDK hands a controller generic cyclonedds samples (``LowState_`` deserialized into nested Python
objects) and has it fill a generic ``LowCmd_`` field by field, motor by motor, before the CRC and a generic
``serialize()``. :class:`VendorStyleDriver` is the Go2 driver with its read and write done that way; the link
checks (CRC, frozen tick, another commander), the simulated-clock handshake and everything after the read are the
driver's own, so the two loops differ only in how a frame becomes numbers and numbers become a frame.

The CRC is the one thing the baseline does not do the vendor's way: its pure-Python word loop would cost
milliseconds. It packs every field into the C struct in Python (the SDK's ``struct.pack`` of each field) and runs
masq-deploy's CRC (compiled where it was built) over the result, which flatters the baseline.
"""

from __future__ import annotations

import numpy as np

from masq_deploy.drivers.base import NUM_JOINTS, JointCommand
from masq_deploy.drivers.go2.codec import POS_STOP_F, VEL_STOP_F, LowCmdBuffer, LowStateBuffer
from masq_deploy.drivers.go2.crc import lowcmd_crc, lowstate_crc
from masq_deploy.drivers.go2.go2 import MODE_FOC, Go2Driver
from masq_deploy.drivers.go2.msgs import LowCmd_, LowState_
from masq_deploy.drivers.mujoco_sim.simtime import SimTimeTransport
from masq_deploy.errors import DriverError


def _lowstate_crc_ok(msg: LowState_) -> bool:
    """The CRC check of a generic LowState: every field packed into the C struct in Python, then the CRC."""
    return lowstate_crc(LowStateBuffer.from_idl(msg).c_bytes()) == msg.crc


def _new_lowcmd() -> LowCmd_:
    """A generic LowCmd with the low-level header, the leg motors in FOC mode and every other slot stopped."""
    msg = LowCmd_()
    msg.head = b"\xfe\xef"
    msg.level_flag = 0xFF
    msg.gpio = 0
    for i, m in enumerate(msg.motor_cmd):
        m.mode = MODE_FOC if i < NUM_JOINTS else 0
        m.q, m.dq, m.kp, m.kd, m.tau = POS_STOP_F, VEL_STOP_F, 0.0, 0.0, 0.0
    return msg


class VendorStyleDriver(Go2Driver):
    """:class:`~masq_deploy.drivers.go2.go2.Go2Driver` with the vendor SDK's generic read and write (see the module)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._msg_out = _new_lowcmd()

    def _poll(self) -> None:
        valid, newest = 0, None
        for frame in self.transport.take_lowstate():
            self.stats["states_received"] += 1
            try:
                msg = LowState_.deserialize(bytes(frame))
            except Exception:
                self.stats["frame_errors"] += 1
                continue
            if not _lowstate_crc_ok(msg):
                self.stats["crc_errors"] += 1
                continue
            valid += 1
            newest = msg
            self._check_tick(int(msg.tick))
        self.stats["states_valid"] += valid
        if newest is not None:
            self._copy_state(newest, valid)
            self._state.stamp = self.clock()
        if self._take_foreign is not None:
            handles = self._take_foreign()
            if handles:
                self._check_foreign(handles)

    def _copy_state(self, msg: LowState_, valid: int) -> None:
        st = self._state
        st.tick = int(msg.tick)
        for i in range(NUM_JOINTS):
            m = msg.motor_state[i]
            st.q[i] = m.q
            st.dq[i] = m.dq
            st.tau_est[i] = m.tau_est
            st.motor_temp[i] = m.temperature
            st.motor_lost[i] = m.lost
            st.motor_error[i] = m.reserve[0]
        imu = msg.imu_state
        for j in range(4):
            st.quat[j] = imu.quaternion[j]
            st.foot_force[j] = msg.foot_force[j]
        for j in range(3):
            st.gyro[j] = imu.gyroscope[j]
            st.acc[j] = imu.accelerometer[j]
            st.rpy[j] = imu.rpy[j]
        st.wireless_remote[:] = np.frombuffer(bytes(msg.wireless_remote), dtype=np.uint8)
        st.battery_soc, st.power_v, st.power_a = float(msg.bms_state.soc), float(msg.power_v), float(msg.power_a)
        st.seq += valid

    def _send(self, cmd: JointCommand) -> JointCommand:
        if not cmd.is_finite():
            raise DriverError("refusing to send a LowCmd with NaN or Inf in it (the supervisor should have damped)")
        sent = self._sent
        sent.copy_from(cmd)
        np.clip(sent.tau, -self._tau_max, self._tau_max, out=sent.tau)
        msg = self._msg_out
        for i in range(NUM_JOINTS):
            m = msg.motor_cmd[i]
            m.q = float(sent.q[i])
            m.dq = float(sent.dq[i])
            m.kp = float(sent.kp[i])
            m.kd = float(sent.kd[i])
            m.tau = float(sent.tau[i])
        msg.crc = lowcmd_crc(LowCmdBuffer.from_idl(msg).c_bytes())
        self.transport.write_lowcmd(msg.serialize())
        self.last_crc = msg.crc
        self.stats["commands_sent"] += 1
        return sent


def vendor_style_sim_driver(robot, *, interface: str, domain: int):
    """:class:`VendorStyleDriver` on a fake robot's simulated clock, and that clock (as ``sim_time_driver``)."""
    dds = robot.dds
    transport = SimTimeTransport(interface=interface, domain=domain, lowstate_topic=dds.lowstate_topic,
                                 lowcmd_topic=dds.lowcmd_topic, motion_switcher=dds.motion_switcher_service,
                                 rpc_timeout_s=dds.rpc_timeout_s)
    clock = transport.clock
    return VendorStyleDriver(robot, interface=interface, domain=domain, transport=transport, clock=clock.now), clock
