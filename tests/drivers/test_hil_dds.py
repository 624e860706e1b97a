"""End to end over real CycloneDDS on loopback: the Go2 driver against ``masq-deploy sim`` in another process, on
the fake robot's simulated clock."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from dds_helpers import FakeRobotProcess, free_domain, loopback_dds, sim_time_go2

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.go2.codec import LowCmdBuffer, LowStateBuffer, SportModeStateBuffer
from masq_deploy.drivers.go2.dds_raw import take_raw, write_raw
from masq_deploy.drivers.go2.go2 import Go2Driver
from masq_deploy.drivers.go2.msgs import LowState_, SportModeState_
from masq_deploy.drivers.go2.rpc import READER_QOS, WRITER_QOS
from masq_deploy.drivers.mujoco_sim.command_latency import load_command_log
from masq_deploy.errors import ConfigError, DriverError, DriverTimeoutError
from masq_deploy.safety import Mode, Supervisor

ROBOT = load_robot_config("go2")
pytestmark = pytest.mark.slow


def _sport_reader(drv: Go2Driver):
    dp = drv.transport._dp
    return DataReader(dp, Topic(dp, ROBOT.dds.sportstate_topic, SportModeState_), qos=READER_QOS)


def _sport_stamp(sport: SportModeStateBuffer) -> float:
    """A rt/sportmodestate sample's stamp: the fake robot's simulator time (s)."""
    return sport.stamp_sec + sport.stamp_nanosec * 1e-9


def test_driver_releases_sport_mode_stands_the_robot_and_holds_it() -> None:
    # The Go2 driver and the supervisor with the Go2's own 20 ms state watchdog, on the fake robot's simulated
    # clock: 5 s of it, one command per 2 ms tick.
    loopback_dds()
    domain = free_domain()
    with FakeRobotProcess(domain, duration=120) as robot:
        drv, clock = sim_time_go2(domain)
        heights: list[tuple[float, float]] = []
        ages = []
        with drv:
            drv.activate()
            assert drv.released_modes == ["normal"]  # the release went through the motion_switcher RPC
            reader, sport = _sport_reader(drv), SportModeStateBuffer()
            sup = Supervisor(ROBOT)
            sup.request("stand")
            t0 = None
            for _ in range(2500):
                clock.sleep_until(clock.now())
                now = clock.now()
                t0 = now if t0 is None else t0
                st = drv.read()
                ages.append(now - st.stamp)
                drv.write(sup.tick(now, st, state_age=now - st.stamp))
                for frame in take_raw(reader):
                    sport.update(frame)
                    heights.append((_sport_stamp(sport) - t0, float(sport.position[2])))
            assert sup.mode is Mode.STAND, list(sup.events)
            assert drv.stats["crc_errors"] == 0
            sent = drv.stats["commands_sent"]
        stats = robot.stop()
    # Every tick read the state of its own instant: the LowState each clock sample names is there when it is.
    assert max(ages) == 0.0, max(ages)
    h = np.array(heights)
    assert h[0, 1] < 0.2, "the fake robot starts lying down"
    # rt/sportmodestate at 100 Hz of simulated time, every sample of the stand.
    assert np.allclose(np.diff(h[:, 0]), 0.01, atol=1e-6), np.diff(h[:, 0])
    up = h[h[:, 1] >= 0.25]
    assert len(up) and up[0, 0] <= 3.0, f"trunk never reached 0.25 m within 3 s: {h[::50]}"
    hold = h[h[:, 0] >= 3.0]
    assert hold[:, 1].min() >= 0.25 and hold[-1, 0] >= 4.98, "did not hold the stand for 2 s"
    # The commands reached the robot intact, one per tick: the activation's and 2500 of the stand, each the answer
    # that let the fake robot step; it applied each. The driver's three damping frames on deactivation come after,
    # each answering an instant of its own: applied too.
    assert sent == 2501
    assert stats.lowcmd_valid == stats.lowcmd_applied == sent + 3, (sent, stats)
    assert stats.lowcmd_bad_crc == 0 and stats.lowcmd_bad_frame == 0, stats


def test_a_fake_robot_started_standing_and_left_passive_keeps_publishing_as_it_collapses() -> None:
    # Passive motors fold the legs under the trunk: for a while no foot touches the floor, only the trunk does. The
    # driver answers each tick, but sport mode still owns the motors, so the fake robot follows none of it.
    loopback_dds()
    domain = free_domain()
    with FakeRobotProcess(domain, duration=120, extra=["--pose", "standing"]) as robot:
        drv, clock = sim_time_go2(domain, release_sport_mode=False)
        forces, ticks = [], []
        with drv:
            drv.activate()
            for _ in range(1000):
                clock.sleep_until(clock.now())
                st = drv.read()
                forces.append(st.foot_force.copy())
                ticks.append((st.tick, round(clock.now() * 1e3)))
                drv.write(drv._sent)
        stats = robot.stop()
    assert not robot.failed, robot.stderr
    # 2 s of simulated time, a fresh state (tick = simulator ms) on every one of its 1000 ticks.
    assert all(tick == now_ms for tick, now_ms in ticks) and ticks[-1][1] - ticks[0][1] == 1998, ticks[::100]
    assert stats.lowstate_sent >= 1000 and stats.lowcmd_ignored_sport_mode >= 1000, stats
    assert np.isfinite(forces).all()


def test_bad_crc_lowcmd_is_ignored_by_the_fake_robot_and_bad_lowstate_dropped_by_the_driver(tmp_path) -> None:
    loopback_dds()
    domain = free_domain()
    path = tmp_path / "commands.npz"
    with FakeRobotProcess(domain, duration=120, extra=["--no-sport-mode", f"--command-log={path}"]) as robot:
        drv, clock = sim_time_go2(domain, release_sport_mode=False)
        with drv:
            # A LowCmd whose CRC is wrong: the fake robot must ignore it and count it.
            bad = LowCmdBuffer()
            bad.set_low_level_header()
            bad.mode[:12] = 1
            bad.kp[:12] = 100.0
            frame = bytearray(bad.encode())
            frame[-1] ^= 0x5A
            frame = bytes(frame)
            # A LowState with a wrong CRC on the robot's own topic: the driver must drop it and count it.
            dp = drv.transport._dp
            writer = DataWriter(dp, Topic(dp, ROBOT.dds.lowstate_topic, LowState_), qos=WRITER_QOS)
            ls = LowStateBuffer()
            ls.q[:12] = 9.0
            corrupt = bytearray(ls.encode())
            corrupt[40] ^= 0x01
            corrupt = bytes(corrupt)
            # Its first command (damping at the measured pose) starts the fake robot's clock; then each bad frame
            # answers one instant (the answer is a LowCmd's source timestamp, whatever the frame holds), so the
            # fake robot takes every one of them.
            drv.activate()
            first = drv.last_crc
            for _ in range(20):
                write_raw(writer, corrupt)
                clock.sleep_until(clock.now())
                assert not np.any(drv.read().q == 9.0)
                drv.transport.write_lowcmd(frame)
            # The deactivation's damping answers the next instant; once the one after it is here, the fake robot has
            # applied it.
            clock.sleep_until(clock.now())
            drv.deactivate()
            last = drv.last_crc
            clock.sleep_until(clock.now())
            crc_errors = drv.stats["crc_errors"]
        stats = robot.stop()
    # The test's writer is on the driver's own participant: every corrupt state reached the driver, and was dropped.
    assert crc_errors == 20
    assert stats.lowcmd_bad_crc == 20, stats
    # Only the driver's own two commands ever reached the motors: no bad-CRC command was followed.
    assert load_command_log(path).crc.tolist() == [first, last]


def test_configure_without_a_robot_times_out_with_the_link_named() -> None:
    loopback_dds()
    domain = free_domain()
    drv = Go2Driver(ROBOT, interface="lo", domain=domain)
    with pytest.raises(DriverTimeoutError, match=rf"interface lo, domain {domain}, topic rt/lowstate"):
        drv.configure()
    drv.shutdown()


def test_unknown_interface_lists_the_available_ones() -> None:
    drv = Go2Driver(ROBOT, interface="eth-does-not-exist", domain=3)
    with pytest.raises(ConfigError, match=r"'eth-does-not-exist' does not exist on this host; available: .*lo"):
        drv.configure()


def test_refuses_to_activate_while_another_process_publishes_lowcmd() -> None:
    loopback_dds()
    domain = free_domain()
    with FakeRobotProcess(domain, duration=20, extra=["--no-sport-mode"]):
        # Nothing here is timed: the first driver's commands answer the fake robot's clock, which moves as they come.
        first, _ = sim_time_go2(domain, release_sport_mode=False)
        second = Go2Driver(ROBOT, interface="lo", domain=domain, release_sport_mode=False)
        with first, second:
            first.activate()
            stop = threading.Event()

            def keep_commanding() -> None:
                while not stop.is_set():
                    first.write(first._sent)
                    time.sleep(0.002)

            pub = threading.Thread(target=keep_commanding, daemon=True)
            pub.start()
            try:
                with pytest.raises(DriverError, match=r"another process already publishes rt/lowcmd"):
                    second.activate()
            finally:
                stop.set()
                pub.join(timeout=2)
