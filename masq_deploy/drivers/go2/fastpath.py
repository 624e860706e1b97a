"""The Go2 driver's per-tick copies as a few index operations: LowState record to RobotState, JointCommand to LowCmd.

A LowState's numbers lie scattered in its C record (twelve motor structs, the IMU struct, the BMS struct); a
RobotState keeps them in three flat buffers (:data:`~masq_deploy.drivers.base.STATE_FLOAT_FIELDS`). Copying field
by field costs a numpy call per field, about 1 us each on a small computer. Here the element indices of every field
are worked out once from the record's own layout, so a state is filled by one gather per source type (float32,
int16, uint8, uint32) and a command goes out by one scatter.

Where the compiled wire codec was loaded (:mod:`~masq_deploy.drivers.go2.compiled`), the float fields are one gather
call over a plan of (element, byte offset, type), and a command one call that also checks it and clamps its torque.
"""

from __future__ import annotations

import numpy as np

from masq_deploy.drivers.base import (
    COMMAND_FIELDS,
    NUM_JOINTS,
    STATE_FLOAT_FIELDS,
    STATE_FLOAT_SLICES,
    JointCommand,
    RobotState,
)
from masq_deploy.drivers.go2 import compiled
from masq_deploy.drivers.go2.codec import LowCmdBuffer, LowStateBuffer

#: The compiled gather's type codes, by the numpy type the record holds.
_KINDS = {np.dtype("<f4"): 0, np.dtype("<i2"): 1, np.dtype(np.uint8): 2, np.dtype("<u4"): 3}


def element_index(base: np.ndarray, view: np.ndarray, itemsize: int) -> np.ndarray:
    """The indices of ``view``'s elements in ``base``'s buffer read as items of ``itemsize`` bytes.

    Args:
        base: The array that owns the buffer (a frame's C record).
        view: A 0-d or 1-d view into it (a field, or a field of an array of structs).
        itemsize: The item size the indices count in.

    Raises:
        ValueError: an element does not start on a multiple of ``itemsize``.
    """
    start = view.__array_interface__["data"][0] - base.__array_interface__["data"][0]
    offsets = start + np.arange(view.size, dtype=np.intp) * (view.strides[0] if view.ndim else 0)
    if (offsets % itemsize).any():
        raise ValueError(f"field elements at byte offsets {offsets.tolist()} are not {itemsize}-byte aligned")
    return offsets // itemsize


class StateGather:
    """Fills a :class:`~masq_deploy.drivers.base.RobotState` from a LowState record in five index operations.

    Args:
        frame: The record states are read from (the driver's newest valid frame); its buffer must not be replaced.
    """

    def __init__(self, frame: LowStateBuffer) -> None:
        rec = frame._record
        motors, c = frame.c["motor_state"], frame.c
        float32 = {
            "q": motors["q"][:NUM_JOINTS],
            "dq": motors["dq"][:NUM_JOINTS],
            "tau_est": motors["tau_est"][:NUM_JOINTS],
            "quat": frame.quaternion,
            "gyro": frame.gyroscope,
            "acc": frame.accelerometer,
            "rpy": frame.rpy,
            "power_v": c["power_v"],
            "power_a": c["power_a"],
        }
        names = [name for name, _ in STATE_FLOAT_FIELDS]
        if names[: len(float32)] != list(float32):
            raise ValueError(f"RobotState's float buffer must begin with {list(float32)}, not {names}")
        self._f32 = rec.view("<f4").reshape(-1)
        self._i16 = rec.view("<i2").reshape(-1)
        self._u8 = rec.view(np.uint8).reshape(-1)
        self._u32 = rec.view("<u4").reshape(-1)
        self._f32_index = np.concatenate([element_index(rec, v, 4) for v in float32.values()])
        self._f32_to = slice(0, self._f32_index.size)
        self._force_index = element_index(rec, frame.foot_force, 2)
        self._force_to = STATE_FLOAT_SLICES["foot_force"]
        # Motor temperatures and the battery's state of charge: both octets, in the order the buffer keeps them.
        self._u8_index = np.concatenate([element_index(rec, frame.temperature[:NUM_JOINTS], 1),
                                         element_index(rec, c["bms_state"]["soc"], 1)])
        temp = STATE_FLOAT_SLICES["motor_temp"]
        if STATE_FLOAT_SLICES["battery_soc"].start != temp.stop:
            raise ValueError("RobotState's battery_soc must follow motor_temp in its float buffer")
        self._u8_to = slice(temp.start, temp.stop + 1)
        # reserve[0] is read as the motor's error word (the Go2 documents none).
        self._u32_index = np.concatenate([element_index(rec, motors["lost"][:NUM_JOINTS], 4),
                                          element_index(rec, motors["reserve"][:NUM_JOINTS, 0], 4)])
        self._tick_at = int(element_index(rec, c["tick"], 4)[0])
        remote = element_index(rec, frame.wireless_remote, 1)
        self._remote = slice(int(remote[0]), int(remote[-1]) + 1)
        self._wire = compiled.WIRE
        # The same float copies as one plan for the compiled gather: (element of f, byte offset, type).
        plan = []
        for dst, index, dtype in ((self._f32_to, self._f32_index, self._f32.dtype),
                                  (self._force_to, self._force_index, self._i16.dtype),
                                  (self._u8_to, self._u8_index, self._u8.dtype)):
            elements = range(dst.start, dst.start + index.size)
            plan += [(i, int(at) * dtype.itemsize, _KINDS[dtype]) for i, at in zip(elements, index, strict=True)]
        self._plan = np.array(plan, dtype=np.int64).tobytes()

    def tick(self) -> int:
        """The record's ``tick`` (ms)."""
        return int(self._u32[self._tick_at])

    def fill(self, state: RobotState) -> None:
        """Copy the record's numbers into ``state`` (everything but ``stamp`` and ``seq``)."""
        f = state.f
        if self._wire is not None:
            self._wire.gather_f64(self._u8, f, self._plan)
        else:
            f[self._f32_to] = self._f32[self._f32_index]
            f[self._force_to] = self._i16[self._force_index]
            f[self._u8_to] = self._u8[self._u8_index]
        state.u[:] = self._u32[self._u32_index]
        state.wireless_remote[:] = self._u8[self._remote]
        state.tick = int(self._u32[self._tick_at])


class CommandScatter:
    """Puts a :class:`~masq_deploy.drivers.base.JointCommand` into a LowCmd record's leg motor slots in one scatter.

    Args:
        frame: The record commands are written into.
        tau_max: (12,) torque limits (N m) that :meth:`send` clamps to; None: 0 (only :meth:`put` is used).
    """

    def __init__(self, frame: LowCmdBuffer, tau_max: np.ndarray | None = None) -> None:
        rec = frame._record
        self._f32 = rec.view("<f4").reshape(-1)
        self._index = np.stack([element_index(rec, getattr(frame, name)[:NUM_JOINTS], 4) for name in COMMAND_FIELDS])
        self._wire = compiled.WIRE
        self._rec_u8 = rec.view(np.uint8).reshape(-1)
        self._index_i64 = self._index.astype(np.int64).reshape(-1)
        self._tau_row = COMMAND_FIELDS.index("tau")
        self._tau_max = np.zeros(NUM_JOINTS) if tau_max is None else np.array(tau_max, dtype=np.float64)
        if self._tau_max.shape != (NUM_JOINTS,) or not (self._tau_max >= 0.0).all():
            raise ValueError(f"tau_max: expected {NUM_JOINTS} limits >= 0, got {tau_max!r}")
        self._neg_tau_max = -self._tau_max

    def put(self, cmd: JointCommand) -> None:
        """Write ``cmd``'s q, dq, kp, kd and tau into the record (as float32)."""
        self._f32[self._index] = cmd.buf

    def send(self, cmd: JointCommand, sent: JointCommand) -> bool:
        """What the driver sends for ``cmd``: False, with nothing written, when a number in it is NaN or Inf (or their
        sum overflows); otherwise ``sent`` becomes ``cmd`` with its torque clamped to +-tau_max and goes into the
        record, and True."""
        if self._wire is not None:
            return self._wire.put_command(cmd.buf, sent.buf, self._rec_u8, self._index_i64, self._tau_max,
                                          self._tau_row)
        if not cmd.is_finite():
            return False
        sent.copy_from(cmd)
        tau = sent.tau
        np.minimum(tau, self._tau_max, out=tau)
        np.maximum(tau, self._neg_tau_max, out=tau)
        self.put(sent)
        return True
