"""The policy on a thread of its own: the real loop, supervisor, ONNX policy and MuJoCo physics in lockstep.

On a simulated clock the loop waits for the thread, so a run does not depend on how fast the host is; on a wall clock
it never waits: late actions leave the previous targets in place, and a step still out when the next is due damps.
The wall clock here is a fake one that says it is the wall clock, and the policy's steps are held at a gate the test
opens, so each case plays out tick for tick the same on any host.
"""

from __future__ import annotations

import json
import random
import threading
import time

import numpy as np
import pytest

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.mujoco_sim.driver import SimDriver
from masq_deploy.runtime.clock import FakeClock
from masq_deploy.runtime.onnx_policy import OnnxPolicy
from masq_deploy.runtime.policy_thread import PolicyThread
from masq_deploy.runtime.session import RunOptions, run_session

ROBOT = load_robot_config("go2")


class WallFake(FakeClock):
    """A fake clock the loop takes for the wall clock: it never waits for the policy thread on it."""

    wall = True


class GatedPolicy:
    """A real OnnxPolicy whose steps from ``gate_from`` on wait at a gate; can sleep or raise on a step."""

    def __init__(self, inner: OnnxPolicy, *, gate_from: int | None = None, raise_at: int | None = None,
                 jitter_s: float = 0.0, seed: int = 0) -> None:
        self.inner, self.contract = inner, inner.contract
        self.gate_from, self.raise_at, self.jitter_s = gate_from, raise_at, jitter_s
        self.gate = threading.Event()
        self.steps = 0
        self.threads: set[str] = set()
        self._rng = random.Random(seed)

    def reset(self) -> None:
        self.inner.reset()

    def step(self, obs: np.ndarray) -> np.ndarray:
        self.steps += 1
        self.threads.add(threading.current_thread().name)
        if self.gate_from is not None and self.steps >= self.gate_from:
            assert self.gate.wait(10.0), "the test never opened the gate"
        if self.jitter_s:
            time.sleep(self._rng.uniform(0.0, self.jitter_s))
        if self.steps == self.raise_at:
            raise RuntimeError("a step that fails")
        return self.inner.step(obs)


def _run(policy, tmp_path, clock, *, on_tick=None, duration=3.0, policy_thread=True):
    driver = SimDriver(ROBOT, clock=clock.now)
    opts = RunOptions(auto=True, duration=duration, run_root=tmp_path, realtime=False, keyboard=False,
                      policy_thread=policy_thread)
    return run_session(opts, driver=driver, clock=clock, install_signals=False, on_tick=on_tick, policy=policy), driver


def _events(result, kind: str) -> list[dict]:
    lines = (result.run_dir / "events.jsonl").read_text().splitlines()
    return [e for e in map(json.loads, lines) if e["kind"] == kind]


def test_the_actions_go_out_one_tick_after_their_observation(example_policy_path, tmp_path) -> None:
    policy = GatedPolicy(OnnxPolicy.load(example_policy_path))
    applied: list[int] = []  # ticks whose targets came from a new step

    def on_tick(loop) -> None:
        if loop.stepped:
            applied.append(loop.tick_count)

    result, _ = _run(policy, tmp_path, FakeClock(50.0), on_tick=on_tick)
    assert result.exit_code == 0 and result.final_mode == "PASSIVE", result.reason
    po = result.timing["policy"]
    assert {k: po[k] for k in ("steps", "thread", "late_steps", "late_ticks")} == {
        "steps": len(applied), "thread": True, "late_steps": 0, "late_ticks": 0}
    # The wall time of a step on the thread, over every step but the first (inline).
    assert 0.0 < po["thread_step_us"]["p50"] <= po["thread_step_us"]["p99"] <= po["thread_step_us"]["max"]
    # The first step runs on the control thread, so the supervisor has a target on the tick POLICY begins; from the
    # second on, each step is handed over on its tick and its targets go out on the next.
    gaps = np.diff(applied)
    assert len(applied) > 50 and gaps[0] == 11 and set(gaps[1:].tolist()) == {10}, gaps[:5]
    assert "masq-policy" in policy.threads and "MainThread" in policy.threads


def test_a_lockstep_run_is_the_same_however_long_the_steps_take(example_policy_path, tmp_path) -> None:
    sent = []
    for i, jitter in enumerate((0.0, 0.004)):  # up to two whole ticks of wall time per step, at random
        policy = GatedPolicy(OnnxPolicy.load(example_policy_path), jitter_s=jitter, seed=i)
        cmds: list[np.ndarray] = []
        result, _ = _run(policy, tmp_path / str(i), FakeClock(50.0), duration=2.0,
                         on_tick=lambda loop, out=cmds: out.append(loop.driver._sent.q.copy()))
        assert result.exit_code == 0, result.reason
        assert result.timing["policy"]["late_steps"] == 0
        sent.append(np.array(cmds))
    assert sent[0].shape == sent[1].shape and np.array_equal(sent[0], sent[1])


def test_late_actions_hold_the_previous_targets_on_a_wall_clock(example_policy_path, tmp_path) -> None:
    policy = GatedPolicy(OnnxPolicy.load(example_policy_path), gate_from=3)
    policy.gate.set()
    seen: dict = {}

    def on_tick(loop) -> None:
        w = loop.worker
        gated = "held" in seen and "open" not in seen
        if not gated:
            assert w.wait(5.0)  # each step back before the next tick, as a fast computer would have it
        if "held" not in seen and loop.sup.mode.value == "POLICY" and loop.policy_steps == 2 and policy.steps == 2:
            policy.gate.clear()  # the third step will wait at the gate
            seen["held"] = loop.q_policy.copy()
        elif "held" in seen and "open" not in seen and w.busy:
            seen.setdefault("out_from", loop.tick_count)
            assert np.array_equal(loop.q_policy, seen["held"]), "a late step must leave the targets as they were"
            if loop.tick_count - seen["out_from"] == 4:
                seen["open"] = loop.tick_count
                policy.gate.set()
                assert w.wait(5.0)  # back before the next tick, so the case plays out the same on any host
        elif "open" in seen and "applied" not in seen and loop.stepped:
            seen["applied"] = loop.tick_count

    result, _ = _run(policy, tmp_path, WallFake(50.0), on_tick=on_tick)
    assert result.exit_code == 0 and result.final_mode == "PASSIVE", result.reason
    # Handed over on out_from; not back on out_from + 1 .. out_from + 4; taken on the tick after the gate opened.
    assert seen["applied"] == seen["open"] + 1
    assert result.timing["policy"]["late_steps"] == 1 and result.timing["policy"]["late_ticks"] == 4
    assert len(_events(result, "policy_late")) == 1 and not _events(result, "policy_stall")


def test_a_step_not_back_within_the_state_timeout_damps(example_policy_path, tmp_path) -> None:
    policy = GatedPolicy(OnnxPolicy.load(example_policy_path), gate_from=4)
    modes: list[str] = []
    handed: list[int] = []  # the ticks a step was handed to the thread on
    was_pending = [False]

    def on_tick(loop) -> None:
        modes.append(loop.sup.mode.value)
        pending = loop.worker.pending
        if pending and not was_pending[0]:
            handed.append(loop.tick_count)
        was_pending[0] = pending
        if loop.sup.mode.value == "DAMPING":
            policy.gate.set()  # let the thread finish, so the run can close it
        elif len(handed) < 3:
            assert loop.worker.wait(5.0)  # the steps before the gate are back before the next tick

    result, driver = _run(policy, tmp_path, WallFake(50.0), on_tick=on_tick)
    assert result.exit_code == 1 and result.final_mode == "DAMPING"
    assert result.fault.kind == "policy_stall", result.fault
    assert "limit 20 ms" in result.fault.reason, result.fault
    # The 4th step (the 3rd handed over) waits at the gate. The 5th falls due 20 ms later, not yet past the Go2's
    # 20 ms state timeout: it is skipped and the 4th's targets hold. The tick after, the 4th is 22 ms out: DAMPING,
    # straight from POLICY, and the motors got damping from that tick on.
    first = modes.index("DAMPING")
    assert first == handed[2] + 11, (handed, first)
    assert modes[first - 1] == "POLICY" and set(modes[first:]) == {"DAMPING"}
    assert result.timing["policy"]["skipped_steps"] == 1
    assert driver._sent.kp.max() == 0.0


def test_a_step_that_raises_on_the_thread_damps(example_policy_path, tmp_path) -> None:
    policy = GatedPolicy(OnnxPolicy.load(example_policy_path), raise_at=6)
    result, _ = _run(policy, tmp_path, FakeClock(50.0))
    assert result.exit_code == 1 and result.final_mode == "DAMPING"
    assert result.fault.kind == "policy_nan", result.fault


def test_the_thread_takes_one_step_at_a_time(example_policy_path) -> None:
    policy = GatedPolicy(OnnxPolicy.load(example_policy_path), gate_from=1)
    w = PolicyThread(policy).start()
    try:
        obs = np.zeros((policy.contract.num_agents, policy.contract.obs_dim), np.float32)
        assert w.poll() is None and not w.busy
        w.submit(obs)
        assert w.busy and w.pending and w.poll() is None
        with pytest.raises(RuntimeError, match="still in flight"):
            w.submit(obs)
        policy.gate.set()
        assert w.wait(5.0) and not w.busy
        actions = w.poll()
        assert actions is not None and actions.shape == (policy.contract.num_agents, policy.contract.act_dim)
        assert w.poll() is None and not w.pending  # taken once
        w.submit(obs)
        assert w.wait(5.0)
        w.discard()
        assert w.poll() is None and w.steps == 2
    finally:
        w.close()
    assert not w._thread.is_alive()


def test_the_thread_asks_for_its_own_real_time_priority(example_policy_path, caplog) -> None:
    import os

    from masq_deploy.runtime.policy_thread import POLICY_PRIORITY

    policy = GatedPolicy(OnnxPolicy.load(example_policy_path))
    w = PolicyThread(policy, priority=POLICY_PRIORITY).start()
    try:
        w.submit(np.zeros((policy.contract.num_agents, policy.contract.obs_dim), np.float32))
        assert w.wait(5.0)
        tid = w._thread.native_id
        if any("real-time priority not permitted" in r.getMessage() for r in caplog.records):
            assert os.sched_getscheduler(tid) != os.SCHED_FIFO  # refused, said so, and runs on
        else:
            assert os.sched_getscheduler(tid) == os.SCHED_FIFO
            assert os.sched_getparam(tid).sched_priority == POLICY_PRIORITY == 49
        # The thread that started it keeps its own scheduler.
        assert os.sched_getscheduler(0) != os.SCHED_FIFO
    finally:
        w.close()


def test_a_close_ends_the_thread_whether_or_not_a_handed_over_step_was_picked_up(example_policy_path) -> None:
    policy = OnnxPolicy.load(example_policy_path)
    obs = np.zeros((policy.contract.num_agents, policy.contract.obs_dim), np.float32)
    # Not picked up: the thread never started, so the hand-over's lock is still released when close comes.
    idle = PolicyThread(policy)
    idle.submit(obs)
    idle.close(timeout_s=1.0)
    idle.close(timeout_s=1.0)
    # Picked up and done, then another handed over and closed at once.
    worker = PolicyThread(policy).start()
    worker.submit(obs)
    assert worker.wait(5.0) and worker.poll() is not None
    worker.submit(obs)
    worker.close(timeout_s=5.0)
    assert not worker._thread.is_alive()
    worker.close(timeout_s=1.0)
