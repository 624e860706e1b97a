"""Distil the gait controller into the MASQ actor with DAgger, then export and score the result.

One call, :func:`train_reference`, does the whole job and is deterministic given its :class:`TrainConfig`:

1. For each DAgger iteration i with beta_i falling from 1 to 0: run collection episodes on the deployed loop
   (:mod:`masq_deploy.reference.dagger`), the expert executing with probability beta_i per control segment and the
   student otherwise, every visited state labelled with the expert's normalized action; add them to the dataset.
2. Train the :class:`~masq_deploy.export.actor.RecurrentActor` on the whole dataset: truncated BPTT over each
   leg's sequence (the four legs are four agents of one shared actor), MSE to the labels, Adam. The GRU state is
   carried from one chunk to the next within an episode and starts at zero at each episode start, as it does on
   the robot at each entry into POLICY.
3. Save ``actor.pt`` (MAPPO's state_dict, its key names), ``spec.toml`` (the contract), export ``policy.onnx``
   through :func:`~masq_deploy.export.onnx_export.export_policy` (parity checked), and run the evaluator's scenario
   table on the exported file.

The result is a reference policy produced by this toolkit, distilled from a model-based controller; it is not the
MASQ paper's trained weights.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import multiprocessing
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from masq_deploy.config import RobotConfig, load_robot_config
from masq_deploy.contract import ActionSection, CommandsSection, PolicyContract, PolicySection, load_policy_spec
from masq_deploy.errors import ExportError
from masq_deploy.reference.dagger import (
    CommandRanges,
    EpisodeData,
    Randomization,
    mirror_episode,
    run_episode,
    sample_episode,
)
from masq_deploy.reference.gait_controller import GaitController, GaitControllerConfig
from masq_deploy.reference.scoring import EvalReport, evaluate_lockstep
from masq_deploy.runtime.gait import VELOCITY_COMMANDS

#: Episode walking time per wall-clock second of one collection worker on this machine (2 shared cores), with
#: the student in the loop; :meth:`TrainConfig.for_budget` plans with it. It is a fast hour's figure: the host's
#: speed varies by the hour, and runs of the same plan measured 4.3, 3.5 and 2.8 (47.7, 57.1 and 69.4 minutes).
SIM_S_PER_WALL_S = 4.5
#: Policy steps of one leg per wall-clock second of training (forward and backward), one thread, H = 128, on the
#: same shared machine, in a fast hour (43,000 and 36,000 in slower ones).
TRAIN_STEPS_PER_WALL_S = 45000.0
#: How much faster two gradient shards train side by side than one whole batch, on two cores
#: (``benchmarks/train_shards.py``: 1.36 and 1.56 in two runs).
SHARD_SPEEDUP = 1.4
#: Collection workers the budget assumes (the machine's cores); more or fewer change speed, never results.
PLAN_WORKERS = 2


@dataclasses.dataclass(kw_only=True)
class TrainConfig:
    """Everything a reference-policy run depends on; the same config gives the same files."""

    seed: int = 0
    #: MLP width and GRU state size H (MAPPO's hidden_size); layer_N = 1, recurrent_N = 1.
    hidden: int = 128
    #: DAgger iterations; beta falls linearly from 1 (iteration 0) to 0 (the last two).
    iterations: int = 8
    #: Policy steps collected per iteration: episodes (in seed order) are added until they reach it.
    steps_per_iteration: int = 20000
    #: Walking time of one collection episode (s).
    episode_s: float = 20.0
    #: Passes over the whole dataset after each iteration's collection, and more after the last one (with the
    #: learning rate decaying): the fit keeps improving for tens of passes, the data is what DAgger adds.
    epochs: int = 3
    final_epochs: int = 12
    #: Least data an iteration's epochs pass over, in iterations' worth (``steps_per_iteration`` each): the early
    #: iterations, with little data, get more epochs (15, 8, 5, 4, then ``epochs``). With 3 epochs on the first
    #: iteration's data the first student fitted to a loss of 0.033 and its 17 % of the next iteration's segments
    #: felled 30 of 40 episodes (13 of 13 trots); with 15 epochs, a loss of 0.008 and 11 of 40 (1 of 13 trots).
    min_passes: int = 15
    #: Truncated-BPTT length (policy steps): 50 steps are 1 s, two cycles of a 2 Hz gait.
    seq_len: int = 50
    #: Episodes per gradient batch (four leg sequences each).
    batch_episodes: int = 16
    #: Chance that an episode enters a batch as its left-right mirror image
    #: (:func:`~masq_deploy.reference.dagger.mirror_episode`), drawn each time: the student then has no
    #: preferred turning direction, which it could not correct, seeing no yaw rate.
    mirror_prob: float = 0.5
    lr: float = 1e-3
    #: Learning rate at the end of the final epochs (cosine decay from ``lr``).
    final_lr: float = 3e-5
    #: Gradient-norm clip.
    max_grad_norm: float = 1.0
    #: Policy steps per control segment: who acts (expert or student) is drawn once per segment.
    segment_steps: int = 25
    #: STAND time (s) before a collection episode that starts standing, where a short one does; one that starts
    #: lying (``Randomization.lying_prob``) stands up in the robot config's time.
    stand_s: float = 0.5
    #: The robot config's heading hold in the collection loop. Off, as the bundled policy was distilled: the
    #: student learns to hold its heading from its gait alone, and the hold closes the loop when it is deployed
    #: (the final evaluation runs with the robot config's setting).
    heading_hold: bool = False
    #: Collection worker processes; 0 collects in this process. Changes speed only.
    workers: int = PLAN_WORKERS
    #: torch threads for training. One: on two shared cores a second thread made an epoch 15 times slower here,
    #: its OpenMP workers spinning against the other processes.
    threads: int = 1
    #: Gradient shards: each batch's gradient is the sum of this many parts (its episodes split in consecutive
    #: groups), each computed on its own copy of the student. Part of the recipe, since a split changes the float
    #: sums and so the weights; ``shard_threads`` only decides whether the parts run side by side. One is the
    #: whole batch, bit for bit as before shards existed. Two trained 1.26 times faster in a whole run (its
    #: final epochs 1.5 times), but no run with them has made a policy that was kept.
    grad_shards: int = 1
    #: Compute the shards in parallel threads, one core each (torch releases the interpreter lock inside its
    #: operations), while the collection workers wait. Changes speed only.
    shard_threads: bool = True
    commands: CommandRanges = dataclasses.field(default_factory=CommandRanges)
    randomization: Randomization = dataclasses.field(default_factory=Randomization)

    def epochs_at(self, it: int) -> int:
        """Epochs after iteration ``it``'s collection, the final epochs of the last iteration not included."""
        return max(self.epochs, math.ceil(self.min_passes / (it + 1)))

    def epochs_after(self, it: int) -> int:
        """All epochs after iteration ``it``'s collection: :meth:`epochs_at`, plus the final ones after the last."""
        return self.epochs_at(it) + (self.final_epochs if it == self.iterations - 1 else 0)

    def betas(self) -> list[float]:
        """beta of each iteration."""
        span = max(1, self.iterations - 2)
        return [max(0.0, 1.0 - i / span) for i in range(self.iterations)]

    def estimate_s(self) -> float:
        """Planned wall time (s) on this machine: collection, training, then export and evaluation."""
        dt = 0.02
        collect = self.iterations * self.steps_per_iteration * dt / (SIM_S_PER_WALL_S * PLAN_WORKERS)
        width = (self.hidden / 128.0) ** 2
        passes = sum((i + 1) * self.epochs_after(i) for i in range(self.iterations))
        speed = TRAIN_STEPS_PER_WALL_S * (SHARD_SPEEDUP if self.grad_shards > 1 and self.shard_threads else 1.0)
        train = passes * self.steps_per_iteration * 4 * width / speed
        return collect + train + 90.0

    @classmethod
    def for_budget(cls, minutes: float, seed: int = 0, **overrides: Any) -> TrainConfig:
        """The config whose planned wall time fits ``minutes`` on this machine.

        The plan depends only on ``minutes`` (never on measured speed), so a run is reproducible: the steps per
        iteration grow with the budget, iterations and epochs stay.
        """
        cfg = cls(seed=seed, **overrides)
        lo, hi = 1, 400
        while lo < hi:
            n = (lo + hi + 1) // 2
            if dataclasses.replace(cfg, steps_per_iteration=500 * n).estimate_s() <= minutes * 60.0:
                lo = n
            else:
                hi = n - 1
        return dataclasses.replace(cfg, steps_per_iteration=500 * lo)


def reference_contract(robot: RobotConfig, expert: GaitControllerConfig | None = None,
                       commands: CommandRanges | None = None) -> PolicyContract:
    """The reference policy's contract: the paper's 35-value layout, the expert's gains, the default gait table.

    The velocity commands' ranges are those the policy is trained on, not the wider defaults of the layout: the
    runtime clips every command to the contract's range, so no operator can drive the policy past what it was
    taught.

    Args:
        robot: Robot config (the default pose the actions are offsets from).
        expert: The expert's config (kp, kd); its defaults when None.
        commands: The training's command ranges; their defaults when None.

    Returns:
        The contract, without a network section (export adds it).
    """
    cfg = expert if expert is not None else GaitControllerConfig()
    trained = commands if commands is not None else CommandRanges()
    section = CommandsSection()
    for name, (lo, hi) in zip(VELOCITY_COMMANDS, (trained.vx, trained.vy, trained.wz), strict=True):
        i = section.names.index(name)
        section.min[i], section.max[i] = float(lo), float(hi)
    q0 = dict(zip(robot.robot.joint_names, robot.joints.default_pos, strict=True))
    default_pos = {leg: [float(q0[f"{leg}_{j}_joint"]) for j in ("hip", "thigh", "calf")]
                   for leg in ("FL", "FR", "RL", "RR")}
    return PolicyContract(
        policy=PolicySection(name="masq_reference", kind="multi_agent", activation="relu", dt=0.02,
                             description="Reference MASQ policy produced by masq-deploy: a MAPPO R_Actor distilled "
                                         "with DAgger from a model-based gait controller on the MuJoCo fake Go2. "
                                         "Not the MASQ paper's trained weights."),
        action=ActionSection(scale=0.25, hip_scale_reduction=1.0, clip=100.0, kp=[float(k) for k in cfg.kp],
                             kd=[float(k) for k in cfg.kd], default_pos=default_pos),
        commands=section,
    )


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {type(v).__name__}")


def _toml_table(path: str, table: dict[str, Any], out: list[str]) -> None:
    scalars = {k: v for k, v in table.items() if v is not None and not isinstance(v, dict)
               and not (isinstance(v, list) and v and isinstance(v[0], dict))}
    if path:
        out.append(f"\n[{path}]")
    out.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
    for k, v in table.items():
        sub = f"{path}.{k}" if path else k
        if isinstance(v, dict):
            _toml_table(sub, v, out)
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                out.append(f"\n[[{sub}]]")
                out.extend(f"{ik} = {_toml_value(iv)}" for ik, iv in item.items() if iv is not None)


def write_spec(contract: PolicyContract, path: Path, header: str = "") -> None:
    """Write a contract as a policy spec (TOML) and check that it reads back to the same contract.

    Raises:
        ExportError: The file does not read back to ``contract``.
    """
    data = contract.to_dict()
    data.pop("network", None)
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    _toml_table("", data, lines)
    path.write_text("\n".join(lines) + "\n")
    back = load_policy_spec(path).to_dict()
    back.pop("network", None)
    if back != data:
        raise ExportError(f"{path}: the written spec does not read back to the contract")


# ---- the network ---------------------------------------------------------------------------------------------------

def build_student(hidden: int, seed: int) -> Any:
    """A MAPPO R_Actor (obs 35, act 3, layer_N 1, recurrent_N 1, relu) with MAPPO's initialization.

    Linear layers orthogonal with the ReLU gain and zero bias, the action mean orthogonal with gain 0.01, GRU
    weights orthogonal with zero biases, log-std zero (MAPPO's ``AddBias(torch.zeros)``; distillation never
    trains it).
    """
    import torch
    from torch import nn

    from masq_deploy.export.actor import RecurrentActor

    torch.manual_seed(seed)
    actor = RecurrentActor(obs_dim=35, act_dim=3, hidden=[hidden, hidden], recurrent_n=1, rnn_hidden=hidden,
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
        import copy

        self.models = [actor] + [copy.deepcopy(actor) for _ in range(shards - 1)]
        self._pool = None
        if threads and shards > 1:
            from concurrent.futures import ThreadPoolExecutor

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
        import torch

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
    import torch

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


def _by_gait(episodes: Sequence[EpisodeData]) -> dict[str, dict[str, int]]:
    """Per gait, an iteration's episodes and falls: where an iteration's falls came from."""
    out: dict[str, dict[str, int]] = {}
    for e in episodes:
        row = out.setdefault(e.spec.gait, {"episodes": 0, "falls": 0})
        row["episodes"] += 1
        row["falls"] += int(e.fell)
    return dict(sorted(out.items()))


# ---- collection workers ------------------------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _expert(robot: RobotConfig, contract: PolicyContract) -> GaitController:
    return GaitController(robot, contract)


def _worker_init(robot: RobotConfig, contract: PolicyContract, stand_s: float) -> None:
    import torch

    # Each worker is one core's worth of work; torch's own pool would oversubscribe the machine.
    torch.set_num_threads(1)
    _WORKER.update(robot=robot, contract=contract, stand_s=stand_s, student=None, version=None)


def _collect(task: tuple[Any, int, dict | None, int]) -> EpisodeData:
    spec, version, weights, hidden = task
    student = None
    if weights is not None:
        if _WORKER["version"] != version:
            import torch

            net = build_student(hidden, 0)
            net.load_state_dict({k: torch.from_numpy(v) for k, v in weights.items()})
            _WORKER.update(student=net.eval(), version=version)
        student = _WORKER["student"]
    return run_episode(spec, _WORKER["robot"], _WORKER["contract"], expert_factory=_expert, student=student,
                       standing_stand_s=_WORKER["stand_s"])


def _episodes_in_order(pool: Any, task: Callable[[int], tuple], window: int) -> Iterator[EpisodeData]:
    """Collection episodes 0, 1, 2, ... in order, ``window`` of them running at a time on ``pool``.

    The caller stops when it has enough, so the data is the shortest run of episodes in seed order that reaches
    the target, whatever the number of workers. A worker that finishes takes the next episode at once (no
    batch waits for its longest episode); the few still running when the caller stops are left to finish and
    dropped.
    """
    if pool is None:
        k = 0
        while True:
            yield _collect(task(k))
            k += 1
    running: collections.deque = collections.deque()
    k = 0
    while True:
        while len(running) < max(1, window):
            running.append(pool.apply_async(_collect, (task(k),)))
            k += 1
        yield running.popleft().get()


class Progress:
    """One status line on stderr, rewritten in place on a terminal, printed every ``every_s`` otherwise."""

    def __init__(self, stream: Any = None, every_s: float = 15.0) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s = every_s
        self.t0 = time.monotonic()
        self._last = -math.inf
        self._width = 0

    def update(self, text: str, *, force: bool = False) -> None:
        """Show ``text`` (prefixed with the elapsed time)."""
        now = time.monotonic()
        el = now - self.t0
        line = f"[{int(el // 60):3d}:{int(el % 60):02d}] {text}"
        if self.tty:
            if force or now - self._last >= 0.2:
                self.stream.write("\r" + line.ljust(self._width))
                self._width = len(line)
                self._last = now
                self.stream.flush()
        elif force or now - self._last >= self.every_s:
            self.stream.write(line + "\n")
            self._last = now
            self.stream.flush()

    def done(self, text: str) -> None:
        """Finish the current line with ``text``."""
        self.update(text, force=True)
        if self.tty:
            self.stream.write("\n")
            self._width = 0
            self.stream.flush()


@dataclasses.dataclass(kw_only=True)
class TrainResult:
    """What :func:`train_reference` wrote and measured."""

    out_dir: Path
    actor_path: Path
    spec_path: Path
    onnx_path: Path
    #: Export's parity figure (max |torch - onnxruntime|).
    parity: float
    #: Per iteration: beta, episodes, steps, falls, tracking error, loss, wall time.
    history: list[dict[str, float]]
    evaluation: EvalReport | None
    wall_s: float


def _train_iteration(actor: Any, optim: Any, data: Sequence[EpisodeData], cfg: TrainConfig,
                     rng: np.random.Generator, it: int, beta: float, prog: Progress,
                     contract: PolicyContract | None = None) -> float:
    """The epochs after one iteration's collection; the last iteration adds the cosine-decayed final epochs."""
    last = it == cfg.iterations - 1
    plain = cfg.epochs_at(it)
    epochs = cfg.epochs_after(it)
    loss = float("nan")
    for e in range(epochs):
        final = last and e >= plain

        def lr_at(frac: float, e: int = e, final: bool = final) -> float:
            if not final:
                return cfg.lr
            x = (e - plain + frac) / cfg.final_epochs
            return cfg.final_lr + 0.5 * (cfg.lr - cfg.final_lr) * (1.0 + math.cos(math.pi * x))

        def report(frac: float, mean: float, e: int = e) -> None:
            prog.update(f"iter {it + 1}/{cfg.iterations} beta {beta:.2f} | train epoch {e + 1}/{epochs} "
                        f"{100 * frac:3.0f}% loss {mean:.4f}")

        loss = train_epoch(actor, optim, data, cfg, rng, lr_at, report, contract=contract)
    return loss


def train_reference(out_dir: str | Path, cfg: TrainConfig, *, robot: RobotConfig | None = None,
                    evaluate: bool = True, progress: Progress | None = None) -> TrainResult:
    """Run DAgger, save actor.pt and spec.toml, export policy.onnx and score it on the scenario table.

    Args:
        out_dir: Where the files go (created).
        cfg: The run's configuration.
        robot: Robot config; "go2" when None.
        evaluate: Run the lockstep scenario table on the exported policy at the end.
        progress: Status output; a :class:`Progress` on stderr when None.

    Returns:
        The result; ``history`` and the table are also written to ``train_log.json`` and ``evaluation.txt``.
    """
    import torch

    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prog = progress if progress is not None else Progress()
    base_robot = robot if robot is not None else load_robot_config("go2")
    rig_robot = base_robot.with_heading_hold(cfg.heading_hold)
    expert_cfg = GaitControllerConfig()
    contract = reference_contract(base_robot, expert_cfg, cfg.commands)
    pool = None
    if cfg.workers > 0:
        # Forked before this process runs any torch operation (so no OpenMP pool is copied half-alive), and
        # not spawned: spawn re-runs the main module, which `python -m masq_deploy.cli` does not guard.
        pool = multiprocessing.get_context("fork").Pool(cfg.workers, initializer=_worker_init,
                                                        initargs=(rig_robot, contract, cfg.stand_s))
    else:
        _worker_init(rig_robot, contract, cfg.stand_s)
    torch.set_num_threads(cfg.threads)
    actor = build_student(cfg.hidden, cfg.seed)
    optim = torch.optim.Adam(actor.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed)
    decimation = contract.policy.ticks_per_step(base_robot.rates.command_hz)
    data: list[EpisodeData] = []
    history: list[dict[str, float]] = []
    try:
        for it, beta in enumerate(cfg.betas()):
            wall0 = time.perf_counter()
            weights = None if it == 0 else {k: v.detach().numpy().copy() for k, v in actor.state_dict().items()}

            def task(k: int, it: int = it, beta: float = beta, weights: dict | None = weights) -> tuple:
                spec = sample_episode(cfg.seed * 1_000_003 + it * 10_007 + k, duration_s=cfg.episode_s, beta=beta,
                                      commands=cfg.commands, randomization=cfg.randomization,
                                      decimation=decimation)
                return (spec, it, weights, cfg.hidden)

            new: list[EpisodeData] = []
            got = 0
            for ep in _episodes_in_order(pool, task, 2 * cfg.workers):
                new.append(ep)
                got += ep.steps
                prog.update(f"iter {it + 1}/{cfg.iterations} beta {beta:.2f} | collect "
                            f"{min(got, cfg.steps_per_iteration)}/{cfg.steps_per_iteration} steps, {len(new)} "
                            f"episodes, {sum(e.fell for e in new)} falls")
                if got >= cfg.steps_per_iteration:
                    break
            data.extend(e for e in new if len(e.obs))
            collect_s = time.perf_counter() - wall0
            loss = _train_iteration(actor, optim, data, cfg, rng, it, beta, prog, contract=contract)
            steps = int(sum(e.steps for e in new))
            student_steps = int(sum((~e.expert_acted).sum() for e in new))
            row = {"iteration": it, "beta": beta, "epochs": cfg.epochs_after(it), "episodes": len(new), "steps": steps,
                   "student_fraction": student_steps / max(1, steps), "falls": int(sum(e.fell for e in new)),
                   "tracking_err": float(np.mean([e.tracking_err for e in new])), "loss": loss,
                   "dataset_steps": int(sum(len(e.obs) for e in data)), "collect_s": collect_s,
                   "wall_s": time.perf_counter() - wall0, "by_gait": _by_gait(new)}
            history.append(row)
            prog.done(f"iter {it + 1}/{cfg.iterations} beta {beta:.2f} | {row['episodes']} episodes "
                      f"({100 * row['student_fraction']:.0f}% student steps), {row['falls']} falls ("
                      + ", ".join(f"{g} {n['falls']}/{n['episodes']}" for g, n in row["by_gait"].items())
                      + "), tracking "
                      f"{row['tracking_err']:.3f} m/s | loss {loss:.4f} | {row['wall_s']:.0f} s")
    finally:
        if pool is not None:
            pool.close()
            pool.join()

    from masq_deploy.export.onnx_export import export_policy

    actor_path, spec_path, onnx_path = out / "actor.pt", out / "spec.toml", out / "policy.onnx"
    torch.save({k: v.detach().clone().contiguous() for k, v in actor.state_dict().items()}, actor_path)
    write_spec(contract, spec_path, header=(
        "Policy spec of the masq-deploy reference policy (written by `masq-deploy train-reference`).\n"
        "A MAPPO R_Actor distilled with DAgger from the model-based gait controller in\n"
        "masq_deploy/reference/gait_controller.py; not the MASQ paper's trained weights.\n\n"
        f"masq-deploy export {actor_path.name} --spec {spec_path.name} -o policy.onnx"))
    report = export_policy(actor_path, spec_path, onnx_path)
    (out / "train_log.json").write_text(json.dumps({"config": dataclasses.asdict(cfg), "history": history,
                                                    "parity": report.max_abs_err}, indent=2) + "\n")
    evaluation = None
    if evaluate:
        evaluation = evaluate_lockstep(onnx_path, robot=base_robot,
                                       progress=lambda name: prog.update(f"evaluate: {name} done", force=True))
        prog.done("evaluation done")
        (out / "evaluation.txt").write_text(evaluation.table() + "\n")
    return TrainResult(out_dir=out, actor_path=actor_path, spec_path=spec_path, onnx_path=onnx_path,
                       parity=report.max_abs_err, history=history, evaluation=evaluation,
                       wall_s=time.perf_counter() - t_start)
