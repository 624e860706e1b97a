"""The fake robot's fault injection: flags parsed strictly, and drops/latency seen by a real driver over DDS."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from dds_helpers import FakeRobotProcess, free_domain, loopback_dds, on_a_quiet_host

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.go2.go2 import Go2Driver
from masq_deploy.drivers.mujoco_sim.server import ScheduledFault, host_stall_behind, stall_behind
from masq_deploy.errors import ConfigError
from masq_deploy.safety.supervisor import Mode, SafetyEvent

ROBOT = load_robot_config("go2")


def test_fault_specs_parse() -> None:
    f = ScheduledFault.parse("3.0:push:0,60,0:0.2")
    assert (f.t, f.kind, f.args, f.duration) == (3.0, "push", (0.0, 60.0, 0.0), 0.2)
    assert ScheduledFault.parse("5:stop_state") == ScheduledFault(t=5.0, kind="stop_state")
    assert ScheduledFault.parse("2:dead_motor:2:1.5").args == (2.0,)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("soon:push:0,1,0", r"expected T:KIND"),
        ("1:teleport", r"unknown kind 'teleport'; known: stop_state, push"),
        ("1:push:0,1", r"push takes 3 number\(s\), got 2"),
        ("1:dead_motor:x", r"dead_motor takes 1 number"),
    ],
)
def test_bad_fault_specs_are_one_line_errors(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        ScheduledFault.parse(text)


def _receive_for(drv: Go2Driver, seconds: float) -> list[tuple[float, int]]:
    """``(stamp, tick)`` of each new state the driver read, polled every 0.5 ms for ``seconds``."""
    seen, last = [], -1
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        st = drv.read()
        if st.seq != last:
            seen.append((st.stamp, st.tick))
            last = st.seq
        time.sleep(0.0005)
    return seen


@pytest.mark.slow
def test_drop_rate_and_latency_reach_the_driver() -> None:
    loopback_dds()
    domain = free_domain()
    with FakeRobotProcess(
        domain, duration=20, extra=["--no-sport-mode", "--drop-rate", "0.5", "--latency", "0.05", "--seed", "3"]
    ) as robot:
        with Go2Driver(ROBOT, interface="lo", domain=domain, release_sport_mode=False) as drv:
            drv.read()
            valid0 = drv.stats["states_valid"]
            seen = _receive_for(drv, 2.0)
            valid = drv.stats["states_valid"] - valid0
        stats = robot.stop()
    # About half the states the fake robot made in that window reached the driver: every frame is counted
    # (the reader keeps 64), so a poll the host delayed loses none. The robot makes one state per 2 ms tick.
    ticks = np.array([t for _, t in seen])
    made = (ticks[-1] - ticks[0]) / 2 + 1
    assert made > 500, made
    assert 0.35 < valid / made < 0.65, (valid, made)
    assert 0.35 < stats["lowstate_dropped"] / (stats["lowstate_dropped"] + stats["lowstate_sent"]) < 0.65
    # ticks advance 2 ms per state; with drops, gaps are multiples of 2 ms
    assert np.all(np.diff(ticks) % 2 == 0) and np.diff(ticks).max() >= 4


@pytest.mark.slow
def test_dead_motor_fault_stops_that_joint_responding() -> None:
    from masq_deploy.drivers.base import JointCommand

    loopback_dds()
    domain = free_domain()
    with FakeRobotProcess(domain, duration=20, extra=["--no-sport-mode", "--fault", "0:dead_motor:1"]):
        with Go2Driver(ROBOT, interface="lo", domain=domain, release_sport_mode=False) as drv:
            drv.activate()
            q0 = drv.read().q.copy()
            target = q0.copy()
            target[[1, 4]] -= 0.5  # both front thighs asked to move by 0.5 rad
            cmd = JointCommand(q=target, kp=np.full(12, 40.0), kd=np.full(12, 1.0))
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.0:
                drv.write(cmd)
                time.sleep(0.002)
            q1 = drv.read().q
    moved = q0 - q1
    assert moved[4] > 0.15, f"a live motor follows its target: moved {moved[4]:.3f} rad of 0.5"
    # The dead one is moved only by the body it is part of: 0.005-0.009 rad on a quiet host, 0.055 once beside four
    # CPU hogs, where the live one moved 0.19 rad (it stops on the ground).
    assert abs(moved[1]) < 0.5 * moved[4], f"the dead motor does not: moved {moved[1]:.3f} rad, the live {moved[4]:.3f}"


@pytest.mark.slow
@pytest.mark.parametrize("stall_s", [0.04, 0.3], ids=["caught-up", "skipped"])
def test_a_stall_of_the_fake_robot_is_measured_and_reported(stall_s: float) -> None:
    """A fake robot the host does not run is a robot gone silent to the controller: its own record says so, for a
    stall it catches up on and for one past 100 ms, whose ticks it skips."""
    loopback_dds()

    def attempt(i: int):
        with FakeRobotProcess(free_domain(), duration=20,
                              extra=["--no-sport-mode", "--fault", f"1.0:stall:{stall_s}"]) as robot:
            with Go2Driver(ROBOT, interface="lo", domain=robot.domain, release_sport_mode=False) as drv:
                seen = _receive_for(drv, 2.5)
            stats = robot.stop()
        (kind, fired, sim_t), = stats["faults_fired"]
        assert kind == "stall" and sim_t == pytest.approx(1.0, abs=0.003), stats["faults_fired"]
        # The stall that began nearest the fault: the host can add others, longer ones too.
        stall = min(stats["stalls"], key=lambda s: abs(s[0] - fired), default=None)
        return np.array([st for st, _ in seen]), fired, stall, stats, robot.stderr

    def spoiled(run) -> str | None:
        _, fired, stall, _, _ = run
        # It starts at the deadline of the tick after the frozen one, 2 ms after the frozen tick's deadline. That
        # tick fired the fault when it started, late by what the host held it up: 5 ms or more, and that delay is a
        # stall the fault's joins, from the frozen tick's deadline. Its start then measures the host.
        if stall is not None and stall[0] - fired < -0.0021:
            return f"the host held the fake robot up {(fired - stall[0]) * 1e3:.1f} ms before the fault fired"
        return None

    stamps, fired, stall, stats, stderr = on_a_quiet_host(attempt, spoiled)
    assert stall is not None, stats
    t_stall, ms = stall
    assert -0.0021 < t_stall - fired <= 0.0021, (t_stall, fired)
    assert stall_s * 1e3 - 2.0 < ms < stall_s * 1e3 + 20.0, stats["stalls"]
    assert stats["stall_max_ms"] >= ms
    # At least the injected one: the host can add a stall of its own past the watchdog.
    assert stats["stalls_over_state_timeout"] >= 1, stats
    assert (stats["resyncs"] >= 1) == (stall_s > 0.1), stats
    # The driver's silence: the longest gap in the states it read that began near the fault (it reads states the
    # host delivered late a little after the fault). Both clocks are this host's monotonic clock: it begins where
    # the stall does, within the delivery delay of a busy host (13 ms seen here).
    gaps = np.diff(stamps)
    near = np.flatnonzero(np.abs(stamps[:-1] - fired) < 0.02)
    assert len(near), "the driver read states around the fault"
    i = int(near[np.argmax(gaps[near])])
    assert stall_s - 0.005 < gaps[i] < stall_s + 0.06, f"the driver saw a {gaps[i] * 1e3:.1f} ms gap"
    assert abs(t_stall - stamps[i]) < 0.02, (t_stall, stamps[i])
    assert "held up" in stderr and "state watchdog" in stderr


def test_stall_behind_finds_only_a_stall_that_covers_the_watchdog_window() -> None:
    summary = {"stalls": [[100.0, 8.0], [200.0, 30.0], [300.0, 6.0]]}
    # Tripped 21 ms into the 30 ms stall: that stall covers the 20 ms window before the trip.
    assert stall_behind(summary, 200.021, 0.020) == (200.0, 30.0)
    # A trip long after any stall, or before one began, has another cause.
    assert stall_behind(summary, 250.0, 0.020) is None
    assert stall_behind(summary, 199.99, 0.020) is None
    # A short stall explains nothing, inside the window or not: the rest of the silence had another cause.
    assert stall_behind(summary, 300.030, 0.020) is None
    assert stall_behind(summary, 300.021, 0.020) is None
    assert stall_behind({"stalls": [[400.0, 15.0]]}, 400.021, 0.020) == (400.0, 15.0)
    assert stall_behind({}, 1.0, 0.020) is None


def test_host_stall_behind_names_the_side_the_host_held_up() -> None:
    trip = SafetyEvent(t=200.021, kind="state_timeout", reason="no fresh LowState", mode=Mode.DAMPING)
    assert host_stall_behind(trip, {"stalls": [[200.0, 30.0]]}, 0.020) == ("the fake robot", 30.0)
    late = dataclasses.replace(trip, tick_late_s=0.018)
    assert host_stall_behind(late, {"stalls": []}, 0.020) == ("the control loop", pytest.approx(18.0))
    assert host_stall_behind(dataclasses.replace(trip, tick_late_s=0.004), {}, 0.020) is None
    tilt = SafetyEvent(t=200.021, kind="tilt", reason="pitch", mode=Mode.DAMPING, tick_late_s=0.05)
    assert host_stall_behind(tilt, {"stalls": [[200.0, 30.0]]}, 0.020) is None
    assert host_stall_behind(None, {}, 0.020) is None
