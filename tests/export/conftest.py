"""Checkpoints written by hand from the documented key lists, and reference forwards in plain torch ops.

Nothing here uses masq_deploy: the state_dicts follow GO2_FACTS.md section 4 (MAPPO), HARL's module layout and
rsl_rl's ActorCritic, and the reference forwards spell out LayerNorm/Linear/GRU-cell equations on the raw
tensors, so a wrong key mapping or layer order in the package shows up as a numerical mismatch.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
F = torch.nn.functional

ROOT = Path(__file__).resolve().parents[2]
MASQ_EXAMPLE = ROOT / "examples" / "masq_example"
PPO_EXAMPLE = ROOT / "examples" / "ppo_baseline"

_ACT = {"relu": torch.relu, "tanh": torch.tanh, "elu": F.elu}


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _rand(g: torch.Generator, *shape: int, scale: float) -> torch.Tensor:
    return (torch.rand(*shape, generator=g) * 2 - 1) * scale


def _ln(sd: dict, g: torch.Generator, prefix: str, n: int) -> None:
    # Gains and biases away from 1 / 0, so that a LayerNorm loaded from the wrong key would change the output.
    sd[f"{prefix}.weight"] = 1.0 + 0.2 * torch.randn(n, generator=g)
    sd[f"{prefix}.bias"] = 0.2 * torch.randn(n, generator=g)


def _lin(sd: dict, g: torch.Generator, prefix: str, n_out: int, n_in: int) -> None:
    sd[f"{prefix}.weight"] = _rand(g, n_out, n_in, scale=n_in ** -0.5)
    sd[f"{prefix}.bias"] = _rand(g, n_out, scale=n_in ** -0.5)


def _gru(sd: dict, g: torch.Generator, n_in: int, h: int, layers: int) -> None:
    for k in range(layers):
        sd[f"rnn.rnn.weight_ih_l{k}"] = _rand(g, 3 * h, n_in if k == 0 else h, scale=h ** -0.5)
        sd[f"rnn.rnn.weight_hh_l{k}"] = _rand(g, 3 * h, h, scale=h ** -0.5)
        sd[f"rnn.rnn.bias_ih_l{k}"] = _rand(g, 3 * h, scale=h ** -0.5)
        sd[f"rnn.rnn.bias_hh_l{k}"] = _rand(g, 3 * h, scale=h ** -0.5)
    _ln(sd, g, "rnn.norm", h)


def mappo_state_dict(*, obs: int = 35, hidden: int = 64, layer_n: int = 1, recurrent_n: int = 1, act: int = 3,
                     feature_norm: bool = True, seed: int = 0) -> dict[str, torch.Tensor]:
    """The MAPPO R_Actor keys of GO2_FACTS.md section 4, random values."""
    g, sd = _gen(seed), {}
    if feature_norm:
        _ln(sd, g, "base.feature_norm", obs)
    _lin(sd, g, "base.mlp.fc1.0", hidden, obs)
    _ln(sd, g, "base.mlp.fc1.2", hidden)
    for j in range(layer_n):
        _lin(sd, g, f"base.mlp.fc2.{j}.0", hidden, hidden)
        _ln(sd, g, f"base.mlp.fc2.{j}.2", hidden)
    _gru(sd, g, hidden, hidden, recurrent_n)
    _lin(sd, g, "act.action_out.fc_mean", act, hidden)
    sd["act.action_out.logstd._bias"] = torch.zeros(act, 1)
    return sd


def harl_state_dict(*, obs: int = 35, hidden: tuple[int, ...] = (96, 64), recurrent_n: int = 1, act: int = 3,
                    seed: int = 0) -> dict[str, torch.Tensor]:
    """HARL StochasticPolicy keys: flat base.mlp.fc.{3k,3k+2}, GRU of hidden[-1], flat log_std."""
    g, sd = _gen(seed), {}
    _ln(sd, g, "base.feature_norm", obs)
    widths = [obs, *hidden]
    for k in range(len(hidden)):
        _lin(sd, g, f"base.mlp.fc.{3 * k}", widths[k + 1], widths[k])
        _ln(sd, g, f"base.mlp.fc.{3 * k + 2}", widths[k + 1])
    _gru(sd, g, hidden[-1], hidden[-1], recurrent_n)
    _lin(sd, g, "act.action_out.fc_mean", act, hidden[-1])
    sd["act.action_out.log_std"] = torch.ones(act)
    return sd


def rsl_checkpoint(*, obs: int = 45, hidden: tuple[int, ...] = (128, 64, 32), act: int = 12,
                   normalizer: bool = False, seed: int = 0) -> dict:
    """An rsl_rl OnPolicyRunner checkpoint: model_state_dict with actor.*, critic.*, std."""
    g, model = _gen(seed), {}
    for prefix, out in (("actor", act), ("critic", 1)):
        widths = [obs, *hidden, out]
        for k in range(len(widths) - 1):
            _lin(model, g, f"{prefix}.{2 * k}", widths[k + 1], widths[k])
    model["std"] = torch.ones(act)
    if normalizer:
        model["actor_obs_normalizer._mean"] = torch.randn(1, obs, generator=g)
        model["actor_obs_normalizer._var"] = torch.rand(1, obs, generator=g) + 0.5
        model["actor_obs_normalizer._std"] = model["actor_obs_normalizer._var"].sqrt()
        model["actor_obs_normalizer.count"] = torch.tensor(1000)
    return {"model_state_dict": model, "optimizer_state_dict": {}, "iter": 10, "infos": None}


def _ref_gru(sd: dict, x: torch.Tensor, h: torch.Tensor, layers: int) -> tuple[torch.Tensor, torch.Tensor]:
    """GRU equations (gate order r, z, n) over layers; h [N, layers, H] -> new h [N, layers, H]."""
    new = []
    for k in range(layers):
        hk = h[:, k]
        gi = x @ sd[f"rnn.rnn.weight_ih_l{k}"].T + sd[f"rnn.rnn.bias_ih_l{k}"]
        gh = hk @ sd[f"rnn.rnn.weight_hh_l{k}"].T + sd[f"rnn.rnn.bias_hh_l{k}"]
        i_r, i_z, i_n = gi.chunk(3, dim=1)
        h_r, h_z, h_n = gh.chunk(3, dim=1)
        r = torch.sigmoid(i_r + h_r)
        z = torch.sigmoid(i_z + h_z)
        n = torch.tanh(i_n + r * h_n)
        x = (1 - z) * n + z * hk
        new.append(x)
    return x, torch.stack(new, dim=1)


def _norm(sd: dict, prefix: str, x: torch.Tensor) -> torch.Tensor:
    return F.layer_norm(x, (x.shape[-1],), sd[f"{prefix}.weight"], sd[f"{prefix}.bias"], eps=1e-5)


def ref_mappo(sd: dict, obs: torch.Tensor, h: torch.Tensor, masks: torch.Tensor, *, activation: str = "relu",
              harl: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """MAPPO/HARL recurrent actor by hand: obs [N, D], h [N, R, H], masks [N, 1] -> actions, new h."""
    act = _ACT[activation]
    x = _norm(sd, "base.feature_norm", obs) if "base.feature_norm.weight" in sd else obs
    if harl:
        k = 0
        while f"base.mlp.fc.{3 * k}.weight" in sd:
            x = act(x @ sd[f"base.mlp.fc.{3 * k}.weight"].T + sd[f"base.mlp.fc.{3 * k}.bias"])
            x = _norm(sd, f"base.mlp.fc.{3 * k + 2}", x)
            k += 1
    else:
        x = _norm(sd, "base.mlp.fc1.2", act(x @ sd["base.mlp.fc1.0.weight"].T + sd["base.mlp.fc1.0.bias"]))
        j = 0
        while f"base.mlp.fc2.{j}.0.weight" in sd:
            x = act(x @ sd[f"base.mlp.fc2.{j}.0.weight"].T + sd[f"base.mlp.fc2.{j}.0.bias"])
            x = _norm(sd, f"base.mlp.fc2.{j}.2", x)
            j += 1
    layers = sum(1 for key in sd if key.startswith("rnn.rnn.weight_ih_l"))
    y, h = _ref_gru(sd, x, h * masks.unsqueeze(-1), layers)
    y = _norm(sd, "rnn.norm", y)
    return y @ sd["act.action_out.fc_mean.weight"].T + sd["act.action_out.fc_mean.bias"], h


def ref_rsl(model: dict, obs: torch.Tensor, *, activation: str = "elu") -> torch.Tensor:
    """rsl_rl actor by hand: optional (x - mean) / (std + 0.01), Linear layers with the activation between."""
    x = obs
    if "actor_obs_normalizer._mean" in model:
        x = (x - model["actor_obs_normalizer._mean"]) / (model["actor_obs_normalizer._std"] + 1e-2)
    k = 0
    while f"actor.{2 * k}.weight" in model:
        if k:
            x = _ACT[activation](x)
        x = x @ model[f"actor.{2 * k}.weight"].T + model[f"actor.{2 * k}.bias"]
        k += 1
    return x


#: A multi-agent layout summing to 36: the paper's minus director and agent_id, plus body angular velocity.
SPEC_36 = """
[policy]
kind = "multi_agent"
[[observation]]
term = "dof_pos"
[[observation]]
term = "dof_vel"
[[observation]]
term = "last_last_action"
[[observation]]
term = "last_action"
[[observation]]
term = "projected_gravity"
[[observation]]
term = "commands"
[[observation]]
term = "base_lin_vel"
[[observation]]
term = "base_ang_vel"
"""


@pytest.fixture
def builders() -> dict[str, Callable]:
    """The hand-written checkpoint builders and reference forwards."""
    return {"mappo": mappo_state_dict, "harl": harl_state_dict, "rsl": rsl_checkpoint, "ref_mappo": ref_mappo,
            "ref_rsl": ref_rsl, "spec_36": SPEC_36}


@pytest.fixture
def write_pt(tmp_path: Path) -> Callable[..., Path]:
    """Save an object with torch.save under tmp_path and return the path."""

    def write(obj: object, name: str = "actor.pt") -> Path:
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(obj, path)
        return path

    return write


def spec_text(*, kind: str = "multi_agent", activation: str = "relu", extra: str = "") -> str:
    """A minimal policy spec; the observation layout defaults to the contract's for the kind."""
    return f'[policy]\nname = "test"\nkind = "{kind}"\nactivation = "{activation}"\n{extra}'


@pytest.fixture
def write_spec(tmp_path: Path) -> Callable[..., Path]:
    """Write a spec TOML under tmp_path and return the path."""

    def write(text: str | None = None, name: str = "spec.toml", **kw: str) -> Path:
        path = tmp_path / name
        path.write_text(text if text is not None else spec_text(**kw))
        return path

    return write
