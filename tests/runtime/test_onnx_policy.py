"""OnnxPolicy: loads only files that match their contract, steps without torch, resets the GRU state."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")

from masq_deploy.errors import ContractError, PolicyLoadError  # noqa: E402
from masq_deploy.runtime import REQUIRED_METADATA, OnnxPolicy  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
MASQ = ROOT / "examples" / "masq_example"
PPO = ROOT / "examples" / "ppo_baseline"


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict[str, Path]:
    """The two examples exported once (export needs torch; the policy under test does not)."""
    pytest.importorskip("torch")
    from masq_deploy.export import export_policy

    out = tmp_path_factory.mktemp("policies")
    return {"masq": export_policy(MASQ / "actor.pt", MASQ / "spec.toml", out / "masq.onnx", steps=40).path,
            "ppo": export_policy(PPO / "model.pt", PPO / "spec.toml", out / "ppo.onnx", steps=40).path}


def _obs(seed: int, steps: int, shape: tuple[int, int]) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((steps, *shape)).astype(np.float32)


def _rollout(policy: OnnxPolicy, obs: np.ndarray) -> np.ndarray:
    return np.stack([policy.step(o).copy() for o in obs])


def _edited(src: Path, dst: Path, edit) -> Path:
    model = onnx.load(str(src))
    edit(model)
    onnx.save(model, str(dst))
    return dst


def _set_meta(model, key: str, value: str | None) -> None:
    kept = [(p.key, p.value) for p in model.metadata_props if p.key != key]
    del model.metadata_props[:]
    for k, v in kept:
        model.metadata_props.add(key=k, value=v)
    if value is not None:
        model.metadata_props.add(key=key, value=value)


def _contract_json(path: Path) -> dict:
    return json.loads({p.key: p.value for p in onnx.load(str(path)).metadata_props}["masq_deploy.contract"])


# ---- loading and stepping ------------------------------------------------------------------------------------------

def test_attributes_come_from_the_contract(exported):
    policy = OnnxPolicy.load(exported["masq"])
    assert (policy.recurrent, policy.num_agents, policy.obs_dim, policy.act_dim) == (True, 4, 35, 3)
    assert policy.contract.policy.name == "masq_example"
    assert policy.inputs == {"obs": ((4, 35), "tensor(float)"), "h_in": ((1, 4, 64), "tensor(float)")}
    assert policy.hidden.shape == (1, 4, 64) and not policy.hidden.any()


def test_step_matches_torch_and_carries_the_state(exported):
    torch = pytest.importorskip("torch")
    from masq_deploy.export import load_checkpoint

    actor = load_checkpoint(MASQ / "actor.pt").build_actor("relu")
    policy = OnnxPolicy.load(exported["masq"])
    obs = _obs(0, 30, (4, 35))
    h = torch.zeros(1, 4, 64)
    with torch.inference_mode():
        for o in obs:
            ref, h = actor.step(torch.from_numpy(o), h)
            np.testing.assert_allclose(policy.step(o), ref.numpy(), atol=1e-5, rtol=0)
            np.testing.assert_allclose(policy.hidden, h.numpy(), atol=1e-5, rtol=0)
    assert np.abs(policy.hidden).max() > 0.01  # the state moved, so carrying it was tested


def test_reset_makes_outputs_equal_a_fresh_policy(exported):
    used, fresh = OnnxPolicy.load(exported["masq"]), OnnxPolicy.load(exported["masq"])
    _rollout(used, _obs(1, 17, (4, 35)))  # an odd count leaves the state in the second buffer
    probe = _obs(2, 10, (4, 35))
    without_reset = _rollout(used, probe[:3])
    used.reset()
    assert not used.hidden.any()
    after = _rollout(used, probe)
    assert np.array_equal(after, _rollout(fresh, probe))
    assert not np.allclose(without_reset, after[:3], atol=1e-4)  # the state mattered before the reset


def test_the_state_is_per_step_not_per_call_order(exported):
    """Stepping the same inputs twice after a reset gives the same outputs: nothing else is carried."""
    policy = OnnxPolicy.load(exported["masq"])
    probe = _obs(3, 8, (4, 35))
    first = _rollout(policy, probe)
    policy.reset()
    assert np.array_equal(first, _rollout(policy, probe))


def test_step_returns_an_internal_buffer_overwritten_by_the_next_step(exported):
    policy = OnnxPolicy.load(exported["masq"])
    obs = _obs(4, 2, (4, 35))
    a = policy.step(obs[0])
    kept = a.copy()
    b = policy.step(obs[1])
    assert b is a and not np.array_equal(a, kept)


def test_hidden_is_read_only(exported):
    policy = OnnxPolicy.load(exported["masq"])
    with pytest.raises(ValueError):
        policy.hidden[0, 0, 0] = 1.0


def test_feed_forward_policy(exported):
    policy = OnnxPolicy.load(exported["ppo"])
    assert (policy.recurrent, policy.num_agents, policy.obs_dim, policy.act_dim) == (False, 1, 45, 12)
    obs = _obs(5, 3, (1, 45))
    first = _rollout(policy, obs)
    assert first.shape == (3, 1, 12)
    policy.reset()
    assert np.array_equal(first, _rollout(policy, obs))


@pytest.mark.parametrize(("obs", "got"), [
    (np.zeros((4, 34), np.float32), "got float32 [4, 34]"),
    (np.zeros((4, 35), np.float64), "got float64 [4, 35]"),
    (np.zeros(140, np.float32), "got float32 [140]"),
    ([[0.0] * 35] * 4, "got list"),
])
def test_step_rejects_wrong_shape_or_dtype(exported, obs, got):
    policy = OnnxPolicy.load(exported["masq"])
    with pytest.raises(ValueError, match=re.escape("obs: expected a float32 array of shape [4, 35], " + got)):
        policy.step(obs)


def test_step_accepts_non_contiguous_views(exported):
    policy = OnnxPolicy.load(exported["masq"])
    big = _obs(6, 1, (35, 4))[0]
    a = policy.step(big.T).copy()
    policy.reset()
    assert np.array_equal(a, policy.step(np.ascontiguousarray(big.T)))


# ---- load errors ---------------------------------------------------------------------------------------------------

def _load_error(path: Path, exc: type = PolicyLoadError) -> str:
    with pytest.raises(exc) as info:
        OnnxPolicy.load(path)
    msg = str(info.value)
    assert msg.startswith(str(path)) and "\n" not in msg
    return msg


def test_missing_file(tmp_path):
    assert _load_error(tmp_path / "none.onnx").endswith("file not found")


def test_file_that_is_not_onnx(tmp_path):
    path = tmp_path / "policy.onnx"
    path.write_text("this is a text file")
    assert ": not an ONNX model (" in _load_error(path)


def test_wrong_input_name(exported, tmp_path):
    def rename(model):
        model.graph.input[0].name = "observation"
        for node in model.graph.node:
            node.input[:] = ["observation" if i == "obs" else i for i in node.input]

    msg = _load_error(_edited(exported["masq"], tmp_path / "renamed.onnx", rename))
    assert "graph has inputs ['observation', 'h_in'] and outputs ['actions', 'h_out']" in msg
    assert "expected inputs ['obs', 'h_in'] -> outputs ['actions', 'h_out'] (GRU)" in msg
    assert "['obs', 'h_in', 'c_in'] -> ['actions', 'h_out', 'c_out'] (LSTM)" in msg


def test_file_without_contract_metadata(exported, tmp_path):
    path = _edited(exported["masq"], tmp_path / "bare.onnx", lambda m: m.metadata_props.__delitem__(slice(None)))
    assert f"metadata keys missing: {', '.join(REQUIRED_METADATA)}" in _load_error(path)


def test_one_missing_metadata_key_is_named(exported, tmp_path):
    path = _edited(exported["masq"], tmp_path / "nosha.onnx",
                   lambda m: _set_meta(m, "masq_deploy.checkpoint_sha256", None))
    assert _load_error(path).endswith("metadata keys missing: masq_deploy.checkpoint_sha256 (is this a file "
                                      "written by 'masq-deploy export'?)")


def test_invalid_contract_json_gives_the_contract_error(exported, tmp_path):
    path = _edited(exported["masq"], tmp_path / "badjson.onnx",
                   lambda m: _set_meta(m, "masq_deploy.contract", "{not json"))
    assert "the policy contract is not valid JSON" in _load_error(path, ContractError)


def test_incomplete_contract_names_the_key(exported, tmp_path):
    data = _contract_json(exported["masq"])
    del data["network"]["obs_dim"]
    path = _edited(exported["masq"], tmp_path / "noobs.onnx",
                   lambda m: _set_meta(m, "masq_deploy.contract", json.dumps(data)))
    assert "network.obs_dim: expected this key (it is required)" in _load_error(path, ContractError)


def test_contract_without_network_section(exported, tmp_path):
    data = _contract_json(exported["masq"])
    data["network"] = None
    path = _edited(exported["masq"], tmp_path / "nonet.onnx",
                   lambda m: _set_meta(m, "masq_deploy.contract", json.dumps(data)))
    assert "has no network section" in _load_error(path, ContractError)


def test_contract_that_disagrees_with_the_graph(exported, tmp_path):
    data = _contract_json(exported["masq"])
    data["network"]["rnn_hidden"] = 32
    path = _edited(exported["masq"], tmp_path / "h32.onnx",
                   lambda m: _set_meta(m, "masq_deploy.contract", json.dumps(data)))
    msg = _load_error(path)
    assert "graph disagrees with its contract" in msg
    assert "h_in [1, 4, 64] expected [1, 4, 32]" in msg and "h_out [1, 4, 64] expected [1, 4, 32]" in msg


def test_contract_saying_feed_forward_for_a_recurrent_graph(exported, tmp_path):
    data = _contract_json(exported["masq"])
    data["network"]["recurrent_n"] = 0
    path = _edited(exported["masq"], tmp_path / "r0.onnx",
                   lambda m: _set_meta(m, "masq_deploy.contract", json.dumps(data)))
    assert "graph is recurrent but the contract says recurrent_n = 0" in _load_error(path)


def test_runtime_never_imports_torch(exported):
    code = ("import sys; sys.modules['torch'] = None; import numpy as np; from masq_deploy.runtime import OnnxPolicy; "
            f"p = OnnxPolicy.load({str(exported['masq'])!r}); print(p.step(np.zeros((4, 35), np.float32)).shape)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "(4, 3)"


@pytest.fixture(scope="module")
def lstm_policy(tmp_path_factory) -> tuple[Path, object]:
    """A whole-body LSTM policy (2 layers of 16) as an ONNX file with h and c state, and its torch twin."""
    torch = pytest.importorskip("torch")
    from masq_deploy.contract import PolicyContract

    class Net(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.rnn = torch.nn.LSTM(10, 16, num_layers=2)
            self.out = torch.nn.Linear(16, 12)

        def forward(self, obs, h, c):
            y, (h2, c2) = self.rnn(obs.unsqueeze(0), (h, c))
            return self.out(y.squeeze(0)), h2, c2

    torch.manual_seed(0)
    net = Net().eval()
    path = tmp_path_factory.mktemp("lstm") / "lstm.onnx"
    z = torch.zeros(2, 1, 16)
    torch.onnx.export(net, (torch.zeros(1, 10), z, z), str(path), input_names=["obs", "h_in", "c_in"],
                      output_names=["actions", "h_out", "c_out"], opset_version=17, dynamo=False)
    contract = PolicyContract.from_dict({
        "policy": {"kind": "single_agent"}, "obs_clip": 0.0,
        "observation": [{"term": "projected_gravity"}, {"term": "base_lin_vel"}, {"term": "base_ang_vel"},
                        {"term": "commands", "size": 1}],
        "network": {"architecture": "rsl_rl_rnn", "obs_dim": 10, "act_dim": 12, "hidden": [16],
                    "recurrent_n": 2, "rnn_hidden": 16, "rnn_type": "lstm"}}, "t")
    model = onnx.load(str(path))
    for key, value in (("masq_deploy.contract", contract.to_json()), ("masq_deploy.checkpoint_sha256", "0" * 64),
                       ("masq_deploy.version", "0"), ("masq_deploy.source_checkpoint", "lstm.pt")):
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))
    return path, net


def test_an_lstm_policy_carries_h_and_c_and_matches_torch(lstm_policy):
    import torch

    path, net = lstm_policy
    policy = OnnxPolicy.load(path)
    assert policy.recurrent and policy.state_names == (("h_in", "h_out"), ("c_in", "c_out"))
    obs = _obs(1, 30, (1, 10))
    h = c = torch.zeros(2, 1, 16)
    with torch.inference_mode():
        for k, o in enumerate(obs):
            if k == 15:
                policy.reset()
                h = c = torch.zeros(2, 1, 16)
            ref, h, c = net(torch.from_numpy(o), h, c)
            np.testing.assert_allclose(policy.step(o), ref.numpy(), atol=1e-5, rtol=1e-5)
            np.testing.assert_allclose(policy.state("c_in"), c.numpy(), atol=1e-5)
            np.testing.assert_allclose(policy.hidden, h.numpy(), atol=1e-5)
    assert np.abs(policy.state("c_in")).max() > 0.01
    policy.reset()
    assert not policy.state("c_in").any() and not policy.hidden.any()


def test_an_lstm_graph_that_disagrees_with_its_contract_is_refused(lstm_policy, tmp_path):
    path, _ = lstm_policy
    data = _contract_json(path)
    data["network"]["rnn_type"] = "gru"
    gru = _edited(path, tmp_path / "gru.onnx", lambda m: _set_meta(m, "masq_deploy.contract", json.dumps(data)))
    assert "graph carries h and c (an LSTM) but the contract says rnn_type = 'gru'" in _load_error(gru)
    data = _contract_json(path)
    data["network"]["rnn_hidden"] = 32
    wide = _edited(path, tmp_path / "wide.onnx", lambda m: _set_meta(m, "masq_deploy.contract", json.dumps(data)))
    msg = _load_error(wide)
    assert "h_in [2, 1, 16] expected [2, 1, 32]" in msg and "c_in [2, 1, 16] expected [2, 1, 32]" in msg
