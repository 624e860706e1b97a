"""Checkpoint import: layouts, inferred sizes, outputs against hand-written forwards, and every error message."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from masq_deploy.errors import CheckpointError  # noqa: E402
from masq_deploy.export import load_checkpoint  # noqa: E402


def _rollout_matches(actor, ref, sd: dict, *, obs_dim: int, h_shape: tuple[int, int, int], harl: bool = False,
                     activation: str = "relu", steps: int = 12) -> float:
    """Step the loaded actor and the reference side by side (a reset at step 6); return the worst error."""
    g = torch.Generator().manual_seed(1)
    n = h_shape[0]
    h_mod = torch.zeros(h_shape)
    h_ref = torch.zeros(h_shape)
    worst = 0.0
    with torch.inference_mode():
        for k in range(steps):
            obs = torch.randn(n, obs_dim, generator=g) * 2
            masks = torch.zeros(n, 1) if k == 6 else torch.ones(n, 1)
            a_mod, h_mod = actor(obs, h_mod, masks)
            a_ref, h_ref = ref(sd, obs, h_ref, masks, activation=activation, harl=harl)
            worst = max(worst, (a_mod - a_ref).abs().max().item(), (h_mod - h_ref).abs().max().item())
    return worst


@pytest.mark.parametrize(("layer_n", "recurrent_n", "hidden"), list(itertools.product((1, 2), (1, 2), (64, 128))))
def test_mappo_layouts_import_and_match_the_reference(builders, write_pt, layer_n, recurrent_n, hidden):
    sd = builders["mappo"](hidden=hidden, layer_n=layer_n, recurrent_n=recurrent_n, seed=layer_n + recurrent_n)
    ckpt = load_checkpoint(write_pt(sd))
    s = ckpt.spec
    assert (s.layout, s.obs_dim, s.act_dim) == ("mappo_rnn", 35, 3)
    assert s.hidden == (hidden,) * (layer_n + 1)
    assert (s.recurrent_n, s.rnn_hidden, s.feature_norm) == (recurrent_n, hidden, True)
    actor = ckpt.build_actor("relu")
    # MAPPO's own key names, no renaming: the module's state_dict has exactly the checkpoint's keys.
    assert set(actor.state_dict()) == set(sd)
    err = _rollout_matches(actor, builders["ref_mappo"], sd, obs_dim=35, h_shape=(4, recurrent_n, hidden))
    assert err < 1e-5


def test_activation_comes_from_the_spec_not_the_weights(builders, write_pt):
    sd = builders["mappo"](hidden=64)
    ckpt = load_checkpoint(write_pt(sd))
    tanh = ckpt.build_actor("tanh")
    assert _rollout_matches(tanh, builders["ref_mappo"], sd, obs_dim=35, h_shape=(4, 1, 64), activation="tanh") < 1e-5
    relu = ckpt.build_actor("relu")
    assert _rollout_matches(relu, builders["ref_mappo"], sd, obs_dim=35, h_shape=(4, 1, 64), activation="tanh") > 1e-3


def test_mappo_without_feature_norm_reads_obs_dim_from_fc1(builders, write_pt):
    sd = builders["mappo"](obs=40, feature_norm=False)
    ckpt = load_checkpoint(write_pt(sd))
    assert (ckpt.spec.obs_dim, ckpt.spec.feature_norm, ckpt.spec.obs_dim_key) == (40, False, "base.mlp.fc1.0.weight")
    err = _rollout_matches(ckpt.build_actor("relu"), builders["ref_mappo"], sd, obs_dim=40, h_shape=(4, 1, 64))
    assert err < 1e-5


@pytest.mark.parametrize("recurrent_n", [1, 2])
def test_harl_layout_maps_onto_the_same_module(builders, write_pt, recurrent_n):
    sd = builders["harl"](hidden=(96, 64), recurrent_n=recurrent_n)
    ckpt = load_checkpoint(write_pt(sd, "actor_agent0.pt"))
    s = ckpt.spec
    assert (s.layout, s.obs_dim, s.hidden, s.recurrent_n, s.rnn_hidden, s.act_dim) == (
        "harl_rnn", 35, (96, 64), recurrent_n, 64, 3)
    actor = ckpt.build_actor("relu")
    assert torch.equal(actor.act.action_out.logstd._bias, sd["act.action_out.log_std"].reshape(3, 1))
    err = _rollout_matches(actor, builders["ref_mappo"], sd, obs_dim=35, h_shape=(4, recurrent_n, 64), harl=True)
    assert err < 1e-5


@pytest.mark.parametrize("normalizer", [False, True])
def test_rsl_rl_mlp_imports_and_skips_the_critic(builders, write_pt, normalizer):
    blob = builders["rsl"](normalizer=normalizer)
    ckpt = load_checkpoint(write_pt(blob, "model_1500.pt"))
    s = ckpt.spec
    assert (s.layout, s.obs_dim, s.hidden, s.act_dim, s.recurrent_n) == ("mlp", 45, (128, 64, 32), 12, 0)
    assert s.obs_normalizer is normalizer
    assert ckpt.wrapper == "model_state_dict"
    assert not any(k.startswith("critic.") for k in ckpt.state_dict)
    actor = ckpt.build_actor("elu")
    obs = torch.randn(1, 45, generator=torch.Generator().manual_seed(3)) * 3
    with torch.inference_mode():
        got, want = actor(obs), builders["ref_rsl"](blob["model_state_dict"], obs)
    assert (got - want).abs().max().item() < 1e-5


def test_rsl_rl_2x_normalizer_saved_beside_the_model_is_baked_in(builders, write_pt):
    blob = builders["rsl"](normalizer=True)
    model = blob["model_state_dict"]
    blob["obs_norm_state_dict"] = {k.split(".", 1)[1]: model.pop(k) for k in list(model)
                                   if k.startswith("actor_obs_normalizer.")}
    ckpt = load_checkpoint(write_pt(blob))
    assert ckpt.spec.obs_normalizer
    obs = torch.randn(1, 45)
    ref_model = {**model, **{f"actor_obs_normalizer.{k}": v for k, v in blob["obs_norm_state_dict"].items()}}
    with torch.inference_mode():
        assert (ckpt.build_actor("elu")(obs) - builders["ref_rsl"](ref_model, obs)).abs().max().item() < 1e-5


@pytest.mark.parametrize("wrapper", ["model_state_dict", "actor", "state_dict"])
def test_wrapped_state_dicts_are_found(builders, write_pt, wrapper):
    ckpt = load_checkpoint(write_pt({wrapper: builders["mappo"](), "step": 7}))
    assert (ckpt.wrapper, ckpt.spec.layout) == (wrapper, "mappo_rnn")


def test_a_directory_resolves_to_actor_pt_or_actor_agent0_pt(builders, write_pt, tmp_path):
    write_pt(builders["harl"](), "run/actor_agent0.pt")
    assert load_checkpoint(tmp_path / "run").path.name == "actor_agent0.pt"
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match=r"a directory without actor\.pt or actor_agent0\.pt"):
        load_checkpoint(tmp_path / "empty")


def test_float64_checkpoints_are_read_as_float32(builders, write_pt):
    sd = {k: v.double() for k, v in builders["mappo"]().items()}
    ckpt = load_checkpoint(write_pt(sd))
    assert all(v.dtype == torch.float32 for v in ckpt.state_dict.values())


def test_sha256_is_the_file_digest(builders, write_pt):
    import hashlib

    path = write_pt(builders["mappo"]())
    assert load_checkpoint(path).sha256 == hashlib.sha256(path.read_bytes()).hexdigest()


# ---- errors: one line, naming the file ---------------------------------------------------------------------------

def _error(path: Path) -> str:
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(str(path))
    return msg


def test_truncated_checkpoint(builders, write_pt):
    path = write_pt(builders["mappo"]())
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 100, 300):
        path.write_bytes(data[:cut])
        assert "not a torch checkpoint (truncated or corrupted zip archive; " in _error(path)


def test_text_file_renamed_pt(tmp_path):
    path = tmp_path / "actor.pt"
    path.write_text("step,reward\n1,0.5\n")
    assert "not a torch checkpoint (starts with b'step,rew'" in _error(path)


def test_empty_file(tmp_path):
    path = tmp_path / "actor.pt"
    path.write_bytes(b"")
    assert _error(path).endswith("not a torch checkpoint (empty file)")


def test_missing_file(tmp_path):
    assert _error(tmp_path / "nope.pt").endswith("file not found")


def test_pickled_objects_are_refused_by_weights_only(write_pt):
    path = write_pt({"model": torch.nn.Linear(2, 2)})
    assert "torch.load(weights_only=True) refuses" in _error(path)


def test_a_bare_tensor_is_not_a_state_dict(write_pt):
    assert "expected a state_dict (a dict of tensors), got Tensor" in _error(write_pt(torch.zeros(3)))


def test_no_state_dict_inside_lists_the_top_level_keys(write_pt):
    msg = _error(write_pt({"iter": 3, "infos": {"a": 1}}))
    assert "no state_dict found: top-level keys ['infos', 'iter']" in msg


def test_unknown_layout_lists_keys_found_and_layouts_known(write_pt):
    msg = _error(write_pt({"encoder.weight": torch.zeros(2, 2), "head.bias": torch.zeros(2)}))
    assert "unknown actor layout: found keys encoder.weight, head.bias (2 in all)" in msg
    for name in ("mappo_rnn", "harl_rnn", "mlp"):
        assert name in msg


def test_missing_key_is_listed(builders, write_pt):
    sd = builders["mappo"]()
    del sd["base.mlp.fc1.2.bias"], sd["rnn.norm.weight"]
    msg = _error(write_pt(sd))
    assert "does not match the mappo_rnn layout" in msg
    assert "missing keys: base.mlp.fc1.2.bias, rnn.norm.weight" in msg


def test_wrong_shape_lists_found_and_expected(builders, write_pt):
    sd = builders["mappo"](hidden=64)
    sd["base.mlp.fc2.0.0.weight"] = torch.zeros(64, 63)
    msg = _error(write_pt(sd))
    assert "shapes found vs expected: base.mlp.fc2.0.0.weight (64, 63) expected (64, 64)" in msg


def test_unexpected_key_is_listed(builders, write_pt):
    sd = builders["mappo"]()
    sd["base.mlp.fc3.weight"] = torch.zeros(3)
    assert "unexpected keys: base.mlp.fc3.weight" in _error(write_pt(sd))


def test_actor_without_gru_is_refused(builders, write_pt):
    sd = {k: v for k, v in builders["mappo"]().items() if not k.startswith("rnn.")}
    sd["act.action_out.fc_mean.weight"] = torch.zeros(3, 64)
    assert "no GRU (rnn.rnn.weight_ih_l0)" in _error(write_pt(sd))


def test_non_finite_weights_are_refused(builders, write_pt):
    sd = builders["mappo"]()
    sd["rnn.rnn.weight_hh_l0"][0, 0] = float("nan")
    assert "non-finite values (NaN or inf) in rnn.rnn.weight_hh_l0" in _error(write_pt(sd))


def test_rsl_rl_wrong_std_shape_is_caught(builders, write_pt):
    blob = builders["rsl"]()
    blob["model_state_dict"]["std"] = torch.ones(11)
    assert "std (11,) expected (12,)" in _error(write_pt(blob))


def test_missing_first_layer_is_reported_as_missing_not_unknown(builders, write_pt):
    sd = builders["mappo"]()
    del sd["base.mlp.fc1.0.weight"]
    msg = _error(write_pt(sd))
    assert "missing keys: base.mlp.fc1.0.weight" in msg and "shapes found" not in msg
