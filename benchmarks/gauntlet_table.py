"""Policies side by side on the same gauntlet, the held-out robots' whole tables, and the gauntlet's scaling.

Each policy (``--policy NAME=FILE``, repeatable; ``NAME=expert`` is the plain gait controller, the bundled
policy's teacher, ``NAME=privileged`` the privileged teacher) meets the same robots: the gauntlet's draws depend on
its seed alone. Then each policy runs the whole scenario table on each held-out robot. With ``--scaling`` the first
policy's gauntlet of one scenario runs again on ``--workers`` workers and on one, back to back, so the file gives how
the same gauntlet's wall time scales, measured in the same run.

Usage: ``python benchmarks/gauntlet_table.py --policy old=OLD.onnx --policy teacher=expert [--robots 30]
[--workers 2] [--scaling] [--out docs/results/gauntlet.md]``
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pickle
import subprocess
import sys
import time
from pathlib import Path

from results import REPO, provenance

from masq_deploy.cli.gauntlet_run import EXPERTS, ProgressBar
from masq_deploy.config import load_robot_config
from masq_deploy.evaluation.dynamics_ranges import HELD_OUT, ranges_table
from masq_deploy.evaluation.gauntlet import (
    GAUNTLET_SCENARIOS,
    Case,
    Gauntlet,
    build_cases,
    open_pool,
    run_gauntlet,
)
from masq_deploy.evaluation.gauntlet_report import SHIP_SHARE, shipping_misses, telling_splits
from masq_deploy.evaluation.randomization import RigDraw
from masq_deploy.evaluation.scenarios import SCENARIOS

#: NAME=expert is the plain gait controller (the bundled policy's teacher), NAME=privileged the privileged one.
FACTORIES = {"expert": EXPERTS["expert (plain)"], "privileged": EXPERTS["expert (privileged)"]}


def _policy(text: str) -> tuple[str, str]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=FILE.onnx or NAME=expert, got {text!r}")
    if path in FACTORIES:
        return name, path
    if not Path(path).is_file():
        raise argparse.ArgumentTypeError(f"{path}: no such policy file")
    return name, str(Path(path).resolve())


def _key(path: str, cases: list[Case]) -> str | None:
    """What a cached gauntlet depends on: the policy (its file's bytes, or the teacher's name), the cases, each robot
    config as it loads (a named one's file lives outside masq_deploy/, and a per-robot override file may change it),
    and the package's code (the git tree of masq_deploy/). None when the package has uncommitted changes: never
    cached."""
    git = ["git", "-C", str(REPO)]
    if subprocess.run([*git, "status", "--porcelain", "masq_deploy"], capture_output=True, text=True).stdout.strip():
        return None
    h = hashlib.sha256()
    h.update(Path(path).read_bytes() if Path(path).is_file() else path.encode())
    h.update(pickle.dumps([(c.scenario, c.robot, c.draw, c.seed, c.robot_config, c.velocity_hold) for c in cases]))
    for config in sorted({c.robot_config for c in cases}):
        h.update(json.dumps(load_robot_config(config).to_dict(), sort_keys=True).encode())
    h.update(subprocess.run([*git, "rev-parse", "HEAD:masq_deploy"], capture_output=True, text=True).stdout.encode())
    return h.hexdigest()[:16]


def _run(name: str, path: str, cases: list[Case], workers: int, cache: Path | None = None) -> Gauntlet:
    """Run a gauntlet, or read it from ``cache`` where the same policy, cases and code ran before (its wall time
    is then that run's, and says so)."""
    key = _key(path, cases) if cache is not None else None
    hit = cache / f"{key}.pkl" if cache is not None and key is not None else None
    if hit is not None and hit.is_file():
        print(f"{name}: from {hit}", file=sys.stderr, flush=True)
        g = pickle.loads(hit.read_bytes())
        g.cached = True
        return g
    g = _run_pool(name, cases, workers)
    if hit is not None:
        hit.parent.mkdir(parents=True, exist_ok=True)
        hit.write_bytes(pickle.dumps(g))
    return g


def _run_pool(name: str, cases: list[Case], workers: int) -> Gauntlet:
    pool = open_pool(workers)
    print(f"{name}: {len(cases)} cases on {workers} worker(s)", file=sys.stderr, flush=True)
    try:
        return run_gauntlet(cases, pool, progress=ProgressBar(sys.stderr), policy=name, which="wide",
                            robots=sum(c.index >= 0 for c in cases) // max(1, len({c.scenario for c in cases})),
                            seed=0, scenarios=list(dict.fromkeys(c.scenario for c in cases)), bar=0.9)
    finally:
        pool.close()


def _gauntlet_cases(path: str, robots: int, seed: int, robot_config: str = "go2",
                    velocity_hold: bool | None = None) -> list[Case]:
    return build_cases(path, list(GAUNTLET_SCENARIOS), robots=robots, seed=seed, robot_config=robot_config,
                       velocity_hold=velocity_hold, factory=FACTORIES.get(path))


def _held_out_cases(path: str, robot_config: str = "go2", velocity_hold: bool | None = None) -> list[Case]:
    factory = FACTORIES.get(path)
    return [Case(policy=path, robot_config=robot_config, heading_hold=None, velocity_hold=velocity_hold,
                 scenario=sc.name, robot=robot, index=-1, draw=RigDraw(dynamics=dyn), seed=0, factory=factory)
            for robot, dyn in HELD_OUT.items() for sc in SCENARIOS]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=_policy, action="append", required=True, metavar="NAME=FILE")
    parser.add_argument("--robots", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--robot", default="go2", metavar="NAME|FILE",
                        help="robot config every case runs the loop with (default go2)")
    parser.add_argument("--velocity-hold", choices=("on", "off"), default=None,
                        help="the velocity hold on or off in every case (default: the robot config's)")
    parser.add_argument("--scaling", action="store_true",
                        help="rerun the first policy's gauntlet of --scaling-scenario on N workers and on one")
    parser.add_argument("--scaling-scenario", default="trot_0.5")
    parser.add_argument("--note", action="append", default=[], metavar="TEXT",
                        help="a line under the provenance, e.g. how a policy file was made (repeatable)")
    parser.add_argument("--out", type=Path, help="write the results file here")
    parser.add_argument("--cache", type=Path, help="keep each gauntlet here, and reuse one of the same policy, "
                                                   "cases and commit")
    args = parser.parse_args(argv)

    hold = None if args.velocity_hold is None else args.velocity_hold == "on"
    runs = {name: _run(name, path, _gauntlet_cases(path, args.robots, args.seed, args.robot, hold), args.workers,
                       args.cache) for name, path in args.policy}
    held = {name: _run(f"{name} held out", path, _held_out_cases(path, args.robot, hold), args.workers, args.cache)
            for name, path in args.policy}
    names = [n for n, _ in args.policy]
    cmd = "python benchmarks/gauntlet_table.py " + " ".join(argv if argv is not None else sys.argv[1:])
    out = [f"# Gauntlet: {', '.join(names)} on the same robots", "", provenance(cmd), "",
           f"{args.robots} robots drawn from the wide set (seed {args.seed}), each scenario on every one of them, "
           "in lockstep from lying, through STAND. A robot passes a scenario when every row of it passes. The "
           "held-out robots are fixed ones no draw makes.", "", *[f"- {n}" for n in args.note],
           *([""] if args.note else []),
           "| scenario | " + " | ".join(f"{n}: passed (fell)" for n in names) + " |",
           "|---|" + "---|" * len(names)]
    for s in GAUNTLET_SCENARIOS:
        cells = []
        for n in names:
            rs = [r for r in runs[n].drawn() if r.case.scenario == s]
            cells.append(f"{sum(r.passed for r in rs)}/{len(rs)} ({sum(r.fell_at_s is not None for r in rs)})")
        out.append(f"| {s} | " + " | ".join(cells) + " |")
    out += ["", "Ready (every scenario on 90 % of the draws and on the held-out robots): "
            + ", ".join(f"{n} {'yes' if runs[n].ready else 'no'}" for n in names), "",
            "## Held-out robots: the whole table", "",
            "| robot | " + " | ".join(f"{n}: scenarios passed" for n in names) + " |", "|---|" + "---|" * len(names)]
    for robot, dyn in HELD_OUT.items():
        cells = []
        for n in names:
            rs = [r for r in held[n].results if r.case.robot == robot]
            cells.append(f"{sum(r.passed for r in rs)}/{len(rs)}")
        out.append(f"| {robot} ({dyn.describe()}) | " + " | ".join(cells) + " |")
    for n in names:
        failed = [r.failure() for r in held[n].results if not r.passed]
        if failed:
            out += ["", f"{n}, held-out failures:", *[f"- {f}" for f in failed]]
    out += ["", "## The bar for shipping", "",
            f"A candidate replaces the bundled policy when every scenario walks without a fall on {SHIP_SHARE:.0%} "
            f"of the draws, trot 0.5 m/s covers 4.0 m in 10 s on {SHIP_SHARE:.0%} of them, and both held-out robots "
            "pass the whole table (and, over DDS, the table still passes on the nominal robot: not run here).", ""]
    for n in names:
        misses = shipping_misses(runs[n].drawn(), held[n].results)
        out.append(f"- {n}: " + ("meets it" if not misses else "misses it: " + "; ".join(misses)))
    out += ["", "## What the failures depend on", ""]
    for n in names:
        splits = telling_splits(runs[n].drawn(), top=3)
        out.append(f"- {n}: " + ("; ".join(sp.describe("a case") for sp in splits) if splits else "no split"))
    out += ["", "## Wall time", ""]
    for n in names:
        g = runs[n]
        beside = " (from the cache: an earlier run of this code; its wall time is what that run measured)" \
            if getattr(g, "cached", False) else ""
        out.append(f"- {n}: {len(g.results)} cases in {g.wall_s:.0f} s on {g.workers} workers "
                   f"({sum(r.wall_s for r in g.results) / len(g.results):.2f} s per case inside its worker){beside}")
    if args.scaling:
        # The first policy's gauntlet of one scenario on the same robots, on 1 and on N workers back to back: the
        # whole gauntlet on one worker would take as long again as all the rest.
        name, path = args.policy[0]
        t0 = time.perf_counter()
        cases = build_cases(path, [args.scaling_scenario], robots=args.robots, seed=args.seed,
                            factory=FACTORIES.get(path))
        again = _run_pool(f"{name} on {args.workers} workers", cases, args.workers)
        one = _run_pool(f"{name} on 1 worker", cases, 1)
        first = [[(x.metric, x.value) for x in r.rows] for r in runs[name].results
                 if r.case.scenario == args.scaling_scenario]
        same = [[(x.metric, x.value) for x in r.rows] for r in one.results] == \
            [[(x.metric, x.value) for x in r.rows] for r in again.results] == first
        out.append(f"- scaling, {name}'s gauntlet of {args.scaling_scenario} alone ({len(one.results)} cases: "
                   f"{args.robots} draws and the held-out robots) again, back to back: {one.wall_s:.0f} s on 1 "
                   f"worker, {again.wall_s:.0f} s on {args.workers}: {one.wall_s / again.wall_s:.2f}x faster on "
                   f"{args.workers} workers; its figures are {'identical' if same else 'DIFFERENT'} in all three "
                   f"runs ({time.perf_counter() - t0:.0f} s)")
    out += ["", "## The ranges", "", ranges_table()]
    text = "\n".join(out) + "\n"
    if args.out:
        args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
