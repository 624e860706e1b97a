"""Repeated trials of scenarios: robots drawn per trial in lockstep, fresh fake robots over DDS."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from masq_deploy.cli import main
from masq_deploy.config import load_robot_config
from masq_deploy.drivers.mujoco_sim.dynamics import SimDynamics
from masq_deploy.evaluation.lockstep import evaluate_lockstep
from masq_deploy.evaluation.randomization import Randomization, RigDraw, draw_rig
from masq_deploy.evaluation.scenarios import SCENARIOS, Push, Scenario, Trace, fall_time, fell, is_down
from masq_deploy.evaluation.sweep import sweep_hil, sweep_lockstep
from masq_deploy.runtime.session import DEFAULT_POLICY
from masq_deploy.training.dagger import DaggerAgent, expert_policy
from masq_deploy.training.gait_controller import GaitController
from masq_deploy.training.recipe import reference_contract

ROBOT = load_robot_config("go2")


def test_rig_draws_follow_the_randomization_and_the_nominal_robot_draws_nothing() -> None:
    rng = np.random.default_rng(0)
    draws = [draw_rig(rng, Randomization()) for _ in range(400)]
    noise = np.array([d.sensor_noise_std for d in draws])
    delay = np.array([d.delay_ticks for d in draws])
    assert 0.62 < (noise > 0).mean() < 0.78 and noise.max() <= 0.01
    assert 0.27 < (delay > 0).mean() < 0.43 and set(delay.tolist()) == {0, 1, 2, 3}
    assert all(0.8 <= d.friction_scale <= 1.2 and -0.3 <= d.payload_kg <= 1.0 for d in draws)
    # A whole policy step of latency is the decimation's ticks.
    stepped = draw_rig(np.random.default_rng(1), Randomization(latency_prob=0.0, step_latency_prob=1.0), decimation=7)
    assert stepped.delay_ticks == 7
    assert all(draw_rig(np.random.default_rng(k), Randomization.none()) == RigDraw() for k in range(20))
    assert RigDraw(delay_ticks=1, payload_kg=0.5).describe() == ("noise 0.0000, latency 1 tick, friction x1.00, "
                                                                 "payload +0.50 kg")


def _trace(tilt: list[float], height: list[float]) -> Trace:
    n = len(tilt)
    rpy = np.zeros((n, 3))
    rpy[:, 1] = tilt
    pos = np.zeros((n, 3))
    pos[:, 2] = height
    z3, z4 = np.zeros((n, 3)), np.zeros((n, 4), bool)
    return Trace(time=np.arange(n) * 0.01, base_pos=pos, rpy=rpy, est_lin_vel=z3, true_lin_vel=z3, contact=z4,
                 expected_stance=z4, wall_s=0.0)


def test_fall_time_is_the_first_sample_at_or_past_either_limit() -> None:
    assert fall_time(_trace([0.1, 0.3, -0.59, 0.2], [0.3] * 4)) is None
    assert fall_time(_trace([0.1, 0.3, -0.61, 0.2], [0.3] * 4)) == pytest.approx(0.02)
    assert fall_time(_trace([0.1, 0.1, 0.1, 0.1], [0.3, 0.17, 0.3, 0.3])) == pytest.approx(0.01)
    # The scenario metrics' fall test is the same one.
    assert not fell(_trace([0.1, 0.3, -0.59, 0.2], [0.3] * 4))
    assert fell(_trace([0.1, 0.1, 0.1, 0.1], [0.3, 0.17, 0.3, 0.3]))
    # And the collection rig's, on one ground-truth sample: at either limit is down, inside both is up.
    assert is_down(0.18, (0.0, 0.0, 0.0)) and is_down(0.3, (-0.6, 0.0, 3.0)) and is_down(0.3, (0.0, 0.6, 0.0))
    assert not is_down(0.181, (0.59, -0.59, 3.0))


def test_a_lockstep_sweep_meets_the_same_robots_in_every_scenario_and_names_each_failed_trial() -> None:
    walk = Scenario(name="walk", gait="trot", command=(0.3, 0.0, 0.0), duration_s=1.5, metrics=("max_tilt",))
    # A 600 N shove for 0.2 s (about 8 m/s into a 15 kg trunk) throws the robot over whatever it stands on.
    shove = Scenario(name="shove", gait="trot", duration_s=1.5, metrics=("max_tilt",),
                     pushes=(Push(at_s=0.3, force=(0.0, 600.0, 0.0), duration_s=0.2),))
    report = sweep_lockstep(DEFAULT_POLICY, [walk, shove], trials=2, seed=5, robot=ROBOT)
    assert [(t.scenario, t.index) for t in report.trials] == [("walk", 0), ("walk", 1), ("shove", 0), ("shove", 1)]
    expected = [draw_rig(np.random.default_rng([5, k]), Randomization()) for k in range(2)]
    assert [t.draw for t in report.trials] == expected * 2 and expected[0] != expected[1]
    walked, shoved = report.by_scenario()["walk"], report.by_scenario()["shove"]
    assert all(t.passed and t.fell_at_s is None and t.max_tilt < 0.3 for t in walked), report.table()
    assert all(not t.passed and 0.3 < t.fell_at_s < 1.5 for t in shoved), report.table()
    assert not report.passed
    table = report.table()
    assert re.search(r"^walk\s+2\s+2\s+0\s", table, re.M) and re.search(r"^shove\s+2\s+0\s+2\s", table, re.M), table
    failure = shoved[0].failure()
    assert failure.startswith("shove #0: fell at ") and "max_tilt" in failure and expected[0].describe() in failure
    assert f"  {failure}" in table and re.search(r"\n2/4 trials pass; [0-9.]+ s wall in all$", table), table
    assert "start pose: lying; per lockstep trial: sensor noise 0..0.01 in 70% of trials" in table
    # A trial over DDS names the longest stall its host made: the policy walked that long blind.
    held = dataclasses.replace(shoved[0], draw=None, host_stall_ms=64.4)
    assert held.failure() == failure.replace(f"; {expected[0].describe()}", "") + (
        "; the host held the fake robot or the loop up 64 ms at most")
    # The draws are the sweep's own: another seed meets other robots.
    other = sweep_lockstep(DEFAULT_POLICY, [walk], trials=1, seed=6, robot=ROBOT)
    assert other.trials[0].draw != expected[0]


def test_trials_must_be_a_positive_count(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match="trials must be at least 1, got 0"):
        sweep_lockstep(DEFAULT_POLICY, [], trials=0)
    with pytest.raises(SystemExit) as info:
        main(["evaluate", "--trials", "0"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--trials: expected a whole number from 1 to 1000, got '0'" in err
    # The same parser, with its own bounds, reads train-reference --shards.
    with pytest.raises(SystemExit):
        main(["train-reference", "--shards", "9"])
    assert "--shards: expected a whole number from 1 to 8, got '9'" in capsys.readouterr().err
    # A seed that would draw nothing is refused, not ignored.
    for argv in (["evaluate", "--seed", "3"], ["evaluate", "--hil", "--trials", "2", "--seed", "3"]):
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--seed: only a lockstep sweep (--trials without --hil) draws robots" in err


def test_the_cli_prints_the_sweep_and_fails_when_a_trial_fails(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", "--trials", "2", "--scenario", "zero", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^zero\s+2\s+2\s+0\s", out, re.M) and "2/2 trials pass" in out, out


def test_the_expert_runs_in_the_policy_slot_on_the_same_rigs_and_walks_the_bound_where_students_fell() -> None:
    expert = expert_policy(ROBOT, reference_contract(ROBOT))
    # The sweep's first two robots carry +0.89 and +0.94 kg: two students of the recipe fell in bound_0.3 on both,
    # at 1.9-2.2 s, and their teacher must walk them (the gap is the student's to close, not a limit of the expert).
    bound = next(sc for sc in SCENARIOS if sc.name == "bound_0.3")
    report = sweep_lockstep(expert, [bound], trials=2, robot=ROBOT)
    assert [t.draw.payload_kg > 0.85 for t in report.trials] == [True, True]
    assert report.passed and report.policy == "expert (gait controller)", report.table()
    assert all(t.max_tilt < 0.3 for t in report.trials), report.table()
    # It records nothing while it is evaluated: a sweep of many trials holds no growing dataset.
    assert expert.obs == [] and expert.labels == []
    table = evaluate_lockstep(expert, [bound], robot=ROBOT)
    assert table.passed and table.policy == "expert (gait controller)"


def test_a_dagger_agent_outside_a_loop_says_so() -> None:
    contract = reference_contract(ROBOT)
    agent = DaggerAgent(contract, GaitController(ROBOT, contract))
    with pytest.raises(RuntimeError, match="not bound to a loop"):
        agent.step(np.zeros((4, 35), np.float32))


def test_the_cli_scores_the_expert_in_lockstep_only(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", "--expert", "--scenario", "zero"]) == 0
    out = capsys.readouterr().out
    assert "lockstep evaluation of expert (gait controller)" in out and "3/3 rows pass" in out, out
    for argv, why in ((["evaluate", "--expert", "--hil"], "--expert: lockstep only"),
                      (["evaluate", "--expert", "--policy", str(DEFAULT_POLICY)], "--expert: scores the gait "
                                                                                  "controller in the policy's place")):
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and why in err, err


@pytest.mark.slow
def test_a_hil_sweep_runs_each_trial_on_a_fresh_fake_robot_over_dds() -> None:
    walk = Scenario(name="trot_2s", gait="trot", command=(0.4, 0.0, 0.0), duration_s=2.0, metrics=("max_tilt",))
    # On the fake robot's simulated clock (the default), with the Go2's own config and 20 ms watchdog.
    report = sweep_hil(DEFAULT_POLICY, [walk], trials=2, realtime=False)
    assert [t.index for t in report.trials] == [0, 1] and report.mode == "hil"
    assert all(t.passed and t.draw is None and t.fell_at_s is None for t in report.trials), report.table()
    # Each trial scored its own walk: the latency row of each came from its own fake robot's command log, every
    # policy step on the tick after its state's (the policy thread's, as a run steps it).
    assert all(any(r.metric == "cmd_latency" and r.value == 1.0 for r in t.rows) for t in report.trials)
    # Two fresh fake robots of one seed on simulated time are the same run, to the bit, whatever the host did
    # meanwhile; and no host stall is on record.
    first, second = report.trials
    assert first.rows == second.rows and first.max_tilt == second.max_tilt, report.table()
    assert first.host_stall_ms == second.host_stall_ms == 0.0
    assert "each trial a fresh fake robot over DDS" in report.table()
    with pytest.raises(ValueError, match="adds a latency in lockstep only"):
        sweep_hil(DEFAULT_POLICY, [Scenario(name="lag", delay_ticks=2)], trials=1)


def test_a_dynamics_set_adds_a_robot_to_each_draw_and_changes_none_of_the_draws_before_it() -> None:
    plain = [draw_rig(np.random.default_rng([1, k]), Randomization()) for k in range(30)]
    wide = [draw_rig(np.random.default_rng([1, k]), Randomization(dynamics_set="wide")) for k in range(30)]
    strip = lambda d: dataclasses.replace(d, dynamics=SimDynamics())  # noqa: E731
    assert [strip(d) for d in wide] == plain
    assert all(d.dynamics.nominal for d in plain) and not any(d.dynamics.nominal for d in wide)
    some = [draw_rig(np.random.default_rng([1, k]), Randomization(dynamics_set="wide", dynamics_prob=0.5))
            for k in range(60)]
    assert 15 < sum(d.dynamics.nominal for d in some) < 45
    with pytest.raises(ValueError, match="dynamics_set: unknown 'huge'"):
        Randomization(dynamics_set="huge")


def test_the_rigs_friction_and_payload_compound_a_robots_own() -> None:
    from masq_deploy.evaluation.rig import LockstepRig

    policy = expert_policy(ROBOT, reference_contract(ROBOT))
    rig = LockstepRig(ROBOT, policy, friction_scale=1.1, payload_kg=0.5,
                      dynamics=SimDynamics(friction_scale=0.8, payload_kg=1.0, joint_damping=0.7))
    plain = LockstepRig(ROBOT, policy)
    m, p, feet = rig.sim.model, plain.sim.model, rig.sim.map.foot_geoms
    np.testing.assert_allclose(m.geom_friction[feet, 0], p.geom_friction[feet, 0] * 0.88)
    trunk = rig.sim.map.trunk_body
    assert m.body_mass[trunk] == pytest.approx(p.body_mass[trunk] + 1.5)
    assert np.all(m.dof_damping[rig.sim.map.dof_adr] == 0.7)
