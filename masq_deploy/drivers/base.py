"""The driver interface every robot link implements: lifecycle, state in, commands out.

Lifecycle (ros2_control's hardware states): UNCONFIGURED -> configure() -> INACTIVE -> activate() ->
ACTIVE -> deactivate() -> INACTIVE -> shutdown() -> FINALIZED. Entering the context manager
configures, leaving it shuts down, so every exit path ends passive.
"""

from __future__ import annotations

import abc
import enum
import functools
import math
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from masq_deploy.errors import DriverError

NUM_JOINTS = 12

#: The position target of a command that holds no position: with kp = 0 the motor ignores it (Unitree's
#: ``PosStopF``). Damping and passive commands carry it, so they never depend on a measured value.
NO_POSITION = 2.146e9


class LifecycleState(enum.Enum):
    """Where a driver is in its lifecycle."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"


#: What to call to reach each state, for error messages.
_HOW_TO_REACH = {
    LifecycleState.INACTIVE: "call configure() first",
    LifecycleState.ACTIVE: "call activate() first",
}

F = TypeVar("F", bound=Callable[..., Any])


def requires_state(*states: LifecycleState) -> Callable[[F], F]:
    """Guard a driver method: raise :class:`DriverError` saying what to call unless in one of ``states``."""

    def deco(fn: F) -> F:
        @functools.wraps(fn)
        def wrapper(self: Driver, *args: Any, **kwargs: Any) -> Any:
            if self.lifecycle not in states:
                hint = _HOW_TO_REACH.get(states[0], "")
                raise DriverError(
                    f"{type(self).__name__}.{fn.__name__}() needs state {'/'.join(s.value for s in states)}, "
                    f"but the driver is {self.lifecycle.value}" + (f": {hint}" if hint else "")
                )
            return fn(self, *args, **kwargs)

        return wrapper  # type: ignore[return-value]

    return deco


#: RobotState's float fields, in the order they lie in its buffer (:attr:`RobotState.f`), with their lengths. The
#: fields a Go2 LowState carries as float32 come first, so a driver fills them with one gather.
STATE_FLOAT_FIELDS: tuple[tuple[str, int], ...] = (
    ("q", NUM_JOINTS), ("dq", NUM_JOINTS), ("tau_est", NUM_JOINTS), ("quat", 4), ("gyro", 3), ("acc", 3), ("rpy", 3),
    ("power_v", 1), ("power_a", 1), ("foot_force", 4), ("motor_temp", NUM_JOINTS), ("battery_soc", 1),
)
#: RobotState's uint32 fields, in the order they lie in :attr:`RobotState.u`.
STATE_U32_FIELDS: tuple[tuple[str, int], ...] = (("motor_lost", NUM_JOINTS), ("motor_error", NUM_JOINTS))
#: JointCommand's fields, the rows of :attr:`JointCommand.buf`.
COMMAND_FIELDS: tuple[str, ...] = ("q", "dq", "kp", "kd", "tau")


def field_slices(fields: tuple[tuple[str, int], ...]) -> dict[str, slice]:
    """Each field's slice of a flat buffer that holds ``(name, size)`` fields one after the other."""
    out, at = {}, 0
    for name, n in fields:
        out[name] = slice(at, at + n)
        at += n
    return out


#: Where each field lies in :attr:`RobotState.f` and :attr:`RobotState.u`.
STATE_FLOAT_SLICES = field_slices(STATE_FLOAT_FIELDS)
STATE_U32_SLICES = field_slices(STATE_U32_FIELDS)
_STATE_SCALARS = ("power_v", "power_a", "battery_soc")
_STATE_ARRAYS = frozenset([n for n, _ in STATE_FLOAT_FIELDS if n not in _STATE_SCALARS]
                          + [n for n, _ in STATE_U32_FIELDS] + ["wireless_remote"])


class BufferFloat:
    """A float field that lives in a numpy buffer of its object: read as a Python float, set in place.

    Args:
        buffer: The name of the object's attribute that holds the buffer.
        at: The field's index in it.
    """

    def __init__(self, buffer: str, at: int) -> None:
        self.buffer, self.at = buffer, at

    def __get__(self, obj: object | None, owner: type) -> object:
        if obj is None:
            return self
        return float(getattr(obj, self.buffer)[self.at])

    def __set__(self, obj: object, value: float) -> None:
        getattr(obj, self.buffer)[self.at] = value


class BufferViews:
    """A record whose named arrays are views into its buffers: assigning one copies into the view, so the buffers
    never move. A subclass names its arrays in ``_ARRAYS``, and every field its constructor takes in ``_FIELDS``."""

    _ARRAYS: frozenset[str] = frozenset()
    _FIELDS: frozenset[str] = frozenset()

    def __setattr__(self, name: str, value: object) -> None:
        if name in self._ARRAYS:
            getattr(self, name)[:] = value
        else:
            object.__setattr__(self, name, value)

    def _assign(self, fields: dict[str, object]) -> None:
        """Set each of ``fields``; a name that is not one of the record's fields (its buffers and methods are not) is
        a TypeError."""
        for name, value in fields.items():
            if name not in self._FIELDS:
                raise TypeError(f"{type(self).__name__} has no field {name!r}")
            setattr(self, name, value)


class RobotState(BufferViews):
    """One state sample in SI units, joints in SDK order.

    Every number lives in three preallocated buffers, so copying a sample is three copies and a driver fills it with
    a few gathers: :attr:`f` (float64: the fields of :data:`STATE_FLOAT_FIELDS`), :attr:`u` (uint32: the motor
    flags) and :attr:`wireless_remote`. The named arrays are views into them; assigning one copies into the view
    (``state.q = x`` is ``state.q[:] = x``), so the views always stay the buffer's.

    Attributes:
        stamp: Receive time (s, time.monotonic()).
        tick: The robot's own clock (ms), from LowState.tick.
        q: (12,) joint positions (rad).
        dq: (12,) joint velocities (rad/s).
        tau_est: (12,) estimated joint torques (N m).
        quat: (4,) IMU orientation quaternion (w, x, y, z).
        gyro: (3,) body angular velocity (rad/s).
        acc: (3,) body specific force (m/s^2; about +9.81 on z at rest).
        rpy: (3,) roll, pitch, yaw (rad).
        foot_force: (4,) foot force sensor readings, SDK leg order (FR, FL, RR, RL).
        wireless_remote: (40,) uint8 raw remote bytes.
        motor_temp: (12,) motor winding temperatures (deg C).
        motor_lost: (12,) uint32 each motor's lost-frame counter, as the robot reports it.
        motor_error: (12,) uint32 each motor's error word (0: no error).
        battery_soc: Battery state of charge (%), from the BMS.
        power_v: Battery voltage (V); 0 when the source reports none.
        power_a: Battery current (A).
        seq: Count of valid states received so far; a reader sees a new sample when it changes, and one that
            jumps by more than 1 says how many samples arrived since the last read (only the newest is kept).
    """

    _ARRAYS = _STATE_ARRAYS
    _FIELDS = _STATE_ARRAYS | frozenset((*_STATE_SCALARS, "stamp", "tick", "seq"))
    power_v = BufferFloat("f", STATE_FLOAT_SLICES["power_v"].start)
    power_a = BufferFloat("f", STATE_FLOAT_SLICES["power_a"].start)
    battery_soc = BufferFloat("f", STATE_FLOAT_SLICES["battery_soc"].start)

    def __init__(self, **fields: object) -> None:
        object.__setattr__(self, "f", np.zeros(sum(n for _, n in STATE_FLOAT_FIELDS)))
        object.__setattr__(self, "u", np.zeros(sum(n for _, n in STATE_U32_FIELDS), dtype=np.uint32))
        object.__setattr__(self, "wireless_remote", np.zeros(40, dtype=np.uint8))
        for name, sl in STATE_FLOAT_SLICES.items():
            if name not in _STATE_SCALARS:
                object.__setattr__(self, name, self.f[sl])
        for name, sl in STATE_U32_SLICES.items():
            object.__setattr__(self, name, self.u[sl])
        self.quat[0] = 1.0
        self.stamp = 0.0
        self.tick = 0
        self.seq = 0
        self._assign(fields)

    def __repr__(self) -> str:
        return f"RobotState(seq={self.seq}, tick={self.tick}, stamp={self.stamp}, q={self.q.tolist()})"

    def copy_from(self, other: RobotState) -> None:
        """Copy every field of ``other`` into this sample's buffers (no allocation)."""
        self.f[:] = other.f
        self.u[:] = other.u
        self.wireless_remote[:] = other.wireless_remote
        object.__setattr__(self, "stamp", other.stamp)
        object.__setattr__(self, "tick", other.tick)
        object.__setattr__(self, "seq", other.seq)

    def copy(self) -> RobotState:
        """An independent copy."""
        out = RobotState()
        out.copy_from(self)
        return out


class JointCommand(BufferViews):
    """One command for the 12 motors, SDK order: tau = tau_ff + kp (q - q_m) + kd (dq - dq_m).

    The five arrays are the rows of one (5, 12) float64 buffer :attr:`buf` (:data:`COMMAND_FIELDS` order), so a copy
    or a finiteness check is one call; assigning a field copies into its row.

    Attributes:
        q: (12,) target positions (rad).
        dq: (12,) target velocities (rad/s).
        kp: (12,) stiffness (N m/rad).
        kd: (12,) damping (N m s/rad).
        tau: (12,) feed-forward torque (N m).
    """

    _ARRAYS = _FIELDS = frozenset(COMMAND_FIELDS)

    def __init__(self, **fields: object) -> None:
        object.__setattr__(self, "buf", np.zeros((len(COMMAND_FIELDS), NUM_JOINTS)))
        for i, name in enumerate(COMMAND_FIELDS):
            object.__setattr__(self, name, self.buf[i])
        self._assign(fields)

    def __repr__(self) -> str:
        return "JointCommand(" + ", ".join(f"{n}={getattr(self, n).tolist()}" for n in COMMAND_FIELDS) + ")"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, JointCommand):
            return NotImplemented
        return bool(np.array_equal(self.buf, other.buf))

    __hash__ = None  # type: ignore[assignment]

    @classmethod
    def damping(cls, kd: float, q: np.ndarray | None = None) -> JointCommand:
        """Zero stiffness, damping ``kd`` towards zero velocity: the robot folds down slowly.

        The position target is :data:`NO_POSITION` unless ``q`` is given (it has no effect with kp = 0; a test
        may use it to tell frames apart). Nothing measured goes in, so a NaN state still damps.
        """
        return cls().set_damping(kd, q)

    def set_damping(self, kd: float, q: np.ndarray | None = None) -> JointCommand:
        """Turn this command into a damping command in place (see :meth:`damping`)."""
        self.buf[:] = 0.0
        self.q[:] = NO_POSITION if q is None else q
        self.kd[:] = kd
        return self

    def copy_from(self, other: JointCommand) -> None:
        """Copy every array of ``other`` into this command (no allocation)."""
        self.buf[:] = other.buf

    def holds_position(self) -> np.ndarray:
        """(12,) bool: the joints whose position target means anything (kp > 0)."""
        return self.kp > 0.0

    def is_finite(self) -> bool:
        """True when no field holds NaN or Inf (a sum of finite values that overflows counts as not finite)."""
        return math.isfinite(self.buf.sum())


class Driver(abc.ABC):
    """A robot link with a lifecycle. Subclasses set ``name`` and ``joint_names`` and the hooks."""

    #: Registered driver type name.
    name: str = ""
    #: Joint names in SDK order; readable before configure().
    joint_names: tuple[str, ...] = ()

    def __init__(self) -> None:
        self.lifecycle = LifecycleState.UNCONFIGURED

    # ---- lifecycle --------------------------------------------------------------------------------
    @requires_state(LifecycleState.UNCONFIGURED)
    def configure(self) -> None:
        """Open the transport and block until the first valid state arrives (or raise a timeout)."""
        self._on_configure()
        self.lifecycle = LifecycleState.INACTIVE

    @requires_state(LifecycleState.INACTIVE)
    def activate(self) -> None:
        """Seed the outgoing command from the measured joints; writes are allowed from here on."""
        self._on_activate()
        self.lifecycle = LifecycleState.ACTIVE

    @requires_state(LifecycleState.ACTIVE)
    def deactivate(self) -> None:
        """Send a damping command and refuse further writes."""
        self.lifecycle = LifecycleState.INACTIVE
        self._on_deactivate()

    def shutdown(self) -> None:
        """Deactivate if active, close the transport; safe to call twice."""
        if self.lifecycle is LifecycleState.FINALIZED:
            return
        try:
            if self.lifecycle is LifecycleState.ACTIVE:
                self.deactivate()
        finally:
            self._on_shutdown()
            self.lifecycle = LifecycleState.FINALIZED

    def __enter__(self) -> Driver:
        self.configure()
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    # ---- I/O --------------------------------------------------------------------------------------
    @requires_state(LifecycleState.INACTIVE, LifecycleState.ACTIVE)
    def read(self) -> RobotState:
        """The latest state; never blocks. The returned sample is reused by the next call."""
        return self._read()

    @requires_state(LifecycleState.ACTIVE)
    def write(self, cmd: JointCommand) -> JointCommand:
        """Send a command; returns what was actually sent (after the driver's own clipping)."""
        return self._write(cmd)

    def fault(self) -> str | None:
        """Why the link can no longer be trusted (another commander, a frozen stream...), or None.

        The control loop asks every tick, right after :meth:`read`, and latches DAMPING on an answer; it must be
        cheap when nothing is wrong. The base link has no such faults.
        """
        return None

    # ---- hooks ------------------------------------------------------------------------------------
    @abc.abstractmethod
    def _on_configure(self) -> None: ...

    @abc.abstractmethod
    def _on_activate(self) -> None: ...

    @abc.abstractmethod
    def _on_deactivate(self) -> None: ...

    @abc.abstractmethod
    def _on_shutdown(self) -> None: ...

    @abc.abstractmethod
    def _read(self) -> RobotState: ...

    @abc.abstractmethod
    def _write(self, cmd: JointCommand) -> JointCommand: ...
