"""Imported whole-body policies in the real loop (lockstep, MuJoCo, onnxruntime): the history restarts at each
POLICY entry, and the previous action a policy sees is the clipped one, as its training stack fed it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("yaml")

from isaaclab_sources import go2_flat_env, write_isaaclab_run  # noqa: E402
from legged_gym_sources import go2_cfg_dict, write_cfg_dump, write_policy_mlp  # noqa: E402

from masq_deploy.config import load_robot_config  # noqa: E402
from masq_deploy.drivers.mujoco_sim.driver import SimDriver  # noqa: E402
from masq_deploy.importers import load_source, write_imported  # noqa: E402
from masq_deploy.runtime.clock import FakeClock  # noqa: E402
from masq_deploy.runtime.onnx_policy import OnnxPolicy  # noqa: E402
from masq_deploy.runtime.operator import OperatorInput  # noqa: E402
from masq_deploy.runtime.session import RunOptions, run_session  # noqa: E402

ROBOT = load_robot_config("go2")


class Recorder:
    """A real OnnxPolicy that keeps each observation it is given; ``scale`` multiplies its actions."""

    def __init__(self, path: Path, scale: float = 1.0) -> None:
        self.inner = OnnxPolicy.load(path)
        self.contract = self.inner.contract
        self.scale = scale
        self.obs: list[np.ndarray] = []
        self.resets: list[int] = []  # len(obs) at each reset

    def reset(self) -> None:
        self.resets.append(len(self.obs))
        self.inner.reset()

    def step(self, obs: np.ndarray) -> np.ndarray:
        self.obs.append(obs.copy())
        return self.inner.step(obs) * self.scale


def _run(policy: Recorder, tmp_path: Path, *, duration: float, on_tick=None, operator=None) -> None:
    clock = FakeClock(100.0)
    opts = RunOptions(auto=True, duration=duration, run_root=tmp_path / "runs", realtime=False, keyboard=False)
    run_session(opts, driver=SimDriver(ROBOT, clock=clock.now), clock=clock, install_signals=False,
                operator=operator, on_tick=on_tick, policy=policy)


def _import(fmt: str, args: dict, path: Path, out: Path) -> Path:
    return write_imported(load_source(fmt, path, **args), out).path


def test_history_fills_with_the_first_frame_at_every_policy_entry(tmp_path) -> None:
    written = write_isaaclab_run(tmp_path / "src", env=go2_flat_env(group_history=3))
    policy = Recorder(_import("isaaclab", {}, written.root, tmp_path / "h.onnx"))
    sl = policy.contract.term_slices()["projected_gravity"]
    op = OperatorInput()
    plan = {"stand": False, "again": False}

    def on_tick(loop) -> None:
        if loop.sup.mode.value == "POLICY" and len(policy.obs) == 10 and not plan["stand"]:
            op.request("stand", "test")
            plan["stand"] = True
        elif plan["stand"] and not plan["again"] and loop.sup.mode.value == "STAND" and loop.sup.interpolation_done():
            op.request("policy", "test")
            plan["again"] = True

    _run(policy, tmp_path, duration=9.0, on_tick=on_tick, operator=op)
    assert plan["again"] and len(policy.resets) == 2
    for start in policy.resets:
        first = policy.obs[start][0, sl].reshape(3, 3)  # three frames of gravity, oldest first
        assert np.array_equal(first[0], first[2]) and np.array_equal(first[1], first[2]), first
        # Two steps later the oldest frame is the first one and the newest is that step's own.
        later = policy.obs[start + 2][0, sl].reshape(3, 3)
        assert np.array_equal(later[0], first[2]) and not np.array_equal(later[2], first[2])
        assert np.array_equal(later[1], policy.obs[start + 1][0, sl].reshape(3, 3)[2])


def test_the_previous_action_fed_back_is_clipped_as_legged_gym_clips_it(tmp_path) -> None:
    cfg = go2_cfg_dict()
    cfg["normalization"]["clip_actions"] = 1.5
    out = _import("legged_gym", {"config": write_cfg_dump(tmp_path / "cfg.yaml", cfg)},
                  write_policy_mlp(tmp_path / "src"), tmp_path / "lg.onnx")
    policy = Recorder(out, scale=1e3)  # actions far beyond the clip
    assert policy.contract.action.clip == 1.5 and policy.contract.obs_clip == 100.0
    _run(policy, tmp_path, duration=3.0)
    last = np.stack([o[0, policy.contract.term_slices()["last_action"]] for o in policy.obs[1:]])
    assert np.abs(last).max() == pytest.approx(1.5) and (np.abs(last) == 1.5).any()
