"""Fail-safe exits on the lockstep rig: a hung tick, a stop out of POLICY, a cleanup step that fails."""

from __future__ import annotations

import json

import numpy as np
import pytest

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.mujoco_sim.driver import SimDriver
from masq_deploy.runtime.clock import FakeClock
from masq_deploy.runtime.onnx_policy import OnnxPolicy
from masq_deploy.runtime.operator import OperatorInput
from masq_deploy.runtime.session import DEFAULT_POLICY, RunOptions, run_session

ROBOT = load_robot_config("go2")
PERIOD = 1.0 / ROBOT.rates.command_hz


def _run(tmp_path, *, driver=None, clock=None, duration=5.0, operator=None, on_tick=None, auto=True, **kw):
    clock = clock or FakeClock(100.0)
    driver = driver or SimDriver(ROBOT, clock=clock.now)
    opts = RunOptions(auto=auto, duration=duration, run_root=tmp_path, realtime=False, keyboard=False, **kw)
    return run_session(
        opts,
        driver=driver,
        clock=clock,
        install_signals=False,
        operator=operator,
        on_tick=on_tick,
        policy=OnnxPolicy.load(DEFAULT_POLICY),
    )


def _events(run_dir) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]


def test_a_tick_that_hangs_longer_than_the_state_timeout_damps_on_the_next_tick(tmp_path) -> None:
    clock = FakeClock(100.0)
    seen: dict[str, int] = {}

    def on_tick(loop) -> None:
        if loop.sup.mode.value == "POLICY" and "hung" not in seen:
            # This tick takes 100 ms: the read that follows brings a fresh state, so only the gap can tell.
            clock.advance(0.1)
            seen["hung"] = loop.tick_count
        elif "hung" in seen and "damped" not in seen and loop.sup.mode.value == "DAMPING":
            seen["damped"] = loop.tick_count

    result = _run(tmp_path, clock=clock, on_tick=on_tick)
    assert seen["damped"] == seen["hung"] + 1, seen
    assert result.fault.kind == "loop_stall" and "since the previous tick began" in result.fault.reason
    assert result.exit_code == 1 and result.final_mode == "DAMPING"


def test_a_duration_without_auto_halts_the_walk_before_it_sits(tmp_path) -> None:
    op = OperatorInput()
    vx: list[float] = []

    def on_tick(loop) -> None:
        mode = loop.sup.mode.value
        if mode == "PASSIVE" and loop.tick_count == 1:
            op.request("stand", "test")
        elif mode == "STAND" and loop.sup.interpolation_done() and not loop.stopping:
            op.set_velocity(0.8, 0.0, 0.0)
            op.request("policy", "test")
        elif mode == "POLICY":
            vx.append(loop.commands.velocity()[0])

    result = _run(tmp_path, auto=False, duration=6.0, operator=op, on_tick=on_tick)
    assert result.exit_code == 0 and result.final_mode == "PASSIVE", result.reason
    events = _events(result.run_dir)
    stopping = next(e for e in events if e["kind"] == "stopping")
    to_sit = next(e for e in events if e["reason"].startswith("POLICY -> SIT"))
    assert "duration reached" in stopping["reason"] and to_sit["t"] - stopping["t"] == pytest.approx(1.0, abs=PERIOD)
    v = np.array(vx)
    n_halt = round(1.0 / PERIOD)
    # The operator still asks for 0.8 m/s: the last second of POLICY is at zero all the same.
    assert v.max() == pytest.approx(0.8) and np.all(v[-n_halt + 10:] == 0.0)


def test_a_stop_from_stand_sits_at_once(tmp_path) -> None:
    seen: dict[str, float] = {}

    def on_tick(loop) -> None:
        if loop.sup.mode.value == "STAND" and loop.sup.interpolation_done() and "asked" not in seen:
            loop.soft_stop("test stop")
            seen["asked"] = loop.tick_count

    result = _run(tmp_path, auto=False, duration=None, on_tick=on_tick, operator=_standing_operator())
    assert result.final_mode == "PASSIVE" and result.counts.get("stopping", 0) == 0
    assert [f"{e['from']} -> {e['to']}" for e in _events(result.run_dir) if e["kind"] == "transition"][-2:] == [
        "STAND -> SIT",
        "SIT -> PASSIVE",
    ]


def _standing_operator() -> OperatorInput:
    op = OperatorInput()
    op.request("stand", "test")
    return op


class _FailingShutdown(SimDriver):
    """A link whose deactivation fails (a DDS error at the worst moment)."""

    def _on_deactivate(self) -> None:
        super()._on_deactivate()
        raise RuntimeError("the link broke while damping")


def test_a_failing_cleanup_step_skips_none_after_it_and_fails_the_run(tmp_path) -> None:
    clock = FakeClock(100.0)
    result = _run(tmp_path, clock=clock, driver=_FailingShutdown(ROBOT, clock=clock.now), duration=3.0)
    for name in ("timing.json", "summary.json"):
        assert (result.run_dir / name).exists(), name
    summary = json.loads((result.run_dir / "summary.json").read_text())
    assert result.exit_code == 1 and summary["exit_code"] == 1
    assert "cleanup failed: damp and close the robot link" in summary["reason"]
