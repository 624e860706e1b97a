"""Faults the Go2 driver finds in the link itself while active, reported by ``fault()``: another process commanding
the motors, and a LowState stream whose tick froze or went back.

Unit tests go through a fake transport; the end-to-end ones run against ``masq-deploy sim`` on its simulated clock
over CycloneDDS, with the commander that intrudes in a process of its own.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from cyclonedds.domain import DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.topic import Topic
from dds_helpers import REPO_ROOT, FakeRobotProcess, free_domain, loopback_dds, sim_time_go2
from fakes import FakeTransport, lowstate

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.base import JointCommand
from masq_deploy.drivers.go2.codec import LowCmdBuffer
from masq_deploy.drivers.go2.dds_raw import write_raw
from masq_deploy.drivers.go2.go2 import STALE_TICK_FRAMES, Go2Driver, tick_advances
from masq_deploy.drivers.go2.msgs import LowCmd_
from masq_deploy.drivers.go2.transport import DdsTransport
from masq_deploy.drivers.mujoco_sim.fault_injection import ScheduledFault
from masq_deploy.runtime.session import RunOptions, run_session

ROBOT = load_robot_config("go2")


class Watched(FakeTransport):
    """A fake transport that also hands over other processes' LowCmd samples, as publication handles."""

    def __init__(self) -> None:
        super().__init__()
        self.foreign: list[int] = []
        self.described: list[int] = []

    def take_foreign_lowcmds(self) -> list[int]:
        handles, self.foreign = self.foreign, []
        return handles

    def describe_lowcmd_publisher(self, handle: int) -> str:
        self.described.append(handle)
        return f"participant 0110abcd-{handle}, host robot, pid 42"


def active(transport: FakeTransport, tick: int = 1000) -> Go2Driver:
    transport.inbox.append(lowstate(tick=tick))
    drv = Go2Driver(ROBOT, transport=transport, release_sport_mode=False, watchdog_s=0)
    drv.configure()
    drv.activate()
    return drv


def feed(drv: Go2Driver, t: FakeTransport, ticks: list[int]) -> list[str | None]:
    """One read per frame; ``fault()`` after each."""
    out = []
    for tick in ticks:
        t.inbox.append(lowstate(tick=tick))
        drv.read()
        out.append(drv.fault())
    return out


# ---- the tick ---------------------------------------------------------------------------------------
def test_tick_order_is_modulo_its_wrap() -> None:
    assert tick_advances(1002, 1000) and not tick_advances(1000, 1000) and not tick_advances(998, 1000)
    assert tick_advances(0, 2**32 - 2) and not tick_advances(2**32 - 2, 0)


def test_a_tick_that_stops_advancing_is_a_fault_after_ten_valid_frames() -> None:
    t = FakeTransport()
    drv = active(t)
    assert feed(drv, t, [1002, 1004, 1006]) == [None] * 3
    # Frames keep coming with fresh CRCs, the tick stands at 1006: nine are tolerated, the tenth is the fault.
    seen = feed(drv, t, [1006] * STALE_TICK_FRAMES)
    assert seen[:-1] == [None] * (STALE_TICK_FRAMES - 1)
    assert seen[-1] == ("the LowState tick stopped at 1006 ms: 10 valid frames in a row did not advance the "
                        "robot's clock (a frozen or replayed state stream)")
    # It stays reported, whatever comes next.
    assert feed(drv, t, [1008]) == [seen[-1]]


def test_frames_that_arrive_together_count_one_by_one_and_bad_ones_not_at_all() -> None:
    t = FakeTransport()
    drv = active(t)
    t.inbox += [lowstate(tick=1000) for _ in range(9)] + [lowstate(tick=1000, corrupt=True)]
    drv.read()
    assert drv.fault() is None, "nine stale valid frames and a corrupt one"
    t.inbox += [lowstate(tick=1000)]
    drv.read()
    assert "stopped at 1000 ms" in drv.fault()


def test_a_tick_that_goes_back_is_a_fault_and_a_late_frame_or_two_is_not() -> None:
    t = FakeTransport()
    drv = active(t, tick=100_000)
    # A frame handed over twice, one a tick old, nine at one tick: then the clock goes on, and the count restarts.
    stale_nine = [100_004] * (STALE_TICK_FRAMES - 1)
    assert feed(drv, t, [100_002, 100_002, 100_000, 100_004, *stale_nine, 100_006]) == [None] * 14
    # Replayed from a minute ago: it advances again, but below where the robot's clock had got to.
    seen = feed(drv, t, list(range(40_006, 40_006 + 2 * STALE_TICK_FRAMES, 2)))
    assert seen[:-1] == [None] * (STALE_TICK_FRAMES - 1)
    assert seen[-1] == ("the LowState tick went back from 100006 to 40024 ms: 10 valid frames in a row did not "
                        "advance the robot's clock (a frozen or replayed state stream)")


def test_before_activation_a_repeated_first_state_is_no_fault() -> None:
    # A fake robot on simulated time publishes its first instant again and again until the first command.
    t = FakeTransport()
    t.inbox += [lowstate(tick=0) for _ in range(3 * STALE_TICK_FRAMES)]
    drv = Go2Driver(ROBOT, transport=t, release_sport_mode=False, watchdog_s=0)
    drv.configure()
    t.inbox += [lowstate(tick=0) for _ in range(3 * STALE_TICK_FRAMES)]
    drv.read()
    assert drv.fault() is None
    drv.activate()
    assert feed(drv, t, [0, 0, 2, 4]) == [None] * 4


def test_the_fake_robot_schedules_tick_faults() -> None:
    assert ScheduledFault.parse("1.5:freeze_tick") == ScheduledFault(t=1.5, kind="freeze_tick")
    assert ScheduledFault.parse("2:freeze_tick:0.5").duration == 0.5
    f = ScheduledFault.parse("2:rewind_tick:60")
    assert (f.kind, f.args, f.duration) == ("rewind_tick", (60.0,), 0.0)


# ---- another commander ------------------------------------------------------------------------------
def test_another_commander_while_active_is_a_fault_that_names_it() -> None:
    t = Watched()
    drv = active(t)
    assert feed(drv, t, [1002, 1004]) == [None, None]
    t.foreign = [7, 7, 7]
    drv.read()
    assert drv.fault() == ("another process publishes rt/lowcmd (participant 0110abcd-7, host robot, pid 42): two "
                           "commanders fight over the motors; 3 of its commands arrived since the last read")
    assert t.described == [7] and drv.stats["foreign_lowcmds"] == 3
    # Named once; counted on.
    t.foreign = [7]
    drv.read()
    assert t.described == [7] and drv.stats["foreign_lowcmds"] == 4


def test_a_commander_that_cannot_be_named_is_still_a_fault() -> None:
    class Nameless(Watched):
        def describe_lowcmd_publisher(self, handle: int) -> str:
            raise RuntimeError("discovery data gone")

    t = Nameless()
    drv = active(t)
    t.foreign = [9]
    drv.read()
    assert drv.fault().startswith("another process publishes rt/lowcmd (not named: RuntimeError: discovery data")


def test_nothing_is_watched_outside_activity() -> None:
    t = Watched()
    t.inbox.append(lowstate())
    drv = Go2Driver(ROBOT, transport=t, release_sport_mode=False, watchdog_s=0)
    drv.configure()
    t.foreign = [3]
    drv.read()
    assert drv.fault() is None and t.foreign == [3], "INACTIVE: the activation's listening window judges these"
    drv.activate()
    drv.deactivate()
    t.foreign = [4]
    drv.read()
    assert t.foreign == [4]


# ---- end to end over DDS ----------------------------------------------------------------------------
#: Another commander in a process of its own: the project's codec and cyclonedds, damping frames at 500 Hz.
_INTRUDER = textwrap.dedent(
    """
    import sys, time
    from masq_deploy.drivers.go2.transport import configure_cyclonedds
    configure_cyclonedds("lo")
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.topic import Topic
    from masq_deploy.drivers.go2.codec import LowCmdBuffer
    from masq_deploy.drivers.go2.dds_raw import write_raw
    from masq_deploy.drivers.go2.msgs import LowCmd_
    dp = DomainParticipant(int(sys.argv[1]))
    writer = DataWriter(dp, Topic(dp, "rt/lowcmd", LowCmd_))
    cmd = LowCmdBuffer()
    cmd.set_low_level_header()
    cmd.set_motors_stopped()
    print("publishing", flush=True)
    end = time.monotonic() + float(sys.argv[2])
    while time.monotonic() < end:
        write_raw(writer, cmd.encode())
        time.sleep(0.002)
    """
)


@pytest.mark.slow
def test_the_transport_sees_only_other_participants_commands_and_names_their_process() -> None:
    loopback_dds()
    domain = free_domain()
    transport = DdsTransport(interface="lo", domain=domain)
    transport.open()
    frame = LowCmdBuffer()
    frame.set_low_level_header()
    try:
        # Its own commands are not another commander's.
        for _ in range(20):
            transport.write_lowcmd(frame.encode())
        time.sleep(0.05)
        assert transport.take_foreign_lowcmds() == []
        # A second participant, even in this process, is.
        dp = DomainParticipant(domain)
        writer = DataWriter(dp, Topic(dp, "rt/lowcmd", LowCmd_))
        handles: list[int] = []
        give_up = time.monotonic() + 10.0
        while not handles and time.monotonic() < give_up:
            write_raw(writer, frame.encode())
            time.sleep(0.01)
            handles = transport.take_foreign_lowcmds()
        assert handles, "the second participant's commands never arrived"
        who = transport.describe_lowcmd_publisher(handles[0])
        assert who.startswith(f"participant {dp.guid}, host {socket.gethostname()}, pid {os.getpid()} (this "
                              "process), process "), who
    finally:
        transport.close()


def _answer(drv: Go2Driver, clock, cmd: JointCommand) -> None:
    clock.sleep_until(clock.now())
    drv.read()
    drv.write(cmd)


@pytest.mark.slow
def test_a_second_commander_mid_run_is_named_on_the_read_that_first_sees_it() -> None:
    loopback_dds()
    domain = free_domain()
    with FakeRobotProcess(domain, duration=120, extra=["--no-sport-mode"]):
        drv, clock = sim_time_go2(domain, release_sport_mode=False)
        with drv:
            drv.activate()
            hold = JointCommand.damping(ROBOT.gains.damping_kd)
            for _ in range(250):  # half a second of simulated time, alone on the topic
                _answer(drv, clock, hold)
                assert drv.fault() is None
            intruder = subprocess.Popen([sys.executable, "-c", _INTRUDER, str(domain), "20"], cwd=REPO_ROOT,
                                        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            try:
                assert intruder.stdout.readline().strip() == "publishing", intruder.stderr.read()
                first_seen = named = None
                # Discovery takes a moment on the wall clock; the simulated clock goes on meanwhile, 2 ms a tick.
                for k in range(5000):
                    _answer(drv, clock, hold)
                    if first_seen is None and drv.stats["foreign_lowcmds"]:
                        first_seen = k
                    if drv.fault() is not None:
                        named = k
                        break
                fault = drv.fault()
            finally:
                intruder.kill()
                intruder.wait(timeout=10)
    assert first_seen is not None, "the driver never saw the other commander's samples"
    # On the very tick whose read took its first sample: well within 0.1 s (50 ticks) of simulated time.
    assert named == first_seen, (first_seen, named)
    assert fault.startswith("another process publishes rt/lowcmd (participant "), fault
    assert f"host {socket.gethostname()}" in fault and f"pid {intruder.pid}, " in fault, fault
    assert f"pid {os.getpid()}" not in fault


@pytest.mark.slow
def test_a_frozen_tick_on_the_fake_robot_is_reported_within_ten_frames() -> None:
    loopback_dds()
    domain = free_domain()
    with FakeRobotProcess(domain, duration=120, extra=["--no-sport-mode", "--fault", "1.0:freeze_tick"]) as robot:
        drv, clock = sim_time_go2(domain, release_sport_mode=False)
        seen = []
        with drv:
            drv.activate()
            hold = JointCommand.damping(ROBOT.gains.damping_kd)
            for _ in range(750):
                _answer(drv, clock, hold)
                seen.append((round(clock.now() * 1e3), drv.read().tick, drv.fault()))
        stats = robot.stop()
    assert stats.fault_count("freeze_tick") == 1, stats
    now_ms = np.array([n for n, _, _ in seen])
    first = next(i for i, (_, _, f) in enumerate(seen) if f is not None)
    # Fine up to the fault at 1 s; the state of 1002 ms is the first that carries the frozen 1000, and the tenth
    # such state (1020 ms) is the fault: on simulated time that holds on any host, within a tick.
    assert all(f is None for n, _, f in seen if n <= 1000)
    assert 1018 <= now_ms[first] <= 1024, now_ms[first]
    assert seen[first][2] == ("the LowState tick stopped at 1000 ms: 10 valid frames in a row did not advance the "
                              "robot's clock (a frozen or replayed state stream)")
    assert {t for n, t, _ in seen if n > 1002} == {1000}, "frames kept coming, every one with the frozen tick"


@pytest.mark.slow
def test_a_run_whose_robot_clock_goes_back_ends_in_damping(tmp_path) -> None:
    # The whole run path on simulated time: standing up, the tick jumps back 60 s at 2 s (a replayed stream), and
    # the loop damps on the driver's fault.
    loopback_dds()
    domain = free_domain()
    with FakeRobotProcess(domain, duration=120, extra=["--fault", "2.0:rewind_tick:60"]) as robot:
        opts = RunOptions(interface="lo", domain=domain, auto=True, duration=6.0, run_root=tmp_path, keyboard=False,
                          use_remote=False, clock="sim")
        result = run_session(opts, install_signals=False)
        robot.stop()
    assert result.final_mode == "DAMPING" and result.exit_code == 1, result.reason
    assert result.fault.kind == "driver_fault", result.fault
    assert result.fault.reason.startswith("the LowState tick went back from "), result.fault.reason
    # Ten frames after the jump, on the loop's clock.
    assert 2.0 < result.fault.t < 2.05, result.fault
