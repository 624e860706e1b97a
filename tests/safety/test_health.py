"""The health monitors, sample by sample: every level of every reading, the debounce, the hysteresis, the motor flags;
and the supervisor's reaction to them (SIT that ends damped, DAMPING, a stand refused)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from masq_deploy.config import CONFIG_DIR, RobotConfig, load_robot_config
from masq_deploy.config_health import HealthConfig
from masq_deploy.config_schema import from_dict, read_toml
from masq_deploy.drivers.base import RobotState
from masq_deploy.errors import ConfigError
from masq_deploy.safety import Mode, Supervisor
from masq_deploy.safety.health import HealthMonitor, Level
from masq_deploy.safety.supervisor import HEALTH_HALT_S

ROBOT = load_robot_config("go2")
CFG = ROBOT.health
HZ = ROBOT.rates.command_hz
DT = 1.0 / HZ
NAMES = ROBOT.robot.joint_names
#: Samples a reading must hold a level before it counts.
TEMP_N = round(CFG.motor_temp_debounce_s * HZ)
BATTERY_N = round(CFG.battery_debounce_s * HZ)


class Feed:
    """A monitor and one state sample that each :meth:`send` makes a new one."""

    def __init__(self, cfg: HealthConfig = CFG) -> None:
        self.mon = HealthMonitor(cfg, HZ, NAMES)
        self.state = RobotState()
        self.state.motor_temp[:] = 40.0
        self.state.battery_soc, self.state.power_v = 80.0, 31.0
        self.events: list = []

    def send(self, n: int = 1) -> list:
        """``n`` new samples of the state as it is; the events they raised."""
        out = []
        for _ in range(n):
            self.state.seq += 1
            if self.mon.update(self.state):
                out += list(self.mon.events)
        self.events += out
        return out


def _kinds(events) -> list[tuple[str, str, Level]]:
    return [(e.monitor, e.channel, e.level) for e in events]


def test_a_healthy_robot_raises_nothing_and_stays_ok() -> None:
    f = Feed()
    assert f.send(2000) == [] and f.mon.level is Level.OK


@pytest.mark.parametrize(
    ("temp", "level"),
    [(CFG.motor_temp_warn_c, Level.WARN), (CFG.motor_temp_sit_c, Level.SIT), (CFG.motor_temp_damping_c, Level.DAMPING)],
)
def test_each_temperature_level_counts_after_the_debounce_and_once(temp, level) -> None:
    f = Feed()
    f.state.motor_temp[2] = temp
    assert f.send(TEMP_N - 1) == []  # one sample short of the debounce: nothing yet
    got = f.send()
    # One event, at the highest level reached (no warning first for a motor that is already hot).
    assert _kinds(got) == [("motor_temperature", "FR_calf_joint", level)]
    assert f"{temp:.0f} C at or above the {level.name} level" in got[0].reason
    assert f.mon.level is level
    assert f.send(3 * TEMP_N) == []  # still there: not again


def test_one_noisy_sample_never_acts() -> None:
    f = Feed()
    for _ in range(20):
        f.state.motor_temp[5] = 120.0  # a garbled byte
        f.send()
        f.state.motor_temp[5] = 40.0
        f.send(TEMP_N - 2)
    assert f.events == [] and f.mon.level is Level.OK


def test_a_temperature_warns_once_per_crossing_with_hysteresis() -> None:
    f = Feed()
    warn, hyst = CFG.motor_temp_warn_c, CFG.motor_temp_hysteresis_c
    f.state.motor_temp[7] = warn + 1
    f.send(TEMP_N)
    assert [e.level for e in f.events] == [Level.WARN]
    # Flickering around the level within the hysteresis: no new warning, no clear.
    for v in (warn - 1, warn, warn - hyst + 1, warn + 1) * 30:
        f.state.motor_temp[7] = v
        f.send()
    assert [e.level for e in f.events] == [Level.WARN]
    f.state.motor_temp[7] = warn - hyst - 1
    assert [e.level for e in f.send()] == [Level.OK] and f.mon.level is Level.OK
    f.state.motor_temp[7] = warn + 2
    f.send(TEMP_N)
    assert [e.level for e in f.events] == [Level.WARN, Level.OK, Level.WARN]


@pytest.mark.parametrize(
    ("soc", "level"),
    [(CFG.battery_soc_warn_pct, Level.WARN), (CFG.battery_soc_sit_pct, Level.SIT),
     (CFG.battery_soc_damping_pct, Level.DAMPING)],
)
def test_each_charge_level_counts_after_the_battery_debounce(soc, level) -> None:
    f = Feed()
    f.state.battery_soc = soc
    assert f.send(BATTERY_N - 1) == []
    assert _kinds(f.send()) == [("battery_soc", "battery", level)]
    assert f.mon.level is level


@pytest.mark.parametrize(
    ("volts", "level"),
    [(CFG.battery_v_warn, Level.WARN), (CFG.battery_v_sit, Level.SIT), (CFG.battery_v_damping, Level.DAMPING)],
)
def test_each_voltage_level_counts_after_the_battery_debounce(volts, level) -> None:
    f = Feed()
    f.state.power_v = volts
    assert f.send(BATTERY_N - 1) == []
    got = f.send()
    assert _kinds(got) == [("battery_voltage", "battery", level)] and f"{volts:.2f} V" in got[0].reason


def test_a_voltage_sag_shorter_than_the_debounce_is_no_empty_battery() -> None:
    f = Feed()
    for _ in range(5):
        f.state.power_v = CFG.battery_v_damping - 1.0  # a stride's torque peak
        f.send(BATTERY_N // 2)
        f.state.power_v = 31.0
        f.send(10)
    assert f.events == [] and f.mon.level is Level.OK


def test_no_battery_reading_is_not_an_empty_battery() -> None:
    f = Feed()
    f.state.battery_soc, f.state.power_v = 0.0, 0.0  # a source without a BMS
    assert f.send(2 * BATTERY_N) == [] and f.mon.level is Level.OK


def test_a_lost_counter_that_rises_warns_at_once_and_damps_after_its_count() -> None:
    f = Feed()
    f.state.motor_lost[4] = 3  # an old count from before the run: not a motor being lost
    f.send(100)
    assert f.events == []
    got = []
    for _ in range(CFG.lost_damping_ticks):
        f.state.motor_lost[4] += 1
        got.append([e.level for e in f.send()])
    assert got[0] == [Level.WARN] and all(g == [] for g in got[1:-1]) and got[-1] == [Level.DAMPING]
    assert "FL_thigh_joint lost frames for 10 samples in a row" in f.events[-1].reason
    assert f.mon.level is Level.DAMPING


def test_intermittent_losses_warn_once_and_never_damp() -> None:
    f = Feed()
    for _ in range(200):  # a frame lost every other sample: never two in a row
        f.state.motor_lost[9] += 1
        f.send(2)
    assert [e.level for e in f.events] == [Level.WARN]
    # Clear for flag_clear_s: the warning re-arms, and a new loss warns again.
    f.send(round(CFG.flag_clear_s * HZ))
    f.state.motor_lost[9] += 1
    f.send()
    assert [e.level for e in f.events] == [Level.WARN, Level.OK, Level.WARN]


def test_an_error_word_damps_after_its_count_and_can_be_left_unwatched() -> None:
    f = Feed()
    f.state.motor_error[11] = 1  # overheat, in Unitree's actuator codes
    f.send(CFG.error_damping_ticks)
    assert [e.level for e in f.events] == [Level.WARN, Level.DAMPING]
    assert "RL_calf_joint reported an error" in f.events[-1].reason and "value 1" in f.events[-1].reason
    off = Feed(dataclasses.replace(CFG, error_damping_ticks=0))
    off.state.motor_error[11] = 1
    assert off.send(100) == [] and off.mon.level is Level.OK


def test_a_sample_already_judged_is_not_counted_again() -> None:
    f = Feed()
    f.state.motor_temp[0] = 95.0
    f.state.seq = 7
    for _ in range(5 * TEMP_N):
        f.mon.update(f.state)
    assert f.mon.level is Level.OK and f.mon.temperature.count.max() == 1


@pytest.mark.parametrize("nan_at", [0, 11])
def test_a_nan_reading_is_judged_alike_wherever_it_lies(nan_at) -> None:
    # A NaN among the readings: the band skips the sample, whether the NaN comes before or after a hot motor.
    f = Feed()
    f.state.motor_temp[5] = CFG.motor_temp_damping_c + 1
    f.state.motor_temp[nan_at] = np.nan
    f.send(3 * TEMP_N)
    assert f.events == [] and f.mon.level is Level.OK
    f.state.motor_temp[nan_at] = 40.0
    f.send(TEMP_N)
    assert _kinds(f.events) == [("motor_temperature", NAMES[5], Level.DAMPING)]


def test_the_quiet_path_allocates_no_array() -> None:
    tracemalloc = pytest.importorskip("tracemalloc")
    f = Feed()
    f.send(10)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    f.send(500)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename") if "health" in str(s.traceback))
    assert grown < 4096, grown


# ---- the config ---------------------------------------------------------------------------------------------------
def test_the_packaged_thresholds_are_in_order_and_below_the_motor_protection() -> None:
    assert CFG.motor_temp_warn_c < CFG.motor_temp_sit_c < CFG.motor_temp_damping_c <= 90.0
    assert CFG.battery_v_damping > 24.0 and CFG.battery_soc_warn_pct > CFG.battery_soc_sit_pct


@pytest.mark.parametrize(
    ("key", "value", "words"),
    [
        ("motor_temp_damping_c", 95.0, "health.motor_temp_damping_c: expected a value <= 90"),
        ("motor_temp_sit_c", 60.0, "health.motor_temp_sit_c: expected motor_temp_warn_c < motor_temp_sit_c"),
        ("battery_v_damping", 24.0, "health.battery_v_damping: expected a value > 24"),
        ("battery_soc_sit_pct", 30.0, "health.battery_soc_sit_pct: expected battery_soc_warn_pct >"),
        ("lost_damping_ticks", 0, "health.lost_damping_ticks: expected a value >= 1"),
    ],
)
def test_a_bad_threshold_names_the_file_and_the_key(key, value, words) -> None:
    doc = read_toml(CONFIG_DIR / "go2.toml")
    doc["health"][key] = value
    with pytest.raises(ConfigError) as err:
        from_dict(RobotConfig, doc, "go2_test.toml")
    assert str(err.value).startswith("go2_test.toml: ") and words in str(err.value), str(err.value)


# ---- the supervisor -----------------------------------------------------------------------------------------------
class Rig:
    """A supervisor fed a new state sample every tick; the measured joints follow a stiff command."""

    def __init__(self) -> None:
        self.events = []
        self.sup = Supervisor(ROBOT, on_event=self.events.append)
        self.t = 0.0
        self.state = RobotState()
        self.state.q[:] = ROBOT.joints.lying_pos
        self.state.motor_temp[:] = 40.0
        self.state.battery_soc, self.state.power_v = 80.0, 31.0
        self.cmd = None

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.t += DT
            self.state.seq += 1
            self.cmd = self.sup.tick(self.t, self.state, state_age=0.001, q_policy=np.array(ROBOT.joints.default_pos))
            if self.cmd.kp.any():
                self.state.q[:] = self.cmd.q

    def until(self, mode: Mode, limit: int = 5000) -> int:
        for k in range(limit):
            if self.sup.mode is mode:
                return k
            self.tick()
        raise AssertionError(f"never reached {mode}; events {[(e.kind, e.reason) for e in self.events]}")

    def walk(self) -> None:
        self.sup.request("stand")
        self.tick(round(ROBOT.safety.stand_duration_s * HZ) + 2)
        self.sup.request("policy")
        self.tick()
        assert self.sup.mode is Mode.POLICY


def test_a_sit_level_sits_the_robot_down_and_the_sit_ends_damped() -> None:
    rig = Rig()
    rig.walk()
    rig.state.motor_temp[8] = CFG.motor_temp_sit_c + 1
    rig.tick(TEMP_N)
    # Out of POLICY the loop halts the walk first; a supervisor that no loop halts sits by itself a little later.
    assert rig.sup.mode is Mode.POLICY and "RR_calf_joint" in rig.sup.health_stop
    rig.until(Mode.SIT, round(HEALTH_HALT_S * HZ) + 2)
    move = next(e for e in rig.events if e.kind == "transition" and e.transition.to is Mode.SIT)
    assert move.transition.frm is Mode.POLICY and "RR_calf_joint" in move.reason and "no halt" in move.reason
    rig.until(Mode.DAMPING, round(ROBOT.safety.sit_duration_s * HZ) + 5)
    assert rig.sup.latched.kind == "health_damping" and "sat down: damping latched" in rig.sup.latched.reason
    assert not rig.cmd.kp.any() and np.allclose(rig.cmd.kd, ROBOT.gains.damping_kd)
    # The robot lies damped: a reset is allowed, a stand is not while the motor is hot.
    rig.sup.request("reset")
    rig.tick()
    rig.sup.request("stand")
    rig.tick()
    assert rig.sup.mode is Mode.PASSIVE
    assert any(e.kind == "refused" and "health monitors" in e.reason for e in rig.events)


def test_a_sit_level_while_standing_sits_at_once() -> None:
    rig = Rig()
    rig.sup.request("stand")
    rig.tick(100)
    rig.state.battery_soc = CFG.battery_soc_sit_pct - 1
    rig.tick(BATTERY_N)
    assert rig.sup.mode is Mode.SIT and rig.sup.counts["health_sit"] == 1
    rig.sup.request("stand")
    rig.tick()
    assert rig.sup.mode is Mode.SIT  # refused: the health monitors hold it down
    rig.until(Mode.DAMPING, round(ROBOT.safety.sit_duration_s * HZ) + 5)
    assert rig.sup.latched.kind == "health_damping" and rig.sup.health_stop is None


def test_a_damping_level_damps_on_its_sample() -> None:
    rig = Rig()
    rig.state.motor_lost[1] = 5  # the count the robot booted with
    rig.walk()
    for k in range(CFG.lost_damping_ticks):
        assert rig.sup.mode is Mode.POLICY, k
        rig.state.motor_lost[1] += 1
        rig.tick()
    assert rig.sup.mode is Mode.DAMPING and rig.sup.latched.kind == "health_damping"
    assert not rig.cmd.kp.any()
    kinds = [e.kind for e in rig.events if e.kind.startswith("health")]
    assert kinds == ["health_warn", "health_damping"]


def test_a_sit_level_while_lying_latches_damping() -> None:
    rig = Rig()
    rig.tick(10)
    rig.state.battery_soc = CFG.battery_soc_sit_pct
    rig.tick(BATTERY_N)
    assert rig.sup.mode is Mode.DAMPING and rig.sup.latched.kind == "health_damping"
    assert "lying: damping latched" in rig.sup.latched.reason


def test_a_warning_changes_no_mode_and_an_operator_sit_still_ends_passive() -> None:
    rig = Rig()
    rig.walk()
    rig.state.motor_temp[2] = CFG.motor_temp_warn_c
    rig.tick(TEMP_N)
    assert rig.sup.mode is Mode.POLICY and rig.sup.counts["health_warn"] == 1
    rig.sup.request("sit")
    rig.tick()
    rig.until(Mode.PASSIVE, round(ROBOT.safety.sit_duration_s * HZ) + 5)
