"""Health monitors: motor temperature, motor lost and error flags, battery charge and voltage, every new state.

Each monitor has levels (:class:`Level`): WARN logs once per crossing, SIT asks the supervisor to sit the robot
down (and damp once it sits), DAMPING latches damping at once. An analog reading reaches a level once it has stayed
at or past it for the debounce time, and leaves it once it has come back by the hysteresis; the flags count
consecutive samples. :meth:`HealthMonitor.update` runs on the control thread: while all is well it reduces each
reading as a Python list (on 12 values cheaper than a numpy call) and compares floats; the numpy work on
preallocated arrays starts only when a reading nears a level or a flag is set.

What the robot reports (``RobotState``): ``motor_temp`` (deg C), ``motor_lost`` (each motor's lost-frame counter: a
counter that rises is a motor whose frames are being lost), ``motor_error`` (each motor's error word, non-zero when
set), ``battery_soc`` (%) and ``power_v`` (V). A ``power_v`` of 0 or less is no battery reading (a source without a
BMS): the battery monitors skip it.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence

import numpy as np

from masq_deploy.config_health import HealthConfig
from masq_deploy.drivers.base import NUM_JOINTS, RobotState


class Level(enum.IntEnum):
    """How bad a reading is, in order."""

    OK = 0
    WARN = 1
    SIT = 2
    DAMPING = 3


#: The event kind of each level reached (OK: a warning cleared).
EVENT_KINDS = {Level.OK: "health_clear", Level.WARN: "health_warn", Level.SIT: "health_sit",
               Level.DAMPING: "health_damping"}
_LEVELS = (Level.WARN, Level.SIT, Level.DAMPING)
# NaN-propagating reductions, called as ufuncs: ndarray.max() and friends go through a Python wrapper first.
_MAX, _MIN = np.maximum.reduce, np.minimum.reduce


@dataclasses.dataclass(frozen=True, slots=True)
class HealthEvent:
    """A monitor channel that reached a level (or, at OK, came back below its warning).

    Attributes:
        monitor: ``motor_temperature``, ``battery_soc``, ``battery_voltage``, ``motor_lost`` or ``motor_error``.
        channel: The joint name for a motor monitor, ``battery`` for the battery.
        level: The level reached.
        reason: One line for the log, the run files and telemetry.
    """

    monitor: str
    channel: str
    level: Level
    reason: str

    @property
    def kind(self) -> str:
        """The supervisor event kind: ``health_warn``, ``health_sit``, ``health_damping`` or ``health_clear``."""
        return EVENT_KINDS[self.level]


class ThresholdBand:
    """Three levels (warn, sit, damping) over ``n`` channels of one reading, with debounce and hysteresis.

    Args:
        name: The monitor's name.
        channels: One name per channel.
        levels: The warn, sit and damping thresholds, in the reading's unit.
        hysteresis: How far a reading must come back past a level to leave it.
        debounce: Consecutive samples at or past a level before it counts (>= 1).
        falling: The reading is bad when low (a battery) rather than high (a temperature).
        unit: The unit in messages.
        digits: Decimals in messages.
    """

    def __init__(self, name: str, channels: Sequence[str], levels: Sequence[float], hysteresis: float,
                 debounce: int, *, falling: bool = False, unit: str = "", digits: int = 0) -> None:
        self.name, self.channels, self.unit, self.digits = name, tuple(channels), unit, digits
        n = len(self.channels)
        self._sign = -1.0 if falling else 1.0
        # Kept with the sign applied, so every comparison is "at or above": -soc >= -10 is soc <= 10.
        self._thr = self._sign * np.asarray(levels, dtype=np.float64).reshape(1, 3)
        self._clear = self._thr - hysteresis
        self.levels = tuple(float(v) for v in levels)
        self.hysteresis = float(hysteresis)
        self.debounce = max(1, int(debounce))
        self._lowest = float(self._clear.min())
        #: Consecutive samples at or past each level, and the levels each channel is at, (n, 3).
        self.count = np.zeros((n, 3), dtype=np.int64)
        self.on = np.zeros((n, 3), dtype=bool)
        self._x = np.zeros(n)
        self._above = np.zeros((n, 3), dtype=bool)
        self._reached = np.zeros((n, 3), dtype=bool)
        self._new = np.zeros((n, 3), dtype=bool)
        self._idle = True

    def level(self) -> Level:
        """The highest level any channel is at."""
        cols = np.flatnonzero(self.on.any(axis=0))
        return _LEVELS[int(cols[-1])] if len(cols) else Level.OK

    def update(self, x: np.ndarray, out: list[HealthEvent]) -> bool:
        """Take one sample of every channel; append the events it raises to ``out``. Returns whether any level
        changed."""
        if self._idle:
            # Far from every level (or NaN anywhere): nothing counts, nothing to clear. Python's max() of the
            # readings settles most samples; it may step over a NaN, so the ufunc (NaN wins) has the last word.
            xs = x.tolist()
            if not (max(xs) if self._sign > 0 else -min(xs)) >= self._lowest:
                return False
            if not (_MAX(x) if self._sign > 0 else -_MIN(x)) >= self._lowest:
                return False
        sx = x if self._sign > 0 else np.multiply(x, self._sign, out=self._x)
        np.greater_equal(sx[:, None], self._thr, out=self._above)
        self.count += 1
        self.count *= self._above
        np.greater_equal(self.count, self.debounce, out=self._reached)
        np.greater(self._reached, self.on, out=self._new)
        changed = False
        if self._new.any():
            changed = True
            for i in np.flatnonzero(self._new.any(axis=1)):
                top = int(np.flatnonzero(self._new[i])[-1])
                out.append(self._event(int(i), _LEVELS[top], x[i], self.levels[top]))
            self.on |= self._reached
        # A level is left once the reading is back past it by the hysteresis (and the levels above it with it).
        np.greater_equal(sx[:, None], self._clear, out=self._above)
        np.less(self._above, self.on, out=self._new)  # on and back below the clear threshold
        if self._new.any():
            changed = True
            for i in np.flatnonzero(self._new[:, 0]):
                clear = self._sign * float(self._clear[0, 0])
                out.append(HealthEvent(self.name, self.channels[i], Level.OK,
                                       f"{self.name}: {self.channels[i]} {self._fmt(x[i])} back past "
                                       f"{self._fmt(clear)} (warn level {self._fmt(self.levels[0])})"))
            self.on &= self._above
        self._idle = not self.on.any() and not self.count.any()
        return changed

    def _fmt(self, v: float) -> str:
        return f"{v:.{self.digits}f}{self.unit}"

    def _event(self, i: int, level: Level, value: float, threshold: float) -> HealthEvent:
        past = "at or below" if self._sign < 0 else "at or above"
        return HealthEvent(self.name, self.channels[i], level,
                           f"{self.name}: {self.channels[i]} {self._fmt(value)} {past} the {level.name} level "
                           f"{self._fmt(threshold)}")

    @property
    def idle(self) -> bool:
        """No channel counts towards a level or is at one."""
        return self._idle

    @property
    def quiet_from(self) -> float:
        """A reading past which (above it for a rising one, below for a falling one) an idle band has nothing to do."""
        return self._sign * self._lowest


class FlagCounter:
    """Per-motor flags counted over consecutive samples: WARN after ``warn`` in a row, DAMPING after ``damping``.

    A channel's warning re-arms once its flag has been clear for ``clear`` samples in a row.

    Args:
        name: The monitor's name.
        channels: The joint names.
        warn: Consecutive flagged samples before a warning.
        damping: Consecutive flagged samples before DAMPING.
        clear: Consecutive clear samples before a channel's levels re-arm.
        what: What a flagged sample means, for messages.
    """

    def __init__(self, name: str, channels: Sequence[str], warn: int, damping: int, clear: int, what: str) -> None:
        self.name, self.channels, self.what = name, tuple(channels), what
        self.warn, self.damping, self.clear = int(warn), int(damping), max(1, int(clear))
        n = len(self.channels)
        self.count = np.zeros(n, dtype=np.int64)
        self.clean = np.zeros(n, dtype=np.int64)
        #: The level each channel is at.
        self.at = np.zeros(n, dtype=np.int64)
        self._busy = False

    def level(self) -> Level:
        """The highest level any channel is at."""
        return Level(int(self.at.max()))

    @property
    def busy(self) -> bool:
        """A channel counts flagged samples or is at a level."""
        return self._busy

    def update(self, flag: np.ndarray, detail: np.ndarray, out: list[HealthEvent]) -> bool:
        """Take one sample's flags ((n,) bool) and the raw values they came from (for messages); append the events
        to ``out``. Returns whether any level changed."""
        if not self._busy and not flag.any():
            return False
        self.count += 1
        self.count *= flag
        self.clean += 1
        self.clean *= ~flag
        changed = False
        for level, need in ((Level.DAMPING, self.damping), (Level.WARN, self.warn)):
            hit = (self.count >= need) & (self.at < level)
            if hit.any():
                changed = True
                for i in np.flatnonzero(hit):
                    out.append(HealthEvent(self.name, self.channels[i], level,
                                           f"{self.name}: {self.channels[i]} {self.what} for {self.count[i]} "
                                           f"samples in a row (value {int(detail[i])}; {level.name} after {need})"))
                self.at[hit] = level
        done = (self.clean >= self.clear) & (self.at > 0)
        if done.any():
            changed = True
            for i in np.flatnonzero(done):
                out.append(HealthEvent(self.name, self.channels[i], Level.OK,
                                       f"{self.name}: {self.channels[i]} clear for {self.clear} samples"))
            self.at[done] = 0
        self._busy = bool(self.count.any() or self.at.any())
        return changed


class HealthMonitor:
    """Every health monitor of one robot, fed each new state sample.

    Args:
        cfg: The thresholds (the robot config's ``[health]`` table).
        sample_hz: The state rate (Hz), to turn debounce times into sample counts.
        joint_names: The 12 joint names in SDK order, for messages.
    """

    def __init__(self, cfg: HealthConfig, sample_hz: float, joint_names: Sequence[str]) -> None:
        self.cfg = cfg
        names = tuple(joint_names)

        def samples(seconds: float) -> int:
            return max(1, round(seconds * sample_hz))

        self.temperature = ThresholdBand(
            "motor_temperature", names,
            (cfg.motor_temp_warn_c, cfg.motor_temp_sit_c, cfg.motor_temp_damping_c),
            cfg.motor_temp_hysteresis_c, samples(cfg.motor_temp_debounce_s), unit=" C")
        self.soc = ThresholdBand(
            "battery_soc", ("battery",),
            (cfg.battery_soc_warn_pct, cfg.battery_soc_sit_pct, cfg.battery_soc_damping_pct),
            cfg.battery_soc_hysteresis_pct, samples(cfg.battery_debounce_s), falling=True, unit=" %")
        self.voltage = ThresholdBand(
            "battery_voltage", ("battery",), (cfg.battery_v_warn, cfg.battery_v_sit, cfg.battery_v_damping),
            cfg.battery_v_hysteresis, samples(cfg.battery_debounce_s), falling=True, unit=" V", digits=2)
        clear = samples(cfg.flag_clear_s)
        self.lost = FlagCounter("motor_lost", names, cfg.lost_warn_ticks, cfg.lost_damping_ticks, clear,
                                "lost frames")
        self.error: FlagCounter | None = None
        if cfg.error_damping_ticks > 0:
            self.error = FlagCounter("motor_error", names, cfg.error_warn_ticks, cfg.error_damping_ticks, clear,
                                     "reported an error")
        #: The highest level any monitor is at now (the supervisor refuses to stand while it is SIT or worse).
        self.level = Level.OK
        #: Events of the latest :meth:`update` (reused: read them before the next call).
        self.events: list[HealthEvent] = []
        self._battery = np.zeros(2)
        self._soc_view, self._v_view = self._battery[0:1], self._battery[1:2]
        self._prev_lost = np.zeros(NUM_JOINTS, dtype=np.uint32)
        self._lost_total = 0
        self._lost_flag = np.zeros(NUM_JOINTS, dtype=bool)
        self._error_flag = np.zeros(NUM_JOINTS, dtype=bool)
        self._seq = -1
        self._primed = False
        # The bands' thresholds are fixed: their quiet readings, taken once.
        self._soc_quiet, self._v_quiet = self.soc.quiet_from, self.voltage.quiet_from

    def update(self, state: RobotState) -> bool:
        """Judge a state sample (a sample already judged is skipped). Returns whether :attr:`events` holds events
        of this call; :attr:`level` is then up to date."""
        if state.seq == self._seq:
            return False
        self._seq = state.seq
        events = self.events
        if events:
            events.clear()
        changed = self.temperature.update(state.motor_temp, events)
        soc, volts = state.battery_soc, state.power_v
        # Plain float tests first: a full battery costs no numpy call. (The bands' flags are read as attributes
        # here and below, not through their properties: this runs every tick.)
        if volts > 0.0 and not (self.soc._idle and self.voltage._idle and soc > self._soc_quiet
                                and volts > self._v_quiet):
            b = self._battery
            b[0], b[1] = soc, volts
            changed |= self.soc.update(self._soc_view, events)
            changed |= self.voltage.update(self._v_view, events)
        # Lost counters only rise: an unchanged total is an unchanged sample (summed as Python ints: exact, and
        # cheaper than a ufunc on 12 values).
        lost = state.motor_lost
        total = sum(lost.tolist())
        if not self._primed:
            self._prev_lost[:] = lost
            self._primed = True
        elif total != self._lost_total or self.lost._busy:
            np.not_equal(lost, self._prev_lost, out=self._lost_flag)
            changed |= self.lost.update(self._lost_flag, lost, events)
            self._prev_lost[:] = lost
        self._lost_total = total
        if self.error is not None and (self.error._busy or any(state.motor_error.tolist())):
            np.not_equal(state.motor_error, 0, out=self._error_flag)
            changed |= self.error.update(self._error_flag, state.motor_error, events)
        if changed:
            bands = (self.temperature, self.soc, self.voltage, self.lost) + ((self.error,) if self.error else ())
            self.level = max(m.level() for m in bands)
        return bool(events)

    def worst(self) -> HealthEvent | None:
        """The most severe event of the latest :meth:`update` (the first of its level), or None."""
        return max(self.events, key=lambda e: e.level, default=None)
