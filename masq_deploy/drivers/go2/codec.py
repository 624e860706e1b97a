"""Fast, allocation-free LowCmd / LowState / SportModeState codec over numpy structured dtypes.

cyclonedds-python's generic serializer costs ~0.4-0.6 ms per LowCmd or LowState: a 500 Hz loop cannot afford
it. Here each frame lives in a preallocated numpy record with the natural-alignment C layout
(``*_C_DTYPE``), which is what the CRC runs over and gives every per-motor field a uniform stride, so
``buf.q`` is a plain (20,) float32 view. Encoding fills the CRC and copies the C record into the CDR bytes
with three slice copies; decoding is the reverse. Both layouts are derived from the dataclasses in
:mod:`masq_deploy.drivers.go2.msgs`, so they cannot drift from the wire types.

The serialized sample (what ``msg.serialize()`` returns and what a DataWriter puts on the wire) is the 4-byte
encapsulation header ``00 01 00 00`` (plain CDR, little-endian) followed by the CDR payload. CDR aligns each
primitive to its own size but, unlike C, does not pad a nested struct to its alignment, so the first motor's
``mode`` byte sits in what is padding in C and every later field is 4 bytes earlier than in the C struct. Only
plain CDR (XCDR1) is accepted: it is what cyclonedds-python and the robot's CycloneDDS 0.10.x write for these
final types. XCDR2 (header ``00 07``) lays the same sample out differently (a length word in front of each
array of structs), so such frames are refused with a :class:`FrameError` rather than misread.

Raw DDS I/O: :func:`write_raw` hands pre-encoded bytes to a cyclonedds-python ``DataWriter`` and
:func:`take_raw` takes serialized samples from a ``DataReader``, skipping the generic (de)serializer::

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

import dataclasses
import typing
from dataclasses import dataclass
from typing import Any, ClassVar

import cyclonedds.idl.types as idl_types
import numpy as np
from cyclonedds._clayer import ddspy_take, ddspy_write, ddspy_write_ts
from cyclonedds.core import DDSException, InstanceState, SampleState, ViewState
from cyclonedds.idl import IdlStruct

from masq_deploy.drivers.base import NO_POSITION
from masq_deploy.drivers.go2.crc import WordCrc
from masq_deploy.drivers.go2.msgs import LowCmd_, LowState_, SportModeState_
from masq_deploy.errors import MasqDeployError

ENCAPSULATION_SIZE = 4
"""Bytes of the RTPS encapsulation header in front of every serialized sample."""
_CDR_LE = 0x01  # second header byte of plain little-endian CDR; the first is 0x00
_XCDR2_LE = 0x07  # second header byte of little-endian XCDR2 for final types

POS_STOP_F = NO_POSITION
"""Position target that tells a motor to ignore its position loop (Unitree's ``PosStopF``)."""
VEL_STOP_F = 16000.0
"""Velocity target that tells a motor to ignore its velocity loop (Unitree's ``VelStopF``)."""

_PRIMITIVES = {
    "byte": "u1",
    "uint8": "u1",
    "int8": "i1",
    "int16": "<i2",
    "uint16": "<u2",
    "int32": "<i4",
    "uint32": "<u4",
    "float32": "<f4",
}
# 8-byte primitives are left out on purpose: their CDR alignment depends on the stream's maximum alignment,
# and the fixed-layout types have none.


class FrameError(MasqDeployError, ValueError):
    """A serialized frame has the wrong length or encapsulation header; the message says what was expected."""


# --------------------------------------------------------------------------------------------------
# Layout derivation


@dataclass(frozen=True)
class _Leaf:
    """One primitive field (or primitive array) at its offsets in both layouts."""

    path: str
    dtype: np.dtype
    count: int
    c_offset: int
    cdr_offset: int

    @property
    def nbytes(self) -> int:
        return self.dtype.itemsize * self.count


def _kind(hint: Any) -> tuple[str, Any, int]:
    """Classify a field's type hint as ``("prim", numpy code, n)`` or ``("struct", class, n)``.

    ``n`` is 0 for a scalar, else the array length.
    """
    if isinstance(hint, type) and issubclass(hint, IdlStruct):
        return "struct", hint, 0
    args = typing.get_args(hint)
    if len(args) == 2 and isinstance(args[1], str) and args[1] in _PRIMITIVES:
        return "prim", _PRIMITIVES[args[1]], 0
    if len(args) == 2 and isinstance(args[1], idl_types.array):
        sub = _kind(args[1].subtype)
        if sub[2] != 0:
            raise TypeError(f"nested arrays are not supported: {hint}")
        return sub[0], sub[1], args[1].length
    raise TypeError(f"type {hint} has no fixed-size layout (only octet/integer/float32 scalars, arrays, structs)")


def _fields(cls: type[IdlStruct]) -> list[tuple[str, tuple[str, Any, int]]]:
    hints = typing.get_type_hints(cls, include_extras=True)
    return [(f.name, _kind(hints[f.name])) for f in dataclasses.fields(cls)]


def _c_dtype(cls: type[IdlStruct]) -> np.dtype:
    """Little-endian C struct layout of ``cls`` with natural alignment and trailing padding."""
    spec = []
    for name, (kind, sub, n) in _fields(cls):
        base = _c_dtype(sub) if kind == "struct" else np.dtype(sub)
        spec.append((name, base, (n,)) if n else (name, base))
    return np.dtype(spec, align=True)


def _leaves(cls: type[IdlStruct], c_dtype: np.dtype, c_base: int, cdr_pos: int, prefix: str) -> tuple[list, int]:
    """Walk ``cls`` in declaration order, returning its leaves and the CDR position after it."""
    out = []
    for name, (kind, sub, n) in _fields(cls):
        c_off = c_base + c_dtype.fields[name][1]
        if kind == "struct":
            sub_dtype = c_dtype.fields[name][0].base
            for k in range(max(n, 1)):
                path = f"{prefix}{name}[{k}]." if n else f"{prefix}{name}."
                sub_leaves, cdr_pos = _leaves(sub, sub_dtype, c_off + k * sub_dtype.itemsize, cdr_pos, path)
                out.extend(sub_leaves)
        else:
            dt = np.dtype(sub)
            cdr_pos += -cdr_pos % dt.itemsize
            out.append(_Leaf(prefix + name, dt, max(n, 1), c_off, cdr_pos))
            cdr_pos += dt.itemsize * max(n, 1)
    return out, cdr_pos


class FrameLayout:
    """Both byte layouts of one fixed-size wire type and the copy plan between them.

    Args:
        name: Human name used in error messages, e.g. ``"LowState"``.
        idl_type: The IdlStruct class from :mod:`~masq_deploy.drivers.go2.msgs`.
    """

    def __init__(self, name: str, idl_type: type[IdlStruct]) -> None:
        self.name = name
        """Name used in error messages."""
        self.idl_type = idl_type
        """The generic wire type."""
        self.c_dtype = _c_dtype(idl_type)
        """Natural-alignment little-endian C struct; the CRC runs over its uint32 words."""
        leaves, payload_end = _leaves(idl_type, self.c_dtype, 0, 0, "")
        self.leaves: tuple[_Leaf, ...] = tuple(leaves)
        """Every primitive field with its C offset and CDR payload offset."""
        payload = payload_end + (-payload_end % 4)
        self.frame_size = ENCAPSULATION_SIZE + payload
        """Bytes of a serialized sample, encapsulation header included."""
        self.cdr_dtype = np.dtype(
            {
                "names": ["encapsulation"] + [leaf.path for leaf in leaves],
                "formats": [("u1", (4,))]
                + [(leaf.dtype, (leaf.count,)) if leaf.count > 1 else leaf.dtype for leaf in leaves],
                "offsets": [0] + [ENCAPSULATION_SIZE + leaf.cdr_offset for leaf in leaves],
                "itemsize": self.frame_size,
            }
        )
        """The serialized sample (header first) with one flat field per primitive, named by path."""
        if self.c_dtype.itemsize % 4:
            raise TypeError(f"{name}: C struct size {self.c_dtype.itemsize} is not a whole number of words")

        # Merge leaves into runs where the gap since the previous leaf is the same in both layouts: the pad
        # bytes in between are then copied too, and the mask below clears them on the C side.
        runs: list[list[int]] = []
        for leaf in leaves:
            if runs:
                c0, d0, n = runs[-1]
                if leaf.c_offset - (c0 + n) == leaf.cdr_offset - (d0 + n) >= 0:
                    runs[-1][2] = leaf.c_offset + leaf.nbytes - c0
                    continue
            runs.append([leaf.c_offset, leaf.cdr_offset, leaf.nbytes])
        self.runs: tuple[tuple[int, int, int], ...] = tuple((c0, ENCAPSULATION_SIZE + d0, n) for c0, d0, n in runs)
        """Copy plan: ``(c_offset, frame_offset, length)`` byte runs."""

        mask = np.zeros(self.c_dtype.itemsize, dtype=np.uint8)
        for leaf in leaves:
            mask[leaf.c_offset : leaf.c_offset + leaf.nbytes] = 0xFF
        self.pad_mask = mask.view("<u4")
        """uint32 words with every C padding byte zero: the robot's CRC assumes zeroed padding."""
        self.pad_mask.flags.writeable = False

        names = self.c_dtype.names
        self.has_crc = names[-1] == "crc" and self.c_dtype.fields["crc"][1] == self.c_dtype.itemsize - 4
        """Whether the last C word is a CRC over all the words before it."""


LOWCMD_LAYOUT = FrameLayout("LowCmd", LowCmd_)
LOWSTATE_LAYOUT = FrameLayout("LowState", LowState_)
SPORTMODESTATE_LAYOUT = FrameLayout("SportModeState", SportModeState_)

LOWCMD_C_DTYPE: np.dtype = LOWCMD_LAYOUT.c_dtype
"""LowCmd as the 812-byte little-endian C struct the CRC covers."""
LOWSTATE_C_DTYPE: np.dtype = LOWSTATE_LAYOUT.c_dtype
"""LowState as the 1180-byte little-endian C struct the CRC covers."""
SPORTMODESTATE_C_DTYPE: np.dtype = SPORTMODESTATE_LAYOUT.c_dtype
"""SportModeState as a little-endian C struct."""
LOWCMD_CDR_DTYPE: np.dtype = LOWCMD_LAYOUT.cdr_dtype
"""A serialized LowCmd sample (812 bytes: header, then CDR), flat fields named like ``"motor_cmd[3].q"``."""
LOWSTATE_CDR_DTYPE: np.dtype = LOWSTATE_LAYOUT.cdr_dtype
"""A serialized LowState sample (1180 bytes: header, then CDR), flat fields named like ``"motor_state[0].q"``."""
SPORTMODESTATE_CDR_DTYPE: np.dtype = SPORTMODESTATE_LAYOUT.cdr_dtype
"""A serialized SportModeState sample (header, then CDR)."""


# --------------------------------------------------------------------------------------------------
# Frame buffers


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
        self._frame[1] = _CDR_LE
        self._frame_ro = memoryview(self._frame).toreadonly()
        # Slice copies between memoryviews cost about half of the same copies between numpy arrays.
        self._frame_mv = memoryview(self._frame)
        self._c_mv = memoryview(self._c_u8)
        self._runs = tuple((slice(c0, c0 + n), slice(d0, d0 + n)) for c0, d0, n in lay.runs)
        if lay.has_crc:
            self._crc = WordCrc(self._c_words.size - 1)
            self._crc_src = self._c_u8[:-4]

    # -- wire side ------------------------------------------------------------------------------

    def encode(self, *, fill_crc: bool = True) -> memoryview:
        """Serialize the record into the frame buffer.

        Args:
            fill_crc: Compute the CRC and store it in the record's ``crc`` first (types with a CRC only).

        Returns:
            Read-only view of the full serialized sample (header included), valid until the next
            ``encode`` of this buffer; ``bytes(...)`` it to keep it.
        """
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
            data: The full serialized sample, encapsulation header included, e.g. from :func:`take_raw`.

        Returns:
            ``self``.

        Raises:
            FrameError: ``data`` is not little-endian plain CDR or has the wrong length; the record is then
                left as it was.
        """
        lay = self.layout
        src = memoryview(data)
        if src.format != "B" or src.ndim != 1:
            src = src.cast("B")
        n = len(src)
        if n >= ENCAPSULATION_SIZE and (src[0] != 0 or src[1] != _CDR_LE):
            got = f"{src[0]:02x} {src[1]:02x}"
            if src[0] == 0 and src[1] == _XCDR2_LE:
                raise FrameError(
                    f"{lay.name} frame: expected plain CDR (header 00 01), got XCDR2 (00 07); "
                    "make the writer use the XCDR1 data representation"
                )
            raise FrameError(f"{lay.name} frame: expected encapsulation header 00 01 (little-endian CDR), got {got}")
        if n != lay.frame_size:
            raise FrameError(f"{lay.name} frame: expected {lay.frame_size} bytes, got {n}")
        c = self._c_mv
        for c_slice, f_slice in self._runs:
            c[c_slice] = src[f_slice]
        w = self._c_words
        np.bitwise_and(w, self._mask, out=w)
        return self

    def crc_ok(self) -> bool:
        """Whether the record's ``crc`` matches its content (LowCmd and LowState; other types raise TypeError)."""
        if not self.layout.has_crc:
            raise TypeError(f"{self.layout.name} has no crc field")
        return self._crc.of_bytes(self._crc_src) == int(self._c_words[-1])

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
    for name, (kind, _sub, n) in _fields(type(msg)):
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
    for name, (kind, sub, n) in _fields(cls):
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


# --------------------------------------------------------------------------------------------------
# Raw DDS I/O

_ANY_STATE = SampleState.Any | ViewState.Any | InstanceState.Any


def write_raw(writer: Any, frame: bytes | bytearray | memoryview, timestamp_ns: int | None = None) -> None:
    """Publish an already serialized sample through a cyclonedds-python ``DataWriter``.

    ``DataWriter.write`` serializes its argument and hands the bytes to the C layer; this does only the
    second step. The frame must be a whole serialized sample of the writer's topic type, header included,
    with a length that is a multiple of 4 (true for every frame this module produces).

    Args:
        writer: A ``cyclonedds.pub.DataWriter``.
        frame: Serialized sample, e.g. ``LowCmdBuffer.encode()``.
        timestamp_ns: The sample's DDS source timestamp (ns); the writer's clock of day when None.

    Raises:
        cyclonedds.core.DDSException: the C layer refused the write.
    """
    ret = ddspy_write(writer._ref, frame) if timestamp_ns is None else ddspy_write_ts(writer._ref, frame, timestamp_ns)
    if ret < 0:
        raise DDSException(ret, f"while writing a raw sample on {writer!r}")


def take_raw(reader: Any, max_samples: int = 16) -> list[bytes]:
    """Take serialized samples from a cyclonedds-python ``DataReader`` without deserializing them.

    Samples without data (dispose or unregister notifications) are dropped.

    Args:
        reader: A ``cyclonedds.sub.DataReader``.
        max_samples: Most samples to take in one call.

    Returns:
        The samples' bytes, header included, oldest first; empty if none is waiting.

    Raises:
        cyclonedds.core.DDSException: the C layer refused the take.
    """
    return [data for data, _ in take_raw_stamped(reader, max_samples)]


def take_raw_stamped(reader: Any, max_samples: int = 16) -> list[tuple[bytes, int]]:
    """:func:`take_raw`, each sample with its source timestamp: when the writer wrote it, in ns since the Unix epoch
    on the writer's clock (its ``CLOCK_REALTIME``)."""
    ret = ddspy_take(reader._ref, _ANY_STATE, max_samples)
    if isinstance(ret, int):
        raise DDSException(ret, f"while taking raw samples from {reader!r}")
    return [(data, info.source_timestamp) for data, info in ret if info.valid_data]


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
        self.stats = stats
        self._received, self._bad_frame, self._bad_crc, self._valid = keys

    def feed(self, frames: list[bytes]) -> int:
        """Check ``frames`` (oldest first); returns how many were valid. :attr:`latest` holds the newest of them."""
        valid = 0
        stats, scratch = self.stats, self._scratch
        for frame in frames:
            stats[self._received] += 1
            try:
                scratch.update(frame)
            except FrameError:
                stats[self._bad_frame] += 1
                continue
            if not scratch.crc_ok():
                stats[self._bad_crc] += 1
                continue
            valid += 1
            self.latest.c[...] = scratch.c
        stats[self._valid] += valid
        return valid
