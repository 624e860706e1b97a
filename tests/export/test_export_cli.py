"""``masq-deploy export`` / ``inspect`` through ``masq_deploy.cli.main``: output, exit codes, one-line errors."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

from masq_deploy.cli import main  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
MASQ = ROOT / "examples" / "masq_example"
PPO = ROOT / "examples" / "ppo_baseline"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The example exported once through the CLI: (path, stdout)."""
    out = tmp_path_factory.mktemp("cli") / "policy.onnx"
    # capsys is function-scoped; a module-scoped fixture captures stdout itself.
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["export", str(MASQ / "actor.pt"), "--spec", str(MASQ / "spec.toml"), "-o", str(out)])
    assert rc == 0
    return out, buf.getvalue()


def test_export_prints_layout_parity_and_path(exported):
    out, text = exported
    lines = {line.split()[0]: line for line in text.splitlines()}
    assert "MAPPO R_Actor (GRU): obs 35 -> LayerNorm -> MLP [64, 64] -> GRU 64 x1" in lines["layout"]
    assert "max abs error" in lines["parity"] and "max rel error" in lines["parity"]
    assert "within atol 5e-05 + rtol 0.0001 |value| over 200 steps" in lines["parity"]
    assert "GRU reset at step 100" in lines["parity"]
    assert lines["wrote"].startswith(f"wrote       {out} (") and out.is_file()


def test_inspect_prints_io_sizes_provenance_and_contract(exported, capsys):
    out, _ = exported
    assert main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    sha = hashlib.sha256((MASQ / "actor.pt").read_bytes()).hexdigest()
    for needle in (f"({out.stat().st_size} bytes, ", "parameters in the graph", "opset 17",
                   f"masq-deploy 0.1.0 from actor.pt (sha256 {sha})",
                   "obs [4, 35] float32", "h_in [1, 4, 64] float32", "actions [4, 3] float32",
                   "h_out [1, 4, 64] float32", "mappo_rnn: obs 35, hidden [64, 64], GRU 64 x 1, act 3",
                   "timing: dt 0.02 s (50 Hz)", "gait (default trot"):
        assert needle in text, needle
    rows = [line.split() for line in text.splitlines()]
    assert ["3", "3", "dof_vel", "0.05", "-", "-"] in rows  # offset, size, term, scale, clip, history
    assert ["34", "1", "agent_id", "1", "-", "-"] in rows
    assert ["1", "FR", "1", "FR_hip_joint,", "FR_thigh_joint,", "FR_calf_joint"] in rows
    assert ["7", "RL_thigh_joint", "1", "0.25", "20", "0.5"] in rows  # index, joint, default, scale, kp, kd
    assert ["trot", "2", "0.5", "0.5", "0", "0", "0.5"] in rows  # Delta_i per leg FL FR RL RR
    assert ["9", "footswing_height", "0.08", "0.15", "0.03", "0.35"] in rows


def test_inspect_json_dumps_the_contract(exported, capsys):
    out, _ = exported
    assert main(["inspect", str(out), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["network"]["architecture"] == "mappo_rnn"
    assert data["policy"]["kind"] == "multi_agent"
    assert len(data["observation"]) == 9


def test_export_errors_are_one_line_on_stderr(tmp_path, capsys):
    spec = tmp_path / "spec.toml"
    spec.write_text('[policy]\nkind = "single_agent"\n')
    rc = main(["export", str(MASQ / "actor.pt"), "--spec", str(spec), "-o", str(tmp_path / "p.onnx")])
    err = capsys.readouterr().err
    assert rc == 1
    assert err.startswith("masq-deploy export: error: ") and err.count("\n") == 1
    assert "policy.kind = 'single_agent'" in err


def test_export_refusal_prints_the_figure(tmp_path, capsys):
    out = tmp_path / "p.onnx"
    rc = main(["export", str(MASQ / "actor.pt"), "--spec", str(MASQ / "spec.toml"), "-o", str(out),
               "--atol", "1e-12", "--rtol", "0", "--steps", "40"])
    err = capsys.readouterr().err
    assert rc == 1 and not out.exists()
    assert "max abs error" in err and "max rel error" in err and "exceed atol 1e-12 + rtol 0 * |value|" in err


def test_export_of_a_bad_checkpoint(tmp_path, capsys):
    bad = tmp_path / "actor.pt"
    bad.write_text("not a checkpoint")
    rc = main(["export", str(bad), "--spec", str(MASQ / "spec.toml"), "-o", str(tmp_path / "p.onnx")])
    assert rc == 1 and f"{bad}: not a torch checkpoint" in capsys.readouterr().err


def test_inspect_of_a_file_that_is_not_onnx(tmp_path, capsys):
    bad = tmp_path / "p.onnx"
    bad.write_text("hello")
    assert main(["inspect", str(bad)]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"masq-deploy inspect: error: {bad}: not an ONNX model (")


def test_export_without_torch_gives_the_install_hint(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "torch", None)  # makes `import torch` fail as if it were not installed
    rc = main(["export", str(MASQ / "actor.pt"), "--spec", str(MASQ / "spec.toml"), "-o", str(tmp_path / "p.onnx")])
    err = capsys.readouterr().err
    assert rc == 1
    assert "needs the Python package 'torch': pip install 'masq-deploy[export]'" in err and err.count("\n") == 1


def test_inspect_works_without_torch(exported):
    out, _ = exported
    code = ("import sys; sys.modules['torch'] = None; from masq_deploy.cli import main; "
            f"sys.exit(main(['inspect', {str(out)!r}]))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "obs [4, 35] float32" in result.stdout


def test_ppo_export_and_inspect(tmp_path, capsys):
    out = tmp_path / "ppo.onnx"
    assert main(["export", str(PPO / "model.pt"), "--spec", str(PPO / "spec.toml"), "-o", str(out)]) == 0
    assert "rsl_rl ActorCritic (MLP): obs 45 -> MLP [128, 64, 32] -> act 12" in capsys.readouterr().out
    assert main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    assert "obs [1, 45] float32" in text and "h_in" not in text
    assert "action: q_des = default_pos + scale * clip(action, +-100); per joint (leg order):" in text
    assert "0      FL_hip_joint    0.1      0.25   20  0.5" in text
