"""End to end over real CycloneDDS on loopback: the Go2 driver against ``masq-deploy sim`` in another process."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from dds_helpers import PATIENT, FakeRobotProcess, free_domain, loopback_dds

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.go2.codec import LowCmdBuffer, LowStateBuffer, SportModeStateBuffer, take_raw, write_raw
from masq_deploy.drivers.go2.go2 import Go2Driver
from masq_deploy.errors import ConfigError, DriverError, DriverTimeoutError
from masq_deploy.safety import Mode, Supervisor

ROBOT = load_robot_config("go2")
pytestmark = pytest.mark.slow


def _sport_reader(drv: Go2Driver):
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    from masq_deploy.drivers.go2.msgs import SportModeState_
    from masq_deploy.drivers.go2.rpc import READER_QOS

    dp = drv.transport._dp
    return DataReader(dp, Topic(dp, ROBOT.dds.sportstate_topic, SportModeState_), qos=READER_QOS)


def test_driver_releases_sport_mode_stands_the_robot_and_holds_it() -> None:
    loopback_dds()
    domain = free_domain()
    with FakeRobotProcess(domain, duration=25) as robot:
        drv = Go2Driver(ROBOT, interface="lo", domain=domain)
        heights: list[tuple[float, float]] = []
        with drv:
            drv.activate()
            assert drv.released_modes == ["normal"]  # the release went through the motion_switcher RPC
            reader, sport = _sport_reader(drv), SportModeStateBuffer()
            sup = Supervisor(PATIENT)  # a stand, not the 20 ms watchdog, on a shared machine
            sup.request("stand")
            t0 = time.monotonic()
            k = 0
            while (now := time.monotonic()) - t0 < 5.0:
                st = drv.read()
                drv.write(sup.tick(now, st, state_age=now - st.stamp))
                for frame in take_raw(reader):
                    heights.append((now - t0, float(sport.update(frame).position[2])))
                k += 1
                time.sleep(max(0.0, t0 + k * 0.002 - time.monotonic()))
            assert sup.mode is Mode.STAND, list(sup.events)
            assert drv.stats["crc_errors"] == 0 and drv.stats["states_valid"] > 2000
            sent = drv.stats["commands_sent"]
        stats = robot.stop()
    h = np.array(heights)
    assert h[0, 1] < 0.2, "the fake robot starts lying down"
    up = h[h[:, 1] >= 0.25]
    assert len(up) and up[0, 0] <= 3.0, f"trunk never reached 0.25 m within 3 s: {h[::50]}"
    hold = h[h[:, 0] >= 3.0]
    assert hold[:, 1].min() >= 0.25 and hold[-1, 0] - 3.0 >= 1.9, "did not hold the stand for 2 s"
    # The commands reached the robot intact. Its reader keeps the latest 10, as the robot's does, so a fake robot
    # the host stalls for 50 ms misses some; how many it applied depends on the host too (two commands within
    # one of its ticks are one).
    assert sent > 1000 and stats["lowcmd_valid"] >= 0.8 * sent, (sent, stats)
    assert stats.get("lowcmd_bad_crc", 0) == 0 and stats["lowcmd_applied"] > 0


def test_a_fake_robot_started_standing_and_left_passive_keeps_publishing_as_it_collapses() -> None:
    # Passive motors fold the legs under the trunk: for a while no foot touches the floor, only the trunk does.
    loopback_dds()
    domain = free_domain()
    with FakeRobotProcess(domain, duration=3.0, extra=["--pose", "standing"]) as robot:
        drv = Go2Driver(ROBOT, interface="lo", domain=domain)
        forces = []
        with drv:
            t0 = time.monotonic()
            while time.monotonic() - t0 < 2.0:
                forces.append(drv.read().foot_force.copy())
                time.sleep(0.01)
        stats = robot.stop()
    assert not robot.failed, robot.stderr
    assert stats["lowstate_sent"] > 1000 and np.isfinite(forces).all()


def test_bad_crc_lowcmd_is_ignored_by_the_fake_robot_and_bad_lowstate_dropped_by_the_driver() -> None:
    from cyclonedds.pub import DataWriter
    from cyclonedds.topic import Topic

    from masq_deploy.drivers.go2.msgs import LowState_
    from masq_deploy.drivers.go2.rpc import WRITER_QOS

    loopback_dds()
    domain = free_domain()
    with FakeRobotProcess(domain, duration=20, extra=["--no-sport-mode"]) as robot:
        drv = Go2Driver(ROBOT, interface="lo", domain=domain, release_sport_mode=False)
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
            deadline = time.monotonic() + 3.0
            # Both are sent again and again: discovery on a loaded host can take longer than one write.
            while drv.stats["crc_errors"] == 0 and time.monotonic() < deadline:
                write_raw(writer, bytes(corrupt))
                drv.transport.write_lowcmd(frame)
                time.sleep(0.01)
                drv.read()
            assert drv.stats["crc_errors"] >= 1
            assert not np.any(drv.read().q == 9.0)
            for _ in range(20):
                drv.transport.write_lowcmd(frame)
                time.sleep(0.01)
        stats = robot.stop()
    assert stats.get("lowcmd_bad_crc", 0) >= 1
    assert stats.get("lowcmd_applied", 0) == 0, "a bad-CRC command was followed"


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
        first = Go2Driver(ROBOT, interface="lo", domain=domain, release_sport_mode=False)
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
