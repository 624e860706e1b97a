"""The reference policy's recipe: the training's configuration, the policy's contract, and its spec file.

A :class:`TrainConfig` is everything a run depends on (:func:`masq_deploy.training.distill.train_reference` is
deterministic given it); :meth:`TrainConfig.for_budget` plans one from a wall-time budget.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

from masq_deploy.config import RobotConfig
from masq_deploy.config_schema import from_dict, read_toml, to_dict, toml_value
from masq_deploy.contract import (
    MASQ_DEFAULT_OBS,
    ActionSection,
    CommandsSection,
    ObsTerm,
    PolicyContract,
    PolicySection,
    load_policy_spec,
)
from masq_deploy.errors import ConfigError, ExportError
from masq_deploy.evaluation.randomization import Randomization
from masq_deploy.runtime.gait import VELOCITY_COMMANDS
from masq_deploy.training.episodes import GAIT_WEIGHTS, CommandRanges
from masq_deploy.training.gait_controller_config import TEACHERS, GaitControllerConfig, teacher_config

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
    #: (:func:`~masq_deploy.training.student.mirror_episode`), drawn each time: the student then has no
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
    #: The robot config's velocity hold in the collection loop: off, so the student learns to follow its command
    #: from its gait, whatever the config's default; the final evaluation runs with the robot config's setting.
    velocity_hold: bool = False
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
    #: The teacher: "plain", the gait controller on the bundled model's dynamics (the bundled policy's), or
    #: "privileged", which reads the true dynamics of each episode's robot
    #: (:meth:`~masq_deploy.training.gait_controller_config.GaitControllerConfig.privileged_teacher`).
    expert: str = "plain"
    #: Gait name -> how often a collection episode walks it (weights, normalized when drawn); every name must be
    #: in the contract's gait table.
    gaits: dict[str, float] = dataclasses.field(default_factory=lambda: dict(GAIT_WEIGHTS))
    #: The student also observes the body's angular velocity (the IMU's gyroscope, ``base_ang_vel`` scaled 0.25,
    #: after the projected gravity): 38 values per leg instead of the paper's 35. The teacher's pace and yaw loops
    #: feed back on those rates, which the paper's layout leaves the student to infer from its joints.
    gyro: bool = False
    commands: CommandRanges = dataclasses.field(default_factory=CommandRanges)
    randomization: Randomization = dataclasses.field(default_factory=Randomization)

    def __post_init__(self) -> None:
        if self.expert not in TEACHERS:
            raise ValueError(f"TrainConfig.expert: unknown {self.expert!r}, expected one of {', '.join(TEACHERS)}")
        unknown = sorted(set(self.gaits) - set(GAIT_WEIGHTS))
        if unknown:
            raise ValueError(f"TrainConfig.gaits: unknown gait {unknown[0]!r}, expected some of "
                             f"{', '.join(sorted(GAIT_WEIGHTS))}")
        bad = [g for g, w in self.gaits.items() if not (math.isfinite(w) and w >= 0.0)]
        if bad or sum(self.gaits.values()) <= 0.0:
            raise ValueError(f"TrainConfig.gaits: expected weights >= 0 with a positive sum, got {self.gaits}")

    def expert_config(self) -> GaitControllerConfig:
        """The teacher's config."""
        return teacher_config(self.expert)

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


#: The file a run writes beside its policy: its whole :class:`TrainConfig`, which ``--recipe`` reads back.
RECIPE_FILE = "recipe.toml"


def read_recipe(path: str | Path) -> dict[str, Any]:
    """The :class:`TrainConfig` fields a recipe file sets, checked: ``TrainConfig(**read_recipe(path))`` is valid.

    A recipe is a TOML file of TrainConfig's fields (any subset; ``[commands]`` and ``[randomization]`` of
    theirs). A table of a nested config keeps the defaults of the keys it leaves out; a mapping (``[gaits]``,
    ``[commands.gait_scale]``) is replaced whole.

    Raises:
        ConfigError: The file cannot be read, or a key is unknown, of the wrong type or out of its range (one line
            naming the file and the key).
    """
    data = read_toml(path)
    try:
        cfg = from_dict(TrainConfig, data, str(path))
    except ValueError as exc:  # a __post_init__ check: it names the field and what it expected
        raise ConfigError(f"{path}: {exc}") from None
    return {name: getattr(cfg, name) for name in data}


def write_recipe(cfg: TrainConfig, path: Path, header: str = "") -> None:
    """Write ``cfg`` whole as a recipe file, and check that it reads back to the same config.

    Raises:
        ConfigError: The file does not read back to ``cfg``.
    """
    _write_toml(path, to_dict(cfg), header)
    if TrainConfig(**read_recipe(path)) != cfg:
        raise ConfigError(f"{path}: the written recipe does not read back to the run's config")


#: Where the gyroscope's term goes in the reference layout (:attr:`TrainConfig.gyro`): after the projected gravity.
GYRO_TERM = ("base_ang_vel", 3, 0.25)


def reference_obs(gyro: bool = False) -> list[ObsTerm]:
    """The reference policy's observation: the paper's 35-value layout, with the gyroscope's term when ``gyro``."""
    layout = list(MASQ_DEFAULT_OBS)
    if gyro:
        layout.insert([t for t, _, _ in layout].index("projected_gravity") + 1, GYRO_TERM)
    return [ObsTerm(term=t, size=n, scale=float(sc)) for t, n, sc in layout]


def reference_contract(robot: RobotConfig, expert: GaitControllerConfig | None = None,
                       commands: CommandRanges | None = None, *, gyro: bool = False) -> PolicyContract:
    """The reference policy's contract: the paper's layout, the expert's gains, the default gait table.

    The velocity commands' ranges are those the policy is trained on, not the wider defaults of the layout: the
    runtime clips every command to the contract's range, so no operator can drive the policy past what it was
    taught.

    Args:
        robot: Robot config (the default pose the actions are offsets from).
        expert: The expert's config (kp, kd); its defaults when None.
        commands: The training's command ranges; their defaults when None.
        gyro: Observe the body's angular velocity too (:func:`reference_obs`).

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
        observation=reference_obs(gyro),
        action=ActionSection(scale=0.25, hip_scale_reduction=1.0, clip=100.0, kp=[float(k) for k in cfg.kp],
                             kd=[float(k) for k in cfg.kd], default_pos=default_pos),
        commands=section,
    )


def _toml_table(path: str, table: dict[str, Any], out: list[str]) -> None:
    scalars = {k: v for k, v in table.items() if v is not None and not isinstance(v, dict)
               and not (isinstance(v, list) and v and isinstance(v[0], dict))}
    if path:
        out.append(f"\n[{path}]")
    out.extend(f"{k} = {toml_value(v)}" for k, v in scalars.items())
    for k, v in table.items():
        sub = f"{path}.{k}" if path else k
        if isinstance(v, dict):
            _toml_table(sub, v, out)
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                out.append(f"\n[[{sub}]]")
                out.extend(f"{ik} = {toml_value(iv)}" for ik, iv in item.items() if iv is not None)


def _write_toml(path: Path, data: dict[str, Any], header: str) -> None:
    """``data`` as a TOML file at ``path``, under ``header`` as comment lines."""
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    _toml_table("", data, lines)
    path.write_text("\n".join(lines) + "\n")


def write_spec(contract: PolicyContract, path: Path, header: str = "") -> None:
    """Write a contract as a policy spec (TOML) and check that it reads back to the same contract.

    Raises:
        ExportError: The file does not read back to ``contract``.
    """
    data = contract.to_dict()
    data.pop("network", None)
    _write_toml(path, data, header)
    back = load_policy_spec(path).to_dict()
    back.pop("network", None)
    if back != data:
        raise ExportError(f"{path}: the written spec does not read back to the contract")
