"""``masq-deploy evaluate --gauntlet``: build the cases, run them on a pool with a progress bar, write the report."""

from __future__ import annotations

import argparse
import functools
import sys
import time
from collections.abc import Sequence
from typing import Any, TextIO

from masq_deploy.errors import ConfigError
from masq_deploy.training.gait_controller_config import TEACHERS


class ProgressBar:
    """A one-line bar on a terminal (redrawn in place), a line per tenth of the cases elsewhere (a log, CI).

    Args:
        stream: Where it writes (stderr).
        label: What is counted.
    """

    def __init__(self, stream: TextIO, label: str = "cases") -> None:
        self.stream = stream
        self.label = label
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._next_line = 0.1

    def __call__(self, done: int, total: int, failed: int) -> None:
        frac = done / total if total else 1.0
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / done * (total - done) if done else 0.0
        text = f"{done}/{total} {self.label}, {failed} failed, {elapsed:.0f} s, about {eta:.0f} s left"
        if self.tty:
            width = 30
            filled = round(width * frac)
            self.stream.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {text}")
            if done == total:
                self.stream.write("\n")
        elif frac + 1e-9 >= self._next_line or done == total:
            self.stream.write(f"  {text}\n")
            self._next_line = (int(frac * 10) + 1) / 10
        self.stream.flush()


def expert(teacher: str, robot: Any) -> Any:
    """A gait controller of ``TEACHERS`` in the policy's place (a gauntlet's factory, bound to a teacher)."""
    from masq_deploy.training.dagger import expert_policy
    from masq_deploy.training.gait_controller_config import teacher_config
    from masq_deploy.training.recipe import reference_contract

    return expert_policy(robot, reference_contract(robot), teacher_config(teacher))


#: The policy names that run a gait controller in the policy's place, and the factory of each (picklable).
EXPERTS = {f"expert ({t})": functools.partial(expert, t) for t in TEACHERS}


def _refuse(args: argparse.Namespace) -> None:
    for flag, given in (("--hil", args.hil), ("--trials", args.trials is not None), ("--model", args.model),
                        ("--dynamics", args.dynamics)):
        if given:
            raise ConfigError(f"{flag}: not with --gauntlet, which draws its own robots in lockstep")


def run_gauntlet_cli(args: argparse.Namespace, policy: str, scenarios: Sequence[str] | None) -> int:
    """Run the gauntlet ``args`` asks for; print the summary; exit 0 when the policy is ready, 1 when not."""
    from masq_deploy.evaluation.gauntlet import (
        GAUNTLET_SCENARIOS,
        build_cases,
        default_workers,
        open_pool,
        run_gauntlet,
        write_draws,
    )
    from masq_deploy.evaluation.gauntlet_report import count, plot, summary

    _refuse(args)
    names = list(scenarios or GAUNTLET_SCENARIOS)
    seed = args.seed or 0
    heading_hold = False if args.no_heading_hold else None
    cases = build_cases(policy, names, robots=args.robots, which=args.dynamics_set, seed=seed,
                        held_out=not args.no_held_out, robot_config=args.robot, heading_hold=heading_hold,
                        velocity_hold=args.velocity_hold,
                        start_pose=args.start_pose, factory=EXPERTS.get(policy))
    workers = args.gauntlet_workers if args.gauntlet_workers is not None else default_workers()
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"masq-deploy evaluate --gauntlet: {count(len(cases), 'case')} ({count(len(names), 'scenario')} on "
          f"{count(args.robots, args.dynamics_set + ' robot')}{'' if args.no_held_out else ' and the held-out ones'}), "
          f"{'Ray at ' + args.ray if args.ray else count(workers, 'worker')}", file=sys.stderr, flush=True)
    pool = open_pool(workers, args.ray)
    try:
        g = run_gauntlet(cases, pool, progress=ProgressBar(sys.stderr), policy=policy, which=args.dynamics_set,
                         robots=args.robots, seed=seed, scenarios=names, bar=args.bar)
    finally:
        pool.close()
    write_draws(g, args.out)
    png = args.out / "gauntlet.png"
    text = summary(g, plot=png.name if plot(g, png) else None)
    (args.out / "gauntlet.md").write_text(text)
    print(text)
    print(f"wrote {args.out / 'gauntlet.md'}, the draws and every result under {args.out}")
    return 0 if g.ready else 1
