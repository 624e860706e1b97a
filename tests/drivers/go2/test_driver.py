"""The Go2 driver through its transport seam: wire fields, CRC checks, lifecycle guards, passive exit."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from fakes import FakeTransport, lowstate

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.base import JointCommand, LifecycleState
from masq_deploy.drivers.go2.codec import POS_STOP_F, VEL_STOP_F, FrameFilter, LowStateBuffer
from masq_deploy.drivers.go2.go2 import Go2Driver
from masq_deploy.errors import DriverError, DriverTimeoutError

ROBOT = load_robot_config("go2")


def make_driver() -> tuple[Go2Driver, FakeTransport]:
    t = FakeTransport()
    t.inbox.append(lowstate())
    return Go2Driver(ROBOT, transport=t, interface="lo", domain=5), t


def test_lowcmd_carries_the_robots_header_modes_and_crc() -> None:
    drv, t = make_driver()
    drv.configure()
    drv.activate()
    cmd = JointCommand(q=np.arange(12) * 0.1, kp=np.full(12, 20.0), kd=np.full(12, 0.5))
    drv.write(cmd)
    sent = t.sent[-1]
    assert list(sent.head) == [0xFE, 0xEF] and sent.level_flag == 0xFF and sent.gpio == 0
    assert list(sent.mode[:12]) == [1] * 12 and list(sent.mode[12:]) == [0] * 8
    assert np.allclose(sent.q[12:], POS_STOP_F) and np.allclose(sent.dq[12:], VEL_STOP_F)
    assert not sent.kp[12:].any() and not sent.kd[12:].any() and not sent.tau[12:].any()
    assert np.allclose(sent.q[:12], cmd.q) and np.allclose(sent.kp[:12], 20.0)
    assert sent.crc_ok()
    assert t.released and drv.released_modes == ["normal"]


def test_state_is_si_arrays_in_sdk_order_with_tick_and_stamp() -> None:
    drv, t = make_driver()
    drv.configure()
    st = drv.read()
    assert np.allclose(st.q, np.linspace(0.1, 1.2, 12)) and st.tick == 7 and st.stamp > 0
    assert list(st.foot_force) == [10, 20, 30, 40] and st.seq == 1


def test_corrupt_lowstate_is_dropped_and_counted() -> None:
    drv, t = make_driver()
    drv.configure()
    t.inbox += [lowstate(q0=5.0, corrupt=True), lowstate()[:-8]]
    st = drv.read()
    assert st.q[0] == pytest.approx(0.1)  # the corrupt frame was not used
    assert drv.stats["crc_errors"] == 1 and drv.stats["frame_errors"] == 1


def test_seq_counts_every_valid_frame_so_a_reader_knows_what_it_missed() -> None:
    drv, t = make_driver()
    drv.configure()
    before = drv.read().seq
    # Three frames arrived between two reads, one of them corrupt: the newest valid one is the state, and seq
    # says two samples came.
    t.inbox += [lowstate(q0=0.3), lowstate(q0=5.0, corrupt=True), lowstate(q0=0.4)]
    st = drv.read()
    assert st.q[0] == pytest.approx(0.4) and st.seq == before + 2
    assert drv.read().seq == before + 2  # nothing new: seq stays


def test_configure_times_out_naming_the_link() -> None:
    t = FakeTransport()
    t.inbox.append(lowstate(corrupt=True))
    drv = Go2Driver(ROBOT, transport=t)
    with pytest.raises(
        DriverTimeoutError,
        match=r"no valid LowState within 2.0 s on fake transport; 1 frames with a "
        r"bad CRC.*--iface.*--domain",
    ):
        drv.configure()


def test_lifecycle_guards_say_what_to_call() -> None:
    drv, _ = make_driver()
    with pytest.raises(DriverError, match=r"write\(\) needs state active, but the driver is unconfigured"):
        drv.write(JointCommand())
    drv.configure()
    with pytest.raises(DriverError, match=r"call activate\(\) first"):
        drv.write(JointCommand())


def test_refuses_to_activate_while_another_process_commands_the_motors() -> None:
    drv, t = make_driver()
    t.others = 1
    drv.configure()
    with pytest.raises(DriverError, match="another process already publishes rt/lowcmd"):
        drv.activate()
    assert drv.lifecycle is LifecycleState.INACTIVE and not t.sent


def test_context_manager_always_ends_in_damping() -> None:
    drv, t = make_driver()
    with pytest.raises(RuntimeError):
        with drv:
            drv.activate()
            drv.write(JointCommand(q=np.zeros(12), kp=np.full(12, 20.0)))
            raise RuntimeError("control loop crashed")
    last = t.sent[-1]
    assert not last.kp[:12].any() and np.allclose(last.kd[:12], ROBOT.gains.damping_kd)
    assert drv.lifecycle is LifecycleState.FINALIZED and t.closed == 1
    drv.shutdown()  # idempotent
    assert t.closed == 1


def test_nan_command_is_refused() -> None:
    drv, t = make_driver()
    drv.configure()
    drv.activate()
    n = len(t.sent)
    with pytest.raises(DriverError, match="NaN"):
        drv.write(JointCommand(q=np.full(12, np.nan)))
    assert len(t.sent) == n


def test_a_corrupt_frame_after_a_good_one_never_overwrites_it() -> None:
    stats: Counter = Counter()
    filt = FrameFilter(LowStateBuffer, stats, ("rx", "bad_frame", "bad_crc", "ok"))
    assert filt.feed([lowstate(q0=0.5), lowstate(q0=7.0, corrupt=True), b"\x00\x01short"]) == 1
    assert filt.latest.q[0] == pytest.approx(0.5) and filt.latest.crc_ok()
    assert stats == Counter(rx=3, ok=1, bad_crc=1, bad_frame=1)
