"""The Go2 driver's own watchdog: a control thread that stops writing is damped by the driver, not by the robot.

The logic is driven by hand through :meth:`Go2Driver._watch_once` with made-up times (no sleeps); one real-time
test runs the thread against ``masq-deploy sim --clock wall`` over CycloneDDS.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from dds_helpers import FakeRobotProcess, free_domain, loopback_dds
from fakes import FakeTransport, lowstate

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.base import NO_POSITION, JointCommand
from masq_deploy.drivers.go2.go2 import WATCHDOG_CHECK_S, Go2Driver
from masq_deploy.drivers.go2.transport import DdsTransport
from masq_deploy.drivers.mujoco_sim.command_latency import load_command_log
from masq_deploy.drivers.mujoco_sim.simtime import SimTimeTransport
from masq_deploy.errors import DriverError

ROBOT = load_robot_config("go2")
PERIOD = 1.0 / ROBOT.rates.command_hz


class HandDriven(FakeTransport):
    """A transport off the wall clock: the watchdog thread stays off and the test calls ``_watch_once`` itself."""

    wall_clock = False


class WallFake(FakeTransport):
    """A transport on the wall clock: the driver starts its watchdog thread."""

    wall_clock = True


def stiff(k: int = 0) -> JointCommand:
    return JointCommand(q=np.full(12, 0.5 + 1e-3 * k), kp=np.full(12, 20.0), kd=np.full(12, 0.5))


def active(transport: FakeTransport, **kwargs) -> Go2Driver:
    transport.inbox.append(lowstate())
    drv = Go2Driver(ROBOT, transport=transport, release_sport_mode=False, **kwargs)
    drv.configure()
    drv.activate()
    return drv


def is_damping(frame) -> bool:
    return (not frame.kp[:12].any() and np.allclose(frame.kd[:12], ROBOT.gains.damping_kd)
            and np.allclose(frame.q[:12], NO_POSITION) and not frame.tau[:12].any() and frame.crc_ok())


def test_the_watchdog_trips_past_its_limit_and_then_damps_at_the_command_rate() -> None:
    t = HandDriven()
    drv = active(t)
    assert drv._watchdog is None, "off the wall clock there is no thread"
    drv.write(stiff())
    last = drv._last_write
    n = len(t.sent)
    # Within the limit nothing happens, and the next look is a few ms later.
    assert drv._watch_once(last + 0.049) == WATCHDOG_CHECK_S
    assert len(t.sent) == n and drv.fault() is None
    # Past it: latched, one damping frame of its own at once, and the next one a command period later.
    assert drv._watch_once(last + 0.051) == pytest.approx(PERIOD)
    assert drv.fault() == ("the control thread sent nothing for 51 ms (limit 50 ms): the driver's watchdog damped")
    assert len(t.sent) == n + 1 and is_damping(t.sent[-1]) and int(t.sent[-1].crc) == drv.watchdog_crc
    for k in range(3):
        assert drv._watch_once(last + 0.052 + k * PERIOD) == pytest.approx(PERIOD)
    assert len(t.sent) == n + 4 and all(is_damping(f) for f in t.sent[n:]) and drv.watchdog_frames == 4
    # The control thread comes back: whatever it asks for, damping goes out.
    sent = drv.write(stiff(1))
    assert is_damping(t.sent[-1]) and not sent.kp.any()
    assert drv.fault().startswith("the control thread sent nothing for 51 ms")
    drv.deactivate()
    assert all(is_damping(f) for f in t.sent[n:]) and drv.stats["watchdog_frames"] == 4


def test_each_write_resets_the_watchdog() -> None:
    t = HandDriven()
    drv = active(t)
    for k in range(5):
        drv.write(stiff(k))
        assert drv._watch_once(drv._last_write + 0.049) == WATCHDOG_CHECK_S
    assert drv.fault() is None and not drv._watchdog_tripped and all(f.kp[0] == 20.0 for f in t.sent[-5:])
    # The limit is the driver's: at 20 ms, 25 ms of silence trips.
    drv = active(HandDriven(), watchdog_s=0.02)
    drv.write(stiff())
    drv._watch_once(drv._last_write + 0.025)
    assert drv.fault() == "the control thread sent nothing for 25 ms (limit 20 ms): the driver's watchdog damped"


def test_a_stiff_command_on_its_way_out_when_the_watchdog_trips_is_followed_by_damping() -> None:
    class TripsMidWrite(HandDriven):
        """The watchdog thread trips while the control thread's stiff frame is being published."""

        drv: Go2Driver | None = None

        def write_lowcmd(self, frame) -> None:
            super().write_lowcmd(frame)
            if self.drv is not None and self.sent[-1].kp[0] > 0:
                drv, self.drv = self.drv, None
                drv._watch_once(drv._last_write + 1.0)

    t = TripsMidWrite()
    drv = active(t)
    t.drv = drv
    n = len(t.sent)
    drv.write(stiff())
    # The stiff frame, the watchdog's damping, then the control thread's own damping: damping is the last word.
    assert [f.kp[0] > 0 for f in t.sent[n:]] == [True, False, False] and all(is_damping(f) for f in t.sent[n + 1:])


def test_the_watchdog_never_touches_the_control_threads_buffer() -> None:
    t = HandDriven()
    drv = active(t)
    frame = bytes(drv._watchdog_frame)
    for k in range(3):
        drv.write(stiff(k))
    held = drv._tx.c_bytes()
    for k in range(3):
        drv._watch_once(drv._last_write + 0.06 + k * PERIOD)
    # The control thread's buffer holds what it last encoded, the watchdog's frame is the one it encoded at start.
    assert drv._tx.c_bytes() == held and drv._tx.kp[0] == 20.0 and drv._watchdog_frame == frame
    # Its damping and the control thread's after the trip are the same frame on the wire.
    drv.write(stiff(9))
    assert drv.last_crc == drv.watchdog_crc


def test_the_thread_runs_only_while_active_on_the_wall_clock_and_is_joined() -> None:
    drv = active(WallFake())
    thread = drv._watchdog
    assert thread is not None and thread.is_alive() and thread.daemon
    drv.deactivate()
    assert drv._watchdog is None and not thread.is_alive()
    drv.activate()
    again = drv._watchdog
    assert again is not None and again is not thread and again.is_alive()
    drv.shutdown()
    assert drv._watchdog is None and not again.is_alive()
    # Turned off, or on a transport that does not say it is on the wall clock (as an older fake): no thread.
    assert active(WallFake(), watchdog_s=0)._watchdog is None
    assert active(FakeTransport())._watchdog is None
    with pytest.raises(DriverError, match="watchdog_s -1"):
        Go2Driver(ROBOT, transport=HandDriven(), watchdog_s=-1)


def test_only_the_wall_clock_transport_is_on_the_wall_clock() -> None:
    # On simulated time the fake robot does not advance while the controller is silent: nothing to catch.
    assert DdsTransport(interface="lo", domain=0).wall_clock
    assert not SimTimeTransport(interface="lo", domain=0).wall_clock


@pytest.mark.slow
@pytest.mark.realtime
def test_a_hung_control_thread_is_damped_by_the_driver_over_dds(tmp_path) -> None:
    """The controller writes stiff commands for 0.5 s, then its thread hangs for 1 s (it sleeps): the driver's
    watchdog damps within the hang, as the fake robot's motors saw it.

    In real time (on simulated time the fake robot waits for the controller and the watchdog is off). The bound
    (first damping frame at the motors less than 0.5 s after the last stiff one; 50 ms expected) holds on a host
    that does not take either process away for several hundred ms, as a shared 2-vCPU VM.
    """
    loopback_dds()
    path = tmp_path / "commands.npz"
    stiff_crcs = []
    with FakeRobotProcess(free_domain(), duration=30, clock="wall",
                          extra=["--no-sport-mode", f"--command-log={path}"]) as robot:
        with Go2Driver(ROBOT, interface="lo", domain=robot.domain, release_sport_mode=False) as drv:
            drv.activate()
            assert drv._watchdog is not None and drv._watchdog.is_alive()
            q0 = drv.read().q.copy()
            due = time.monotonic()
            written = []
            for k in range(250):
                drv.read()
                drv.write(JointCommand(q=q0 + 1e-4 * (k + 1), kp=np.full(12, 20.0), kd=np.full(12, 0.5)))
                written.append(time.monotonic())
                stiff_crcs.append(drv.last_crc)
                due = max(due, time.monotonic()) + PERIOD
                time.sleep(max(0.0, due - time.monotonic()))
            # Tripped already only if the host itself held this thread past the limit between two writes.
            longest = float(np.diff(written).max())
            assert drv.fault() is None or longest > 0.045, (drv.fault(), longest)
            hang_tick = drv.read().tick
            time.sleep(1.0)  # the hung tick
            fault = drv.fault()
            frames = drv.watchdog_frames
            drv.read()
            drv.write(JointCommand(q=q0, kp=np.full(12, 20.0), kd=np.full(12, 0.5)))
            after = drv.last_crc
            # A fake robot the host held up catches up afterwards: wait until its motors have run past the hang.
            deadline = time.monotonic() + 10.0
            while drv.read().tick < hang_tick + 1100 and time.monotonic() < deadline:
                time.sleep(PERIOD)
            caught_up = drv.read().tick - hang_tick
        stats = robot.stop()
    assert caught_up >= 1100, f"the fake robot simulated {caught_up} ms in the 11 s after the hang began"
    assert fault is not None and fault.startswith("the control thread sent nothing for "), fault
    assert fault.endswith("(limit 50 ms): the driver's watchdog damped")
    # At the command rate through most of the second it hung.
    assert frames >= 200, frames
    log = load_command_log(path)
    crcs = log.crc.tolist()
    stiff_set = set(stiff_crcs)
    last_stiff = max(i for i, c in enumerate(crcs) if c in stiff_set)
    assert last_stiff + 1 < len(crcs), f"nothing reached the motors after the last stiff frame: {stats}"
    assert crcs[last_stiff + 1] == drv.watchdog_crc, "the next frame at the motors was the watchdog's damping"
    gap_ms = log.applied_ms[last_stiff + 1] - log.applied_ms[last_stiff]
    assert 0 < gap_ms < 500, gap_ms
    # Nothing stiff after it: the command written after the hang went out as damping (the same frame).
    assert not stiff_set & set(crcs[last_stiff + 1:]) and after == drv.watchdog_crc
    assert stats.lowcmd_bad_crc == 0, stats
