"""A whole-body policy that walks, in Isaac Lab's format: the bundled reference actor behind a whole-body graph.

The graph takes one observation row in Isaac Lab's layout and joint order (type-grouped: the four hips, the four
thighs, the four calves), rearranges it into the reference actor's four per-leg rows, runs the actor and returns the
12 actions in the same type-grouped order. Its GRU state is the actor's four rows side by side, [1, 1, 4 H]. The
velocity commands come from the observation; the reference's other 12 commands (gait frequency, stance, ...) are its
defaults, built into the graph. Two observation terms are the task's own (``prev_actions``, ``gait_director``), as
a custom Isaac Lab task would define them: the import maps them with ``--map-term``.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import torch
from isaaclab_sources import _term, dump_isaaclab_yaml, go2_agent, go2_flat_env
from torch import nn

from masq_deploy.contract import load_policy_spec
from masq_deploy.export.checkpoint import load_checkpoint

REFERENCE = Path(__file__).resolve().parents[2] / "masq_deploy" / "assets" / "policies"
#: --map-term values for the two custom terms.
MAP_TERMS = ("prev_actions=last_last_action", "gait_director=director")

#: The whole-body row: (Isaac Lab term, size) in order.
LAYOUT = (("base_lin_vel", 3), ("projected_gravity", 3), ("velocity_commands", 3), ("joint_pos", 12),
          ("joint_vel", 12), ("actions", 12), ("prev_actions", 12), ("gait_director", 4))


def _offsets() -> dict[str, slice]:
    out, start = {}, 0
    for name, size in LAYOUT:
        out[name] = slice(start, start + size)
        start += size
    return out


class WholeBody(nn.Module):
    """obs [1, 61], h_in [L, 1, 4 H] -> actions [1, 12] (type-grouped), h_out."""

    def __init__(self) -> None:
        super().__init__()
        spec = load_policy_spec(REFERENCE / "reference_spec.toml")
        ckpt = load_checkpoint(REFERENCE / "reference_actor.pt")
        self.actor = ckpt.build_actor(spec.policy.activation).eval()
        self.layers, self.hidden = ckpt.spec.recurrent_n, ckpt.spec.rnn_hidden
        cm = spec.commands
        scaled = np.array(cm.defaults, np.float32) * np.array(cm.scales, np.float32)
        self.register_buffer("fixed_commands", torch.from_numpy(scaled[3:]).reshape(1, 12).repeat(4, 1))
        self.register_buffer("agent_ids", torch.tensor(spec.policy.agent_ids).reshape(4, 1))
        self.at = _offsets()

    def _legs(self, obs: torch.Tensor, name: str) -> torch.Tensor:
        """A 12-wide type-grouped term as [4 legs, (hip, thigh, calf)]."""
        return obs[0, self.at[name]].reshape(3, 4).t()

    def forward(self, obs: torch.Tensor, h_in: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        at = self.at
        body = lambda name: obs[0, at[name]].reshape(1, -1).repeat(4, 1)  # noqa: E731
        # The reference's per-leg row: dof_pos, dof_vel, last_last_action, last_action, director, gravity,
        # 15 commands, base_lin_vel, agent_id (each already scaled by the task's observation scales).
        rows = torch.cat([self._legs(obs, "joint_pos"), self._legs(obs, "joint_vel"), self._legs(obs, "prev_actions"),
                          self._legs(obs, "actions"), obs[0, at["gait_director"]].reshape(4, 1),
                          body("projected_gravity"), body("velocity_commands"), self.fixed_commands,
                          body("base_lin_vel"), self.agent_ids], dim=1)
        h = h_in.reshape(self.layers, 4, self.hidden)
        actions, h_out = self.actor.step(rows, h)
        return actions.t().reshape(1, 12), h_out.reshape(self.layers, 1, 4 * self.hidden)


def walking_env() -> dict[str, Any]:
    """The Go2 flat env config with this task's observation terms, the reference's gains and command ranges."""
    env = copy.deepcopy(go2_flat_env())
    spec = load_policy_spec(REFERENCE / "reference_spec.toml")
    scales = spec.commands.scales
    env["observations"]["policy"] = {
        "concatenate_terms": True, "concatenate_dim": -1, "enable_corruption": True, "history_length": None,
        "flatten_history_dim": True,
        "base_lin_vel": _term("base_lin_vel", noise=0.1, scale=2.0),
        "projected_gravity": _term("projected_gravity", noise=0.05),
        "velocity_commands": _term("generated_commands", params={"command_name": "base_velocity"},
                                   scale=tuple(scales[:3])),
        "joint_pos": _term("joint_pos_rel", noise=0.01),
        "joint_vel": _term("joint_vel_rel", noise=1.5, scale=0.05),
        "actions": _term("last_action"),
        "prev_actions": _term("masq_tasks.mdp.observations:previous_last_action"),
        "gait_director": _term("masq_tasks.mdp.observations:gait_director", params={"frequency": 2.0}),
    }
    motors = env["scene"]["robot"]["actuators"]["base_legs"]
    motors["stiffness"], motors["damping"] = spec.action.kp[0], spec.action.kd[0]
    cm = spec.commands
    ranges = env["commands"]["base_velocity"]["ranges"]
    for name, key in (("lin_vel_x", "lin_vel_x"), ("lin_vel_y", "lin_vel_y"), ("ang_vel_yaw", "ang_vel_z")):
        i = cm.names.index(name)
        ranges[key] = (cm.min[i], cm.max[i])
    return env


def write_walking_run(base: Path) -> Path:
    """Write the run directory (params/env.yaml, params/agent.yaml, exported/policy.onnx); returns it."""
    run = base / "logs" / "rsl_rl" / "go2_masq_wholebody" / "2026-01-05_12-00-00"
    dump_isaaclab_yaml(run / "params" / "env.yaml", walking_env())
    dump_isaaclab_yaml(run / "params" / "agent.yaml", go2_agent(rnn="gru"))
    net = WholeBody().eval()
    width = sum(size for _, size in LAYOUT)
    state = torch.zeros(net.layers, 1, 4 * net.hidden)
    (run / "exported").mkdir(parents=True, exist_ok=True)
    import warnings

    with warnings.catch_warnings(), torch.inference_mode():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (torch.zeros(1, width), state), str(run / "exported" / "policy.onnx"),
                          input_names=["obs", "h_in"], output_names=["actions", "h_out"], opset_version=17,
                          dynamo=False)
    return run
