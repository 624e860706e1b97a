"""Distil the gait controller into the MASQ actor with DAgger, then export and score the result.

One call, :func:`train_reference`, does the whole job and is deterministic given its :class:`TrainConfig`:

1. For each DAgger iteration i with beta_i falling from 1 to 0: run collection episodes on the deployed loop
   (:mod:`masq_deploy.training.dagger`), the expert executing with probability beta_i per control segment and the
   student otherwise, every visited state labelled with the expert's normalized action; add them to the dataset.
2. Train the :class:`~masq_deploy.export.actor.RecurrentActor` on the whole dataset
   (:mod:`masq_deploy.training.student`): truncated BPTT over each leg's sequence (the four legs are four agents
   of one shared actor), MSE to the labels, Adam. The GRU state is carried from one chunk to the next within an
   episode and starts at zero at each episode start, as it does on the robot at each entry into POLICY.
3. Save ``actor.pt`` (MAPPO's state_dict, its key names), ``spec.toml`` (the contract), ``recipe.toml`` (the
   whole :class:`~masq_deploy.training.recipe.TrainConfig`, which ``--recipe`` reads back), export ``policy.onnx``
   through :func:`~masq_deploy.export.onnx_export.export_policy` (parity checked), and score the exported file on
   the lockstep scenario table (:func:`~masq_deploy.evaluation.lockstep.evaluate_lockstep`).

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
import torch

from masq_deploy.config import RobotConfig, load_robot_config
from masq_deploy.contract import PolicyContract
from masq_deploy.evaluation.lockstep import evaluate_lockstep
from masq_deploy.evaluation.scoring import EvalReport
from masq_deploy.export.onnx_export import export_policy
from masq_deploy.training.dagger import EpisodeData, run_episode
from masq_deploy.training.episodes import sample_episode
from masq_deploy.training.gait_controller import GaitController
from masq_deploy.training.gait_controller_config import GaitControllerConfig
from masq_deploy.training.recipe import RECIPE_FILE, TrainConfig, reference_contract, write_recipe, write_spec
from masq_deploy.training.student import build_student, train_epoch


def _by_gait(episodes: Sequence[EpisodeData]) -> dict[str, dict[str, int]]:
    """Per gait, an iteration's episodes and falls: where an iteration's falls came from."""
    out: dict[str, dict[str, int]] = {}
    for e in episodes:
        row = out.setdefault(e.spec.gait, {"episodes": 0, "falls": 0})
        row["episodes"] += 1
        row["falls"] += int(e.fell)
    return dict(sorted(out.items()))



_WORKER: dict[str, Any] = {}


def _expert(robot: RobotConfig, contract: PolicyContract) -> GaitController:
    return GaitController(robot, contract, _WORKER.get("expert_cfg"))


def _worker_init(robot: RobotConfig, contract: PolicyContract, stand_s: float,
                 expert_cfg: GaitControllerConfig | None = None) -> None:
    # Each worker is one core's worth of work; torch's own pool would oversubscribe the machine.
    torch.set_num_threads(1)
    _WORKER.update(robot=robot, contract=contract, stand_s=stand_s, student=None, version=None,
                   expert_cfg=expert_cfg)


def _collect(task: tuple[Any, int, dict | None, int]) -> EpisodeData:
    spec, version, weights, hidden = task
    student = None
    if weights is not None:
        if _WORKER["version"] != version:
            net = build_student(hidden, 0, _WORKER["contract"].obs_dim)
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
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prog = progress if progress is not None else Progress()
    base_robot = robot if robot is not None else load_robot_config("go2")
    rig_robot = base_robot.with_heading_hold(cfg.heading_hold).with_velocity_hold(cfg.velocity_hold)
    expert_cfg = cfg.expert_config()
    contract = reference_contract(base_robot, expert_cfg, cfg.commands, gyro=cfg.gyro)
    pool = None
    if cfg.workers > 0:
        # Forked before this process runs any torch operation (so no OpenMP pool is copied half-alive), and
        # not spawned: spawn re-runs the main module, which `python -m masq_deploy.cli` does not guard.
        pool = multiprocessing.get_context("fork").Pool(cfg.workers, initializer=_worker_init,
                                                        initargs=(rig_robot, contract, cfg.stand_s, expert_cfg))
    else:
        _worker_init(rig_robot, contract, cfg.stand_s, expert_cfg)
    torch.set_num_threads(cfg.threads)
    actor = build_student(cfg.hidden, cfg.seed, contract.obs_dim)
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
                                      decimation=decimation, gaits=cfg.gaits)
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

    actor_path, spec_path, onnx_path = out / "actor.pt", out / "spec.toml", out / "policy.onnx"
    torch.save({k: v.detach().clone().contiguous() for k, v in actor.state_dict().items()}, actor_path)
    write_spec(contract, spec_path, header=(
        "Policy spec of the masq-deploy reference policy (written by `masq-deploy train-reference`).\n"
        "A MAPPO R_Actor distilled with DAgger from the model-based gait controller in\n"
        "masq_deploy/training/gait_controller.py; not the MASQ paper's trained weights.\n\n"
        f"masq-deploy export {actor_path.name} --spec {spec_path.name} -o policy.onnx"))
    write_recipe(cfg, out / RECIPE_FILE, header=(
        "The whole configuration of the run that made policy.onnx here. The same file makes the same policy:\n"
        f"masq-deploy train-reference --recipe {RECIPE_FILE} --out DIR"))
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
