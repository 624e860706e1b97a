"""The fake robot's command log, and the command latency joined from it and what the control side sent."""

from __future__ import annotations

import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest
from dds_helpers import FakeRobotProcess, free_domain, loopback_dds, sim_time_go2

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.base import JointCommand
from masq_deploy.drivers.go2.go2 import Go2Driver
from masq_deploy.drivers.mujoco_sim.command_latency import (
    CommandLog,
    LoggedCommands,
    SentCommands,
    command_latency,
    load_command_log,
)
from masq_deploy.errors import ConfigError
from masq_deploy.safety import Mode

ROBOT = load_robot_config("go2")


def _log(entries: list[tuple[int, int]], until_ms: int = 10_000) -> LoggedCommands:
    log = CommandLog()
    for crc, ms in entries:
        log.add(crc, ms)
    return log.snapshot(until_ms)


def test_a_steps_latency_is_the_first_of_its_frames_to_act_at_or_after_its_state() -> None:
    # Step 0 (state 96 ms) sent frames 7 then 8: 7 was superseded before the fake robot's tick, 8 acted at 100 ms:
    # 2 ticks of 2 ms. Step 1 (state 104 ms), frame 9: acted the same tick, 0. Step 2 (110 ms), frame 5: never
    # acted. Step 3 (130 ms) sent 7 again: its application at 60 ms came from an earlier send, so only 140 ms counts.
    log = _log([(7, 60), (8, 100), (9, 104), (7, 140)])
    lat = command_latency(np.array([7, 8, 9, 5, 7]), np.array([0, 0, 1, 2, 3]), np.array([96, 104, 110, 130]), log,
                          0.002)
    assert lat.ticks.tolist() == [2.0, 0.0, 5.0]
    assert lat.unmatched == 1
    assert lat.summary() == "median 2, p95 5, max 5 ticks over 3 policy steps, 1 never applied"
    # Linear interpolation between 2 and 5: the summary rounds it.
    assert lat.stats() == pytest.approx((2.0, 4.7, 5.0))
    # A frame newer than everything logged, whose CRC the log holds from before: no match.
    assert command_latency(np.array([9]), np.array([0]), np.array([200]), log, 0.002).unmatched == 1
    empty = command_latency(np.array([5]), np.array([0]), np.array([0]), _log([]), 0.002)
    assert empty.summary() == "no policy step matched (1 taken)"
    with pytest.raises(ValueError, match="no policy step matched"):
        empty.stats()


def test_the_log_keeps_a_run_of_identical_frames_once_and_says_when_it_filled_up(tmp_path) -> None:
    log = CommandLog(limit=3)
    for crc, ms in [(1, 0), (1, 2), (2, 400), (3, 600), (4, 800), (5, 1000)]:
        log.add(crc, ms)
    assert list(log.crc) == [1, 2, 3] and list(log.applied_ms) == [0, 400, 600] and log.full_ms == 800
    assert log.save(tmp_path / "c.npz", now_ms=5000) == 3
    back = load_command_log(tmp_path / "c.npz")
    assert back.crc.tolist() == [1, 2, 3] and back.applied_ms.tolist() == [0, 400, 600]
    assert back.until_ms == 800 and back.full
    # A step that matched nothing just before the log ended (750 ms) may have acted after it: it is left out. One
    # well before the end (100 ms) is a command that never acted.
    lat = command_latency(np.array([9, 9]), np.array([0, 1]), np.array([100, 750]), back, 0.002)
    assert lat.unmatched == 1 and not len(lat.ticks)
    # A log that did not fill up covers everything: both count.
    assert command_latency(np.array([9, 9]), np.array([0, 1]), np.array([100, 750]), _log([(1, 0)]),
                           0.002).unmatched == 2


def test_a_file_that_is_not_a_command_log_is_one_clear_error(tmp_path) -> None:
    bad = tmp_path / "c.npz"
    bad.write_bytes(b"not a log")
    with pytest.raises(ConfigError, match=f"{bad}: not a fake robot command log .*: not an .npz archive$"):
        load_command_log(bad)
    with pytest.raises(ConfigError, match="nothing.npz: no such file; expected a fake robot command log"):
        load_command_log(tmp_path / "nothing.npz")
    np.savez(bad, crc=np.zeros(3, np.uint32))
    with pytest.raises(ConfigError, match=f"{bad}: not a fake robot command log .*applied_ms"):
        load_command_log(bad)
    np.savez(bad, crc=np.zeros(3, np.uint32), applied_ms=np.zeros(2, np.int64), until_ms=0, full=False)
    with pytest.raises(ConfigError, match="crc and applied_ms must be two arrays of one length"):
        load_command_log(bad)


def test_the_control_side_records_each_policy_steps_frames_in_policy_only() -> None:
    sent = SentCommands()
    loop = SimpleNamespace(sup=SimpleNamespace(mode=Mode.STAND), stepped=False, step_state_tick=-1,
                           driver=SimpleNamespace(last_crc=0))
    for k, (mode, stepped) in enumerate([(Mode.STAND, False), (Mode.POLICY, False), (Mode.POLICY, True),
                                         (Mode.POLICY, False), (Mode.POLICY, True), (Mode.SIT, False)]):
        # The tick of the state the step observed, not the tick it went out on (a policy thread's is one before).
        loop.sup.mode, loop.stepped, loop.step_state_tick, loop.driver.last_crc = mode, stepped, 2 * k - 1, 100 + k
        sent.on_tick(loop)
    # Nothing before the first step (no targets of the policy's yet), nothing after POLICY.
    assert list(sent.step_tick) == [3, 7]
    assert list(sent.frame_crc) == [102, 103, 104] and list(sent.frame_step) == [0, 0, 1]


@pytest.mark.slow
def test_commands_sent_over_dds_are_found_in_the_fake_robots_log(tmp_path) -> None:
    loopback_dds()
    domain = free_domain()
    path = tmp_path / "commands.npz"
    crcs, steps, ticks = [], [], []
    with FakeRobotProcess(domain, duration=120, extra=["--no-sport-mode", f"--command-log={path}"]) as robot:
        drv, clock = sim_time_go2(domain, release_sport_mode=False)
        with drv:
            drv.activate()  # its first command (damping at the measured pose) is logged too
            first = drv.last_crc
            q0 = drv.read().q.copy()
            for k in range(100):
                # A new soft target every 10 ticks, repeated in between as the control loop repeats its targets.
                cmd = JointCommand.damping(ROBOT.gains.damping_kd, q0 + 1e-3 * (k + 1))
                for j in range(10):
                    clock.sleep_until(clock.now())
                    st = drv.read()
                    if j == 0:
                        ticks.append(st.tick)
                    drv.write(cmd)
                    crcs.append(drv.last_crc)
                    steps.append(k)
            # The deactivation's damping answers the next instant; once the one after it is here, it has acted.
            clock.sleep_until(clock.now())
            drv.deactivate()
            last = drv.last_crc
            clock.sleep_until(clock.now())
        stats = robot.stop()
    log = load_command_log(path)
    assert stats.command_log_entries == len(log.crc) and not log.full
    # Once per run of identical frames: a thousand writes of a hundred targets, between the driver's own damping
    # commands on activate and deactivate, are 102 entries, and every target is there.
    assert log.crc.tolist() == [first, *dict.fromkeys(crcs), last]
    # Each acted from the simulator tick its state described: the activation's at 0 (the clock starts there), the
    # targets 20 ms apart from the first tick after it.
    assert log.applied_ms.tolist() == [0, *range(2, 2002, 20), 2002]
    lat = command_latency(np.array(crcs), np.array(steps), np.array(ticks), log, 0.002)
    assert lat.unmatched == 0 and lat.ticks.tolist() == [0.0] * 100, lat.summary()


@pytest.mark.slow
@pytest.mark.realtime
def test_the_ticks_that_catch_up_on_a_stall_act_on_the_frames_written_during_it(tmp_path) -> None:
    """A fake robot the host held up 60 ms runs the missed ticks back to back: each acts on the frame the
    controller had written by its deadline, so the frames written during the stall are not lost, and none acts
    early.

    In real time (the catch-up is the real-time server's: on simulated time a stall stops the clock). Needs a host
    that holds neither process up more than about 20 ms at a time, as a shared 2-vCPU VM whose hypervisor takes
    the CPU away 5-20 ms at times: the stall plus such a hold stays under the 100 ms past which the fake robot skips
    the missed ticks instead, and the writer still writes through most of the stall.
    """
    loopback_dds()
    stall_s = 0.06
    path = tmp_path / "commands.npz"
    sent = []  # (monotonic time written, CRC): a new target every 2 ms
    with FakeRobotProcess(free_domain(), duration=20, clock="wall",
                          extra=["--no-sport-mode", f"--command-log={path}", "--fault", f"2.0:stall:{stall_s}"]
                          ) as robot:
        with Go2Driver(ROBOT, interface="lo", domain=robot.domain, release_sport_mode=False) as drv:
            drv.activate()
            q0 = drv.read().q.copy()
            due = time.monotonic()
            # Until the fake robot's clock is well past the stall at 2 s (its tick is its simulator time, ms).
            for k in range(5000):
                if drv.read().tick > 2300:
                    break
                # Stamped before the write: a writer held up between the two can only seem to write early.
                t = time.monotonic()
                drv.write(JointCommand.damping(ROBOT.gains.damping_kd, q0 + 1e-4 * (k + 1)))
                sent.append((t, drv.last_crc))
                # Paced like the control loop: 2 ms apart, and never in a burst after a late one.
                due = max(due, time.monotonic()) + 0.002
                time.sleep(max(0.0, due - time.monotonic()))
        stats = robot.stop()
    (kind, fired, sim_t), = stats.faults_fired
    assert kind == "stall"
    log = load_command_log(path)
    # Caught up, not skipped: no tick was 100 ms late.
    assert stats.resyncs == 0, stats
    # Written while the fake robot slept, a tick's margin at each end: 27 frames at 2 ms, less the 10 of a 20 ms
    # hold of the writer, and what its sleeps overshoot on a busy host.
    during = [(t, crc) for t, crc in sent if fired + 0.003 < t < fired + stall_s - 0.003]
    assert len(during) >= 10, f"the writer wrote {len(during)} frames during the stall"
    where = {crc: i for i, crc in enumerate(log.crc.tolist())}
    # Two written within one tick's 2 ms are that tick's newest and one superseded, as on a robot on time, so a
    # writer whose sleeps overshoot loses some; ticks that caught up in one burst once acted on none of them.
    acted = [(t, where[crc]) for t, crc in during if crc in where]
    assert len(acted) >= len(during) // 2, f"{len(acted)} of {len(during)} frames written during the stall acted"
    at = [i for _, i in acted]
    assert at == sorted(at), "they acted in the order written"
    # Each from a simulator tick no earlier than the one whose deadline followed its writing, give or take how late
    # the host ran the tick that took it (a tick's 2 ms, and 1 ms more): none acted early. Taking every frame in
    # the first tick that caught up would act on the last ones over 50 ms early.
    written_ms = np.array([(t - fired) * 1e3 for t, _ in acted])
    acted_ms = log.applied_ms[at] - round(sim_t * 1e3)
    assert np.all(acted_ms >= written_ms - 3.0), list(zip(written_ms.round(1), acted_ms, strict=True))
    assert stats.lowcmd_held_ticks > 0, stats


def test_a_command_log_in_a_missing_directory_is_refused_in_one_line(tmp_path) -> None:
    bad = tmp_path / "nowhere" / "c.npz"
    proc = subprocess.run([sys.executable, "-m", "masq_deploy.cli", "sim", "--command-log", str(bad), "--duration",
                           "1"], capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and f"--command-log {bad}: directory {bad.parent} does not exist" in lines[0], proc.stderr
