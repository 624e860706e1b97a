"""The control loop and a whole run in lockstep: the real loop, supervisor, estimator, ONNX policy and
MuJoCo physics, with a fake clock so each test runs faster than real time and deterministically."""

from __future__ import annotations

import json

import numpy as np
import pytest

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.mujoco_sim.driver import SimDriver
from masq_deploy.errors import SafetyError
from masq_deploy.runtime.clock import FakeClock
from masq_deploy.runtime.onnx_policy import OnnxPolicy
from masq_deploy.runtime.operator import OperatorInput
from masq_deploy.runtime.session import RunOptions, preflight, run_session
from masq_deploy.runtime.timing import LoopTiming

ROBOT = load_robot_config("go2")
PERIOD = 1.0 / ROBOT.rates.command_hz


class ProbePolicy:
    """Wraps a real OnnxPolicy: counts steps and resets, and can turn one step's action into NaN."""

    def __init__(self, inner: OnnxPolicy, nan_at_step: int | None = None, scale: float = 1.0) -> None:
        self.inner, self.contract = inner, inner.contract
        self.steps = 0
        self.resets = 0
        self.nan_at_step = nan_at_step
        self.scale = scale

    def reset(self) -> None:
        self.resets += 1
        self.inner.reset()

    def step(self, obs: np.ndarray) -> np.ndarray:
        self.steps += 1
        act = self.inner.step(obs) * self.scale
        if self.steps == self.nan_at_step:
            act = act.copy()
            act[1, 1] = np.nan
        return act


def _run(policy, tmp_path, *, duration=5.0, operator=None, on_tick=None, auto=True, **kw):
    clock = FakeClock(100.0)
    driver = SimDriver(ROBOT, clock=clock.now)
    opts = RunOptions(auto=auto, duration=duration, run_root=tmp_path, realtime=False, keyboard=False, **kw)
    result = run_session(
        opts, driver=driver, clock=clock, install_signals=False, operator=operator, on_tick=on_tick, policy=policy
    )
    return result, driver


def _transitions(run_dir) -> list[str]:
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    return [f"{e['from']} -> {e['to']}" for e in events if e["kind"] == "transition"]


def test_auto_run_stands_enters_policy_sits_and_exits_clean(example_policy_path, tmp_path) -> None:
    policy = ProbePolicy(OnnxPolicy.load(example_policy_path))
    result, driver = _run(policy, tmp_path, duration=4.0)
    assert result.exit_code == 0 and result.final_mode == "PASSIVE", result.reason
    assert _transitions(result.run_dir) == ["PASSIVE -> STAND", "STAND -> POLICY", "POLICY -> SIT", "SIT -> PASSIVE"]
    for name in ("config.json", "contract.json", "events.jsonl", "timing.json", "summary.json"):
        assert (result.run_dir / name).exists(), name
    assert result.timing["ticks"] > 2000 and "policy" in result.timing["sections"]
    # In lockstep every tick brings the state the physics just stepped to: none is missed.
    states = result.timing["states"]
    assert states == {"used": result.timing["ticks"], "late": 0, "unseen": 0, "imu_skipped": 0}
    saved = json.loads((result.run_dir / "timing.json").read_text())["states"]
    assert saved == states and f"states        {states['used']} used, 0 after a missed sample" in (
        LoopTiming.format_dict(result.timing))
    # the policy ran at the contract's rate: one step per 10 ticks during the ~2 s in POLICY and the 1 s stop
    assert 130 <= policy.steps <= 160 and policy.resets == 1
    assert driver.lifecycle.value == "finalized"


def test_an_auto_run_stops_walking_before_it_sits(tmp_path) -> None:
    from masq_deploy.runtime.session import DEFAULT_POLICY

    seen: list[float] = []  # the commanded vx of each tick in POLICY

    def on_tick(loop) -> None:
        if loop.sup.mode.value == "POLICY":
            seen.append(loop.commands.velocity()[0])

    # Sitting straight out of a 0.8 m/s trot can throw the robot over (a 10 s profile at 0.8 m/s with the heading
    # hold did: tilt, DAMPING); after a 1 s stop it sits.
    result, _ = _run(OnnxPolicy.load(DEFAULT_POLICY), tmp_path, duration=9.0, command=(0.8, 0.0, 0.0),
                     on_tick=on_tick)
    assert result.exit_code == 0 and result.final_mode == "PASSIVE", result.reason
    vx = np.array(seen)
    assert vx.max() == pytest.approx(0.8)
    # The last second of POLICY is spent at zero velocity.
    assert np.all(vx[-round(1.0 / PERIOD) + 10:] == 0.0) and vx[-round(1.0 / PERIOD) - 10] == pytest.approx(0.8)


def test_a_profiles_first_segment_drives_the_policys_first_step(tmp_path) -> None:
    from masq_deploy.runtime.session import DEFAULT_POLICY

    profile = tmp_path / "p.toml"
    profile.write_text('[[segment]]\nduration = 1.0\ngait = "bound"\nvelocity = [0.3, 0.0, 0.0]\n'
                       '[[segment]]\nduration = 1.0\ngait = "pace"\nvelocity = [0.0, 0.2, 0.0]\n')
    steps: list[tuple[str, float, float]] = []  # (gait, commanded vx, commanded vy) of each policy step

    def on_tick(loop) -> None:
        if loop.sup.mode.value == "POLICY" and loop.stepped:
            vx, vy, _ = loop.commands.velocity()
            steps.append((loop.gait.gait, vx, vy))

    result, _ = _run(OnnxPolicy.load(DEFAULT_POLICY), tmp_path, duration=None, profile=profile, on_tick=on_tick)
    assert result.exit_code == 0 and result.final_mode == "PASSIVE", result.reason
    # The loop starts on the contract's first gait at rest; the autopilot must not leave the first step there.
    assert steps[0] == ("bound", pytest.approx(0.3), 0.0)
    assert ("pace", 0.0, pytest.approx(0.2)) in steps


def test_a_command_beyond_the_policys_range_is_clipped_with_one_warning(tmp_path,
                                                                        caplog: pytest.LogCaptureFixture) -> None:
    from masq_deploy.runtime.session import DEFAULT_POLICY

    policy = OnnxPolicy.load(DEFAULT_POLICY)
    c = policy.contract.commands
    # The bundled policy's contract carries the ranges it was trained on, narrower than the layout's defaults.
    assert (c.min[c.names.index("lin_vel_x")], c.max[c.names.index("lin_vel_x")]) == (-0.5, 1.0)
    operator = OperatorInput()
    seen: list[tuple[float, float]] = []  # (operator's vx, commanded vx) in POLICY

    def on_tick(loop) -> None:
        if loop.sup.mode.value == "POLICY":
            # The autopilot asks 1.2 m/s; after 1 s of it 0.5 m/s, then from 1.5 s 1.4 m/s and -0.9 m/s sideways:
            # two excursions, the second with two commands out of range.
            t = len(seen) * PERIOD
            if 1.0 <= t < 1.5:
                operator.set_velocity(0.5, 0.0, 0.0)
            elif 1.5 <= t < 2.0:
                operator.set_velocity(1.4, -0.9, 0.0)
            seen.append(loop.commands.velocity()[:2])

    with caplog.at_level("WARNING", logger="masq_deploy.runtime.loop"):
        result, _ = _run(policy, tmp_path, duration=6.0, operator=operator, on_tick=on_tick,
                         command=(1.2, 0.0, 0.0))
    assert result.final_mode == "PASSIVE", result.reason
    warnings = [r.getMessage() for r in caplog.records if "beyond the policy's range" in r.getMessage()]
    assert len(warnings) == 3, warnings
    assert warnings[0] == "command lin_vel_x 1.20 is beyond the policy's range [-0.5, 1]: clipped to 1"
    assert sorted(warnings[1:]) == [
        "command lin_vel_x 1.40 is beyond the policy's range [-0.5, 1]: clipped to 1",
        "command lin_vel_y -0.90 is beyond the policy's range [-0.3, 0.3]: clipped to -0.3",
    ]
    commanded = np.array(seen)
    assert commanded[:, 0].max() == pytest.approx(1.0) and commanded[:, 1].min() == pytest.approx(-0.3)
    assert 0.5 in commanded[:, 0]


def test_preflight_names_where_an_unknown_gait_was_asked_for(example_policy_path, tmp_path) -> None:
    policy = OnnxPolicy.load(example_policy_path)
    table = ", ".join(sorted(policy.contract.gait.table))
    with pytest.raises(SafetyError, match=rf"^--gait 'gallop' is not in the policy's gait table \({table}\)$"):
        preflight(RunOptions(gait="gallop"), policy=policy)
    profile = tmp_path / "p.toml"
    profile.write_text('[[segment]]\nduration = 1.0\ngait = "trot"\n[[segment]]\nduration = 1.0\ngait = "amble"\n')
    with pytest.raises(SafetyError, match=r"p.toml: a segment's gait 'amble' is not in"):
        preflight(RunOptions(profile=profile), policy=policy)
    checked = preflight(RunOptions(gait="trot", heading_hold=False), policy=policy)
    assert checked.policy is policy and checked.profile is None and not checked.robot.heading.hold
    assert not checked.robot.velocity.hold
    assert preflight(RunOptions(gait="trot", velocity_hold=True), policy=policy).robot.velocity.hold


@pytest.mark.parametrize("policy_thread", [False, True], ids=["inline", "thread"])
def test_nan_action_damps_on_the_tick_it_comes_back(example_policy_path, tmp_path, policy_thread) -> None:
    policy = ProbePolicy(OnnxPolicy.load(example_policy_path), nan_at_step=5)
    ticks: dict[int, tuple[str, float, int]] = {}  # tick -> (mode, its end on the clock, steps applied so far)

    def on_tick(loop) -> None:
        ticks[loop.tick_count] = (loop.sup.mode.value, loop.clock.now(), loop.policy_steps)

    result, _ = _run(policy, tmp_path, on_tick=on_tick, policy_thread=policy_thread)
    assert result.exit_code == 1 and result.final_mode == "DAMPING"
    assert result.timing["policy"]["thread"] is policy_thread
    # The 4th step's targets went out on tick t4. Inline, the 5th step runs a policy period later; on the thread it is
    # handed over one tick earlier and comes back then: DAMPING on that tick, POLICY until the one before.
    t4 = min(k for k, (_, _, n) in ticks.items() if n == 4)
    due = t4 + round(ROBOT.rates.command_hz * policy.contract.policy.dt)
    assert [ticks[k][0] for k in (due - 1, due)] == ["POLICY", "DAMPING"], "DAMPING on the tick its NaN came back"
    damp = [
        e
        for e in map(json.loads, (result.run_dir / "events.jsonl").read_text().splitlines())
        if e["kind"] == "policy_nan"
    ]
    # Stamped with its tick's start: after the tick before it ended, before its own ended (microseconds kept).
    assert len(damp) == 1 and ticks[due - 1][1] - 1e-6 < damp[0]["t"] <= ticks[due][1] + 1e-6, damp


def test_estop_acts_on_the_next_tick(tmp_path, example_policy_path) -> None:
    op = OperatorInput()
    state = {}

    def on_tick(loop) -> None:
        if loop.sup.mode.value == "POLICY" and "sent" not in state:
            op.estop("test e-stop")
            state["sent"] = loop.tick_count
        elif "sent" in state and "damped" not in state and loop.sup.mode.value == "DAMPING":
            state["damped"] = loop.tick_count

    result, _ = _run(OnnxPolicy.load(example_policy_path), tmp_path, operator=op, on_tick=on_tick)
    assert state["damped"] == state["sent"] + 1 and result.counts["estop"] == 1 and result.exit_code == 1


def test_operator_link_lost_zeroes_velocity_within_0_6_s(tmp_path, example_policy_path) -> None:
    op = OperatorInput(streaming=True)
    log = {}

    def on_tick(loop) -> None:
        now = loop.clock.now()
        if loop.sup.mode.value == "POLICY":
            log.setdefault("t_policy", now)
            if now - log["t_policy"] < 0.5:  # the operator streams for half a second, then goes quiet
                op.set_velocity(0.4, 0.0, 0.0, now=now)
                log["last_heard"] = now
            elif "zero_at" not in log and loop.commands.get("lin_vel_x") == 0.0:
                log["zero_at"] = now
        else:
            op.heartbeat(now)

    result, _ = _run(OnnxPolicy.load(example_policy_path), tmp_path, duration=4.0, operator=op, on_tick=on_tick)
    assert log["zero_at"] - log["last_heard"] <= 0.6
    assert result.counts.get("operator_lost", 0) >= 1


def test_reentering_policy_resets_the_hidden_state(tmp_path, example_policy_path) -> None:
    policy = ProbePolicy(OnnxPolicy.load(example_policy_path))
    op = OperatorInput()
    plan = {"back_to_stand": False, "again": False}

    def on_tick(loop) -> None:
        if loop.sup.mode.value == "POLICY" and policy.steps == 10 and not plan["back_to_stand"]:
            op.request("stand", "test")
            plan["back_to_stand"] = True
        elif (
            plan["back_to_stand"]
            and not plan["again"]
            and loop.sup.mode.value == "STAND"
            and loop.sup.interpolation_done()
        ):
            op.request("policy", "test")
            plan["again"] = True

    _run(policy, tmp_path, duration=9.0, operator=op, on_tick=on_tick)
    assert plan["again"] and policy.resets == 2


def test_huge_actions_are_clamped_to_joint_limits_and_counted(tmp_path, example_policy_path) -> None:
    policy = ProbePolicy(OnnxPolicy.load(example_policy_path), scale=1e4)
    result, _ = _run(policy, tmp_path, duration=3.0)
    assert result.counts.get("joint_limit", 0) > 0
