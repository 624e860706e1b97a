"""The fake robot's fault injection: flags parsed strictly, and drops/latency seen by a real driver over DDS."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from dds_helpers import FakeRobotProcess, free_domain, loopback_dds, sim_time_go2

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.base import JointCommand
from masq_deploy.drivers.go2.go2 import Go2Driver
from masq_deploy.drivers.mujoco_sim.fault_injection import ScheduledFault
from masq_deploy.drivers.mujoco_sim.server import SimServer
from masq_deploy.drivers.mujoco_sim.sim_summary import SimSummary, Stall, host_stall_behind, stall_behind
from masq_deploy.drivers.mujoco_sim.simtime import SimClock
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


def _answer_for(drv: Go2Driver, clock: SimClock, ticks: int) -> list[tuple[float, int, float]]:
    """Drive the fake robot's simulated clock for ``ticks`` ticks, answering each with the driver's last command;
    ``(clock time, tick, wall time)`` of each new state the driver read (its tick is the simulator's ms)."""
    seen, last = [], -1
    for _ in range(ticks):
        clock.sleep_until(clock.now())
        st = drv.read()
        if st.seq != last:
            seen.append((clock.now(), st.tick, time.monotonic()))
            last = st.seq
        drv.write(drv._sent)
    return seen


@pytest.mark.slow
def test_drop_rate_and_latency_reach_the_driver() -> None:
    loopback_dds()
    domain = free_domain()
    with FakeRobotProcess(
        domain, duration=120, extra=["--no-sport-mode", "--drop-rate", "0.5", "--latency", "0.05", "--seed", "3"]
    ) as robot:
        drv, clock = sim_time_go2(domain, release_sport_mode=False)
        with drv:
            drv.activate()
            valid0 = drv.stats["states_valid"]
            seen = _answer_for(drv, clock, 1000)
            valid = drv.stats["states_valid"] - valid0
            waited_in_vain = drv.transport.sim_stats["state_waits_timed_out"]
        stats = robot.stop()
    ticks = np.array([t for _, t, _ in seen])
    # Each state arrived 50 ms (25 ticks) of simulated time after the instant it describes, on the tick it was due.
    age_ms = np.array([round(now * 1e3) for now, _, _ in seen]) - ticks
    # Past the first instant: until the controller's first command the fake robot publishes that one again, past
    # the faults (so no random draw depends on how long the start took), and the driver reads it undelayed.
    later = ticks > 0
    assert set(age_ms[later].tolist()) == {50}, (np.unique(age_ms, return_counts=True), ticks[age_ms != 50])
    # Every state the fake robot published reached the driver (the clock names the newest, and the driver waited
    # for none in vain), one per tick at most: the driver counted no state it did not read.
    # The first instant, published again until the first command, may be counted once more or once less.
    assert waited_in_vain == 0 and len(seen) - 1 <= valid <= len(seen) + 1, (valid, len(seen))
    # About half the states of those 1000 ticks (less the 25 still in flight at the end) were dropped: the gaps
    # between the ticks that arrived are whole ticks of 2 ms, some of them several.
    made = (ticks[-1] - ticks[0]) / 2 + 1
    assert 950 <= made <= 975, (ticks[0], ticks[-1])
    assert 0.35 < valid / made < 0.65, (valid, made)
    assert 0.35 < stats.lowstate_dropped / stats.ticks < 0.65, stats
    assert np.all(np.diff(ticks) % 2 == 0) and np.diff(ticks).max() >= 4


@pytest.mark.slow
def test_dead_motor_fault_stops_that_joint_responding() -> None:
    loopback_dds()
    domain = free_domain()
    with FakeRobotProcess(domain, duration=120, extra=["--no-sport-mode", "--fault", "0:dead_motor:1"]):
        drv, clock = sim_time_go2(domain, release_sport_mode=False)
        with drv:
            drv.activate()
            q0 = drv.read().q.copy()
            target = q0.copy()
            target[[1, 4]] -= 0.5  # both front thighs asked to move by 0.5 rad
            cmd = JointCommand(q=target, kp=np.full(12, 40.0), kd=np.full(12, 1.0))
            for _ in range(500):  # 1 s of simulated time
                clock.sleep_until(clock.now())
                drv.read()
                drv.write(cmd)
            clock.sleep_until(clock.now())
            q1 = drv.read().q
    moved = q0 - q1
    # On simulated time the run is the same on any host: the live thigh moves 0.32 rad of the 0.5 (it stops on the
    # ground), the dead one only with the body it is part of, 0.004 rad.
    assert moved[4] > 0.3, f"a live motor follows its target: moved {moved[4]:.3f} rad of 0.5"
    assert abs(moved[1]) < 0.01, f"the dead motor does not: moved {moved[1]:.3f} rad, the live {moved[4]:.3f}"


@pytest.mark.slow
def test_on_sim_time_a_stall_of_the_fake_robot_is_no_silence() -> None:
    """A fake robot its host does not run for 300 ms stops its clock for that long: the driver on that clock sees
    no gap at all, only the wall time that passed."""
    loopback_dds()
    stall_s = 0.3
    with FakeRobotProcess(free_domain(), duration=120, extra=["--no-sport-mode", "--fault", f"1.0:stall:{stall_s}"]
                          ) as robot:
        drv, clock = sim_time_go2(robot.domain, release_sport_mode=False)
        with drv:
            drv.activate()
            seen = _answer_for(drv, clock, 1250)  # 2.5 s of simulated time
        stats = robot.stop()
    (kind, _, sim_t), = stats.faults_fired
    assert kind == "stall" and stats.fault_count("stall") == 1, stats
    now_ms = np.array([round(now * 1e3) for now, _, _ in seen])
    ticks = np.array([t for _, t, _ in seen])
    # A fresh state on every tick, each of its own instant, 2 ms apart, through the stall as before and after it.
    assert len(seen) == 1250 and np.array_equal(ticks, now_ms) and set(np.diff(ticks).tolist()) == {2}
    # The stall is in wall time only: the tick that waited for it took at least its length (a busy host only adds).
    wall = np.array([w for _, _, w in seen])
    at = int(np.flatnonzero(ticks == round(sim_t * 1e3) + 2)[0])
    assert wall[at] - wall[at - 1] >= stall_s, (wall[at] - wall[at - 1], sim_t)
    # Lockstep keeps no stall record: what the host did is not the robot's doing.
    assert stats.stalls == () and stats.stall_max_ms == 0.0 and "held up" not in robot.stderr


def test_the_real_time_stall_record_keeps_each_stall_at_its_largest_lag(caplog: pytest.LogCaptureFixture) -> None:
    """In real time a tick that starts more than 5 ms late begins a stall; it lasts while the ticks catching up are
    late, at its largest lag, and one past the state watchdog is counted and logged (the fake robot's stderr)."""
    server = SimServer(ROBOT, domain=0)
    limit = ROBOT.safety.state_timeout_s
    stalled = False
    # A 12 ms stall the ticks catch up on, a lag of 4 ms that is none, then a 40 ms one past the 20 ms watchdog.
    for now, lag in [(10.0, 0.012), (10.002, 0.010), (10.004, 0.001), (20.0, 0.004), (30.0, 0.040), (30.002, 0.0)]:
        stalled = server._track_stall(now, lag, stalled)
    assert not stalled
    assert [[round(t, 6), round(lag, 6)] for t, lag in server.stalls] == [[9.988, 0.012], [29.96, 0.04]]
    assert server.stats["stalls"] == 2 and server.stats["stalls_over_state_timeout"] == 1 and 0.04 > limit
    report = server.summary()
    assert report.stall_max_ms == 40.0 and report.stalls == (Stall(9.988, 12.0), Stall(29.96, 40.0))
    assert report.other == {}  # the count of stalls is the record's length
    assert [r.getMessage() for r in caplog.records] == [
        "the fake robot was held up 40.0 ms (longer than the 20 ms state watchdog): the host did not run it on time"]
    server.close()


def _stalls(*stalls: tuple[float, float]) -> SimSummary:
    return SimSummary(stalls=tuple(Stall(*s) for s in stalls))


def test_stall_behind_finds_only_a_stall_that_covers_the_watchdog_window() -> None:
    summary = _stalls((100.0, 8.0), (200.0, 30.0), (300.0, 6.0))
    # Tripped 21 ms into the 30 ms stall: that stall covers the 20 ms window before the trip.
    assert stall_behind(summary, 200.021, 0.020) == (200.0, 30.0)
    # A trip long after any stall, or before one began, has another cause.
    assert stall_behind(summary, 250.0, 0.020) is None
    assert stall_behind(summary, 199.99, 0.020) is None
    # A short stall explains nothing, inside the window or not: the rest of the silence had another cause.
    assert stall_behind(summary, 300.030, 0.020) is None
    assert stall_behind(summary, 300.021, 0.020) is None
    assert stall_behind(_stalls((400.0, 15.0)), 400.021, 0.020) == (400.0, 15.0)
    assert stall_behind(SimSummary(), 1.0, 0.020) is None


def test_host_stall_behind_names_the_side_the_host_held_up() -> None:
    trip = SafetyEvent(t=200.021, kind="state_timeout", reason="no fresh LowState", mode=Mode.DAMPING)
    assert host_stall_behind(trip, _stalls((200.0, 30.0)), 0.020) == ("the fake robot", 30.0)
    late = dataclasses.replace(trip, tick_late_s=0.018)
    assert host_stall_behind(late, SimSummary(), 0.020) == ("the control loop", pytest.approx(18.0))
    assert host_stall_behind(dataclasses.replace(trip, tick_late_s=0.004), None, 0.020) is None
    tilt = SafetyEvent(t=200.021, kind="tilt", reason="pitch", mode=Mode.DAMPING, tick_late_s=0.05)
    assert host_stall_behind(tilt, _stalls((200.0, 30.0)), 0.020) is None
    assert host_stall_behind(None, None, 0.020) is None


def test_the_summary_file_reads_back_as_the_record_it_was_written_from(tmp_path) -> None:
    counters = {"ticks": 500, "lowcmd_valid": 498, "resyncs": 0, "fault_stall": 1, "stalls": 1}
    summary = SimSummary.from_counters(counters, stall_max_ms=30.0, stalls=[Stall(200.0, 30.0)],
                                       faults_fired=[("stall", 200.0, 1.0)], answer_timeouts_ms=[])
    path = tmp_path / "summary.json"
    summary.write(path)
    assert SimSummary.read(path) == summary and list(tmp_path.iterdir()) == [path]
    assert summary.ticks == 500 and summary.lowcmd_bad_crc == 0 and summary.fault_count("stall") == 1
    # Counters the record does not name are kept; the loop's count of stalls is the record's length.
    assert summary.other == {"fault_stall": 1} and summary.stalls == (Stall(200.0, 30.0),)
    assert summary.line().startswith("masq-deploy sim: stopped {") and '"resyncs"' not in summary.line()
