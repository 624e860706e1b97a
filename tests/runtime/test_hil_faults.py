"""Fault reactions in HIL: the real run path over CycloneDDS against ``masq-deploy sim`` in another process.

Both sides run on the fake robot's simulated clock (lockstep), which starts at the controller's first command
(activation): a fault scheduled at 4.5 s fires 4.5 s of simulated time into the session, while the robot walks,
however long the host took to start either process. Each test asserts the reaction and exactly how fast it came:
on simulated time a host that holds either side up stops the clock for both.
"""

from __future__ import annotations

import json

import pytest
from dds_helpers import FakeRobotProcess, free_domain, loopback_dds

from masq_deploy.cli import main
from masq_deploy.config import load_robot_config
from masq_deploy.drivers.go2.go2 import Go2Driver
from masq_deploy.drivers.mujoco_sim.command_latency import load_command_log
from masq_deploy.runtime.onnx_policy import OnnxPolicy
from masq_deploy.runtime.operator import OperatorInput
from masq_deploy.runtime.session import RunOptions, run_session

pytestmark = pytest.mark.slow

ROBOT = load_robot_config("go2")
#: The Go2's command period (s): one tick of the simulated clock.
TICK_S = 1.0 / ROBOT.rates.command_hz


def _events(run_dir) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]


def _hil(tmp_path, policy_path, *, sim_args=(), duration=8.0, **kw):
    """A session with the Go2's own config (its 20 ms state watchdog) against a fresh fake robot, on its clock."""
    loopback_dds()
    domain = free_domain()
    # The bound is wall time, which a simulated run on a busy host exceeds by any factor: generous.
    with FakeRobotProcess(domain, duration=120, extra=list(sim_args)) as robot:
        opts = RunOptions(
            interface="lo",
            domain=domain,
            auto=True,
            duration=duration,
            run_root=tmp_path,
            realtime=False,
            keyboard=False,
            policy=policy_path,
            clock="sim",
        )
        result = run_session(opts, install_signals=False, **kw)
        stats = robot.stop()
    return result, stats


def _fired(stats: dict, kind: str) -> float | None:
    """The simulator time (s) at which the fake robot fired its first ``kind`` fault, from its summary: the loop's
    clock on simulated time."""
    return next((sim_t for k, _, sim_t in stats.faults_fired if k == kind), None)


def test_state_stream_stop_damps_on_the_first_tick_past_the_watchdogs_limit(tmp_path, example_policy_path) -> None:
    limit_s = ROBOT.safety.state_timeout_s
    result, stats = _hil(tmp_path, example_policy_path, sim_args=["--fault", "4.5:stop_state"])
    assert result.final_mode == "DAMPING" and result.exit_code == 1
    assert result.fault is not None and result.fault.kind == "state_timeout", result.fault
    # The fault fires as the tick at its instant begins, before that tick's state goes out: the last state the loop
    # read is the one of the fault's instant. The supervisor trips when a state is older than the limit
    # (state_age > 20 ms); ages are whole 2 ms ticks, and the one that reads exactly 20 ms is computed from two
    # simulator times in float, 0.020000000000000462 s after 4.5 s: that tick is past the limit, and it trips.
    fired = _fired(stats, "stop_state")
    assert fired is not None, stats.faults_fired
    assert fired == pytest.approx(4.5, abs=1e-9), stats.faults_fired
    silence_s = round(limit_s / TICK_S) * TICK_S
    assert result.fault.t - fired == pytest.approx(silence_s, abs=1e-6), (result.fault, fired)
    assert result.fault.tick_late_s == pytest.approx(0.0, abs=1e-9), result.fault
    ev = next(e for e in _events(result.run_dir) if e["kind"] == "state_timeout")
    # The reason gives the silence to 0.1 ms, and no tick of a simulated clock starts late.
    assert ev["reason"] == f"no fresh LowState for {silence_s * 1e3:.1f} ms (limit {limit_s * 1e3:.0f} ms)", ev
    assert ev["reason"] == result.fault.reason
    assert stats.lowstate_withheld > 0


def test_push_past_the_tilt_limit_damps(tmp_path, example_policy_path) -> None:
    result, _ = _hil(tmp_path, example_policy_path, sim_args=["--fault", "4.5:push:0,200,0:0.6"])
    kinds = [e["kind"] for e in _events(result.run_dir)]
    assert "tilt" in kinds and result.final_mode == "DAMPING", _events(result.run_dir)
    # The push, and nothing the host did, ended the run: the tilt latched DAMPING, not the state watchdog.
    assert result.fault is not None and result.fault.kind == "tilt", result.fault


def test_nan_action_damps_on_the_tick_it_comes_back_over_dds(tmp_path, example_policy_path) -> None:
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
    ticks: dict[int, tuple[str, float, int]] = {}  # tick -> (mode, the loop's instant, steps applied so far)

    def on_tick(loop) -> None:
        ticks[loop.tick_count] = (loop.sup.mode.value, loop.clock.now(), loop.policy_steps)

    log_path = tmp_path / "applied.npz"
    result, stats = _hil(tmp_path, None, policy=probe, on_tick=on_tick, sim_args=[f"--command-log={log_path}"])
    # The 19th step's targets went out on tick t19; the 20th, a policy period later (handed to the policy thread one
    # tick before, as a run steps it), came back NaN: DAMPING on that tick, POLICY on the one before.
    t19 = min(k for k, (_, _, n) in ticks.items() if n == 19)
    due = t19 + round(probe.contract.policy.dt / TICK_S)
    assert [ticks[k][0] for k in (due - 1, due)] == ["POLICY", "DAMPING"]
    ev = next(e for e in _events(result.run_dir) if e["kind"] == "policy_nan")
    # The fault is stamped with its tick's instant, which is the loop's clock for the whole of a tick on simulated
    # time: one tick after the one before it (events.jsonl keeps microseconds).
    assert ev["t"] == pytest.approx(ticks[due][1], abs=1e-6), (ticks[due], ev)
    assert ticks[due][1] - ticks[due - 1][1] == pytest.approx(TICK_S, abs=1e-9)
    assert stats.lowcmd_bad_crc == 0
    # What the fake robot's motors acted on, from its own log of the frames that reached them (by CRC): the walking
    # targets up to the fault's instant, and from that instant to the end of the run only the damping frame
    # (kp 0, the config's damping kd, nothing measured in it), the one the driver's watchdog would send.
    applied = load_command_log(log_path)
    damping_crc = Go2Driver(ROBOT).watchdog_crc
    fault_ms = round(ticks[due][1] * 1e3)
    before = applied.crc[applied.applied_ms < fault_ms]
    after = applied.crc[applied.applied_ms >= fault_ms]
    assert before.size > 100 and damping_crc not in before.tolist()
    assert after.size >= 1 and set(after.tolist()) == {damping_crc}, (after[:5], damping_crc)
    assert applied.applied_ms[applied.applied_ms >= fault_ms][0] == fault_ms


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


def test_operator_link_lost_zeroes_velocity_at_the_first_policy_step_past_the_timeout_over_dds(
    tmp_path, example_policy_path
) -> None:
    op = OperatorInput(streaming=True)
    log = {}

    def on_tick(loop) -> None:
        now, k = loop.clock.now(), loop.tick_count
        if loop.sup.mode.value != "POLICY":
            op.heartbeat(now)
            return
        log.setdefault("k0", k)
        # The operator speaks for the first 250 ticks (0.5 s) of POLICY, then falls silent.
        if k - log["k0"] < 250:
            op.set_velocity(0.3, 0.0, 0.0, now=now)
            log["last"], log["k_last"] = now, k
        elif "zero" not in log and loop.commands.get("lin_vel_x") == 0.0:
            log["zero"], log["k_zero"] = now, k

    result, _ = _hil(tmp_path, example_policy_path, operator=op, on_tick=on_tick)
    timeout_s = ROBOT.safety.operator_timeout_s
    # The last message went out on tick k0 + 249. The link is lost on the first tick more than the 0.5 s timeout
    # after it, 251 ticks later (k0 + 500; at exactly 0.5 s, k0 + 499, float rounding may already call it lost).
    # The velocity command changes only at policy steps, every 10th tick from POLICY entry at k0: k0 + 500 is one,
    # so the zero command comes exactly 251 ticks after the last message either way.
    lost_after = int(timeout_s / TICK_S + 1e-9) + 1
    assert log["k_zero"] - log["k_last"] == lost_after, log
    assert log["zero"] - log["last"] == pytest.approx(lost_after * TICK_S, abs=1e-6), log
    assert result.counts.get("operator_lost", 0) == 1, result.counts


def test_joint_out_of_limits_at_startup_is_refused(tmp_path, example_policy_path, capsys) -> None:
    loopback_dds()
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
    out, err = capsys.readouterr()
    assert code == 1
    assert "startup check: joint FR_hip_joint reads" in err and "outside its limits" in err
    # Refused before the first command: the fake robot took no LowCmd, so its simulated clock never started.
    # The fake robot's exit line names only the counters that moved.
    line = next(line for line in out.splitlines() if "sim: stopped" in line)
    assert '"ticks"' not in line and '"lowcmd_received"' not in line, line
