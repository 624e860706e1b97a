"""Fault reactions in HIL: the real run path over CycloneDDS against ``masq-deploy sim`` in another process.

Each test asserts the reaction and how fast it came. The fake robot's own clock starts when its process
does, so scheduled faults fire a few seconds in, while the robot stands or walks.
"""

from __future__ import annotations

import json
import re
import time

import pytest
from dds_helpers import (
    PATIENT,
    FakeRobotProcess,
    free_domain,
    go2_with_state_timeout,
    loopback_dds,
    on_a_quiet_host,
)

from masq_deploy.cli import main
from masq_deploy.runtime.onnx_policy import OnnxPolicy
from masq_deploy.runtime.operator import OperatorInput
from masq_deploy.runtime.session import RunOptions, run_session

pytestmark = pytest.mark.slow


def _events(run_dir) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]



def _hil(tmp_path, policy_path, *, sim_args=(), duration=8.0, robot_config=PATIENT, **kw):
    loopback_dds()
    domain = free_domain()
    with FakeRobotProcess(domain, duration=40, extra=list(sim_args)) as robot:
        opts = RunOptions(
            interface="lo",
            domain=domain,
            auto=True,
            duration=duration,
            run_root=tmp_path,
            realtime=True,
            keyboard=False,
            policy=policy_path,
        )
        result = run_session(opts, install_signals=False, robot=robot_config, **kw)
        stats = robot.stop()
    return result, stats


def _fired(stats: dict, kind: str) -> float | None:
    """When the fake robot fired its first ``kind`` fault (monotonic s), from its summary."""
    return next((t for k, t, _ in stats.get("faults_fired", []) if k == kind), None)


def _silence_ms(reason: str) -> float:
    """How long the loop had gone without a fresh state, from a state-watchdog trip's reason (ms)."""
    return float(re.search(r"for ([0-9.]+) ms", reason).group(1))


#: The state watchdog's limit in the HIL watchdog test (s): the mechanism over DDS, timed against its limit, with a
#: limit the shared test host does not reach by itself (it held a side up 20-34 ms in each of three runs of one CI
#: job). The Go2's own 20 ms is the supervisor's unit test, on a clock of the test's own.
WATCHDOG_S = 0.06


def test_state_stream_stop_damps_within_a_tick_of_the_watchdogs_limit(tmp_path, example_policy_path) -> None:
    # The real watchdog on a shared machine, timed on the loop's own clock. A run whose watchdog the host tripped
    # before the fault fired, or that it held up past what the bounds below allow for, measured the host: it is
    # run again.
    robot = go2_with_state_timeout(WATCHDOG_S)

    def attempt(i: int):
        return _hil(tmp_path / f"try{i}", example_policy_path, sim_args=["--fault", "4.5:stop_state"],
                    robot_config=robot)

    def read_after_s(result, stats) -> float:
        """How long after the fault fired the loop read its last state (s), on the one monotonic clock: the
        watchdog counts its silence from that read."""
        return result.fault.t - _silence_ms(result.fault.reason) / 1e3 - _fired(stats, "stop_state")

    def spoiled(run) -> str | None:
        result, stats = run
        trip, fired = result.fault, _fired(stats, "stop_state")
        if trip is None or trip.kind != "state_timeout":
            return None
        if fired is None:
            # The run ended on the trip, and the fake robot with it, before the fault was due.
            return f"tripped before the fault was due ({trip.reason})"
        if trip.t < fired:
            return f"tripped {(fired - trip.t) * 1e3:.1f} ms before the fault fired ({trip.reason})"
        if trip.tick_late_s > 0.01:
            return f"the tripping tick started {trip.tick_late_s * 1e3:.1f} ms late"
        # The last state went out one 2 ms tick or less before the fault, and is read within a millisecond of it on
        # a quiet host; a shared one holds up its delivery, or the fake robot before the fault, by 3-5 ms at times.
        late = read_after_s(result, stats)
        if abs(late) > 0.01:
            return f"the last state was read {late * 1e3:+.1f} ms from the fault"
        return None

    result, stats = on_a_quiet_host(attempt, spoiled, attempts=4)
    assert result.final_mode == "DAMPING" and result.exit_code == 1
    assert result.fault is not None and result.fault.kind == "state_timeout", result.fault
    ev = next(e for e in _events(result.run_dir) if e["kind"] == "state_timeout")
    # The first 2 ms tick past the limit trips: the silence is the limit, plus at most that tick's period and how
    # late it started. The reason gives the silence to 0.1 ms (60.04 ms reads 60.0).
    silence_ms = _silence_ms(ev["reason"])
    assert silence_ms == _silence_ms(result.fault.reason)
    late_ms = result.fault.tick_late_s * 1e3
    assert WATCHDOG_S * 1e3 <= silence_ms <= WATCHDOG_S * 1e3 + 2.0 + late_ms + 0.1, (ev, late_ms)
    # The silence is the fault's: the fake robot withheld states, and the run kept (above) read its last state
    # within 10 ms of the fault. So from the fault to the damping took the limit, give or take that and a tick.
    assert stats["lowstate_withheld"] > 0


def test_push_past_the_tilt_limit_damps(tmp_path, example_policy_path) -> None:
    result, _ = _hil(tmp_path, example_policy_path, sim_args=["--fault", "4.5:push:0,200,0:0.6"])
    kinds = [e["kind"] for e in _events(result.run_dir)]
    assert "tilt" in kinds and result.final_mode == "DAMPING", _events(result.run_dir)


def test_nan_action_damps_on_that_tick_over_dds(tmp_path, example_policy_path) -> None:
    inner = OnnxPolicy.load(example_policy_path)

    class NanAt20:
        contract = inner.contract
        steps = 0

        def reset(self) -> None:
            inner.reset()

        def step(self, obs):
            self.steps += 1
            act = inner.step(obs)
            if self.steps == 20:
                act = act.copy()
                act[0, 0] = float("nan")
            return act

    probe = NanAt20()
    seen = {}

    def on_tick(loop) -> None:
        # The end of every tick before the one that took the 20th step, then the end of that tick.
        if probe.steps < 20:
            seen["before"] = loop.clock.now()
        elif "mode" not in seen:
            seen["mode"], seen["t"] = loop.sup.mode.value, loop.clock.now()

    result, stats = _hil(tmp_path, None, policy=probe, on_tick=on_tick)
    assert seen["mode"] == "DAMPING"
    ev = next(e for e in _events(result.run_dir) if e["kind"] == "policy_nan")
    # The fault is stamped with its tick's start: after the tick before it ended, before its own tick ended
    # (events.jsonl keeps microseconds).
    assert seen["before"] - 1e-6 < ev["t"] <= seen["t"] + 1e-6, (seen, ev)
    assert stats.get("lowcmd_bad_crc", 0) == 0


def test_estop_damps_on_the_next_tick_over_dds(tmp_path, example_policy_path) -> None:
    op = OperatorInput()
    seen = {}

    def on_tick(loop) -> None:
        if loop.sup.mode.value == "POLICY" and "at" not in seen:
            seen["at"] = loop.tick_count
            op.estop("test e-stop")
        elif "at" in seen and "damped" not in seen and loop.sup.mode.value == "DAMPING":
            seen["damped"] = loop.tick_count

    result, _ = _hil(tmp_path, example_policy_path, operator=op, on_tick=on_tick)
    assert seen["damped"] == seen["at"] + 1 and result.final_mode == "DAMPING"


def test_target_beyond_joint_limit_is_clamped_and_counted_over_dds(tmp_path, example_policy_path) -> None:
    inner = OnnxPolicy.load(example_policy_path)

    class Huge:
        contract = inner.contract

        def reset(self) -> None:
            inner.reset()

        def step(self, obs):
            act = inner.step(obs).copy()
            act[:, 1] = 40.0  # thigh targets ~10 rad past the default pose
            return act

    result, _ = _hil(tmp_path, None, policy=Huge(), duration=6.0)
    assert result.counts.get("joint_limit", 0) > 0


def test_operator_link_lost_zeroes_velocity_within_0_6_s_over_dds(tmp_path, example_policy_path) -> None:
    op = OperatorInput(streaming=True)
    log = {}

    def on_tick(loop) -> None:
        now = loop.clock.now()
        if loop.sup.mode.value != "POLICY":
            op.heartbeat(now)
            return
        log.setdefault("t0", now)
        if now - log["t0"] < 0.5:
            op.set_velocity(0.3, 0.0, 0.0, now=now)
            log["last"] = now
        elif "zero" not in log and loop.commands.get("lin_vel_x") == 0.0:
            log["zero"] = now

    result, _ = _hil(tmp_path, example_policy_path, operator=op, on_tick=on_tick)
    assert log["zero"] - log["last"] <= 0.6
    assert result.counts.get("operator_lost", 0) >= 1


def test_joint_out_of_limits_at_startup_is_refused(tmp_path, example_policy_path, capsys) -> None:
    loopback_dds()
    t0 = time.monotonic()
    code = main(
        [
            "dry-run",
            "--policy",
            str(example_policy_path),
            "--auto",
            "--duration",
            "5",
            "--runs",
            str(tmp_path),
            "--no-rt",
            "--sim-arg=--encoder-offset=0:1.5",
        ]
    )
    err = capsys.readouterr().err
    assert code == 1
    assert "startup check: joint FR_hip_joint reads" in err and "outside its limits" in err
    assert time.monotonic() - t0 < 15
