"""train-reference's teacher and robot flags reach the run's config, and the bundled recipe stays as it was."""

from __future__ import annotations

import pytest

from masq_deploy.cli import main
from masq_deploy.training import distill
from masq_deploy.training.recipe import TrainConfig


def _captured(monkeypatch: pytest.MonkeyPatch, argv: list[str]) -> TrainConfig:
    got: list[TrainConfig] = []

    def fake_train(out, cfg, **kwargs):  # a seam: the run itself is tested in test_dagger
        got.append(cfg)
        raise SystemExit(0)

    monkeypatch.setattr(distill, "train_reference", fake_train)
    with pytest.raises(SystemExit):
        main(["train-reference", "--minutes", "1", *argv])
    return got[0]


def test_the_default_run_is_the_bundled_recipe(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = _captured(monkeypatch, [])
    assert cfg.expert == "plain" and cfg.randomization.dynamics_set is None
    assert cfg.expert_config().privileged is False and cfg.expert_config().damping_ff == 0.0


def test_a_privileged_teacher_on_drawn_robots(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = _captured(monkeypatch, ["--expert", "privileged", "--dynamics-set", "wide", "--dynamics-prob", "0.7"])
    assert cfg.expert == "privileged" and cfg.expert_config().privileged
    assert (cfg.randomization.dynamics_set, cfg.randomization.dynamics_prob) == ("wide", 0.7)
    with pytest.raises(ValueError, match="TrainConfig.expert: unknown 'clever'"):
        TrainConfig(expert="clever")


def test_the_gait_mix_decides_the_collection_gaits() -> None:
    from masq_deploy.training.episodes import GAIT_WEIGHTS, sample_episode

    assert TrainConfig().gaits == GAIT_WEIGHTS
    only_pace = TrainConfig(gaits={"pace": 1.0, "trot": 0.0})
    drawn = {sample_episode(k, duration_s=1.0, beta=1.0, gaits=only_pace.gaits).gait for k in range(20)}
    assert drawn == {"pace"}
    with pytest.raises(ValueError, match="TrainConfig.gaits: unknown gait 'gallop'"):
        TrainConfig(gaits={"gallop": 1.0})
    with pytest.raises(ValueError, match="expected weights >= 0 with a positive sum"):
        TrainConfig(gaits={"trot": -1.0, "pace": 2.0})
    with pytest.raises(ValueError, match="expected weights >= 0 with a positive sum"):
        TrainConfig(gaits={"trot": 0.0})
