"""The student and its fit: MAPPO's R_Actor, trained on the collected episodes by truncated BPTT.

The four legs are four agents of one shared actor, so an episode is four leg sequences. A batch's gradient may be
split in shards (:class:`ShardedGradient`) that run side by side on the cores. An episode may enter a batch as its
left-right mirror image (:func:`mirror_episode`).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import torch
from torch import nn

from masq_deploy.contract import PolicyContract
from masq_deploy.export.actor import RecurrentActor
from masq_deploy.training.dagger import EpisodeData
from masq_deploy.training.recipe import TrainConfig

#: Observation terms whose y component (index 1) changes sign in the left-right mirror image.
_MIRROR_Y_TERMS = ("projected_gravity", "base_lin_vel")
#: Commands that change sign in the mirror image: sideways velocity, yaw rate, body roll.
_MIRROR_COMMANDS = ("lin_vel_y", "ang_vel_yaw", "body_roll")
#: Own-leg terms (hip, thigh, calf per leg): the hip, an abduction joint, changes sign.
_MIRROR_HIP_TERMS = ("dof_pos", "dof_vel", "last_action", "last_last_action")


def mirror_episode(obs: np.ndarray, labels: np.ndarray, contract: PolicyContract) -> tuple[np.ndarray, np.ndarray]:
    """The left-right mirror image of one episode's observations and labels (multi-agent layout).

    The Go2 and every gait of the table are left-right symmetric, so the mirror image of a recorded episode is an
    episode the robot could have walked: each leg does what its mirror leg did, with the hip (abduction)
    angles, sideways velocity, yaw rate and roll reversed. Each leg's director value moves with it: a trot or
    a pace mirrored is the same gait half a cycle later, a bound or a pronk is unchanged. Agent ids stay with
    the leg position. Training on both halves leaves the student no preferred turning direction, which it cannot
    correct by itself: the paper's 35-value layout observes no yaw rate.

    Args:
        obs: (T, 4, obs_dim) observations, agents in the contract's leg order.
        labels: (T, 4, 3) normalized actions (hip, thigh, calf).
        contract: The layout (term slices, leg order, command names).

    Returns:
        New (obs, labels) arrays.
    """
    legs = list(contract.policy.leg_order)
    swap = {"FL": "FR", "FR": "FL", "RL": "RR", "RR": "RL"}
    perm = [legs.index(swap[leg]) for leg in legs]
    out = obs[:, perm].copy()
    lab = labels[:, perm].copy()
    lab[..., 0] *= -1.0
    slices = contract.term_slices()
    for term in _MIRROR_HIP_TERMS:
        if term in slices:
            out[..., slices[term].start] *= -1.0
    for term in _MIRROR_Y_TERMS:
        if term in slices:
            out[..., slices[term].start + 1] *= -1.0
    if "base_ang_vel" in slices:
        # Roll and yaw rates reverse; pitch rate does not.
        sl = slices["base_ang_vel"]
        out[..., sl.start] *= -1.0
        out[..., sl.start + 2] *= -1.0
    if "commands" in slices:
        names = contract.commands.names
        for name in _MIRROR_COMMANDS:
            if name in names:
                out[..., slices["commands"].start + names.index(name)] *= -1.0
    if "agent_id" in slices:
        out[..., slices["agent_id"]] = obs[..., slices["agent_id"]]
    return out, lab


def build_student(hidden: int, seed: int, obs_dim: int = 35) -> Any:
    """A MAPPO R_Actor (obs ``obs_dim``, the paper's 35 by default; act 3, layer_N 1, recurrent_N 1, relu) with
    MAPPO's initialization.

    Linear layers orthogonal with the ReLU gain and zero bias, the action mean orthogonal with gain 0.01, GRU
    weights orthogonal with zero biases, log-std zero (MAPPO's ``AddBias(torch.zeros)``; distillation never
    trains it).
    """
    torch.manual_seed(seed)
    actor = RecurrentActor(obs_dim=obs_dim, act_dim=3, hidden=[hidden, hidden], recurrent_n=1, rnn_hidden=hidden,
                           activation="relu", feature_norm=True)
    gain = nn.init.calculate_gain("relu")
    for block in [actor.base.mlp.fc1, *actor.base.mlp.fc2]:
        nn.init.orthogonal_(block[0].weight, gain=gain)
        nn.init.zeros_(block[0].bias)
    for name, p in actor.rnn.rnn.named_parameters():
        if "weight" in name:
            nn.init.orthogonal_(p)
        else:
            nn.init.zeros_(p)
    nn.init.orthogonal_(actor.act.action_out.fc_mean.weight, gain=0.01)
    nn.init.zeros_(actor.act.action_out.fc_mean.bias)
    return actor


def _sequence_loss(actor: Any, obs: Any, labels: Any, mask: Any, h: Any, count: float | None = None) -> tuple[Any, Any]:
    """Masked MSE over one chunk [L, N, ...] run as one GRU sequence; returns (loss, final state).

    ``count`` is the number of labelled steps the mean is over (the mask's sum when None): a shard of a batch
    divides by the whole batch's count, so the shards' losses, and their gradients, add up to the batch's.
    """
    y, h = actor.rnn.rnn(actor.base(obs), h)
    pred = actor.act.action_out.fc_mean(actor.rnn.norm(y))
    err = ((pred - labels) ** 2).sum(-1) * mask
    n = float(mask.sum()) if count is None else count
    return err.sum() / max(n * labels.shape[-1], 1.0), h


def shard_slices(episodes: int, shards: int) -> list[slice]:
    """Leg columns of a batch's gradient shards: its episodes (four legs each) in ``shards`` consecutive groups.

    The groups are as even as integers allow; an empty one (a batch of fewer episodes than shards) is left out.
    """
    bounds = [k * episodes // shards for k in range(shards + 1)]
    return [slice(4 * a, 4 * b) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


class ShardedGradient:
    """The gradient of a batch as the sum of its shards' gradients, each on its own copy of the student.

    Shard 0 runs on the student itself, the others on replicas whose weights follow the student after every
    optimizer step (:meth:`sync`). With ``threads`` the replicas' shards run in a thread pool while the calling
    thread runs shard 0; the sum is taken in shard order either way, so the result does not depend on it.

    Args:
        actor: The student.
        shards: Number of shards.
        threads: Run shards 1.. in parallel threads.
    """
    def __init__(self, actor: Any, shards: int, *, threads: bool) -> None:
        self.models = [actor] + [copy.deepcopy(actor) for _ in range(shards - 1)]
        self._pool = None
        if threads and shards > 1:
            self._pool = ThreadPoolExecutor(max_workers=shards - 1, thread_name_prefix="grad-shard")

    def backward(self, obs: Any, labels: Any, mask: Any, h: list[Any], slices: Sequence[slice],
                 count: float | None = None) -> tuple[float, list]:
        """Replace the student's ``.grad`` with the chunk's gradient; return its loss and each shard's final state.

        Args:
            obs, labels, mask: The chunk [L, N, ...] of the whole batch.
            h: Each shard's GRU state at the chunk's start.
            slices: Each shard's leg columns (:func:`shard_slices`).
            count: The mask's sum, where the caller has it; computed when None.
        """
        count = float(mask.sum()) if count is None else count

        def run(k: int) -> tuple[Any, Any]:
            model, sl = self.models[k], slices[k]
            loss, h_out = _sequence_loss(model, obs[:, sl], labels[:, sl], mask[:, sl], h[k], count)
            model.zero_grad(set_to_none=True)
            loss.backward()
            return loss.detach(), h_out.detach()

        rest = range(1, len(slices))
        pending = [self._pool.submit(run, k) for k in rest] if self._pool is not None else None
        results = [run(0)]
        results += [f.result() for f in pending] if pending is not None else [run(k) for k in rest]
        actor = self.models[0]
        for k in rest:
            for p, q in zip(actor.parameters(), self.models[k].parameters(), strict=True):
                if q.grad is None:
                    continue
                if p.grad is None:
                    p.grad = q.grad.clone()
                else:
                    p.grad += q.grad
        return float(sum(float(loss) for loss, _ in results)), [h_out for _, h_out in results]

    def sync(self) -> None:
        """Copy the student's weights into the replicas (after an optimizer step)."""
        with torch.no_grad():
            for replica in self.models[1:]:
                for p, q in zip(self.models[0].parameters(), replica.parameters(), strict=True):
                    q.copy_(p)

    def close(self) -> None:
        """Stop the thread pool."""
        if self._pool is not None:
            self._pool.shutdown()


def train_epoch(actor: Any, optim: Any, data: Sequence[EpisodeData], cfg: TrainConfig, rng: np.random.Generator,
                lr_at: Callable[[float], float], report: Callable[[float, float], None] | None = None,
                contract: PolicyContract | None = None) -> float:
    """One pass over the dataset: batches of episodes, truncated BPTT along each, the state carried across chunks.

    Args:
        actor: The student (train mode is set here).
        optim: Its optimizer.
        data: The episodes.
        cfg: Sequence length, batch size, gradient clip.
        rng: Shuffles the episodes.
        lr_at: Learning rate as a function of the epoch's progress in [0, 1).
        report: Called with (progress, mean loss so far) after each gradient step.
        contract: The layout, for mirror images (``cfg.mirror_prob``); no mirroring when None.

    Returns:
        The epoch's mean loss, weighted by labelled steps.
    """
    if not data:
        return float("nan")
    actor.train()
    order = rng.permutation(len(data))
    # Episodes that ended in a fall are short; batching episodes of like length (sorted within a window of eight
    # batches, the batches then shuffled) keeps the padding, computed and masked out, small.
    window = 8 * cfg.batch_episodes
    order = np.concatenate([sorted(order[i:i + window], key=lambda j: len(data[j].obs))
                            for i in range(0, len(order), window)]).astype(int)
    batches = [order[i:i + cfg.batch_episodes] for i in range(0, len(order), cfg.batch_episodes)]
    batches = [batches[i] for i in rng.permutation(len(batches))]
    chunks = sum(math.ceil(max(len(data[j].obs) for j in b) / cfg.seq_len) for b in batches)
    done, total, weight = 0, 0.0, 0.0
    grads = ShardedGradient(actor, cfg.grad_shards, threads=cfg.shard_threads)
    for model in grads.models:
        model.train()
    try:
        for b in batches:
            eps = [data[j] for j in b]
            obs, lab, mask = (torch.from_numpy(x) for x in _batch_arrays(eps, cfg, rng, contract))
            slices = shard_slices(len(eps), cfg.grad_shards)
            h = [torch.zeros(1, sl.stop - sl.start, actor.rnn_hidden) for sl in slices]
            for s in range(0, len(obs), cfg.seq_len):
                for group in optim.param_groups:
                    group["lr"] = lr_at(done / chunks)
                m = mask[s:s + cfg.seq_len]
                w = float(m.sum())
                loss, h = grads.backward(obs[s:s + cfg.seq_len], lab[s:s + cfg.seq_len], m, h, slices, count=w)
                torch.nn.utils.clip_grad_norm_(actor.parameters(), cfg.max_grad_norm)
                optim.step()
                grads.sync()
                total += loss * w
                weight += w
                done += 1
                if report is not None:
                    report(done / chunks, total / max(weight, 1.0))
    finally:
        grads.close()
    actor.eval()
    return total / max(weight, 1.0)


def _batch_arrays(eps: Sequence[EpisodeData], cfg: TrainConfig, rng: np.random.Generator,
                  contract: PolicyContract | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One batch's observations, labels and mask [T, 4 * episodes, ...], padded to its longest episode.

    Each episode enters as its mirror image with probability ``cfg.mirror_prob`` (when ``contract`` is given).
    """
    length = max(len(e.obs) for e in eps)
    n = 4 * len(eps)
    obs = np.zeros((length, n, eps[0].obs.shape[-1]), np.float32)
    lab = np.zeros((length, n, 3), np.float32)
    mask = np.zeros((length, n), np.float32)
    for k, e in enumerate(eps):
        t = len(e.obs)
        e_obs, e_lab = e.obs, e.labels
        if contract is not None and cfg.mirror_prob > 0.0 and rng.random() < cfg.mirror_prob:
            e_obs, e_lab = mirror_episode(e_obs, e_lab, contract)
        obs[:t, 4 * k:4 * k + 4] = e_obs
        lab[:t, 4 * k:4 * k + 4] = e_lab
        mask[:t, 4 * k:4 * k + 4] = 1.0
    return obs, lab, mask
