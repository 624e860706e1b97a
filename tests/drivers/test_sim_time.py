"""Simulated time over DDS: the fake robot's clock, the handshake, and what it makes exact.

The end-to-end tests run the real run path (the Go2 driver over CycloneDDS) against ``masq-deploy sim --clock sim``
in its own process. Nothing here depends on how busy the host is: on simulated time a host that holds either side
up stops the clock for both.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest
from dds_helpers import FakeRobotProcess, free_domain, loopback_dds

from masq_deploy.drivers.go2 import compiled
from masq_deploy.drivers.go2.codec import FrameError, LowCmdBuffer, LowStateBuffer
from masq_deploy.drivers.go2.transport import DdsTransport
from masq_deploy.drivers.mujoco_sim.command_latency import SentCommands
from masq_deploy.drivers.mujoco_sim.process import DOMAINS, claim_domain
from masq_deploy.drivers.mujoco_sim.simtime import (
    CLOCK_TOPIC,
    SimTimeTransport,
    decode_clock,
    encode_clock,
    state_tick,
)
from masq_deploy.errors import DriverError, DriverTimeoutError
from masq_deploy.runtime import estimator
from masq_deploy.runtime.session import RunOptions, run_session
from masq_deploy.runtime.timing import LoopTiming
from masq_deploy.safety import limits


def test_a_clock_sample_round_trips_and_a_foreign_frame_is_refused() -> None:
    frame = encode_clock(123_456_000_000, 123_456)
    assert len(frame) % 4 == 0
    assert decode_clock(frame) == (123_456_000_000, 123_456)
    assert decode_clock(encode_clock(0, -1)) == (0, -1)
    with pytest.raises(FrameError, match=CLOCK_TOPIC):
        decode_clock(frame[:-4])
    with pytest.raises(FrameError, match="00 01 00 00"):
        decode_clock(b"\x00\x07\x00\x00" + frame[4:])


def test_the_tick_of_a_serialized_lowstate_is_read_in_place() -> None:
    buf = LowStateBuffer()
    buf.tick = 4_294_967_000
    assert state_tick(bytes(buf.encode())) == 4_294_967_000
    assert state_tick(b"\x00\x01\x00\x00") == -1


def test_the_read_after_a_wait_that_found_its_state_takes_nothing_more_from_dds() -> None:
    # The wait's last pump brought the announced state; a second take from DDS in the tick's read could only find
    # states of later instants, which wait anyway. A read that follows anything else does take.
    transport = SimTimeTransport(interface="lo", domain=0)  # not opened: the pump below stands in for DDS
    frames = []
    for tick in (2, 4):
        buf = LowStateBuffer()
        buf.tick = tick
        frames.append(bytes(buf.encode()))
    pumps = []

    def pump() -> None:
        pumps.append(len(pumps))
        if len(pumps) == 1:  # the clock at 2 ms, announcing the state of tick 2, and that state
            transport._latest_ns, transport._announced, transport._seen = 2_000_000, 2, 2
            transport._pending.append(frames[0])
        elif len(pumps) == 2:  # a state of a later instant
            transport._pending.append(frames[1])
            transport._seen = 4

    transport._pump = pump
    transport.wait_until(0.002)
    assert len(pumps) == 1
    assert transport.take_lowstate() == [frames[0]] and len(pumps) == 1
    assert transport.take_lowstate() == [] and len(pumps) == 2  # the next read pumps, and holds tick 4 back
    assert transport._pending == [frames[1]]


def test_a_claimed_domain_is_no_other_runs_until_it_is_released(tmp_path) -> None:
    held = [claim_domain(tmp_path) for _ in DOMAINS]
    assert sorted(d for d, _ in held) == list(DOMAINS)
    with pytest.raises(DriverError, match="pass --domain"):
        claim_domain(tmp_path)
    domain, lock = held.pop()
    lock.close()
    again, lock = claim_domain(tmp_path)
    assert again == domain
    for _, f in [*held, (again, lock)]:
        f.close()


def _walk(tmp_path, tag: str, *, sim_args: tuple[str, ...] = (), duration: float = 4.0):
    """A dry run's session (default policy, stand, trot, sit) on simulated time, with the fake robot's trace and
    command log; returns the result, the fake robot's summary, its trace, its command log and the loop's sent CRCs."""
    loopback_dds()
    domain = free_domain()
    trace, commands = tmp_path / f"{tag}.trace.npz", tmp_path / f"{tag}.commands.npz"
    sent = SentCommands()
    extra = ["--clock=sim", f"--trace={trace}", f"--command-log={commands}", *sim_args]
    with FakeRobotProcess(domain, duration=120, extra=extra) as robot:
        opts = RunOptions(interface="lo", domain=domain, auto=True, duration=duration, command=(0.5, 0.0, 0.0),
                          gait="trot", run_root=tmp_path / tag, keyboard=False, use_remote=False, clock="sim")
        result = run_session(opts, install_signals=False, on_tick=sent.on_tick)
        stats = robot.stop()
    return result, stats, dict(np.load(trace)), dict(np.load(commands)), sent, commands


@pytest.mark.slow
def test_two_sim_time_runs_with_one_seed_are_the_same_run_over_dds(tmp_path) -> None:
    # Sensor noise, a push and LowState drops, all drawn from the fake robot's seed: the two runs must still agree
    # to the bit, in the robot's trajectory and in every LowCmd that reached its motors.
    faults = ("--seed=7", "--noise=0.01", "--drop-rate=0.05", "--fault=3.0:push:0,40,0:0.2")
    runs = [_walk(tmp_path, tag, sim_args=faults) for tag in ("a", "b")]
    (res_a, stats_a, tr_a, cmd_a, sent_a, log_a), (res_b, stats_b, tr_b, cmd_b, _, _) = runs
    assert res_a.exit_code == res_b.exit_code == 0, (res_a.reason, res_b.reason)
    assert res_a.timing["ticks"] == res_b.timing["ticks"]
    ticks = res_a.timing["ticks"]
    # Lockstep held all the way: no tick the controller was there for went ahead without its answer.
    for stats in (stats_a, stats_b):
        assert all(ms >= 2 * ticks for ms in stats.answer_timeouts_ms), stats.answer_timeouts_ms
    # After the controller has gone, the fake robot steps on each answer timeout until it is stopped: how many such
    # ticks there are depends on the wall clock, so the comparison ends where the controller's ticks end.
    assert len(tr_a["t"]) >= ticks and len(tr_b["t"]) >= ticks
    for key in ("t", "qpos", "qvel"):
        assert np.array_equal(tr_a[key][:ticks], tr_b[key][:ticks]), key
    n = min(len(cmd_a["crc"]), len(cmd_b["crc"]))
    assert n > 1000
    assert np.array_equal(cmd_a["crc"][:n], cmd_b["crc"][:n])
    assert np.array_equal(cmd_a["applied_ms"][:n], cmd_b["applied_ms"][:n])
    # It walked: the trunk went forward (qpos[0] is the free joint's x).
    assert tr_a["qpos"][ticks - 1, 0] - tr_a["qpos"][0, 0] > 0.5
    assert stats_a.fault_count("push") == 1 and stats_a.lowstate_dropped > 0
    assert stats_a.lowstate_dropped == stats_b.lowstate_dropped
    # Every policy step's targets reached the motors. (Their latency counts from the state a step was computed
    # from, so with states dropped it is that state's age; the dry-run tests assert 0 on a clean link.)
    lat = sent_a.latency(log_a, 0.002)
    assert lat.unmatched == 0 and len(lat.ticks) > 100


@pytest.mark.slow
def test_the_compiled_and_the_pure_python_parts_make_the_same_run_over_dds(tmp_path, monkeypatch) -> None:
    # The controller's wire codec, estimator update and supervisor limits compiled, then all in Python (the fake
    # robot keeps its own): the same trajectory and, frame for frame, the same LowCmds at the motors, so the two
    # write the same bytes, read the same states, estimate the same velocities and limit the same targets.
    assert compiled.WIRE is not None, compiled.describe()
    fast = _walk(tmp_path, "compiled")
    monkeypatch.setattr(compiled, "WIRE", None)
    monkeypatch.setattr(estimator, "_ESTIMATE", None)
    monkeypatch.setattr(limits, "_LIMITS", None)
    slow = _walk(tmp_path, "python")
    (res_a, _, tr_a, cmd_a, _, _), (res_b, _, tr_b, cmd_b, _, _) = fast, slow
    assert res_a.exit_code == res_b.exit_code == 0, (res_a.reason, res_b.reason)
    assert res_a.timing["wire_codec"].startswith("compiled") and res_b.timing["wire_codec"].startswith("pure Python")
    assert "\nwire codec    compiled (masq_deploy.drivers.go2._wire)\n" in LoopTiming.format_dict(res_a.timing)
    assert res_a.timing["estimator_update"] == "compiled (masq_deploy.runtime._estimate)"
    assert res_b.timing["estimator_update"].startswith("pure Python")
    assert res_a.timing["safety_limits"] == "compiled (masq_deploy.safety._limits)"
    assert res_b.timing["safety_limits"].startswith("pure Python")
    ticks = res_a.timing["ticks"]
    assert ticks == res_b.timing["ticks"]
    for key in ("t", "qpos", "qvel"):
        assert np.array_equal(tr_a[key][:ticks], tr_b[key][:ticks]), key
    n = min(len(cmd_a["crc"]), len(cmd_b["crc"]))
    assert n > 1000 and np.array_equal(cmd_a["crc"][:n], cmd_b["crc"][:n])
    assert tr_a["qpos"][ticks - 1, 0] - tr_a["qpos"][0, 0] > 0.5


@pytest.mark.slow
def test_a_controller_that_stops_answering_still_sees_sim_time_pass(tmp_path) -> None:
    loopback_dds()
    domain = free_domain()
    with FakeRobotProcess(domain, duration=30, extra=["--clock=sim", "--answer-timeout=0.02"]) as robot:
        t = SimTimeTransport(interface="lo", domain=domain, clock_timeout_s=5.0)
        t.open()
        frame = bytes(LowCmdBuffer().encode())  # all zero gains: it answers, and the motors stay passive
        clock = t.clock
        # Before the first answer the clock does not move, however long it is waited for.
        give_up = time.monotonic() + 10.0
        while not t.take_lowstate() and time.monotonic() < give_up:
            time.sleep(0.01)
        # A LowCmd stamped with the time of day (a controller in real time, or another run's) answers nothing.
        DdsTransport.write_lowcmd(t, frame)
        time.sleep(0.2)
        t.take_lowstate()
        assert clock.now() == 0.0
        for k in range(1, 6):
            t.write_lowcmd(frame)
            clock.sleep_until(k * 0.002)
            assert clock.now() == pytest.approx(k * 0.002, abs=1e-9)
        # Silent now: each tick waits 20 ms of wall time for an answer, then goes ahead without it.
        time.sleep(0.5)
        clock.sleep_until(clock.now())  # the next instant not answered yet: the newest there is by now
        moved = clock.now() - 0.010
        t.close()
        stats = robot.stop()
    assert 0.010 <= moved <= 0.060, moved
    assert stats.answer_timeouts >= 5


@pytest.mark.slow
def test_a_fake_robot_that_goes_away_ends_the_run_with_the_clock_named(tmp_path) -> None:
    loopback_dds()
    domain = free_domain()
    robot = FakeRobotProcess(domain, duration=30, extra=["--clock=sim"])

    def stop_robot_at_three_seconds(loop) -> None:
        if loop.clock.now() >= 3.0 and robot.returncode is None:
            robot.stop()

    opts = RunOptions(interface="lo", domain=domain, auto=True, duration=8.0, run_root=tmp_path, keyboard=False,
                      use_remote=False, clock="sim")
    try:
        with pytest.raises(DriverTimeoutError, match=f"no {CLOCK_TOPIC} sample .* the fake robot stopped"):
            run_session(opts, install_signals=False, on_tick=stop_robot_at_three_seconds)
    finally:
        robot.stop()
    (run_dir,) = tmp_path.iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["final_mode"] == "DAMPING" and summary["exit_code"] == 1
    assert CLOCK_TOPIC in summary["reason"]
    # The driver's damping frames went out (to nobody, here) after the fault.
    assert summary["driver"]["commands_sent"] > 1500


@pytest.mark.slow
def test_after_a_fault_on_sim_time_the_damping_frames_reach_the_fake_robots_motors(tmp_path) -> None:
    # A push past the tilt limit while trotting: every frame the loop sends from the fault on is a damping command
    # (no stiffness), each one is among the frames the fake robot's motors acted on, by its CRC, and so is the
    # driver's own damping command on the way out, the last frame the motors saw.
    damping: list[tuple[int, float]] = []
    drivers = []

    def after_the_fault(loop) -> None:
        drivers[:] = [loop.driver]
        if loop.sup.mode.value == "DAMPING":
            # The command the driver last put on the wire (its CRC names the frame).
            damping.append((loop.driver.last_crc, float(loop.driver._sent.kp.max())))

    loopback_dds()
    domain = free_domain()
    commands = tmp_path / "commands.npz"
    extra = ["--clock=sim", f"--command-log={commands}", "--fault=3.0:push:0,300,0:0.3"]
    with FakeRobotProcess(domain, duration=120, extra=extra) as robot:
        opts = RunOptions(interface="lo", domain=domain, auto=True, duration=6.0, command=(0.5, 0.0, 0.0),
                          gait="trot", run_root=tmp_path, keyboard=False, use_remote=False, clock="sim")
        result = run_session(opts, install_signals=False, on_tick=after_the_fault)
        robot.stop()
    assert result.final_mode == "DAMPING" and result.fault.kind == "tilt", result.fault
    assert damping and all(kp == 0.0 for _, kp in damping)
    applied = np.load(commands)["crc"].tolist()
    assert {crc for crc, _ in damping} <= set(applied)
    (driver,) = drivers
    assert applied[-1] == driver.last_crc and driver.stats["commands_sent"] >= len(damping) + 3


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--clock", "sim", "--answer-timeout", "0"], "--answer-timeout 0.0: expected a number of seconds > 0"),
        (["--trace", "/no/such/dir/trace.npz"], "--trace /no/such/dir/trace.npz: directory /no/such/dir does not"),
    ],
)
def test_a_bad_lockstep_flag_of_the_fake_robot_is_one_line(flags, message) -> None:
    proc = subprocess.run([sys.executable, "-m", "masq_deploy.cli", "sim", *flags], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode != 0
    assert proc.stderr.strip().count("\n") == 0 and message in proc.stderr, proc.stderr
