"""The fast codec: byte-identical to the generic serializer, C layout and CRC placement, raw DDS I/O."""

import dataclasses
import random
import struct
import time
import typing

import cyclonedds.idl.types as idl_types
import numpy as np
import pytest
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy, Qos
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from masq_deploy.drivers.go2 import codec, dds_raw
from masq_deploy.drivers.go2.cdr_layout import LOWCMD_C_DTYPE, LOWCMD_CDR_DTYPE, LOWSTATE_C_DTYPE, LOWSTATE_CDR_DTYPE
from masq_deploy.drivers.go2.codec import (
    FrameError,
    LowCmdBuffer,
    LowStateBuffer,
    LowStateView,
    SportModeStateBuffer,
    decode_lowcmd,
    decode_lowstate,
    encode_lowcmd,
    encode_lowstate,
)
from masq_deploy.drivers.go2.dds_config import UnknownInterfaceError, cyclonedds_xml
from masq_deploy.drivers.go2.msgs import LowCmd_, LowState_, MotorCmd_, SportModeState_
from masq_deploy.errors import MasqDeployError

pytestmark = pytest.mark.usefixtures("codec")

NUMPY_OF = {
    "byte": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "float32": np.float32,
}


def random_sample(cls: type[IdlStruct], rng: np.random.Generator) -> IdlStruct:
    """A sample with every field random over its full range; floats of both signs and many magnitudes."""
    hints = typing.get_type_hints(cls, include_extras=True)
    values = {}
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        length = None
        holder = typing.get_args(hint)[1] if typing.get_args(hint) else None
        if isinstance(holder, idl_types.array):
            length, hint = holder.length, holder.subtype
            holder = typing.get_args(hint)[1] if typing.get_args(hint) else None
        if isinstance(hint, type) and issubclass(hint, IdlStruct):
            values[f.name] = [random_sample(hint, rng) for _ in range(length)] if length else random_sample(hint, rng)
            continue
        dt = np.dtype(NUMPY_OF[holder])
        n = length or 1
        if dt.kind == "f":
            v = (rng.standard_normal(n) * 10.0 ** rng.integers(-3, 6, n)).astype(dt)
        else:
            info = np.iinfo(dt)
            v = rng.integers(info.min, info.max, n, endpoint=True, dtype=dt)
        if length is None:
            values[f.name] = v[0].item()
        else:
            values[f.name] = v.tobytes() if dt == np.uint8 else v.tolist()
    return cls(**values)


# The C structs packed by hand with the struct module: explicit pad bytes per natural alignment.
MOTOR_CMD_C = "B3x5f3I"
MOTOR_STATE_C = "B3x7fB3xI2I"
LOWCMD_C = "<2BBB2I2IH2x" + MOTOR_CMD_C * 20 + "B3B" + "40B12B2BB" + "x" + "I" + "I"
LOWSTATE_C = "<2BBB2I2IH2x" + "13fB3x" + MOTOR_STATE_C * 20 + "4BiH2B2B15H" + "4h4hI40BB3xfBB2xff4HII"


def pack_lowcmd_c(msg: LowCmd_) -> bytes:
    values = [*msg.head, msg.level_flag, msg.frame_reserve, *msg.sn, *msg.version, msg.bandwidth]
    for m in msg.motor_cmd:
        values += [m.mode, m.q, m.dq, m.tau, m.kp, m.kd, *m.reserve]
    values += [msg.bms_cmd.off, *msg.bms_cmd.reserve, *msg.wireless_remote, *msg.led, *msg.fan, msg.gpio]
    values += [msg.reserve, msg.crc]
    return struct.pack(LOWCMD_C, *values)


def pack_lowstate_c(msg: LowState_) -> bytes:
    imu, bms = msg.imu_state, msg.bms_state
    values = [*msg.head, msg.level_flag, msg.frame_reserve, *msg.sn, *msg.version, msg.bandwidth]
    values += [*imu.quaternion, *imu.gyroscope, *imu.accelerometer, *imu.rpy, imu.temperature]
    for m in msg.motor_state:
        values += [m.mode, m.q, m.dq, m.ddq, m.tau_est, m.q_raw, m.dq_raw, m.ddq_raw, m.temperature, m.lost, *m.reserve]
    values += [bms.version_high, bms.version_low, bms.status, bms.soc, bms.current, bms.cycle]
    values += [*bms.bq_ntc, *bms.mcu_ntc, *bms.cell_vol]
    values += [*msg.foot_force, *msg.foot_force_est, msg.tick, *msg.wireless_remote, msg.bit_flag, msg.adc_reel]
    values += [msg.temperature_ntc1, msg.temperature_ntc2, msg.power_v, msg.power_a, *msg.fan_frequency]
    values += [msg.reserve, msg.crc]
    return struct.pack(LOWSTATE_C, *values)


def bitwise_go2_crc(c_struct: bytes) -> int:
    crc = 0xFFFFFFFF
    for (word,) in struct.iter_unpack("<I", c_struct[:-4]):
        for bit in range(31, -1, -1):
            top = (crc >> 31) ^ ((word >> bit) & 1)
            crc = ((crc << 1) & 0xFFFFFFFF) ^ (0x04C11DB7 if top else 0)
    return crc


# --------------------------------------------------------------------------------------------------
# Layouts


def test_c_layout_sizes_and_offsets():
    assert LOWCMD_C_DTYPE.itemsize == 812 == struct.calcsize(LOWCMD_C)
    assert LOWSTATE_C_DTYPE.itemsize == 1180 == struct.calcsize(LOWSTATE_C)
    assert LOWCMD_C_DTYPE.fields["motor_cmd"][1] == 24
    assert LOWCMD_C_DTYPE.fields["motor_cmd"][0].base.itemsize == 36
    assert LOWCMD_C_DTYPE.fields["crc"][1] == 808
    assert LOWSTATE_C_DTYPE.fields["motor_state"][0].base.itemsize == 48
    assert LOWSTATE_C_DTYPE.fields["tick"][1] == 1100
    assert LOWSTATE_C_DTYPE.fields["crc"][1] == 1176


def test_cdr_layout_offsets_include_the_header():
    assert LOWCMD_CDR_DTYPE.itemsize == 812
    assert LOWSTATE_CDR_DTYPE.itemsize == 1180
    # CDR does not pad the motor struct: the first mode byte sits right after bandwidth.
    assert LOWCMD_CDR_DTYPE.fields["bandwidth"][1] == 4 + 20
    assert LOWCMD_CDR_DTYPE.fields["motor_cmd[0].mode"][1] == 4 + 22
    assert LOWCMD_CDR_DTYPE.fields["motor_cmd[0].q"][1] == 4 + 24
    assert LOWCMD_CDR_DTYPE.fields["motor_cmd[1].mode"][1] == 4 + 56
    assert LOWCMD_CDR_DTYPE.fields["crc"][1] == 808
    assert LOWSTATE_CDR_DTYPE.fields["motor_state[0].mode"][1] == 4 + 77
    assert LOWSTATE_CDR_DTYPE.fields["crc"][1] == 1176


def test_cdr_dtype_reads_a_generic_frame():
    msg = random_sample(LowCmd_, np.random.default_rng(5))
    rec = np.frombuffer(msg.serialize(), dtype=LOWCMD_CDR_DTYPE)[0]
    assert rec["motor_cmd[7].kp"] == np.float32(msg.motor_cmd[7].kp)
    assert rec["motor_cmd[0].mode"] == msg.motor_cmd[0].mode
    assert rec["crc"] == msg.crc
    assert bytes(rec["encapsulation"]) == b"\x00\x01\x00\x00"


# --------------------------------------------------------------------------------------------------
# Byte identity with the generic serializer


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize(
    ("cls", "buffer_cls"),
    [(LowCmd_, LowCmdBuffer), (LowState_, LowStateBuffer), (SportModeState_, SportModeStateBuffer)],
    ids=["LowCmd", "LowState", "SportModeState"],
)
def test_encode_and_decode_are_byte_identical_to_the_generic_serializer(cls, buffer_cls, seed):
    msg = random_sample(cls, np.random.default_rng(seed))
    generic = msg.serialize()

    fast = buffer_cls.from_idl(msg)
    assert bytes(fast.encode(fill_crc=False)) == generic
    assert fast.to_idl() == msg

    decoded = buffer_cls().update(generic)
    assert decoded.to_idl() == cls.deserialize(generic) == msg
    assert bytes(decoded.encode(fill_crc=False)) == generic


def test_xcdr2_frames_are_refused_not_misread():
    msg = random_sample(LowState_, np.random.default_rng(9))
    data = msg.serialize(use_version_2=True)
    assert data[:2] == b"\x00\x07" and len(data) != 1180  # XCDR2 adds a length word per array of structs
    with pytest.raises(FrameError, match="expected plain CDR .* got XCDR2"):
        decode_lowstate(data)


# --------------------------------------------------------------------------------------------------
# CRC placement


def test_lowcmd_crc_is_over_the_c_struct_and_lands_in_the_crc_field():
    msg = random_sample(LowCmd_, np.random.default_rng(11))
    buf = LowCmdBuffer.from_idl(msg)
    frame = bytes(buf.encode())
    on_wire = LowCmd_.deserialize(frame)
    expected = bitwise_go2_crc(pack_lowcmd_c(msg))
    assert on_wire.crc == expected == buf.crc
    assert buf.c_bytes() == pack_lowcmd_c(dataclasses.replace(msg, crc=expected))
    assert encode_lowcmd(msg) == frame
    assert decode_lowcmd(frame).crc_ok()


def test_lowstate_crc_is_over_the_c_struct_and_checked_on_decode():
    msg = random_sample(LowState_, np.random.default_rng(12))
    msg.crc = bitwise_go2_crc(pack_lowstate_c(msg))
    view = decode_lowstate(msg.serialize())
    assert view.crc == msg.crc
    assert view.crc_ok()
    assert view.c_bytes() == pack_lowstate_c(msg)
    assert encode_lowstate(msg) == msg.serialize()

    corrupt = bytearray(msg.serialize())
    corrupt[LOWSTATE_CDR_DTYPE.fields["motor_state[4].q"][1]] ^= 0x10
    assert not view.update(corrupt).crc_ok()


def test_padding_never_reaches_the_crc():
    msg = random_sample(LowState_, np.random.default_rng(13))
    frame = bytearray(encode_lowstate(msg))
    # Pad bytes of the CDR frame: after motor 0's mode and after motor 5's temperature.
    frame[4 + 78] = 0xAA
    frame[LOWSTATE_CDR_DTYPE.fields["motor_state[5].temperature"][1] + 1] = 0x55
    view = decode_lowstate(bytes(frame))
    assert view.crc_ok()
    assert view.to_idl() == dataclasses.replace(msg, crc=view.crc)

    cmd = LowCmdBuffer()
    cmd.c.reshape(1).view(np.uint8)[22:24] = 0xFF  # padding after bandwidth in the C struct
    frame = bytes(cmd.encode())
    assert LowCmd_.deserialize(frame).crc == bitwise_go2_crc(pack_lowcmd_c(LowCmd_()))


# --------------------------------------------------------------------------------------------------
# Views and header


def test_lowcmd_views_write_into_the_frame():
    buf = LowCmdBuffer()
    buf.set_low_level_header()
    buf.mode[:12] = 0x01
    buf.q[:] = np.linspace(-2.0, 2.0, 20)
    buf.dq[3] = -0.25
    buf.tau[19] = -7.5
    buf.kp[:12] = 20.0
    buf.kd[:12] = 0.5
    buf.set_motors_stopped(slice(12, 20))
    frame = buf.encode()
    assert frame is buf.encode()  # one preallocated frame, reused
    msg = LowCmd_.deserialize(bytes(frame))
    assert msg.head == b"\xfe\xef"
    assert (msg.level_flag, msg.gpio) == (0xFF, 0)
    assert [m.mode for m in msg.motor_cmd] == [1] * 12 + [0] * 8
    assert msg.motor_cmd[0].q == pytest.approx(-2.0)
    assert msg.motor_cmd[3].dq == -0.25
    assert msg.motor_cmd[5].kp == 20.0 and msg.motor_cmd[5].kd == 0.5
    assert msg.motor_cmd[13].q == np.float32(codec.POS_STOP_F)
    assert msg.motor_cmd[13].dq == codec.VEL_STOP_F
    assert msg.motor_cmd[19].tau == 0.0 and msg.motor_cmd[19].kp == 0.0
    assert buf.q.shape == buf.mode.shape == (20,)
    assert buf.q.dtype == np.float32 and buf.mode.dtype == np.uint8


def test_lowstate_views_show_the_decoded_values():
    msg = random_sample(LowState_, np.random.default_rng(21))
    msg.imu_state.quaternion = [0.5, -0.5, 0.25, -0.125]
    msg.foot_force = [-32768, -1, 0, 32767]
    view = LowStateView()
    q_view = view.q
    view.update(msg.serialize())
    assert view.q is q_view and np.shares_memory(view.q, view.c)
    assert view.q.tolist() == [m.q for m in msg.motor_state]
    assert view.dq.tolist() == [m.dq for m in msg.motor_state]
    assert view.ddq.tolist() == [m.ddq for m in msg.motor_state]
    assert view.tau_est.tolist() == [m.tau_est for m in msg.motor_state]
    assert view.mode.tolist() == [m.mode for m in msg.motor_state]
    assert view.temperature.tolist() == [m.temperature for m in msg.motor_state]
    assert view.quaternion.tolist() == [0.5, -0.5, 0.25, -0.125]
    assert view.gyroscope.tolist() == msg.imu_state.gyroscope
    assert view.accelerometer.tolist() == msg.imu_state.accelerometer
    assert view.rpy.tolist() == msg.imu_state.rpy
    assert view.foot_force.tolist() == [-32768, -1, 0, 32767] and view.foot_force.dtype == np.int16
    assert view.foot_force_est.tolist() == msg.foot_force_est
    assert view.tick == msg.tick and isinstance(view.tick, int)
    assert view.wireless_remote.tobytes() == msg.wireless_remote
    assert view.power_v == np.float32(msg.power_v)
    assert view.bms_soc == msg.bms_state.soc

    second = random_sample(LowState_, np.random.default_rng(22))
    view.update(second.serialize())
    assert q_view.tolist() == [m.q for m in second.motor_state]


def test_sportmodestate_views():
    msg = random_sample(SportModeState_, np.random.default_rng(31))
    view = codec.SportModeStateView().update(msg.serialize())
    assert view.position.tolist() == msg.position
    assert view.velocity.tolist() == msg.velocity
    assert view.foot_position_body.shape == (4, 3)
    assert view.foot_position_body.reshape(-1).tolist() == msg.foot_position_body
    assert view.yaw_speed == np.float32(msg.yaw_speed)
    assert (view.stamp_sec, view.stamp_nanosec) == (msg.stamp.sec, msg.stamp.nanosec)


def test_load_idl_rejects_another_type():
    with pytest.raises(TypeError, match="expected LowCmd_"):
        LowCmdBuffer().load_idl(MotorCmd_())


# --------------------------------------------------------------------------------------------------
# Corrupt frames


@pytest.mark.parametrize("length", [0, 37, 1179, 1184])
def test_wrong_length_raises_frame_error(length):
    with pytest.raises(FrameError, match=f"^LowState frame: expected 1180 bytes, got {length}$"):
        decode_lowstate(b"\x00\x01\x00\x00" + bytes(max(length - 4, 0)) if length else b"")


@pytest.mark.parametrize("header", [b"\x00\x00", b"\x01\x01", b"\x00\x02", b"\x00\x06"])
def test_bad_encapsulation_header_raises_frame_error(header):
    frame = bytearray(LowCmd_().serialize())
    frame[:2] = header
    expected = f"^LowCmd frame: expected encapsulation header 00 01 .*, got {header.hex(' ')}$"
    with pytest.raises(FrameError, match=expected):
        decode_lowcmd(bytes(frame))


def test_a_rejected_frame_leaves_the_previous_state():
    msg = random_sample(LowState_, np.random.default_rng(51))
    view = decode_lowstate(msg.serialize())
    with pytest.raises(FrameError):
        view.update(msg.serialize()[:-4])
    assert view.to_idl() == msg


def test_crc_ok_needs_a_type_with_a_crc():
    with pytest.raises(TypeError, match="SportModeState has no crc"):
        SportModeStateBuffer().crc_ok()


def test_frame_error_is_a_value_error_with_one_line():
    with pytest.raises(ValueError) as info:
        decode_lowstate(b"\x00" * 37)
    assert isinstance(info.value, MasqDeployError)
    assert "\n" not in str(info.value)


# --------------------------------------------------------------------------------------------------
# DDS round trip on loopback


def test_unknown_interface_lists_the_available_ones():
    with pytest.raises(UnknownInterfaceError, match="available: .*lo"):
        cyclonedds_xml("no-such-if0", None)
    assert isinstance(UnknownInterfaceError("x"), ValueError)


def test_loopback_xml_uses_unicast_discovery():
    xml = cyclonedds_xml("lo", ["127.0.0.1"])
    assert '<NetworkInterface name="lo"/>' in xml
    assert "<AllowMulticast>false</AllowMulticast>" in xml
    assert '<Peer Address="127.0.0.1"/>' in xml
    assert "<ParticipantIndex>auto</ParticipantIndex>" in xml
    assert cyclonedds_xml("lo", None) == xml


@pytest.fixture
def participant(monkeypatch):
    """A participant on a fresh domain (100-200) with the loopback unicast configuration."""
    monkeypatch.setenv("CYCLONEDDS_URI", cyclonedds_xml("lo", ["127.0.0.1"]))
    return DomainParticipant(random.randint(100, 200))


def _endpoints(participant, name, cls):
    qos = Qos(Policy.Reliability.Reliable(max_blocking_time=100_000_000), Policy.History.KeepLast(8))
    topic = Topic(participant, name, cls)
    return DataWriter(participant, topic, qos=qos), DataReader(participant, topic, qos=qos)


def _wait_for(fetch, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = fetch()
        if got:
            return got
        time.sleep(0.01)
    raise AssertionError(f"nothing arrived within {timeout_s} s")


def test_raw_lowcmd_is_received_by_a_generic_reader(participant):
    writer, reader = _endpoints(participant, "rt/lowcmd", LowCmd_)
    buf = LowCmdBuffer.from_idl(random_sample(LowCmd_, np.random.default_rng(41)))
    buf.set_low_level_header()
    dds_raw.write_raw(writer, buf.encode())
    (received,) = _wait_for(lambda: reader.take(8))
    assert received == buf.to_idl()
    assert received.crc == bitwise_go2_crc(buf.c_bytes())

    buf.q[2] = -1.25
    dds_raw.write_raw(writer, buf.encode())
    (frame,) = _wait_for(lambda: dds_raw.take_raw(reader))
    assert frame == bytes(buf.encode())
    back = decode_lowcmd(frame)
    assert back.crc_ok() and back.q[2] == -1.25


def test_generic_lowstate_is_read_raw_and_decoded(participant):
    writer, reader = _endpoints(participant, "rt/lowstate", LowState_)
    msg = random_sample(LowState_, np.random.default_rng(42))
    msg.crc = bitwise_go2_crc(pack_lowstate_c(msg))
    writer.write(msg)
    (frame,) = _wait_for(lambda: dds_raw.take_raw(reader))
    assert frame == msg.serialize()
    view = decode_lowstate(frame)
    assert view.crc_ok()
    assert view.to_idl() == msg
    assert dds_raw.take_raw(reader) == []
