"""train-reference's teacher and robot flags reach the run's config, and the bundled recipe stays as it was."""

from __future__ import annotations

import dataclasses

import pytest

from masq_deploy.cli import main
from masq_deploy.training import distill
from masq_deploy.training.recipe import TrainConfig, read_recipe


def _captured(monkeypatch: pytest.MonkeyPatch, argv: list[str], budget: tuple[str, ...] = ("--minutes", "1")
              ) -> TrainConfig:
    got: list[TrainConfig] = []

    def fake_train(out, cfg, **kwargs):  # a seam: the run itself is tested in test_dagger
        got.append(cfg)
        raise SystemExit(0)

    monkeypatch.setattr(distill, "train_reference", fake_train)
    with pytest.raises(SystemExit):
        main(["train-reference", *budget, *argv])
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


def _recipe(tmp_path, text: str):
    path = tmp_path / "recipe.toml"
    path.write_text(text)
    return path


def test_a_recipe_file_sets_the_run_and_the_flags_override_it(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    path = _recipe(tmp_path, 'expert = "privileged"\nseed = 4\n[gaits]\ntrot = 0.5\npace = 0.5\n'
                             "[commands]\nstart_cruise_prob = 0.8\n[randomization]\ndynamics_set = \"wide\"\n")
    cfg = _captured(monkeypatch, ["--recipe", str(path)])
    assert (cfg.expert, cfg.seed, cfg.gaits) == ("privileged", 4, {"trot": 0.5, "pace": 0.5})
    # A nested table keeps the defaults of the keys it leaves out.
    assert cfg.commands.start_cruise_prob == 0.8 and cfg.commands.vx == TrainConfig().commands.vx
    assert cfg.randomization.dynamics_set == "wide" and cfg.randomization.push_prob == 0.5
    # --minutes 1 planned the steps; the flags win over the file.
    assert cfg.steps_per_iteration == TrainConfig.for_budget(1, seed=4).steps_per_iteration
    cfg = _captured(monkeypatch, ["--recipe", str(path), "--seed", "2", "--dynamics-prob", "0.3"])
    assert cfg.seed == 2 and (cfg.randomization.dynamics_set, cfg.randomization.dynamics_prob) == ("wide", 0.3)


def test_a_recipe_that_fixes_the_steps_takes_no_budget(monkeypatch: pytest.MonkeyPatch, tmp_path, capsys) -> None:
    path = _recipe(tmp_path, "steps_per_iteration = 1234\n")
    assert _captured(monkeypatch, ["--recipe", str(path)], budget=()).steps_per_iteration == 1234
    assert main(["train-reference", "--recipe", str(path), "--minutes", "5"]) != 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{path}: steps_per_iteration:" in err and "no --minutes" in err


@pytest.mark.parametrize(("text", "says"), [
    ("[commands]\nnope = 1\n", "commands.nope: expected one of the known keys"),
    ("[gaits]\npace = \"lots\"\n", "gaits.pace: expected a number, got str 'lots'"),
    ("[gaits]\ngallop = 1.0\n", "TrainConfig.gaits: unknown gait 'gallop'"),
    ("[commands]\nfast_span = [0.9, 0.5]\n", "CommandRanges.fast_span"),
    ("[randomization]\ndynamics_set = \"wild\"\n", "Randomization.dynamics_set: unknown 'wild'"),
    ("hidden = 12 12\n", "not valid TOML"),
])
def test_a_bad_recipe_is_one_line_naming_the_file_and_the_key(tmp_path, capsys, text: str, says: str) -> None:
    path = _recipe(tmp_path, text)
    assert main(["train-reference", "--recipe", str(path), "--out", str(tmp_path / "out")]) != 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err and says in err, err
    assert not (tmp_path / "out").exists()


def test_the_example_recipes_read_and_plan(monkeypatch: pytest.MonkeyPatch) -> None:
    from pathlib import Path

    recipes = sorted((Path(__file__).parents[2] / "examples" / "recipes").glob("*.toml"))
    assert recipes
    for path in recipes:
        cfg = _captured(monkeypatch, ["--recipe", str(path)], budget=("--minutes", "50"))
        assert cfg.steps_per_iteration == TrainConfig.for_budget(50, **read_recipe(path)).steps_per_iteration
    pace = _captured(monkeypatch, ["--recipe", str(recipes[0].with_name("privileged_pace.toml"))])
    assert (pace.expert, pace.gaits["pace"], pace.commands.start_cruise_prob) == ("privileged", 0.3, 0.8)
    assert (pace.randomization.dynamics_set, pace.randomization.dynamics_prob) == ("wide", 0.7)
    assert not pace.gyro
    gyro = _captured(monkeypatch, ["--recipe", str(recipes[0].with_name("privileged_pace_gyro.toml"))])
    assert gyro == dataclasses.replace(pace, gyro=True)
