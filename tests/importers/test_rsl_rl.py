"""rsl_rl checkpoints (model_N.pt) -> contract, graph and reference."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from legged_gym_sources import (  # noqa: E402
    legged_gym_contract,
    make_actor,
    rollout,
    write_policy_mlp,
    write_rsl_checkpoint,
)

from masq_deploy.errors import ContractError  # noqa: E402
from masq_deploy.importers import rsl_rl  # noqa: E402

CASES = {
    # name: (writer options, (architecture, rnn_type, recurrent_n, rnn_hidden), reference class)
    "v2-lstm": (dict(version="2", rnn_type="lstm"), ("rsl_rl_rnn", "lstm", 1, 32), "ActorReference"),
    "v2-gru-2-layers-normalizer": (dict(version="2", rnn_type="gru", layers=2, rnn_hidden=48, normalizer=True),
                                   ("rsl_rl_rnn", "gru", 2, 48), "ActorReference"),
    "v2-lstm-log-std-normalizer": (dict(version="2", std_type="log", normalizer=True), ("rsl_rl_rnn", "lstm", 1, 32),
                                   "ActorReference"),
    "v3-lstm-normalizer": (dict(version="3", normalizer=True, layers=2), ("rsl_rl_rnn", "lstm", 2, 32),
                           "ActorReference"),
    "v3-gru-state-dependent-std": (dict(version="3", rnn_type="gru", state_dependent_std=True),
                                   ("rsl_rl_rnn", "gru", 1, 32), "ActorReference"),
    "v2-mlp-normalizer": (dict(version="2", rnn_type=None, normalizer=True), ("mlp", "gru", 0, 0), "MlpReference"),
    "v3-mlp-normalizer": (dict(version="3", rnn_type=None, normalizer=True), ("mlp", "gru", 0, 0), "MlpReference"),
    "v5-lstm-normalizer": (dict(version="5", normalizer=True), ("rsl_rl_rnn", "lstm", 1, 32), "ActorReference"),
    "v5-mlp": (dict(version="5", rnn_type=None), ("mlp", "gru", 0, 0), "ActorReference"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_import(tmp_path: Path, name: str) -> None:
    options, (arch, rnn_type, layers, rnn_hidden), ref_cls = CASES[name]
    given = legged_gym_contract()
    src = rsl_rl.load(write_rsl_checkpoint(tmp_path / "model_1500.pt", **options), contract=given)
    c = src.contract
    assert src.format == "rsl_rl" and src.source.name == "model_1500.pt"
    net = c.network
    assert (net.architecture, net.rnn_type, net.recurrent_n, net.rnn_hidden) == (arch, rnn_type, layers, rnn_hidden)
    assert (net.obs_dim, net.act_dim, net.hidden) == (48, 12, [32, 32])
    # The rest of the contract is the one given.
    assert c.to_dict() | {"network": None} == type(c).from_dict(given, "given").to_dict() | {"network": None}
    assert type(src.reference).__name__ == ref_cls
    assert any(n.startswith(f"rsl_rl {'actor' if options['version'] == '5' else 'model'}_state_dict") for n in
               src.notes)
    assert any("normalizer" in n for n in src.notes) == bool(options.get("normalizer"))
    assert rollout(src) <= 1.0


def _expected_steps(path: Path, obs: np.ndarray, rnn_type: str, rnn_hidden: int, act_rows: int) -> np.ndarray:
    """rsl_rl 2.x's inference written out: (obs - mean) / (std + 0.01) -> memory_a.rnn -> actor -> the mean."""
    saved = torch.load(path, weights_only=True)
    sd = saved["model_state_dict"]
    norm = saved.get("obs_norm_state_dict") or {k[len("actor_obs_normalizer."):]: v for k, v in sd.items()
                                                  if k.startswith("actor_obs_normalizer.")}
    rnn = (torch.nn.LSTM if rnn_type == "lstm" else torch.nn.GRU)(obs.shape[-1], rnn_hidden)
    rnn.load_state_dict({k[len("memory_a.rnn."):]: v for k, v in sd.items() if k.startswith("memory_a.rnn.")})
    actor = make_actor(rnn_hidden, (32, 32), act_dim=act_rows)
    actor.load_state_dict({k[len("actor."):]: v for k, v in sd.items() if k.startswith("actor.")})
    out, state = [], None
    with torch.no_grad():
        for x in torch.from_numpy(obs):
            if norm:
                x = (x - norm["_mean"]) / (norm["_std"] + 0.01)
            y, state = rnn(x.unsqueeze(0), state)
            out.append(actor(y.squeeze(0))[..., :12].numpy())
    return np.stack(out)


@pytest.mark.parametrize(("options", "act_rows"), [
    (dict(version="2", rnn_type="lstm", normalizer=True), 12),
    (dict(version="3", rnn_type="gru", normalizer=True, state_dependent_std=True), 24),
])
def test_reference_is_rsl_rl_inference(tmp_path: Path, options: dict, act_rows: int) -> None:
    path = write_rsl_checkpoint(tmp_path / "model_1.pt", **options)
    src = rsl_rl.load(path, contract=legged_gym_contract())
    obs = np.random.default_rng(3).normal(0.0, 2.0, (20, 1, 48)).astype(np.float32)
    expected = _expected_steps(path, obs, options["rnn_type"], 32, act_rows)
    src.reference.reset()
    got = np.stack([src.reference.step(o) for o in obs])
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)


def _edited(path: Path, edit) -> Path:
    saved = torch.load(path, weights_only=True)
    edit(saved)
    torch.save(saved, path)
    return path


def _one_line(exc: pytest.ExceptionInfo[ContractError], *words: str) -> None:
    text = str(exc.value)
    assert "\n" not in text, text
    for w in words:
        assert w in text, text


def _actor_out(rows: int):
    def edit(saved: dict) -> None:
        sd = saved["model_state_dict"]
        sd["actor.4.weight"] = sd["actor.4.weight"][:rows]
        sd["actor.4.bias"] = sd["actor.4.bias"][:rows]
        sd["std"] = sd["std"][:rows]
    return edit


def _v5_state_dependent(saved: dict) -> None:
    sd = saved["actor_state_dict"]
    del sd["distribution.std_param"]
    sd["mlp.4.weight"] = torch.cat([sd["mlp.4.weight"]] * 2)
    sd["mlp.4.bias"] = torch.cat([sd["mlp.4.bias"]] * 2)


@pytest.mark.parametrize(("options", "edit", "words"), [
    (dict(), _actor_out(8), ("the actor outputs 8 actions", "a Go2 policy has 12")),
    (dict(), lambda s: s["model_state_dict"].update({"memory_a.rnn.weight_hr_l0": torch.zeros(32, 8)}),
     ("unknown rnn key layout", "memory_a.rnn.weight_hr_l0")),
    (dict(), lambda s: s["model_state_dict"].update({"memory_a.rnn.weight_ih_l0_reverse": torch.zeros(128, 48)}),
     ("unknown rnn key layout", "weight_ih_l0_reverse")),
    (dict(), lambda s: s["model_state_dict"].pop("memory_a.rnn.bias_hh_l0"),
     ("unknown rnn key layout", "missing memory_a.rnn.bias_hh_l0")),
    (dict(), lambda s: s.update(model=s.pop("model_state_dict")), ("no model_state_dict", "top-level keys")),
    (dict(normalizer=True), lambda s: s["obs_norm_state_dict"].update(_mean=torch.zeros(1, 45), _std=torch.ones(1, 45)),
     ("obs_norm_state_dict: the normalizer has 45 observations", "takes 48")),
    (dict(version="3", normalizer=True), lambda s: s["model_state_dict"].update(
        {"actor_obs_normalizer._mean": torch.full((1, 48), float("nan"))}), ("non-finite",)),
    (dict(version="5"), _v5_state_dependent, ("2 x 12", "Beta")),
    (dict(), lambda s: s["model_state_dict"].update({"actor.1.weight": torch.zeros(3)}), ("unknown actor layout",)),
])
def test_refusals(tmp_path: Path, options: dict, edit, words: tuple[str, ...]) -> None:
    path = _edited(write_rsl_checkpoint(tmp_path / "model_7.pt", **options), edit)
    with pytest.raises(ContractError) as exc:
        rsl_rl.load(path, contract=legged_gym_contract())
    _one_line(exc, "model_7.pt", *words)


def test_contract_refusals(tmp_path: Path) -> None:
    path = write_rsl_checkpoint(tmp_path / "model_2.pt")
    with pytest.raises(ContractError) as exc:
        rsl_rl.load(path, contract=legged_gym_contract(obs_dim=45))
    _one_line(exc, "model_2.pt", "memory_a.rnn.weight_ih_l0 takes 48 observations", "layout has 45")
    with pytest.raises(ContractError) as exc:
        rsl_rl.load(path, contract=legged_gym_contract(activation="swish"))
    _one_line(exc, "policy.activation", "'swish'")
    bare = tmp_path / "bare.pt"
    torch.save(torch.load(path, weights_only=True)["model_state_dict"], bare)
    with pytest.raises(ContractError) as exc:
        rsl_rl.load(bare, contract=legged_gym_contract())
    _one_line(exc, "bare.pt", "no model_state_dict: a bare state_dict")
    script = write_policy_mlp(tmp_path)
    with pytest.raises(ContractError) as exc:
        rsl_rl.load(script, contract=legged_gym_contract())
    _one_line(exc, "policy_1.pt", "TorchScript", "legged_gym format")
