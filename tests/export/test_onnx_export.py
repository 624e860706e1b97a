"""ONNX export: one self-contained file with the contract inside, written only when onnxruntime matches torch."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

import masq_deploy  # noqa: E402
from masq_deploy.contract import PolicyContract  # noqa: E402
from masq_deploy.errors import ContractError, ExportError  # noqa: E402
from masq_deploy.export import export_policy  # noqa: E402
from masq_deploy.runtime import OnnxPolicy  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
MASQ = ROOT / "examples" / "masq_example"
PPO = ROOT / "examples" / "ppo_baseline"


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    """The MASQ example exported once for the module: (report, path)."""
    out = tmp_path_factory.mktemp("masq") / "policy.onnx"
    report = export_policy(MASQ / "actor.pt", MASQ / "spec.toml", out)
    return report, out


def test_example_export_passes_parity_over_200_steps_with_a_reset(example):
    report, out = example
    p = report.parity
    assert report.written and out.is_file()
    assert (report.steps, p.steps, p.reset_step) == (200, 200, 100)
    assert p.finite and 0.0 <= report.max_abs_err <= 1e-5
    assert report.max_abs_err == max(p.action_err, p.hidden_err)
    # The GRU state was compared too, and every observation segment was exercised.
    assert p.hidden_err > 0.0
    assert set(p.segments) == {"random", "sinusoid", "constant", "large"}
    assert max(p.segments.values()) == report.max_abs_err


def test_the_file_is_single_and_self_contained(example, tmp_path):
    report, out = example
    assert sorted(os.listdir(out.parent)) == ["policy.onnx"]  # no .onnx.data, no temp file left behind
    model = onnx.load(str(out), load_external_data=False)
    from onnx.external_data_helper import uses_external_data

    assert not any(uses_external_data(t) for t in model.graph.initializer)
    onnx.checker.check_model(model, full_check=True)
    # Copied alone into another directory, it still loads and runs.
    alone = tmp_path / "elsewhere.onnx"
    shutil.copyfile(out, alone)
    policy = OnnxPolicy.load(alone)
    assert np.isfinite(policy.step(np.zeros((4, 35), np.float32))).all()
    assert report.file_bytes == out.stat().st_size
    assert report.onnx_sha256 == hashlib.sha256(out.read_bytes()).hexdigest()


def test_graph_io_names_and_shapes(example):
    _, out = example
    graph = onnx.load(str(out)).graph

    def dims(values):
        return {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim] for v in values}

    assert dims(graph.input) == {"obs": [4, 35], "h_in": [1, 4, 64]}
    assert dims(graph.output) == {"actions": [4, 3], "h_out": [1, 4, 64]}
    assert all(v.type.tensor_type.elem_type == onnx.TensorProto.FLOAT for v in [*graph.input, *graph.output])


def test_metadata_carries_contract_checksum_version_and_source(example):
    report, out = example
    meta = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert meta["masq_deploy.checkpoint_sha256"] == hashlib.sha256((MASQ / "actor.pt").read_bytes()).hexdigest()
    assert meta["masq_deploy.version"] == masq_deploy.__version__
    assert meta["masq_deploy.source_checkpoint"] == "actor.pt"
    contract = PolicyContract.from_json(meta["masq_deploy.contract"], "meta")
    assert contract.to_json() == report.contract.to_json()
    net = contract.network
    assert (net.architecture, net.obs_dim, net.act_dim, net.hidden, net.recurrent_n, net.rnn_hidden) == (
        "mappo_rnn", 35, 3, [64, 64], 1, 64)
    assert json.loads(meta["masq_deploy.contract"])["policy"]["name"] == "masq_example"


def test_onnx_policy_reproduces_the_hand_written_reference(example, builders):
    """The whole chain (import, module, trace, onnxruntime) against plain-torch equations on the raw tensors."""
    _, out = example
    sd = torch.load(MASQ / "actor.pt", weights_only=True)
    policy = OnnxPolicy.load(out)
    rng = np.random.default_rng(5)
    h = torch.zeros(4, 1, 64)
    worst = 0.0
    for k in range(60):
        obs = rng.standard_normal((4, 35)).astype(np.float32) * (1 + k % 3)
        masks = torch.ones(4, 1)
        if k == 30:
            policy.reset()
            masks = torch.zeros(4, 1)
        ref, h = builders["ref_mappo"](sd, torch.from_numpy(obs), h, masks)
        got = policy.step(obs)
        worst = max(worst, float(np.abs(got - ref.numpy()).max()),
                    float(np.abs(policy.hidden - h.transpose(0, 1).numpy()).max()))
    assert worst < 1e-5


def test_ppo_baseline_exports_without_hidden_state(tmp_path):
    report = export_policy(PPO / "model.pt", PPO / "spec.toml", tmp_path / "ppo.onnx")
    graph = onnx.load(str(report.path)).graph
    assert [v.name for v in graph.input] == ["obs"]
    assert [v.name for v in graph.output] == ["actions"]
    policy = OnnxPolicy.load(report.path)
    assert (policy.recurrent, policy.num_agents, policy.obs_dim, policy.act_dim) == (False, 1, 45, 12)
    assert report.max_abs_err <= 1e-5 and report.parity.hidden_err == 0.0
    assert report.contract.network.architecture == "mlp" and report.contract.network.recurrent_n == 0


@pytest.mark.parametrize("layout", ["harl", "mappo_r2"])
def test_other_recurrent_layouts_export(builders, write_pt, write_spec, tmp_path, layout):
    sd = builders["harl"](hidden=(64, 64)) if layout == "harl" else builders["mappo"](hidden=64, recurrent_n=2)
    report = export_policy(write_pt(sd), write_spec(), tmp_path / "p.onnx", steps=40)
    policy = OnnxPolicy.load(report.path)
    r = 1 if layout == "harl" else 2
    assert policy.hidden.shape == (r, 4, 64)
    assert report.max_abs_err <= 1e-5


def test_parity_failure_refuses_to_write_and_reports_the_figure(tmp_path):
    out = tmp_path / "policy.onnx"
    out.write_bytes(b"previous export")
    with pytest.raises(ExportError) as info:
        export_policy(MASQ / "actor.pt", MASQ / "spec.toml", out, atol=1e-12, rtol=0.0)
    msg = str(info.value)
    report = info.value.report
    assert report.max_abs_err > 1e-12 and not report.written and report.parity.worst > 1.0
    assert (f"max abs error {report.max_abs_err:.3g}, max rel error {report.max_rel_err:.3g} exceed atol 1e-12 + "
            "rtol 0 * |value|") in msg
    assert f"{out} was not written" in msg and "\n" not in msg
    assert out.read_bytes() == b"previous export"  # the earlier file is untouched
    assert sorted(os.listdir(tmp_path)) == ["policy.onnx"]  # and the staged file is gone


def test_spec_whose_layout_sums_to_36_is_refused(builders, write_spec, tmp_path):
    spec = write_spec(builders["spec_36"])
    with pytest.raises(ContractError) as info:
        export_policy(MASQ / "actor.pt", spec, tmp_path / "p.onnx")
    msg = str(info.value)
    assert msg.startswith(f"{spec}: observation layout sums to 36")
    assert f"but {MASQ / 'actor.pt'} expects 35 (base.feature_norm.weight)" in msg
    assert not (tmp_path / "p.onnx").exists()


def test_policy_kind_must_match_the_layout(write_spec, tmp_path):
    with pytest.raises(ContractError, match=r"policy.kind = 'single_agent' but .* set policy.kind = 'multi_agent'"):
        export_policy(MASQ / "actor.pt", PPO / "spec.toml", tmp_path / "p.onnx")
    with pytest.raises(ContractError, match=r"policy.kind = 'multi_agent' but .* holds a mlp actor"):
        export_policy(PPO / "model.pt", MASQ / "spec.toml", tmp_path / "p.onnx")


def test_action_size_must_match_the_policy_kind(builders, write_pt, write_spec, tmp_path):
    path = write_pt(builders["mappo"](act=4))
    with pytest.raises(ContractError, match=r"outputs 3 actions per agent but .* outputs 4 "
                                            r"\(act.action_out.fc_mean.weight\)"):
        export_policy(path, write_spec(), tmp_path / "p.onnx")


def test_too_few_steps_and_bad_tol_are_refused(tmp_path):
    with pytest.raises(ExportError, match="at least 8 steps"):
        export_policy(MASQ / "actor.pt", MASQ / "spec.toml", tmp_path / "p.onnx", steps=4)
    with pytest.raises(ExportError, match="atol must be a number >= 0, got nan"):
        export_policy(MASQ / "actor.pt", MASQ / "spec.toml", tmp_path / "p.onnx", atol=float("nan"))
    with pytest.raises(ExportError, match="rtol must be a number >= 0, got -1"):
        export_policy(MASQ / "actor.pt", MASQ / "spec.toml", tmp_path / "p.onnx", rtol=-1.0)


def _large_output_actor(builders) -> dict:
    """A healthy 128-wide, 2-layer recurrent actor whose actions reach about 30 (a large output layer)."""
    sd = builders["mappo"](hidden=128, layer_n=2, recurrent_n=2, seed=3)
    sd["act.action_out.fc_mean.weight"] = sd["act.action_out.fc_mean.weight"] * 20.0
    return sd


def test_a_large_output_actor_is_not_refused_for_float32_rounding(builders, write_pt, write_spec, tmp_path):
    path, spec = write_pt(_large_output_actor(builders)), write_spec()
    report = export_policy(path, spec, tmp_path / "p.onnx")
    p = report.parity
    big = np.abs(p_actions := _rollout_actions(report.path)).max()
    assert big > 5.0, f"the actions should reach several units, got {big:.3g} (of {p_actions.shape})"
    assert report.written and p.worst <= 1.0
    assert 1e-5 < report.max_abs_err < 1e-4 and report.max_rel_err < 1e-4, report
    # The former check, absolute error alone within 1e-5, refuses this healthy actor.
    with pytest.raises(ExportError, match="exceed atol 1e-05 [+] rtol 0"):
        export_policy(path, spec, tmp_path / "q.onnx", atol=1e-5, rtol=0.0)


def _rollout_actions(path) -> np.ndarray:
    policy = OnnxPolicy.load(path)
    rng = np.random.default_rng(0)
    return np.stack([policy.step(rng.standard_normal((4, 35)).astype(np.float32)).copy() for _ in range(50)])


def test_a_wrong_weight_is_caught_by_the_default_tolerance(builders, write_pt, write_spec, tmp_path):
    """The graph's first GRU weight off by 1e-3 of its value, one element: parity at the defaults refuses it."""
    import onnx
    import torch

    from masq_deploy.export.checkpoint import load_checkpoint
    from masq_deploy.export.onnx_export import parity_observations, run_parity, segment_starts

    path = write_pt(_large_output_actor(builders))
    report = export_policy(path, write_spec(), tmp_path / "p.onnx")
    model = onnx.load(str(report.path))
    init = max(model.graph.initializer, key=lambda t: int(np.prod(t.dims)))
    values = onnx.numpy_helper.to_array(init).copy()
    flat = values.reshape(-1)
    i = int(np.abs(flat).argmax())
    flat[i] *= 1.001
    init.CopyFrom(onnx.numpy_helper.from_array(values, init.name))
    bad = tmp_path / "bad.onnx"
    onnx.save(model, str(bad))
    actor = load_checkpoint(path).build_actor("relu")
    obs = parity_observations(200, 4, 35, seed=0, magnitude=100.0)
    with torch.inference_mode():
        wrong = run_parity(actor, OnnxPolicy.load(bad), obs, reset_step=segment_starts(200)[2])
        right = run_parity(actor, OnnxPolicy.load(report.path), obs, reset_step=segment_starts(200)[2])
    assert right.worst <= 1.0 and wrong.worst > 1.0, (right.worst, wrong.worst)


def test_examples_regenerate_from_their_seed(tmp_path):
    def flat(blob):
        return dict(blob.get("model_state_dict", blob))

    for folder, name in ((MASQ, "actor.pt"), (PPO, "model.pt")):
        out = tmp_path / name
        subprocess.run([sys.executable, str(folder / "make_example.py"), "-o", str(out)], check=True,
                       capture_output=True)
        new, old = flat(torch.load(out, weights_only=True)), flat(torch.load(folder / name, weights_only=True))
        assert list(new) == list(old), f"{folder.name}/{name} is stale"
        assert all(torch.equal(new[k], old[k]) for k in new), f"{folder.name}/{name} is stale"


def test_package_imports_do_not_import_torch():
    code = ("import sys; import masq_deploy.export, masq_deploy.runtime, masq_deploy.cli.export_cmd; "
            "from masq_deploy.cli import build_parser; build_parser(); print('torch' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"


def test_an_activation_export_cannot_build_is_refused_in_one_line(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text((MASQ / "spec.toml").read_text().replace('activation = "relu"', 'activation = "selu"'))
    assert 'activation = "selu"' in spec.read_text()
    with pytest.raises(ContractError) as info:
        export_policy(MASQ / "actor.pt", spec, tmp_path / "p.onnx")
    assert str(info.value) == (f"{spec}: policy.activation = 'selu': export builds relu, tanh, elu; a policy with "
                               "another activation comes in through 'masq-deploy import'")
