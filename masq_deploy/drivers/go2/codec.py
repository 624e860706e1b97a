"""Fast, allocation-free LowCmd / LowState / SportModeState buffers: encode to and decode from CDR bytes.

cyclonedds-python's generic serializer costs ~0.4-0.6 ms per LowCmd or LowState: a 500 Hz loop cannot afford
it. Here each frame lives in a preallocated numpy record in its C layout (:mod:`~masq_deploy.drivers.go2.cdr_layout`),
so ``buf.q`` is a plain (20,) float32 view. Encoding fills the CRC and copies the C record into the CDR bytes
with three slice copies; decoding is the reverse. XCDR2 frames (header ``00 07``, a length word in front of each
array of structs) are refused with a :class:`FrameError` rather than misread.

The frames travel through :mod:`~masq_deploy.drivers.go2.dds_raw`, which skips the generic (de)serializer::

    writer = DataWriter(participant, Topic(participant, "rt/lowcmd", LowCmd_))
    cmd = LowCmdBuffer()
    cmd.set_low_level_header()
    cmd.q[:12] = targets
    write_raw(writer, cmd.encode())

    state = LowStateView()
    for frame in take_raw(reader):
        state.update(frame)

Buffers and views are not thread-safe: give each thread its own.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from cyclonedds.idl import IdlStruct

from masq_deploy.drivers.base import NO_POSITION
from masq_deploy.drivers.go2 import compiled
from masq_deploy.drivers.go2.cdr_layout import (
    CDR_LE,
    ENCAPSULATION_SIZE,
    LOWCMD_LAYOUT,
    LOWSTATE_LAYOUT,
    SPORTMODESTATE_LAYOUT,
    XCDR2_LE,
    FrameLayout,
    idl_fields,
)
from masq_deploy.drivers.go2.crc import WordCrc
from masq_deploy.drivers.go2.msgs import LowCmd_, LowState_
from masq_deploy.errors import MasqDeployError

POS_STOP_F = NO_POSITION
"""Position target that tells a motor to ignore its position loop (Unitree's ``PosStopF``)."""
VEL_STOP_F = 16000.0
"""Velocity target that tells a motor to ignore its velocity loop (Unitree's ``VelStopF``)."""


class FrameError(MasqDeployError, ValueError):
    """A serialized frame has the wrong length or encapsulation header; the message says what was expected."""


class _Scalar:
    """Descriptor exposing a 0-d field of the C record as a Python int or float."""

    def __init__(self, *path: str) -> None:
        self.path = path

    def _view(self, obj: _Frame) -> np.ndarray:
        view = obj.c
        for part in self.path:
            view = view[part]
        return view

    def __get__(self, obj: _Frame | None, owner: type) -> Any:
        if obj is None:
            return self
        return self._view(obj).item()

    def __set__(self, obj: _Frame, value: Any) -> None:
        self._view(obj)[...] = value


class _Frame:
    """One preallocated frame in C layout, with encode to and decode from serialized CDR bytes."""

    layout: ClassVar[FrameLayout]

    def __init__(self) -> None:
        lay = self.layout
        self._record = np.zeros(1, dtype=lay.c_dtype)
        self.c: np.ndarray = self._record.reshape(())
        """The C record (0-d structured array); every view below points into it."""
        self._c_u8 = self._record.view(np.uint8)
        self._c_words = self._record.view("<u4")
        self._mask = lay.pad_mask
        self._frame = np.zeros(lay.frame_size, dtype=np.uint8)
        self._frame[1] = CDR_LE
        self._frame_ro = memoryview(self._frame).toreadonly()
        # Slice copies between memoryviews cost about half of the same copies between numpy arrays.
        self._frame_mv = memoryview(self._frame)
        self._c_mv = memoryview(self._c_u8)
        self._runs = tuple((slice(c0, c0 + n), slice(d0, d0 + n)) for c0, d0, n in lay.runs)
        if lay.has_crc:
            self._crc = WordCrc(self._c_words.size - 1)
            self._crc_src = self._c_u8[:-4]
        # The compiled codec, where it was loaded (see compiled.py): the same copies, mask and CRC in one call each.
        self._wire = compiled.WIRE
        self._plan = np.array(lay.runs, dtype=np.int64).tobytes()
        self._mask_u8 = lay.pad_mask.view(np.uint8)

    # -- wire side ------------------------------------------------------------------------------

    def encode(self, *, fill_crc: bool = True) -> memoryview:
        """Serialize the record into the frame buffer.

        Args:
            fill_crc: Compute the CRC and store it in the record's ``crc`` first (types with a CRC only).

        Returns:
            Read-only view of the full serialized sample (header included), valid until the next
            ``encode`` of this buffer; ``bytes(...)`` it to keep it.
        """
        if self._wire is not None:
            self._wire.pack(self._c_u8, self._frame, self._plan, self._mask_u8, fill_crc and self.layout.has_crc)
            return self._frame_ro
        w = self._c_words
        np.bitwise_and(w, self._mask, out=w)
        if fill_crc and self.layout.has_crc:
            w[-1] = self._crc.of_bytes(self._crc_src)
        frame, c = self._frame_mv, self._c_mv
        for c_slice, f_slice in self._runs:
            frame[f_slice] = c[c_slice]
        return self._frame_ro

    def update(self, data: bytes | bytearray | memoryview | np.ndarray) -> _Frame:
        """Decode a serialized sample into the record; the views see the new values.

        Args:
            data: The full serialized sample, encapsulation header included, e.g. from ``dds_raw.take_raw``.

        Returns:
            ``self``.

        Raises:
            FrameError: ``data`` is not little-endian plain CDR or has the wrong length; the record is then
                left as it was.
        """
        src = self._frame_bytes(data)
        if self._wire is not None:
            self._wire.unpack(src, self._c_u8, self._plan, self._mask_u8, False)
            return self
        c = self._c_mv
        for c_slice, f_slice in self._runs:
            c[c_slice] = src[f_slice]
        w = self._c_words
        np.bitwise_and(w, self._mask, out=w)
        return self

    def update_checked(self, data: bytes | bytearray | memoryview | np.ndarray) -> bool:
        """:meth:`update`, then :meth:`crc_ok`: whether the decoded record's CRC holds (LowCmd and LowState).

        Raises:
            FrameError: as :meth:`update`.
        """
        if not self.layout.has_crc:
            raise TypeError(f"{self.layout.name} has no crc field")
        if self._wire is None:
            return self.update(data).crc_ok()
        return self._wire.unpack(self._frame_bytes(data), self._c_u8, self._plan, self._mask_u8, True)

    def _frame_bytes(self, data: bytes | bytearray | memoryview | np.ndarray) -> memoryview:
        """``data`` as bytes, once its header and length are what this type's frames have (else FrameError)."""
        lay = self.layout
        src = memoryview(data)
        if src.format != "B" or src.ndim != 1:
            src = src.cast("B")
        n = len(src)
        if n >= ENCAPSULATION_SIZE and (src[0] != 0 or src[1] != CDR_LE):
            got = f"{src[0]:02x} {src[1]:02x}"
            if src[0] == 0 and src[1] == XCDR2_LE:
                raise FrameError(
                    f"{lay.name} frame: expected plain CDR (header 00 01), got XCDR2 (00 07); "
                    "make the writer use the XCDR1 data representation"
                )
            raise FrameError(f"{lay.name} frame: expected encapsulation header 00 01 (little-endian CDR), got {got}")
        if n != lay.frame_size:
            raise FrameError(f"{lay.name} frame: expected {lay.frame_size} bytes, got {n}")
        return src

    def crc_ok(self) -> bool:
        """Whether the record's ``crc`` matches its content (LowCmd and LowState; other types raise TypeError)."""
        if not self.layout.has_crc:
            raise TypeError(f"{self.layout.name} has no crc field")
        return self._crc.of_bytes(self._crc_src) == int(self._c_words[-1])

    def stored_crc(self) -> int:
        """The record's ``crc`` word as it stands (what :meth:`encode` filled in), without a field lookup."""
        return int(self._c_words[-1])

    def c_bytes(self) -> bytes:
        """A copy of the C record's bytes (what the CRC covers, plus the crc word)."""
        return self._c_u8.tobytes()

    # -- generic types ----------------------------------------------------------------------------

    def load_idl(self, msg: IdlStruct) -> _Frame:
        """Copy every field of a generic sample into the record (slow path).

        Args:
            msg: An instance of ``layout.idl_type``.

        Returns:
            ``self``.
        """
        if not isinstance(msg, self.layout.idl_type):
            raise TypeError(f"expected {self.layout.idl_type.__name__}, got {type(msg).__name__}")
        self._record[0] = _to_record(msg, self.layout.c_dtype)
        return self

    @classmethod
    def from_idl(cls, msg: IdlStruct) -> _Frame:
        """A new buffer holding the fields of ``msg`` (slow path)."""
        return cls().load_idl(msg)

    def to_idl(self) -> IdlStruct:
        """The record as a generic sample (slow path), e.g. for ``DataWriter.write`` or comparisons."""
        return _from_record(self.layout.idl_type, self.c)


def _to_record(msg: IdlStruct, dtype: np.dtype) -> tuple:
    """A generic sample as a nested tuple that numpy assigns to a record of ``dtype``."""
    values = []
    for name, (kind, _sub, n) in idl_fields(type(msg)):
        v = getattr(msg, name)
        if kind == "struct":
            sub_dtype = dtype.fields[name][0].base
            v = [_to_record(x, sub_dtype) for x in v] if n else _to_record(v, sub_dtype)
        elif n and isinstance(v, (bytes, bytearray)):
            v = list(v)
        values.append(v)
    return tuple(values)


def _from_record(cls: type[IdlStruct], rec: np.ndarray) -> IdlStruct:
    """The generic sample of type ``cls`` held in a C record."""
    kwargs = {}
    for name, (kind, sub, n) in idl_fields(cls):
        v = rec[name]
        if kind == "struct":
            kwargs[name] = [_from_record(sub, x) for x in v] if n else _from_record(sub, v)
        elif n:
            # Octet arrays come back from the generic deserializer as bytes; match it.
            kwargs[name] = v.tobytes() if v.dtype == np.uint8 else v.tolist()
        else:
            kwargs[name] = v.item()
    return cls(**kwargs)


class LowCmdBuffer(_Frame):
    """A preallocated LowCmd: write the views, then :meth:`encode` (CRC included) and publish.

    Array views, all in SDK motor order, shape (20,): ``q`` (rad), ``dq`` (rad/s), ``tau`` (N m), ``kp``
    (N m/rad), ``kd`` (N m s/rad) as float32 and ``mode`` as uint8. Header views: ``head`` (2,) uint8,
    ``sn``/``version`` (2,) uint32, ``wireless_remote`` (40,), ``led`` (12,), ``fan`` (2,) uint8.
    """

    layout = LOWCMD_LAYOUT
    level_flag = _Scalar("level_flag")
    frame_reserve = _Scalar("frame_reserve")
    bandwidth = _Scalar("bandwidth")
    gpio = _Scalar("gpio")
    reserve = _Scalar("reserve")
    bms_off = _Scalar("bms_cmd", "off")
    crc = _Scalar("crc")

    def __init__(self) -> None:
        super().__init__()
        motors = self.c["motor_cmd"]
        self.mode: np.ndarray = motors["mode"]
        self.q: np.ndarray = motors["q"]
        self.dq: np.ndarray = motors["dq"]
        self.tau: np.ndarray = motors["tau"]
        self.kp: np.ndarray = motors["kp"]
        self.kd: np.ndarray = motors["kd"]
        self.head: np.ndarray = self.c["head"]
        self.sn: np.ndarray = self.c["sn"]
        self.version: np.ndarray = self.c["version"]
        self.wireless_remote: np.ndarray = self.c["wireless_remote"]
        self.led: np.ndarray = self.c["led"]
        self.fan: np.ndarray = self.c["fan"]

    def set_low_level_header(self) -> None:
        """Set the header the robot expects for low-level control: head FE EF, level_flag 0xFF, gpio 0."""
        self.head[:] = (0xFE, 0xEF)
        self.level_flag = 0xFF
        self.gpio = 0

    def set_motors_stopped(self, motors: slice | list[int] | np.ndarray = slice(None)) -> None:
        """Make motors hold no position or velocity: q = POS_STOP_F, dq = VEL_STOP_F, kp = kd = tau = 0.

        Args:
            motors: SDK motor indices (default: all 20). ``mode`` is left as it is.
        """
        self.q[motors] = POS_STOP_F
        self.dq[motors] = VEL_STOP_F
        self.kp[motors] = 0.0
        self.kd[motors] = 0.0
        self.tau[motors] = 0.0


class LowStateBuffer(_Frame):
    """A preallocated LowState: :meth:`update` from received bytes, or write the views and :meth:`encode`.

    Views (into the C record, refreshed in place by :meth:`update`), SDK motor order: ``q`` (rad), ``dq``
    (rad/s), ``ddq`` (rad/s^2), ``tau_est`` (N m) float32 (20,); ``mode``, ``temperature`` uint8 (20,);
    ``quaternion`` (4,) as w, x, y, z; ``gyroscope`` (rad/s), ``accelerometer`` (m/s^2), ``rpy`` (rad)
    float32 (3,); ``foot_force``, ``foot_force_est`` int16 (4,); ``wireless_remote`` uint8 (40,);
    ``head`` (2,) uint8. Scalars: ``tick`` (ms), ``crc``, ``level_flag``, ``bit_flag``, ``power_v`` (V),
    ``power_a`` (A), ``bms_soc`` (%).
    """

    layout = LOWSTATE_LAYOUT
    tick = _Scalar("tick")
    crc = _Scalar("crc")
    level_flag = _Scalar("level_flag")
    bit_flag = _Scalar("bit_flag")
    power_v = _Scalar("power_v")
    power_a = _Scalar("power_a")
    bms_soc = _Scalar("bms_state", "soc")

    def __init__(self) -> None:
        super().__init__()
        motors, imu = self.c["motor_state"], self.c["imu_state"]
        self.mode: np.ndarray = motors["mode"]
        self.q: np.ndarray = motors["q"]
        self.dq: np.ndarray = motors["dq"]
        self.ddq: np.ndarray = motors["ddq"]
        self.tau_est: np.ndarray = motors["tau_est"]
        self.temperature: np.ndarray = motors["temperature"]
        self.quaternion: np.ndarray = imu["quaternion"]
        self.gyroscope: np.ndarray = imu["gyroscope"]
        self.accelerometer: np.ndarray = imu["accelerometer"]
        self.rpy: np.ndarray = imu["rpy"]
        self.foot_force: np.ndarray = self.c["foot_force"]
        self.foot_force_est: np.ndarray = self.c["foot_force_est"]
        self.wireless_remote: np.ndarray = self.c["wireless_remote"]
        self.head: np.ndarray = self.c["head"]


LowStateView = LowStateBuffer
"""The name the receiving side uses for a :class:`LowStateBuffer`."""


class SportModeStateBuffer(_Frame):
    """A preallocated SportModeState (no CRC on this type).

    Views: ``position`` (3,) (m), ``velocity`` (3,) (m/s), ``quaternion`` (4,) w, x, y, z, ``gyroscope``
    (3,) (rad/s), ``accelerometer`` (3,), ``rpy`` (3,), ``foot_force`` (4,) int16, ``foot_position_body``
    and ``foot_speed_body`` (4, 3). Scalars: ``yaw_speed`` (rad/s), ``body_height`` (m), ``mode``,
    ``gait_type``, ``error_code``, ``stamp_sec``, ``stamp_nanosec``.
    """

    layout = SPORTMODESTATE_LAYOUT
    yaw_speed = _Scalar("yaw_speed")
    body_height = _Scalar("body_height")
    mode = _Scalar("mode")
    gait_type = _Scalar("gait_type")
    error_code = _Scalar("error_code")
    stamp_sec = _Scalar("stamp", "sec")
    stamp_nanosec = _Scalar("stamp", "nanosec")

    def __init__(self) -> None:
        super().__init__()
        imu = self.c["imu_state"]
        self.position: np.ndarray = self.c["position"]
        self.velocity: np.ndarray = self.c["velocity"]
        self.quaternion: np.ndarray = imu["quaternion"]
        self.gyroscope: np.ndarray = imu["gyroscope"]
        self.accelerometer: np.ndarray = imu["accelerometer"]
        self.rpy: np.ndarray = imu["rpy"]
        self.foot_force: np.ndarray = self.c["foot_force"]
        self.foot_position_body: np.ndarray = self.c["foot_position_body"].reshape(4, 3)
        self.foot_speed_body: np.ndarray = self.c["foot_speed_body"].reshape(4, 3)


SportModeStateView = SportModeStateBuffer
"""The name the receiving side uses for a :class:`SportModeStateBuffer`."""


def decode_lowstate(data: bytes | bytearray | memoryview, out: LowStateBuffer | None = None) -> LowStateBuffer:
    """Decode a serialized LowState.

    Args:
        data: The full serialized sample (1180 bytes, header included).
        out: Buffer to decode into (reuse one in a loop to avoid allocation); a new one if None.

    Returns:
        ``out`` (or the new buffer) holding the sample. Check :meth:`LowStateBuffer.crc_ok` before trusting it.

    Raises:
        FrameError: wrong length or encapsulation header.
    """
    return (out if out is not None else LowStateBuffer()).update(data)


def decode_lowcmd(data: bytes | bytearray | memoryview, out: LowCmdBuffer | None = None) -> LowCmdBuffer:
    """Decode a serialized LowCmd (the fake robot's side); arguments as :func:`decode_lowstate`."""
    return (out if out is not None else LowCmdBuffer()).update(data)


def encode_lowstate(msg: LowState_) -> bytes:
    """Serialize a generic LowState with its CRC filled in (slow path, for tests and fakes)."""
    return bytes(LowStateBuffer.from_idl(msg).encode())


def encode_lowcmd(msg: LowCmd_) -> bytes:
    """Serialize a generic LowCmd with its CRC filled in (slow path, for tests and tools)."""
    return bytes(LowCmdBuffer.from_idl(msg).encode())


class FrameFilter:
    """Keeps the newest frame whose CRC holds; counts every frame, and every bad one by reason.

    Each frame is decoded into a scratch buffer and copied into :attr:`latest` only once its length, header and
    CRC check out, so a corrupt frame that arrives after a good one can never overwrite it.

    Args:
        frame_type: :class:`LowCmdBuffer` or :class:`LowStateBuffer`.
        stats: Counter to count into.
        keys: Counter names for (received, bad frame, bad CRC, valid).
    """

    def __init__(self, frame_type: type[_Frame], stats: Any, keys: tuple[str, str, str, str]) -> None:
        self.latest = frame_type()
        self._scratch = frame_type()
        # A copy of the record's bytes: assigning the structured record field by field costs ~30 us.
        self._latest_mv, self._scratch_mv = self.latest._c_mv, self._scratch._c_mv
        self.stats = stats
        self._received, self._bad_frame, self._bad_crc, self._valid = keys

    def feed(self, frames: list[bytes]) -> int:
        """Check ``frames`` (oldest first); returns how many were valid. :attr:`latest` holds the newest of them."""
        valid = 0
        stats, scratch = self.stats, self._scratch
        for frame in frames:
            stats[self._received] += 1
            try:
                ok = scratch.update_checked(frame)
            except FrameError:
                stats[self._bad_frame] += 1
                continue
            if not ok:
                stats[self._bad_crc] += 1
                continue
            valid += 1
            self._latest_mv[:] = self._scratch_mv
        stats[self._valid] += valid
        return valid
