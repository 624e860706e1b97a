"""The gait clock, the temporal director and the command vector a policy observes."""

from __future__ import annotations

import math

import numpy as np

from masq_deploy.contract import PolicyContract

_TWO_PI = 2.0 * np.pi

#: Command names that a gait sets, and the GaitSpec attribute each comes from.
_GAIT_COMMANDS = {
    "gait_frequency": "frequency",
    "gait_phase": "phase",
    "gait_offset": "offset",
    "gait_bound": "bound",
    "gait_duration": "duration",
}


class GaitClock:
    """A gait clock g in cycles, advanced once per policy step: g <- (g + dt * k) mod 1.

    Each leg's phase is g + Delta_i, and the temporal director the policy sees is
    d_i = sin(2 pi (g + Delta_i)). A leg is expected in stance while its phase (mod 1) < duration.

    The phases and the stance change only when the clock or the gait does, so they are worked out then, into
    :attr:`phases_now` and :attr:`stance_now` (arrays reused for the clock's life: copy what you keep).
    """

    def __init__(self, contract: PolicyContract, gait: str | None = None) -> None:
        self._contract = contract
        self._dt = contract.policy.dt
        self._clock = 0.0
        self._offsets = np.zeros(4)
        self._director = np.zeros(4)
        #: (4,) leg phases now, cycles in [0, 1), policy leg order (reused).
        self.phases_now = np.zeros(4)
        #: (4,) bool: the legs the schedule wants on the ground now, policy leg order (reused).
        self.stance_now = np.zeros(4, dtype=bool)
        self.duration = 0.0
        self.set_gait(gait or contract.gait.default)

    @property
    def clock(self) -> float:
        """The gait clock g (cycles, [0, 1))."""
        return self._clock

    @clock.setter
    def clock(self, g: float) -> None:
        self._clock = g
        self._refresh()

    def _refresh(self) -> None:
        p, d = self.phases_now, self._director
        np.add(self._offsets, self._clock, out=p)
        # The director of the unwrapped phase, as sin(2 pi (g + Delta_i)) reads.
        np.multiply(p, _TWO_PI, out=d)
        np.sin(d, out=d)
        np.remainder(p, 1.0, out=p)
        np.less(p, self.duration, out=self.stance_now)

    def set_gait(self, name: str) -> None:
        """Switch gait; the clock keeps running so the switch is continuous in g."""
        table = self._contract.gait.table
        if name not in table:
            raise ValueError(f"unknown gait {name!r}; this policy knows {sorted(table)}")
        self.gait = name
        spec = table[name]
        self.frequency = spec.frequency
        self.duration = spec.duration
        self._offsets[:] = self._contract.leg_phase_offsets(name)
        self._refresh()

    def reset(self) -> None:
        """Start the cycle again at g = 0."""
        self.clock = 0.0

    def advance(self) -> None:
        """One policy step."""
        self.clock = (self.clock + self._dt * self.frequency) % 1.0

    def phases(self) -> np.ndarray:
        """(4,) leg phases in cycles [0, 1), policy leg order (a copy of :attr:`phases_now`)."""
        return self.phases_now.copy()

    def director(self) -> np.ndarray:
        """(4,) temporal director values, policy leg order; the returned array is reused (worked out with the phases,
        when the clock or the gait changes)."""
        return self._director

    def expected_stance(self) -> np.ndarray:
        """(4,) bool: the legs the gait schedule wants on the ground now, policy leg order (a copy of
        :attr:`stance_now`)."""
        return self.stance_now.copy()


#: The velocity commands (m/s, m/s, rad/s) by name, in (vx, vy, wz) order.
VELOCITY_COMMANDS = ("lin_vel_x", "lin_vel_y", "ang_vel_yaw")


class Commands:
    """The command vector in the contract's order, clipped to its ranges.

    Velocity commands come from the operator; gait commands follow the selected gait.
    """

    def __init__(self, contract: PolicyContract) -> None:
        spec = contract.commands
        self.names = list(spec.names)
        self._index = {n: i for i, n in enumerate(self.names)}
        self.values = np.array(spec.defaults, dtype=np.float64)
        self.defaults = self.values.copy()
        self.low = np.array(spec.min, dtype=np.float64)
        self.high = np.array(spec.max, dtype=np.float64)
        self.scales = np.array(spec.scales, dtype=np.float64)
        self._contract = contract
        # Where vx, vy, wz lie in the vector (read every tick for telemetry), when the contract has all three.
        have = [self._index.get(n) for n in VELOCITY_COMMANDS]
        self._velocity_at = np.array(have) if None not in have else None

    def set(self, name: str, value: float) -> float:
        """Set one command by name, clipped to its range; returns the value kept."""
        i = self._index[name]
        self.values[i] = min(max(value, self.low[i]), self.high[i])
        return float(self.values[i])

    def get(self, name: str) -> float:
        """One command's current value."""
        return float(self.values[self._index[name]])

    def set_velocity(self, vx: float, vy: float, wz: float) -> None:
        """Body velocity command (m/s, m/s, rad/s); names that the contract lacks are skipped."""
        for name, v in zip(VELOCITY_COMMANDS, (vx, vy, wz), strict=True):
            if name in self._index:
                self.set(name, v)

    def bounds(self, name: str) -> tuple[float, float]:
        """One command's range (min, max); unbounded for a name the contract lacks."""
        i = self._index.get(name)
        return (-math.inf, math.inf) if i is None else (float(self.low[i]), float(self.high[i]))

    def beyond_range(self, vx: float, vy: float, wz: float) -> dict[str, tuple[float, float, float]]:
        """The velocity commands outside the contract's ranges: name -> (value, min, max). They are clipped."""
        out = {}
        for name, v in zip(VELOCITY_COMMANDS, (vx, vy, wz), strict=True):
            i = self._index.get(name)
            if i is not None and not self.low[i] <= v <= self.high[i]:
                out[name] = (float(v), float(self.low[i]), float(self.high[i]))
        return out

    def velocity(self) -> tuple[float, float, float]:
        """(vx, vy, wz) currently commanded (0 for a name the contract lacks)."""
        if self._velocity_at is not None:
            return tuple(self.values[self._velocity_at].tolist())
        return tuple(self.get(n) if n in self._index else 0.0 for n in VELOCITY_COMMANDS)

    def apply_gait(self, name: str) -> None:
        """Write a gait's parameters into the gait commands."""
        spec = self._contract.gait.table[name]
        for cmd, attr in _GAIT_COMMANDS.items():
            if cmd in self._index:
                self.set(cmd, getattr(spec, attr))

    def scaled(self) -> np.ndarray:
        """Commands as the policy observes them (times their scales)."""
        return self.values * self.scales
