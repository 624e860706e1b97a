"""``masq-deploy import`` as a user runs it: each source format -> import, inspect, a dry run over DDS that stands,
steps the policy and sits; and a whole-body policy in Isaac Lab's format and joint order that walks."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("yaml")

from isaaclab_sources import go2_deploy_cfg, go2_flat_env, write_isaaclab_run, write_unitree_policy  # noqa: E402
from legged_gym_sources import (  # noqa: E402
    write_cfg_dump,
    write_go2_yaml,
    write_policy_lstm,
    write_policy_mlp,
    write_rsl_checkpoint,
)
from walking_source import MAP_TERMS, write_walking_run  # noqa: E402

from masq_deploy.cli import main  # noqa: E402
from masq_deploy.runtime.onnx_policy import OnnxPolicy  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
STEPPED = ["PASSIVE -> STAND", "STAND -> POLICY", "POLICY -> SIT", "SIT -> PASSIVE"]


def _cli(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "masq_deploy.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def _import(capsys, *args: str) -> dict[str, list[str]]:
    assert main(["import", *args]) == 0
    lines: dict[str, list[str]] = {}
    for line in capsys.readouterr().out.splitlines():
        lines.setdefault(line.split()[0], []).append(line)
    return lines


def _dry_run(policy: Path, runs: Path, duration: str = "4") -> tuple[str, dict]:
    """A dry run on simulated time with ``--auto``: exit 0, the four transitions, the run's summary."""
    proc = _cli("dry-run", "--policy", str(policy), "--auto", "--duration", duration, "--runs", str(runs))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    run_dir = Path(next(line.split(": ", 1)[1] for line in proc.stdout.splitlines()
                        if line.startswith("run directory:")))
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    assert [f"{e['from']} -> {e['to']}" for e in events if e["kind"] == "transition"] == STEPPED, events
    assert "ended: finished (mode PASSIVE)" in proc.stdout
    return proc.stdout, json.loads((run_dir / "summary.json").read_text())


def _source(kind: str, base: Path) -> tuple[str, list[str], int]:
    """Write one source as its stack does: (format, import arguments, observation frames per step)."""
    if kind == "isaaclab_lstm_history":
        return "isaaclab", [str(write_isaaclab_run(base, rnn="lstm", env=go2_flat_env(group_history=3)).root)], 3
    if kind == "unitree_rl_lab_history":
        return "unitree_rl_lab", [str(write_unitree_policy(base, deploy=go2_deploy_cfg(history=2)).root)], 2
    if kind == "legged_gym_mlp":
        return "legged_gym", [str(write_policy_mlp(base)), "--config", str(write_go2_yaml(base))], 1
    if kind == "legged_gym_lstm":
        return "legged_gym", [str(write_policy_lstm(base)), "--config",
                              str(write_cfg_dump(base / "cfg.yaml"))], 1
    run = write_isaaclab_run(base).root  # an Isaac Lab run: its env.yaml gives the checkpoint's layout
    return "rsl_rl", [str(write_rsl_checkpoint(run / "model_1500.pt", rnn_type="gru", normalizer=True))], 1


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["isaaclab_lstm_history", "unitree_rl_lab_history", "legged_gym_mlp",
                                  "legged_gym_lstm", "rsl_rl_gru"])
def test_each_source_format_imports_inspects_and_dry_runs(kind, tmp_path, capsys):
    fmt, args, frames = _source(kind, tmp_path / "src")
    out = tmp_path / "policy.onnx"
    lines = _import(capsys, fmt, *args, "-o", str(out))
    assert lines["source"][0].startswith(f"source      {fmt}: ")
    assert "within atol 5e-05 + rtol 0.0001 |value| over 200 steps" in lines["parity"][0]
    assert lines["wrote"][0].startswith(f"wrote       {out} (") and out.is_file()
    assert main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    policy = OnnxPolicy.load(out)
    c = policy.contract
    assert policy.metadata["masq_deploy.source_format"] == fmt and c.policy.kind == "single_agent"
    assert {t.history for t in c.observation} == {frames}
    if frames > 1:
        assert f"{frames} oldest first, fill first" in text
    grouped = fmt in ("isaaclab", "unitree_rl_lab", "rsl_rl")
    assert c.policy_joint_names()[1] == ("FR_hip_joint" if grouped else "FL_thigh_joint")
    _, summary = _dry_run(out, tmp_path / "runs")
    assert summary["final_mode"] == "PASSIVE" and summary["driver"]["commands_sent"] > 0


@pytest.mark.slow
def test_a_whole_body_isaaclab_policy_in_type_grouped_order_walks_over_dds(tmp_path, capsys):
    """The reference actor behind a whole-body graph in Isaac Lab's joint order, imported with two custom terms
    mapped: it walks the fake robot over DDS (the HIL scenario table's trot and turn rows), and a dry run stands,
    walks and sits."""
    run = write_walking_run(tmp_path / "src")
    out = tmp_path / "walk.onnx"
    maps = [arg for m in MAP_TERMS for arg in ("--map-term", m)]
    # Without the mapping, the task's own terms have no source: refused in one line naming the term.
    with pytest.raises(SystemExit):
        main(["import", "isaaclab", str(run), "-o", str(out), "--map-term", "nonsense"])
    assert "argument --map-term: expected NAME=TERM" in capsys.readouterr().err
    assert main(["import", "isaaclab", str(run), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "prev_actions" in err and "--map-term" in err and err.count("\n") == 1 and not out.exists()
    lines = _import(capsys, "isaaclab", str(run), "-o", str(out), *maps, "--name", "wholebody_walker")
    assert "last_last_action 12 + director 4" in lines["policy"][0] and "GRU 512 x 1" in lines["policy"][0]
    policy = OnnxPolicy.load(out)
    assert policy.contract.policy.name == "wholebody_walker" and policy.contract.policy.kind == "single_agent"

    proc = _cli("evaluate", "--hil", "--policy", str(out), "--scenario", "trot_0.8", "--scenario", "yaw_1.0",
                timeout=400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rows = {tuple(line.split()[:2]): line.split() for line in proc.stdout.splitlines() if len(line.split()) > 3}
    assert float(rows[("trot_0.8", "tracking")][2]) >= 4.0, proc.stdout  # metres in 10 s at 0.8 m/s
    assert rows[("trot_0.8", "tracking")][-2:] != ["NO"], proc.stdout
    assert "2/2" in proc.stdout or "rows pass" in proc.stdout
    _dry_run(out, tmp_path / "runs", duration="6")
