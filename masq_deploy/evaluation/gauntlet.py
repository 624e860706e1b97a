"""The deploy-readiness gauntlet: each scenario on many robots drawn from the dynamics ranges, in lockstep.

Draw k of a gauntlet is one robot (:func:`~masq_deploy.evaluation.dynamics_ranges.draw_dynamics`, plus the
training's sensor noise and command latency), seeded by the gauntlet's seed and k alone: every scenario, and every
policy put through a gauntlet of the same seed, meets the same robots. The named held-out robots
(:data:`~masq_deploy.evaluation.dynamics_ranges.HELD_OUT`) run every scenario too. A case (one scenario on one
robot) is deterministic, so the cases run in any order, in worker processes on this machine or as tasks on a Ray
cluster, and give the same report.

A policy is ready when, in every scenario, at least ``bar`` of the drawn robots pass every row, and every held-out
robot passes every scenario.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from masq_deploy.drivers.mujoco_sim.dynamics import SimDynamics, dynamics_from_json, read_json
from masq_deploy.errors import ConfigError
from masq_deploy.evaluation.dynamics_ranges import HELD_OUT, SETS, draw_dynamics
from masq_deploy.evaluation.randomization import Randomization, RigDraw, draw_rig
from masq_deploy.evaluation.scenarios import SCENARIOS, START_POSE, Row, fall_time

#: The scenarios a gauntlet runs by default: every gait, a fast trot and a turn.
GAUNTLET_SCENARIOS = ("trot_0.5", "trot_1.0", "yaw_0.5", "pace_0.3", "bound_0.3", "pronk_0.3")
#: The share of drawn robots that must pass each scenario.
DEFAULT_BAR = 0.9


@dataclasses.dataclass(kw_only=True, frozen=True)
class Case:
    """One scenario on one robot: everything a worker needs to run it, and nothing it must share."""

    #: An ``.onnx`` path, or the name of the policy ``factory`` makes.
    policy: str
    #: Robot config name or ``.toml`` path.
    robot_config: str
    heading_hold: bool | None
    scenario: str
    #: "draw 7", or a held-out robot's name.
    robot: str
    #: The draw's index; -1 for a held-out robot.
    index: int
    draw: RigDraw
    seed: int
    start_pose: str = START_POSE
    #: The velocity hold on or off; None keeps the robot config's.
    velocity_hold: bool | None = None
    #: Makes the policy from the robot config, in place of loading ``policy`` (e.g. the gait controller): a
    #: top-level function, so a case stays picklable.
    factory: Callable[[Any], Any] | None = None


@dataclasses.dataclass(kw_only=True)
class CaseResult:
    """What one case did."""

    case: Case
    rows: list[Row]
    #: POLICY time (s) of the fall, None when the robot stayed up.
    fell_at_s: float | None
    max_tilt: float
    wall_s: float

    @property
    def passed(self) -> bool:
        """Every row passed."""
        return bool(self.rows) and all(r.passed for r in self.rows)

    def failure(self) -> str:
        """What failed, in one line (empty when it passed)."""
        if self.passed:
            return ""
        what = f"fell at {self.fell_at_s:.2f} s; " if self.fell_at_s is not None else ""
        what += ", ".join(f"{r.metric} {r.value:.3g} against {r.target}" for r in self.rows if not r.passed)
        return f"{self.case.scenario} on {self.case.robot}: {what}"


_POLICIES: dict[tuple[str, str, bool | None, bool | None], Any] = {}


def _robot(case: Case) -> Any:
    from masq_deploy.config import load_robot_config

    return load_robot_config(case.robot_config).with_heading_hold(case.heading_hold).with_velocity_hold(
        case.velocity_hold)


def _policy(case: Case, robot: Any) -> Any:
    """The case's policy, loaded once per worker process."""
    key = (case.policy, case.robot_config, case.heading_hold, case.velocity_hold)
    if key not in _POLICIES:
        if case.factory is not None:
            _POLICIES[key] = case.factory(robot)
        else:
            from masq_deploy.runtime.onnx_policy import OnnxPolicy

            _POLICIES[key] = OnnxPolicy.load(case.policy)
    return _POLICIES[key]


def run_case(case: Case) -> CaseResult:
    """Run one case in lockstep (a worker's task: a top-level function of picklable arguments)."""
    from masq_deploy.evaluation.lockstep import run_lockstep_scenario
    from masq_deploy.evaluation.rig import quiet_supervisor
    from masq_deploy.evaluation.scoring import score_rows

    robot = _robot(case)
    sc = next(s for s in SCENARIOS if s.name == case.scenario)
    with quiet_supervisor():
        trace, _, wall = run_lockstep_scenario(_policy(case, robot), sc, robot=robot, start_pose=case.start_pose,
                                               draw=case.draw, seed=case.seed)
    tilt = math.nan if trace is None else float(np.abs(trace.rpy[:, :2]).max())
    return CaseResult(case=case, rows=score_rows(sc, trace, {}), fell_at_s=None if trace is None else fall_time(trace),
                      max_tilt=tilt, wall_s=wall)


def draw_robot(seed: int, index: int, which: str, decimation: int = 10) -> RigDraw:
    """Draw ``index`` of a gauntlet seeded ``seed``: its dynamics from set ``which``, the training's sensor noise
    and command latency (its friction and payload are the dynamics')."""
    rng = np.random.default_rng([seed, index])
    dyn = draw_dynamics(rng, which)
    rnd = Randomization(friction_scale=(1.0, 1.0), payload_kg=(0.0, 0.0))
    sensors = draw_rig(rng, rnd, decimation)
    return RigDraw(sensor_noise_std=sensors.sensor_noise_std, delay_ticks=sensors.delay_ticks, dynamics=dyn)


def build_cases(policy: str, scenarios: Sequence[str], *, robots: int, which: str = "wide", seed: int = 0,
                held_out: bool = True, robot_config: str = "go2", heading_hold: bool | None = None,
                velocity_hold: bool | None = None, start_pose: str = START_POSE,
                factory: Callable[[Any], Any] | None = None) -> list[Case]:
    """Every case of a gauntlet: each scenario on each drawn robot, then on each held-out robot (the nominal
    sensors: no noise, no latency).

    Raises:
        ConfigError: An unknown scenario or set, or fewer than one robot.
    """
    table = {sc.name: sc for sc in SCENARIOS}
    unknown = [n for n in scenarios if n not in table]
    if unknown:
        raise ConfigError(f"--scenario: unknown {', '.join(unknown)}; known: {', '.join(table)}")
    if which not in SETS:
        raise ConfigError(f"--set: unknown {which!r}; expected one of {', '.join(SETS)}")
    if robots < 1:
        raise ConfigError(f"--robots: expected at least 1, got {robots}")
    draws = [draw_robot(seed, k, which) for k in range(robots)]
    cases = []
    common = {"policy": policy, "robot_config": robot_config, "heading_hold": heading_hold,
              "velocity_hold": velocity_hold, "start_pose": start_pose, "factory": factory}
    for name in scenarios:
        cases.extend(Case(**common, scenario=name, robot=f"draw {k}", index=k, draw=d, seed=k)
                     for k, d in enumerate(draws))
        if held_out:
            cases.extend(Case(**common, scenario=name, robot=r, index=-1, draw=RigDraw(dynamics=dyn), seed=0)
                         for r, dyn in HELD_OUT.items())
    return cases


def open_pool(workers: int, ray_address: str | None = None) -> Any:
    """Where cases run: this process (1 worker), worker processes, or a Ray cluster."""
    if ray_address is not None:
        from masq_deploy.evaluation.ray_pool import RayPool

        return RayPool(ray_address)
    from masq_deploy.evaluation.process_pool import ProcessPool

    return ProcessPool(max(1, workers))


def default_workers() -> int:
    """This machine's cores (those this process may use)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


@dataclasses.dataclass(kw_only=True)
class Gauntlet:
    """A gauntlet's results and what it was run with."""

    policy: str
    which: str
    robots: int
    seed: int
    scenarios: list[str]
    bar: float
    results: list[CaseResult]
    wall_s: float
    workers: int

    def drawn(self) -> list[CaseResult]:
        """The drawn robots' results, by scenario then draw."""
        return [r for r in self.results if r.case.index >= 0]

    def held_out(self) -> list[CaseResult]:
        return [r for r in self.results if r.case.index < 0]

    def pass_rate(self, scenario: str) -> float:
        """The share of drawn robots that passed ``scenario``."""
        rs = [r for r in self.drawn() if r.case.scenario == scenario]
        return sum(r.passed for r in rs) / len(rs) if rs else math.nan

    @property
    def ready(self) -> bool:
        """Every scenario passed on ``bar`` of the drawn robots, and on every held-out robot."""
        return (all(self.pass_rate(s) >= self.bar - 1e-12 for s in self.scenarios)
                and all(r.passed for r in self.held_out()))


def run_gauntlet(cases: Sequence[Case], pool: Any, *, progress: Callable[[int, int, int], None] | None = None,
                 **meta: Any) -> Gauntlet:
    """Run the cases on ``pool``; results come back in the cases' order, whatever order they finished in.

    Args:
        cases: From :func:`build_cases`.
        pool: From :func:`open_pool`.
        progress: Called with (done, total, failed) after each case.
        **meta: :class:`Gauntlet`'s other fields (policy, which, robots, seed, scenarios, bar).
    """
    t0 = time.perf_counter()
    out: list[CaseResult | None] = [None] * len(cases)
    failed = 0
    for done, (i, result) in enumerate(pool.imap_unordered(run_case, cases), start=1):
        out[i] = result
        failed += not result.passed
        if progress is not None:
            progress(done, len(cases), failed)
    results = [r for r in out if r is not None]
    return Gauntlet(results=results, wall_s=time.perf_counter() - t0, workers=int(pool.workers), **meta)


def write_draws(gauntlet: Gauntlet, out: Path) -> None:
    """Each robot's draw as ``draws/<robot>.json`` (what ``--dynamics FILE`` reruns), and every case's result as
    ``results.json``."""
    (out / "draws").mkdir(parents=True, exist_ok=True)
    seen: set[str] = set()
    for r in gauntlet.results:
        c = r.case
        if c.robot in seen:
            continue
        seen.add(c.robot)
        name = f"draw_{c.index:03d}" if c.index >= 0 else c.robot
        (out / "draws" / f"{name}.json").write_text(json.dumps(draw_record(c), indent=2) + "\n")
    rows = [{"scenario": r.case.scenario, "robot": r.case.robot, "index": r.case.index, "passed": r.passed,
             "fell_at_s": r.fell_at_s, "max_tilt": r.max_tilt, "wall_s": round(r.wall_s, 3),
             "rows": [dataclasses.asdict(row) for row in r.rows]} for r in gauntlet.results]
    meta = {k: getattr(gauntlet, k) for k in ("policy", "which", "robots", "seed", "scenarios", "bar", "workers")}
    (out / "results.json").write_text(json.dumps({**meta, "wall_s": gauntlet.wall_s, "cases": rows}, indent=1) + "\n")


def draw_record(case: Case) -> dict[str, Any]:
    """A case's robot as JSON: its dynamics, sensor noise, latency and noise seed."""
    d = case.draw
    return {"robot": case.robot, "gauntlet_seed_index": case.index, "sensor_noise_std": d.sensor_noise_std,
            "delay_ticks": d.delay_ticks, "noise_seed": case.seed, "dynamics": d.dynamics.to_dict()}


def load_draw(path: str | Path) -> tuple[RigDraw, int]:
    """A robot a gauntlet wrote (``draws/<robot>.json``), or a bare dynamics file, and its noise seed.

    Raises:
        ConfigError: The file cannot be read as one.
    """
    data = read_json(path)
    dyn = dynamics_from_json(data, str(path))
    # A bare dynamics file has no sensors: no noise, no latency.
    sensors = data if isinstance(data, dict) and "dynamics" in data else {}
    noise, delay, seed = (sensors.get(k, 0) for k in ("sensor_noise_std", "delay_ticks", "noise_seed"))
    for field, value, kind in (("sensor_noise_std", noise, float), ("delay_ticks", delay, int),
                               ("noise_seed", seed, int)):
        if not isinstance(value, (int, float)) or isinstance(value, bool) or value < 0 or kind(value) != value:
            raise ConfigError(f"{path}: {field} must be a number >= 0{' (whole)' if kind is int else ''}, "
                              f"got {value!r}")
    return RigDraw(sensor_noise_std=float(noise), delay_ticks=int(delay), dynamics=dyn), int(seed)


def named_robot(name: str) -> SimDynamics:
    """A held-out robot by name, or "nominal" (the model as it is).

    Raises:
        ConfigError: An unknown name.
    """
    if name == "nominal":
        return SimDynamics()
    if name not in HELD_OUT:
        raise ConfigError(f"--dynamics: {name!r} is neither a file nor a named robot; named robots: nominal, "
                          f"{', '.join(HELD_OUT)}")
    return HELD_OUT[name]


def resolve_draw(text: str) -> tuple[RigDraw, int]:
    """``--dynamics NAME|FILE``: a robot a gauntlet drew (or a bare dynamics file) with its sensors and noise
    seed, or a named robot on the nominal sensors.

    Raises:
        ConfigError: Neither a named robot nor a readable dynamics file.
    """
    if Path(text).suffix == ".json" or Path(text).exists():
        return load_draw(text)
    return RigDraw(dynamics=named_robot(text)), 0


def resolve_dynamics(text: str) -> SimDynamics:
    """The dynamics of ``--dynamics NAME|FILE`` (:func:`resolve_draw`) alone, for the fake robot over DDS."""
    return resolve_draw(text)[0].dynamics
