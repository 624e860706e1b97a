"""CycloneDDS wire types of the Unitree Go2 (``unitree_go::msg::dds_``) and its RPC (``unitree_api::msg::dds_``).

Field order, types and names follow the robot's IDL exactly: DDS matches readers and writers on the type
information hash, so a renamed, reordered or retyped field means the robot never sees our samples.

Every 8-bit unsigned field is ``types.byte`` (IDL ``octet``), never ``types.uint8``: cyclonedds-python 11.x
maps ``uint8`` to the XTypes kind UINT8, while the robot's CycloneDDS 0.10.x and Unitree's IDL use BYTE, and
peers with different kinds never match (or the 0.10.x process crashes).

All structs are ``@final`` with sequential member ids, like the robot's. Every field has a zero default so
that ``LowCmd_()`` is a valid, all-zero sample. The generic (de)serializer of these classes is slow
(hundreds of microseconds per LowCmd/LowState); the control loop uses :mod:`masq_deploy.drivers.go2.codec`.

``masq_deploy/drivers/go2/idl/unitree_go.idl`` and ``unitree_api.idl`` hold the same definitions as IDL
text (for building a CycloneDDS 0.10.x C peer); ``tests/drivers/go2/test_msgs.py`` keeps the two in step.
"""

from dataclasses import dataclass, field
from typing import Any

import cyclonedds.idl.annotations as annotate
import cyclonedds.idl.types as types
from cyclonedds.idl import IdlStruct

_GO = "unitree_go::msg::dds_::"
_API = "unitree_api::msg::dds_::"


def _zeros(n: int) -> Any:
    """A dataclass field defaulting to ``n`` integer zeros."""
    return field(default_factory=lambda: [0] * n)


def _fzeros(n: int) -> Any:
    """A dataclass field defaulting to ``n`` float zeros."""
    return field(default_factory=lambda: [0.0] * n)


def _octets(n: int) -> Any:
    """A dataclass field defaulting to ``n`` zero octets.

    ``bytes`` because that is what the generic deserializer returns for an octet array, so a round trip
    compares equal.
    """
    return field(default_factory=lambda: bytes(n))


# --------------------------------------------------------------------------------------------------
# unitree_go::msg::dds_


@dataclass
@annotate.final
@annotate.autoid("sequential")
class MotorCmd_(IdlStruct, typename=_GO + "MotorCmd_"):  # noqa: N801 - the wire type name
    """Command for one joint motor: PD target plus feed-forward torque."""

    mode: types.byte = 0
    """0x01 enables the motor (FOC mode), 0x00 leaves it passive."""
    q: types.float32 = 0.0
    """Target position (rad)."""
    dq: types.float32 = 0.0
    """Target velocity (rad/s)."""
    tau: types.float32 = 0.0
    """Feed-forward torque (N m)."""
    kp: types.float32 = 0.0
    """Position gain (N m/rad)."""
    kd: types.float32 = 0.0
    """Velocity gain (N m s/rad)."""
    reserve: types.array[types.uint32, 3] = _zeros(3)


@dataclass
@annotate.final
@annotate.autoid("sequential")
class MotorState_(IdlStruct, typename=_GO + "MotorState_"):  # noqa: N801
    """Measured state of one joint motor."""

    mode: types.byte = 0
    q: types.float32 = 0.0
    """Position (rad)."""
    dq: types.float32 = 0.0
    """Velocity (rad/s)."""
    ddq: types.float32 = 0.0
    """Acceleration (rad/s^2)."""
    tau_est: types.float32 = 0.0
    """Estimated output torque (N m)."""
    q_raw: types.float32 = 0.0
    dq_raw: types.float32 = 0.0
    ddq_raw: types.float32 = 0.0
    temperature: types.byte = 0
    """Winding temperature (deg C), unsigned."""
    lost: types.uint32 = 0
    reserve: types.array[types.uint32, 2] = _zeros(2)


@dataclass
@annotate.final
@annotate.autoid("sequential")
class IMUState_(IdlStruct, typename=_GO + "IMUState_"):  # noqa: N801
    """Trunk IMU reading."""

    quaternion: types.array[types.float32, 4] = field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0])
    """Orientation as (w, x, y, z)."""
    gyroscope: types.array[types.float32, 3] = _fzeros(3)
    """Angular velocity in the body frame (rad/s)."""
    accelerometer: types.array[types.float32, 3] = _fzeros(3)
    """Specific force in the body frame (m/s^2)."""
    rpy: types.array[types.float32, 3] = _fzeros(3)
    """Roll, pitch, yaw (rad)."""
    temperature: types.byte = 0
    """IMU temperature (deg C), unsigned."""


@dataclass
@annotate.final
@annotate.autoid("sequential")
class BmsCmd_(IdlStruct, typename=_GO + "BmsCmd_"):  # noqa: N801
    """Battery command."""

    off: types.byte = 0
    reserve: types.array[types.byte, 3] = _octets(3)


@dataclass
@annotate.final
@annotate.autoid("sequential")
class BmsState_(IdlStruct, typename=_GO + "BmsState_"):  # noqa: N801
    """Battery state."""

    version_high: types.byte = 0
    version_low: types.byte = 0
    status: types.byte = 0
    soc: types.byte = 0
    """State of charge (%)."""
    current: types.int32 = 0
    """Battery current (mA), signed."""
    cycle: types.uint16 = 0
    bq_ntc: types.array[types.byte, 2] = _octets(2)
    mcu_ntc: types.array[types.byte, 2] = _octets(2)
    cell_vol: types.array[types.uint16, 15] = _zeros(15)
    """Cell voltages (mV)."""


@dataclass
@annotate.final
@annotate.autoid("sequential")
class LowCmd_(IdlStruct, typename=_GO + "LowCmd_"):  # noqa: N801
    """Low-level command, published on ``rt/lowcmd``; the robot drops it unless ``crc`` is right."""

    head: types.array[types.byte, 2] = _octets(2)
    level_flag: types.byte = 0
    frame_reserve: types.byte = 0
    sn: types.array[types.uint32, 2] = _zeros(2)
    version: types.array[types.uint32, 2] = _zeros(2)
    bandwidth: types.uint16 = 0
    motor_cmd: types.array[MotorCmd_, 20] = field(default_factory=lambda: [MotorCmd_() for _ in range(20)])
    """Per motor, in SDK order (FR, FL, RR, RL; hip, thigh, calf); 12-19 unused on the Go2."""
    bms_cmd: BmsCmd_ = field(default_factory=BmsCmd_)
    wireless_remote: types.array[types.byte, 40] = _octets(40)
    led: types.array[types.byte, 12] = _octets(12)
    fan: types.array[types.byte, 2] = _octets(2)
    gpio: types.byte = 0
    reserve: types.uint32 = 0
    crc: types.uint32 = 0


@dataclass
@annotate.final
@annotate.autoid("sequential")
class LowState_(IdlStruct, typename=_GO + "LowState_"):  # noqa: N801
    """Low-level state, published by the robot on ``rt/lowstate`` at 500 Hz."""

    head: types.array[types.byte, 2] = _octets(2)
    level_flag: types.byte = 0
    frame_reserve: types.byte = 0
    sn: types.array[types.uint32, 2] = _zeros(2)
    version: types.array[types.uint32, 2] = _zeros(2)
    bandwidth: types.uint16 = 0
    imu_state: IMUState_ = field(default_factory=IMUState_)
    motor_state: types.array[MotorState_, 20] = field(default_factory=lambda: [MotorState_() for _ in range(20)])
    """Per motor, in SDK order."""
    bms_state: BmsState_ = field(default_factory=BmsState_)
    foot_force: types.array[types.int16, 4] = _zeros(4)
    """Raw foot contact sensor readings, feet FR, FL, RR, RL."""
    foot_force_est: types.array[types.int16, 4] = _zeros(4)
    tick: types.uint32 = 0
    """Robot clock (ms); stays 0 on simulators that do not fill it."""
    wireless_remote: types.array[types.byte, 40] = _octets(40)
    """The handheld remote's raw packet (keys and sticks)."""
    bit_flag: types.byte = 0
    adc_reel: types.float32 = 0.0
    temperature_ntc1: types.byte = 0
    temperature_ntc2: types.byte = 0
    power_v: types.float32 = 0.0
    """Battery voltage (V)."""
    power_a: types.float32 = 0.0
    """Battery current (A)."""
    fan_frequency: types.array[types.uint16, 4] = _zeros(4)
    reserve: types.uint32 = 0
    crc: types.uint32 = 0


@dataclass
@annotate.final
@annotate.autoid("sequential")
class TimeSpec_(IdlStruct, typename=_GO + "TimeSpec_"):  # noqa: N801
    """A timestamp."""

    sec: types.int32 = 0
    nanosec: types.uint32 = 0


@dataclass
@annotate.final
@annotate.autoid("sequential")
class PathPoint_(IdlStruct, typename=_GO + "PathPoint_"):  # noqa: N801
    """One point of the sport service's planned path."""

    t_from_start: types.float32 = 0.0
    """Time from the path start (s)."""
    x: types.float32 = 0.0
    y: types.float32 = 0.0
    yaw: types.float32 = 0.0
    vx: types.float32 = 0.0
    vy: types.float32 = 0.0
    vyaw: types.float32 = 0.0


@dataclass
@annotate.final
@annotate.autoid("sequential")
class SportModeState_(IdlStruct, typename=_GO + "SportModeState_"):  # noqa: N801
    """The sport service's own state estimate, on ``rt/sportmodestate``."""

    stamp: TimeSpec_ = field(default_factory=TimeSpec_)
    error_code: types.uint32 = 0
    imu_state: IMUState_ = field(default_factory=IMUState_)
    mode: types.byte = 0
    progress: types.float32 = 0.0
    gait_type: types.byte = 0
    foot_raise_height: types.float32 = 0.0
    """(m)."""
    position: types.array[types.float32, 3] = _fzeros(3)
    """Odometry position in the world frame (m)."""
    body_height: types.float32 = 0.0
    """(m)."""
    velocity: types.array[types.float32, 3] = _fzeros(3)
    """Estimated body linear velocity (m/s)."""
    yaw_speed: types.float32 = 0.0
    """(rad/s)."""
    range_obstacle: types.array[types.float32, 4] = _fzeros(4)
    foot_force: types.array[types.int16, 4] = _zeros(4)
    foot_position_body: types.array[types.float32, 12] = _fzeros(12)
    """Feet positions in the body frame, 4 x (x, y, z) (m)."""
    foot_speed_body: types.array[types.float32, 12] = _fzeros(12)
    """Feet velocities in the body frame, 4 x (x, y, z) (m/s)."""
    path_point: types.array[PathPoint_, 10] = field(default_factory=lambda: [PathPoint_() for _ in range(10)])


@dataclass
@annotate.final
@annotate.autoid("sequential")
class WirelessController_(IdlStruct, typename=_GO + "WirelessController_"):  # noqa: N801
    """The remote's sticks and keys, on ``rt/wirelesscontroller``."""

    lx: types.float32 = 0.0
    ly: types.float32 = 0.0
    rx: types.float32 = 0.0
    ry: types.float32 = 0.0
    keys: types.uint16 = 0
    """Key bitmask (bit 0 R1 ... bit 15 left)."""


# --------------------------------------------------------------------------------------------------
# unitree_api::msg::dds_


@dataclass
@annotate.final
@annotate.autoid("sequential")
class RequestIdentity_(IdlStruct, typename=_API + "RequestIdentity_"):  # noqa: N801
    """Which request this is: a unique id and the service's API number."""

    id: types.int64 = 0
    api_id: types.int64 = 0


@dataclass
@annotate.final
@annotate.autoid("sequential")
class RequestLease_(IdlStruct, typename=_API + "RequestLease_"):  # noqa: N801
    """Lease the request is made under (0 when the service needs none)."""

    id: types.int64 = 0


@dataclass
@annotate.final
@annotate.autoid("sequential")
class RequestPolicy_(IdlStruct, typename=_API + "RequestPolicy_"):  # noqa: N801
    """How the service should treat the request."""

    priority: types.int32 = 0
    noreply: bool = False


@dataclass
@annotate.final
@annotate.autoid("sequential")
class RequestHeader_(IdlStruct, typename=_API + "RequestHeader_"):  # noqa: N801
    """Header of an RPC request."""

    identity: RequestIdentity_ = field(default_factory=RequestIdentity_)
    lease: RequestLease_ = field(default_factory=RequestLease_)
    policy: RequestPolicy_ = field(default_factory=RequestPolicy_)


@dataclass
@annotate.final
@annotate.autoid("sequential")
class Request_(IdlStruct, typename=_API + "Request_"):  # noqa: N801
    """RPC request, on ``rt/api/<service>/request``."""

    header: RequestHeader_ = field(default_factory=RequestHeader_)
    parameter: str = ""
    """JSON parameters of the call."""
    binary: types.sequence[types.byte] = field(default_factory=list)


@dataclass
@annotate.final
@annotate.autoid("sequential")
class ResponseStatus_(IdlStruct, typename=_API + "ResponseStatus_"):  # noqa: N801
    """Outcome of an RPC call; code 0 is success."""

    code: types.int32 = 0


@dataclass
@annotate.final
@annotate.autoid("sequential")
class ResponseHeader_(IdlStruct, typename=_API + "ResponseHeader_"):  # noqa: N801
    """Header of an RPC response; ``identity`` echoes the request's."""

    identity: RequestIdentity_ = field(default_factory=RequestIdentity_)
    status: ResponseStatus_ = field(default_factory=ResponseStatus_)


@dataclass
@annotate.final
@annotate.autoid("sequential")
class Response_(IdlStruct, typename=_API + "Response_"):  # noqa: N801
    """RPC response, on ``rt/api/<service>/response``."""

    header: ResponseHeader_ = field(default_factory=ResponseHeader_)
    data: str = ""
    """JSON result of the call."""
    binary: types.sequence[types.byte] = field(default_factory=list)


GO_TYPES: tuple[type[IdlStruct], ...] = (
    MotorCmd_,
    MotorState_,
    IMUState_,
    BmsCmd_,
    BmsState_,
    LowCmd_,
    LowState_,
    TimeSpec_,
    PathPoint_,
    SportModeState_,
    WirelessController_,
)
"""The ``unitree_go::msg::dds_`` types, in the order ``idl/unitree_go.idl`` declares them."""

API_TYPES: tuple[type[IdlStruct], ...] = (
    RequestIdentity_,
    RequestLease_,
    RequestPolicy_,
    RequestHeader_,
    Request_,
    ResponseStatus_,
    ResponseHeader_,
    Response_,
)
"""The ``unitree_api::msg::dds_`` types, in the order ``idl/unitree_api.idl`` declares them."""
