"""The reference policy: a tiny DAgger run end to end, and the shipped default policy walking the fake robot."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from masq_deploy.cli import main  # noqa: E402
from masq_deploy.config import load_robot_config  # noqa: E402
from masq_deploy.contract import MASQ_DEFAULT_OBS, load_policy_spec  # noqa: E402
from masq_deploy.evaluation.hil import evaluate_hil  # noqa: E402
from masq_deploy.evaluation.lockstep import evaluate_lockstep  # noqa: E402
from masq_deploy.evaluation.randomization import Randomization  # noqa: E402
from masq_deploy.evaluation.scenarios import Scenario, fell  # noqa: E402
from masq_deploy.export.checkpoint import load_checkpoint  # noqa: E402
from masq_deploy.runtime.onnx_policy import OnnxPolicy  # noqa: E402
from masq_deploy.runtime.session import DEFAULT_POLICY  # noqa: E402
from masq_deploy.training.dagger import run_episode  # noqa: E402
from masq_deploy.training.distill import train_reference  # noqa: E402
from masq_deploy.training.episodes import CommandRanges, EpisodeSpec, sample_episode  # noqa: E402
from masq_deploy.training.gait_controller import GaitController  # noqa: E402
from masq_deploy.training.gait_controller_config import GaitControllerConfig  # noqa: E402
from masq_deploy.training.recipe import RECIPE_FILE, TrainConfig, read_recipe, reference_contract  # noqa: E402
from masq_deploy.training.student import (  # noqa: E402
    ShardedGradient,
    _sequence_loss,
    build_student,
    mirror_episode,
    shard_slices,
)

ROBOT = load_robot_config("go2")
H = 16


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _mappo_keys(hidden: int) -> dict[str, tuple[int, ...]]:
    """MAPPO R_Actor's state_dict for obs 35, act 3, hidden H, layer_N 1, recurrent_N 1, written out by hand."""
    h = hidden
    return {
        "base.feature_norm.weight": (35,), "base.feature_norm.bias": (35,),
        "base.mlp.fc1.0.weight": (h, 35), "base.mlp.fc1.0.bias": (h,),
        "base.mlp.fc1.2.weight": (h,), "base.mlp.fc1.2.bias": (h,),
        "base.mlp.fc2.0.0.weight": (h, h), "base.mlp.fc2.0.0.bias": (h,),
        "base.mlp.fc2.0.2.weight": (h,), "base.mlp.fc2.0.2.bias": (h,),
        "rnn.rnn.weight_ih_l0": (3 * h, h), "rnn.rnn.weight_hh_l0": (3 * h, h),
        "rnn.rnn.bias_ih_l0": (3 * h,), "rnn.rnn.bias_hh_l0": (3 * h,),
        "rnn.norm.weight": (h,), "rnn.norm.bias": (h,),
        "act.action_out.fc_mean.weight": (3, h), "act.action_out.fc_mean.bias": (3,),
        "act.action_out.logstd._bias": (3, 1),
    }


def test_episode_draw_is_deterministic_and_inside_the_ranges() -> None:
    a = sample_episode(17, duration_s=30.0, beta=0.5)
    b = sample_episode(17, duration_s=30.0, beta=0.5)
    assert a == b and a != sample_episode(18, duration_s=30.0, beta=0.5)
    ranges = CommandRanges()
    cruise = 0
    for seed in range(40):
        spec = sample_episode(seed, duration_s=30.0, beta=1.0)
        k = ranges.gait_scale[spec.gait]
        assert spec.commands[0][0] == 0.0 and len(spec.commands) >= 6
        for _, (vx, vy, wz) in spec.commands:
            if spec.gait != "trot" and vy == wz == 0.0 and ranges.cruise_vx[0] <= vx <= ranges.cruise_vx[1]:
                cruise += 1  # a cruise command (or a range draw that looks like one)
                continue
            assert k * ranges.vx[0] <= vx <= k * ranges.vx[1]
            assert abs(vy) <= k * ranges.vy[1] and abs(wz) <= k * ranges.wz[1]
        assert 0.8 <= spec.friction_scale <= 1.2 and spec.delay_ticks <= 3
    # Bound's range ends at 0.28 m/s forward: its commands above that are cruise commands.
    assert cruise > 20
    assert any(vx > ranges.gait_scale["bound"] * ranges.held_vx[1]
               for seed in range(40) if (spec := sample_episode(seed, duration_s=30.0, beta=1.0)).gait == "bound"
               for _, (vx, _, _) in spec.commands)


def test_a_forward_range_past_the_base_one_is_drawn_only_by_a_trot_straight_ahead() -> None:
    wide = CommandRanges()
    assert wide.vx == (-0.5, 1.0) and wide.base_vx == (-0.5, 0.8)
    fast = {"single": 0, "other": 0}
    for seed in range(60):
        spec = sample_episode(seed, duration_s=30.0, beta=1.0, commands=wide)
        k = wide.gait_scale[spec.gait]
        for _, (vx, vy, wz) in spec.commands:
            assert wide.vx[0] <= vx <= wide.vx[1]
            if vx > wide.base_vx[1]:
                fast["single" if spec.gait == "trot" and vy == wz == 0.0 else "other"] += 1
            elif spec.gait != "trot" and not (vy == wz == 0.0 and wide.cruise_vx[0] <= vx <= wide.cruise_vx[1]):
                assert k * wide.base_vx[0] <= vx <= k * wide.base_vx[1]
    assert fast["single"] > 5 and fast["other"] == 0
    # The same seeds with the forward range at its base one never go past it.
    base = CommandRanges(vx=wide.base_vx)
    assert all(vx <= wide.base_vx[1] for seed in range(60)
               for _, (vx, _, _) in sample_episode(seed, duration_s=30.0, beta=1.0, commands=base).commands)
    # A narrower vx holds every draw; a cap beside it is an error.
    assert CommandRanges(vx=(-0.2, 0.4)).held_vx == (-0.2, 0.4)
    with pytest.raises(ValueError, match=r"CommandRanges.base_vx \(0.9, 1.0\) must overlap vx \(-0.5, 0.8\)"):
        CommandRanges(vx=(-0.5, 0.8), base_vx=(0.9, 1.0))


def _trot_edge_share(ranges: CommandRanges) -> list[float]:
    """Per axis, the share of trot commands that move along that axis alone, in the last quarter of its range."""
    edges, total = [0, 0, 0], 0
    for seed in range(200):
        spec = sample_episode(seed, duration_s=30.0, beta=1.0, commands=ranges)
        if spec.gait != "trot":
            continue
        total += len(spec.commands)
        for _, command in spec.commands:
            moving = [i for i, v in enumerate(command) if v != 0.0]
            if len(moving) == 1:
                i = moving[0]
                lo, hi = (ranges.vx, ranges.vy, ranges.wz)[i]
                assert lo <= command[i] <= hi
                edges[i] += command[i] >= 0.75 * hi or command[i] <= 0.75 * lo
    return [e / total for e in edges]


def test_a_lying_start_is_drawn_last_and_changes_nothing_else_of_the_episode() -> None:
    starts = []
    for seed in range(60):
        standing = sample_episode(seed, duration_s=30.0, beta=1.0, randomization=Randomization(lying_prob=0.0))
        lying = sample_episode(seed, duration_s=30.0, beta=1.0, randomization=Randomization(lying_prob=1.0))
        assert standing.start_pose == "standing" and lying.start_pose == "lying"
        assert dataclasses.replace(lying, start_pose="standing") == standing
        starts.append(sample_episode(seed, duration_s=30.0, beta=1.0,
                                     randomization=Randomization(lying_prob=0.5)).start_pose)
    assert 20 <= starts.count("lying") <= 40
    # The recipe starts about half of its episodes lying; the nominal robot never.
    assert 20 <= sum(sample_episode(seed, duration_s=30.0, beta=1.0).start_pose == "lying" for seed in range(60)) <= 40
    none = Randomization.none()
    nominal = [sample_episode(seed, duration_s=30.0, beta=1.0, randomization=none) for seed in range(60)]
    assert all(e.start_pose == "standing" and e.payload_kg == 0.0 for e in nominal)
    assert "bound" in {e.gait for e in nominal}


def test_the_start_cruise_chance_moves_only_the_first_command_of_the_other_gaits() -> None:
    base, keen = CommandRanges(), CommandRanges(start_cruise_prob=1.0)
    first_cruise = 0
    for seed in range(80):
        a = sample_episode(seed, duration_s=30.0, beta=1.0, commands=base)
        same = sample_episode(seed, duration_s=30.0, beta=1.0, commands=CommandRanges(start_cruise_prob=0.4))
        b = sample_episode(seed, duration_s=30.0, beta=1.0, commands=keen)
        assert same == a  # the chance of cruise_prob is the draw of no start chance at all
        assert b.gait == a.gait
        if a.gait == "trot":
            assert b == a
            continue
        vx, vy, wz = b.commands[0][1]
        assert vy == wz == 0.0 and keen.cruise_vx[0] <= vx <= keen.cruise_vx[1]
        # Where the default start already was a cruise command (about 40 % of them), the episode is the same.
        if a.commands[0][1] == b.commands[0][1]:
            first_cruise += 1
            assert b == a
    assert 0 < first_cruise < 40
    with pytest.raises(ValueError, match="start_cruise_prob must be in"):
        CommandRanges(start_cruise_prob=1.5)


def test_a_gait_payload_range_replaces_the_payload_draw_of_that_gait_alone() -> None:
    uniform, heavy = Randomization(), Randomization(payload_kg_by_gait={"bound": (0.6, 1.0)})
    seen = set()
    for seed in range(60):
        a = sample_episode(seed, duration_s=30.0, beta=1.0, randomization=uniform)
        b = sample_episode(seed, duration_s=30.0, beta=1.0, randomization=heavy)
        seen.add(a.gait)
        if a.gait != "bound":
            assert b == a
            continue
        assert 0.6 <= b.payload_kg <= 1.0
        # The same draw, mapped onto the other range: every other property of the episode is unchanged.
        assert (b.payload_kg - 0.6) / 0.4 == pytest.approx((a.payload_kg + 0.3) / 1.3)
        assert dataclasses.replace(b, payload_kg=a.payload_kg) == a
    assert "bound" in seen
    with pytest.raises(ValueError, match="unknown gait 'gallop'"):
        Randomization(payload_kg_by_gait={"gallop": (0.0, 1.0)})
    with pytest.raises(ValueError, match=r"payload_kg_by_gait\['bound'\] \(1.0, 0.5\) must be a range"):
        Randomization(payload_kg_by_gait={"bound": (1.0, 0.5)})


def test_an_episode_started_lying_stands_up_through_the_supervisor_into_a_narrower_stance() -> None:
    contract = reference_contract(ROBOT)
    hip = contract.term_slices()["dof_pos"].start
    entry = {}
    for pose in ("standing", "lying"):
        spec = EpisodeSpec(seed=3, gait="trot", duration_s=0.2, commands=[(0.0, (0.0, 0.0, 0.0))], pushes=[],
                           start_pose=pose)
        ep = run_episode(spec, ROBOT, contract, expert_factory=GaitController, standing_stand_s=0.2)
        assert not ep.fell and ep.obs.shape == (10, 4, 35)
        # dof_pos is the offset from the default pose; the hips of the first observation, legs FL FR RL RR.
        entry[pose] = ep.obs[0, :, hip]
    # From standing the hips are at the default. From lying, the feet grip the floor as the legs unfold and
    # the hips end closer to the body: the left ones (default +0.1 rad) lower, the right ones higher.
    assert np.abs(entry["standing"]).max() < 0.03
    assert (entry["lying"] * np.array([-1.0, 1.0, -1.0, 1.0]) > 0.04).all(), entry["lying"]
    with pytest.raises(ValueError, match="pose must be one of lying, standing, got 'sitting'"):
        run_episode(dataclasses.replace(spec, start_pose="sitting"), ROBOT, contract, expert_factory=GaitController)


def test_trot_draws_edge_commands_along_one_axis() -> None:
    # A uniform draw reaches the last quarter of the yaw range in about 3 of 100 trot commands.
    vx, vy, wz = _trot_edge_share(CommandRanges(edge_prob=0.0))
    assert wz < 0.05 and vy < 0.03
    vx_e, vy_e, wz_e = _trot_edge_share(CommandRanges())
    assert wz_e > 0.08 and vy_e > 0.04 and vx_e > vx


def test_trot_draws_fast_commands_straight_ahead_at_the_top_of_the_forward_range() -> None:
    def fast_share(ranges: CommandRanges) -> float:
        fast = total = 0
        for seed in range(200):
            spec = sample_episode(seed, duration_s=30.0, beta=1.0, commands=ranges)
            if spec.gait == "trot":
                total += len(spec.commands)
                fast += sum(c[0] >= 0.85 and c[1] == c[2] == 0.0 for _, c in spec.commands)
        return fast / total

    # Without them about 4 in 100 trot commands reach 0.85 m/s straight ahead (edge and uniform draws).
    off, on = fast_share(CommandRanges(fast_prob=0.0)), fast_share(CommandRanges())
    assert off < 0.07 and on > off + 0.08, (off, on)
    # The span is of the forward range's top: a narrower range draws its own top.
    narrow = CommandRanges(vx=(-0.5, 0.6), base_vx=(-0.5, 0.6))
    tops = [c[0] for seed in range(200) for _, c in sample_episode(seed, duration_s=30.0, beta=1.0,
                                                                    commands=narrow).commands if c[1] == c[2] == 0.0]
    assert max(tops) <= 0.6 and sum(t >= 0.51 for t in tops) > 20
    with pytest.raises(ValueError, match=r"fast_span \(0.9, 1.2\) must be fractions 0 < lo <= hi <= 1"):
        CommandRanges(fast_span=(0.9, 1.2))


def test_the_reference_contract_carries_the_trained_command_ranges() -> None:
    def ranges(c) -> dict[str, tuple[float, float]]:
        return {n: (lo, hi) for n, lo, hi in zip(c.commands.names, c.commands.min, c.commands.max, strict=True)}

    trained = ranges(reference_contract(ROBOT))
    assert trained["lin_vel_x"] == (-0.5, 1.0) and trained["lin_vel_y"] == (-0.3, 0.3)
    assert trained["ang_vel_yaw"] == (-1.0, 1.0)
    narrow = ranges(reference_contract(ROBOT, commands=CommandRanges(vx=(-0.2, 0.4), vy=(-0.1, 0.1))))
    assert narrow["lin_vel_x"] == (-0.2, 0.4) and narrow["lin_vel_y"] == (-0.1, 0.1)
    # The gait commands keep the layout's ranges; the bundled spec is exactly this contract's.
    assert narrow["gait_frequency"] == trained["gait_frequency"] == (1.5, 4.0)
    bundled = load_policy_spec(DEFAULT_POLICY.parent / "reference_spec.toml")
    assert ranges(bundled) == trained


def test_student_in_control_is_labelled_by_the_expert(tmp_path) -> None:
    robot = dataclasses.replace(ROBOT, safety=dataclasses.replace(ROBOT.safety, stand_duration_s=0.2))
    contract = reference_contract(robot)
    spec = EpisodeSpec(seed=3, gait="trot", duration_s=1.0, commands=[(0.0, (0.4, 0.0, 0.0))], pushes=[], beta=0.0)
    student = build_student(H, 0)
    ep = run_episode(spec, robot, contract, expert_factory=GaitController, student=student)
    assert ep.obs.shape == (50, 4, 35) and ep.labels.shape == (50, 4, 3)
    assert not ep.expert_acted.any()
    # An untrained student outputs ~0 (gain 0.01 on its action mean) while the expert's labels move the legs.
    with torch.inference_mode():
        out, _ = student.step(torch.from_numpy(ep.obs[0]), torch.zeros(1, 4, H))
    assert np.abs(out.numpy()).max() < 0.1 and np.abs(ep.labels).max() > 0.5
    # The agent-id column is the contract's: the builder made these rows.
    assert ep.obs[:, :, 34].tolist() == [[0.0, 1.0, 2.0, 3.0]] * 50


def test_a_gyro_layout_adds_the_body_rates_and_changes_nothing_else() -> None:
    robot = dataclasses.replace(ROBOT, safety=dataclasses.replace(ROBOT.safety, stand_duration_s=0.2))
    spec = EpisodeSpec(seed=5, gait="trot", duration_s=1.5, commands=[(0.0, (0.0, 0.0, 0.8))], pushes=[], beta=1.0)
    plain = run_episode(spec, robot, reference_contract(robot), expert_factory=GaitController)
    contract = reference_contract(robot, gyro=True)
    gyro = run_episode(spec, robot, contract, expert_factory=GaitController)
    sl = contract.term_slices()["base_ang_vel"]
    assert contract.obs_dim == 38 and (sl.start, sl.stop) == (contract.term_slices()["projected_gravity"].stop, 16 + 3)
    # The expert acts on the same inputs either way, so the robot walks the same: the 35 columns are the same ones.
    assert np.array_equal(np.delete(gyro.obs, np.s_[sl], axis=2), plain.obs)
    assert np.array_equal(gyro.labels, plain.labels)
    # The new columns are the body's, the same for every leg, and they see the turn (yaw rate, scaled 0.25).
    rates = gyro.obs[:, :, sl]
    assert np.array_equal(rates, np.broadcast_to(rates[:, :1], rates.shape))
    assert rates[len(rates) // 2:, 0, 2].mean() > 0.05


def test_a_tiny_gyro_run_trains_and_exports_a_38_value_student(tmp_path) -> None:
    cfg = TrainConfig(seed=2, hidden=H, iterations=2, steps_per_iteration=40, episode_s=1.0, epochs=1,
                      final_epochs=1, seq_len=10, batch_episodes=1, stand_s=0.2, workers=0, gyro=True,
                      randomization=Randomization.none())
    result = train_reference(tmp_path / "ref", cfg, robot=ROBOT, evaluate=False)
    policy = OnnxPolicy.load(result.onnx_path)
    assert policy.obs_dim == 38 and [t.term for t in policy.contract.observation][5:7] == ["projected_gravity",
                                                                                           "base_ang_vel"]
    assert result.parity <= 1e-5 and result.history[1]["student_fraction"] == 1.0
    assert TrainConfig(**read_recipe(tmp_path / "ref" / RECIPE_FILE)).gyro


def test_tiny_dagger_run_writes_a_mappo_checkpoint_that_exports_with_parity(tmp_path) -> None:
    cfg = TrainConfig(seed=1, hidden=H, iterations=2, steps_per_iteration=40, episode_s=1.0, epochs=1,
                      final_epochs=1, seq_len=10, batch_episodes=1, stand_s=0.2, workers=0,
                      randomization=Randomization.none())
    result = train_reference(tmp_path / "ref", cfg, robot=ROBOT, evaluate=False)
    sd = torch.load(result.actor_path, weights_only=True)
    assert {k: tuple(v.shape) for k, v in sd.items()} == _mappo_keys(H)
    init = build_student(H, 1).state_dict()
    assert not torch.equal(sd["act.action_out.fc_mean.weight"], init["act.action_out.fc_mean.weight"])
    assert torch.equal(sd["act.action_out.logstd._bias"], torch.zeros(3, 1))
    ckpt = load_checkpoint(result.actor_path)
    assert ckpt.spec.layout == "mappo_rnn" and tuple(ckpt.spec.hidden) == (H, H) and ckpt.spec.recurrent_n == 1
    assert result.parity <= 1e-5
    assert [h["beta"] for h in result.history] == [1.0, 0.0]
    # One epoch asked for, but the first student's data is one iteration's: it passes over it min_passes times,
    # the second over its two iterations' worth 8 times (ceil(15 / 2)), then the final epoch.
    assert [h["epochs"] for h in result.history] == [15, 9]
    assert result.history[0]["student_fraction"] == 0.0 and result.history[1]["student_fraction"] == 1.0
    # Each iteration's episodes and falls, per gait, add up to its totals.
    for h in result.history:
        assert sum(g["episodes"] for g in h["by_gait"].values()) == h["episodes"] > 0
        assert sum(g["falls"] for g in h["by_gait"].values()) == h["falls"]
        assert set(h["by_gait"]) <= {"trot", "pace", "bound", "pronk"}

    spec = load_policy_spec(result.spec_path)
    policy = OnnxPolicy.load(result.onnx_path)
    for c in (spec, policy.contract):
        assert [(t.term, t.size) for t in c.observation] == [(t, s) for t, s, _ in MASQ_DEFAULT_OBS]
        assert c.action.kp == list(GaitControllerConfig().kp) and c.action.kd == list(GaitControllerConfig().kd)
        assert sorted(c.gait.table) == ["bound", "pace", "pronk", "trot"]
        assert "Not the MASQ paper's trained weights" in c.policy.description
    assert policy.recurrent and policy.obs_dim == 35 and policy.contract.network.rnn_hidden == H

    # The run's recipe is its whole config, and the same file makes the same weights through the CLI.
    assert TrainConfig(**read_recipe(tmp_path / "ref" / RECIPE_FILE)) == cfg
    assert main(["train-reference", "--recipe", str(tmp_path / "ref" / RECIPE_FILE), "--out", str(tmp_path / "again"),
                 "--no-eval"]) == 0
    again = torch.load(tmp_path / "again" / "actor.pt", weights_only=True)
    assert sd.keys() == again.keys() and all(torch.equal(sd[k], again[k]) for k in sd)


def test_the_budget_plan_counts_the_early_iterations_extra_epochs() -> None:
    lean = TrainConfig.for_budget(50.0, min_passes=1)
    full = TrainConfig.for_budget(50.0)
    assert [full.epochs_at(i) for i in range(full.iterations)] == [15, 8, 5, 4, 3, 3, 3, 3]
    assert [lean.epochs_at(i) for i in range(lean.iterations)] == [3] * lean.iterations
    # The extra epochs cost training time, which the same budget takes out of the collection.
    assert full.steps_per_iteration < lean.steps_per_iteration
    assert full.estimate_s() <= 50 * 60 and lean.estimate_s() <= 50 * 60


def test_shards_split_a_batch_by_whole_episodes() -> None:
    assert shard_slices(16, 2) == [slice(0, 32), slice(32, 64)]
    assert shard_slices(5, 2) == [slice(0, 8), slice(8, 20)]
    assert shard_slices(1, 2) == [slice(0, 4)]  # the empty shard is left out
    assert shard_slices(3, 1) == [slice(0, 12)]


def test_the_sharded_gradient_is_the_whole_batchs_gradient() -> None:
    torch.manual_seed(0)
    actor = build_student(H, 0)
    actor.train()
    obs, lab = torch.randn(10, 12, 35), torch.randn(10, 12, 3)
    mask = torch.ones(10, 12)
    mask[6:, 8:] = 0.0  # the third episode ended early: the shards hold unequal counts of labelled steps
    loss, _ = _sequence_loss(actor, obs, lab, mask, torch.zeros(1, 12, H))
    loss.backward()
    whole = {n: p.grad.clone() for n, p in actor.named_parameters() if p.grad is not None}
    slices = shard_slices(3, 2)
    for threads in (False, True):
        grads = ShardedGradient(actor, 2, threads=threads)
        actor.zero_grad(set_to_none=True)
        try:
            total, h = grads.backward(obs, lab, mask, [torch.zeros(1, sl.stop - sl.start, H) for sl in slices],
                                      slices)
        finally:
            grads.close()
        assert total == pytest.approx(float(loss.detach()), rel=1e-6) and [x.shape[1] for x in h] == [4, 8]
        got = {n: p.grad for n, p in actor.named_parameters() if p.grad is not None}
        assert got.keys() == whole.keys()
        for n, g in whole.items():
            assert torch.allclose(got[n], g, rtol=1e-4, atol=1e-7), n
    # The replicas follow the student's weights after a step.
    with torch.no_grad():
        actor.act.action_out.fc_mean.bias += 1.0
    grads.sync()
    assert torch.equal(grads.models[1].act.action_out.fc_mean.bias, actor.act.action_out.fc_mean.bias)


def test_a_run_is_determined_by_its_seed_not_by_the_number_of_workers(tmp_path) -> None:
    def run(seed: int, workers: int, name: str, shard_threads: bool = True) -> dict:
        # Two iterations: the second runs the student of the first in the collection workers.
        cfg = TrainConfig(seed=seed, hidden=H, iterations=2, steps_per_iteration=60, episode_s=0.6, epochs=1,
                          final_epochs=1, seq_len=10, batch_episodes=2, stand_s=0.2, workers=workers,
                          shard_threads=shard_threads)
        result = train_reference(tmp_path / name, cfg, robot=ROBOT, evaluate=False)
        return torch.load(result.actor_path, weights_only=True)

    # Two workers with four episodes running: they finish out of order, and the run must not see it. Nor
    # whether the gradient shards ran side by side.
    a, b, c = run(4, 0, "a"), run(4, 2, "b"), run(4, 2, "c", shard_threads=False)
    assert all(torch.equal(a[k], b[k]) and torch.equal(a[k], c[k]) for k in a)
    # The weights moved from their seeded start: the equality above is not two untouched initializations.
    assert not torch.equal(a["rnn.rnn.weight_hh_l0"], build_student(H, 4).state_dict()["rnn.rnn.weight_hh_l0"])


def test_shipped_default_policy_walks_forward_in_lockstep() -> None:
    assert DEFAULT_POLICY.stat().st_size < 1_000_000
    policy = OnnxPolicy.load(DEFAULT_POLICY)
    assert "Not the MASQ paper's trained weights" in policy.contract.policy.description
    walk = Scenario(name="trot_4s", gait="trot", command=(0.5, 0.0, 0.0), duration_s=4.0,
                    metrics=("forward_info", "schedule"))
    report = evaluate_lockstep(DEFAULT_POLICY, [walk], robot=ROBOT)
    trace = report.traces["trot_4s"]
    forward = next(r.value for r in report.rows if r.metric == "forward_info")
    # Standing still or stepping in place covers well under a metre in 4 s; walking at 0.5 m/s covers ~2 m.
    assert forward >= 1.2, report.table()
    assert not fell(trace), report.table()
    assert abs(trace.base_pos[-1, 1] - trace.base_pos[0, 1]) < 0.5
    assert next(r.value for r in report.rows if r.metric == "schedule") >= 0.8, report.table()


def _narrowing(offset: np.ndarray) -> np.ndarray:
    """(4,) how far each hip (SDK order) stands closer to the body than the default pose (rad)."""
    default_hips = np.asarray(ROBOT.joints.default_pos)[0::3]
    return -np.sign(default_hips) * np.asarray(offset)[0::3]


def test_the_lockstep_table_stands_the_robot_up_from_lying_as_a_session_does() -> None:
    still = Scenario(name="zero_1s", gait="trot", command=(0.0, 0.0, 0.0), duration_s=1.0, metrics=("max_tilt",))
    lying = evaluate_lockstep(DEFAULT_POLICY, [still], robot=ROBOT)
    standing = evaluate_lockstep(DEFAULT_POLICY, [still], robot=ROBOT, start_pose="standing")
    assert lying.passed and standing.passed, lying.table() + standing.table()
    # From lying the feet grip the floor as STAND unfolds the legs: every hip ends closer to the body.
    assert (_narrowing(lying.entry_offsets["zero_1s"]) > 0.04).all(), lying.entry_offsets
    assert np.abs(standing.entry_offsets["zero_1s"].reshape(4, 3)[:, :2]).max() < 0.03, standing.entry_offsets
    assert lying.notes[0].startswith("start pose: lying; at POLICY entry the joints were off the default pose by "
                                     "up to hip 0.0")
    assert standing.notes[0].startswith("start pose: standing;")
    assert "start pose: lying" in lying.table()


@pytest.mark.slow
def test_shipped_default_policy_walks_over_dds_measured_from_the_fake_robots_ground_truth() -> None:
    walk = Scenario(name="trot_4s", gait="trot", command=(0.5, 0.0, 0.0), duration_s=4.0,
                    metrics=("forward_info",))
    # On the fake robot's simulated clock (evaluate_hil's default), with the Go2's own config and 20 ms watchdog.
    report = evaluate_hil(DEFAULT_POLICY, [walk], realtime=False)
    assert report.passed and all(r.metric != "session" for r in report.rows), report.table()
    trace = report.traces["trot_4s"]
    # rt/sportmodestate at 100 Hz of simulated time, every sample of the 4 s walk, and the LowState foot forces show
    # steps.
    assert len(trace.time) == 400 and np.allclose(np.diff(trace.time), 0.01, atol=1e-6), report.table()
    assert trace.contact.any(axis=0).all() and not trace.contact.all(axis=0).any()
    assert next(r.value for r in report.rows if r.metric == "forward_info") >= 1.2, report.table()
    assert not fell(trace), report.table()
    # Every policy step's targets (4 s of walking and 1 s of stopping at 50 Hz) were found in the fake robot's
    # command log. The first acted on the tick of the state it came from (it runs on the control thread, so POLICY
    # has a target at once), each later one on the tick after (the policy thread's); the table gives the latency per
    # scenario and in all.
    lat = report.latency["trot_4s"]
    assert lat.unmatched == 0 and lat.ticks.tolist() == [0.0] + [1.0] * 249, lat.summary()
    row = next(r for r in report.rows if r.metric == "cmd_latency")
    assert row.value == 1.0
    assert report.notes[1:] == ["command latency over DDS (state tick to motors, 2 ms ticks; lockstep is 1 with the "
                                "policy thread, 0 inline): median 1, p95 1, max 1 ticks over 250 policy steps"]
    # The fake robot booted lying, and the session's STAND left the hips narrower than the default pose.
    assert report.notes[0].startswith("start pose: lying; at POLICY entry")
    assert (_narrowing(report.entry_offsets["trot_4s"]) > 0.04).all(), report.entry_offsets


def test_mirror_image_is_an_involution_that_flips_the_lateral_quantities() -> None:
    contract = reference_contract(ROBOT)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(7, 4, 35)).astype(np.float32)
    obs[..., 34] = [0.0, 1.0, 2.0, 3.0]
    lab = rng.normal(size=(7, 4, 3)).astype(np.float32)
    m_obs, m_lab = mirror_episode(obs, lab, contract)
    back_obs, back_lab = mirror_episode(m_obs, m_lab, contract)
    assert np.array_equal(back_obs, obs) and np.array_equal(back_lab, lab)
    # FL (agent 0) takes FR's (agent 1) row: hip angle, hip velocity and hip actions reversed, the rest kept.
    fl, fr = 0, 1
    assert m_obs[:, fl, 0].tolist() == (-obs[:, fr, 0]).tolist() and np.array_equal(m_obs[:, fl, 1:3], obs[:, fr, 1:3])
    assert np.array_equal(m_obs[:, fl, [3, 6, 9]], -obs[:, fr, [3, 6, 9]])
    assert m_obs[:, fl, 12].tolist() == obs[:, fr, 12].tolist()  # the director moves with the leg
    flipped = [14, 17, 18, 27, 32]  # gravity y, commanded vy, wz and roll, estimated vy
    assert np.array_equal(m_obs[:, fl, flipped], -obs[:, fr, flipped])
    assert np.array_equal(m_obs[:, fl, [13, 15, 16, 19, 31, 33]], obs[:, fr, [13, 15, 16, 19, 31, 33]])
    assert m_obs[..., 34].tolist() == obs[..., 34].tolist()  # agent ids stay with the position
    assert np.array_equal(m_lab[:, fl], lab[:, fr] * np.array([-1.0, 1.0, 1.0], np.float32))


def test_mirror_image_of_a_walked_episode_is_the_mirrored_walk() -> None:
    # A pronk moves all legs together, so its mirror image needs no clock shift: sideways left, mirrored, is the
    # same walk sideways right, step for step, through the whole deployed loop and the expert.
    robot = dataclasses.replace(ROBOT, safety=dataclasses.replace(ROBOT.safety, stand_duration_s=0.2))
    contract = reference_contract(robot)

    def walk(vy: float, wz: float) -> object:
        spec = EpisodeSpec(seed=1, gait="pronk", duration_s=1.0, commands=[(0.0, (0.2, vy, wz))], pushes=[], beta=1.0)
        return run_episode(spec, robot, contract, expert_factory=GaitController)

    left, right = walk(0.1, 0.3), walk(-0.1, -0.3)
    m_obs, m_lab = mirror_episode(left.obs, left.labels, contract)
    assert np.abs(left.obs - right.obs).max() > 0.05  # the two walks differ...
    assert np.abs(m_obs - right.obs).max() < 2e-3  # ...by the mirror image
    assert np.abs(m_lab - right.labels).max() < 2e-3
