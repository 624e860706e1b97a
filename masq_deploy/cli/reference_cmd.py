"""``masq-deploy train-reference`` (DAgger distillation of the reference policy) and ``masq-deploy evaluate``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from masq_deploy.cli import argtypes, command
from masq_deploy.config import REST_POSES, load_robot_config
from masq_deploy.errors import ConfigError
from masq_deploy.evaluation.scenarios import HIL_SCENARIOS, SCENARIOS, START_POSE
from masq_deploy.runtime.clock import CLOCKS


def _add_train(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("runs/reference"),
                   help="where actor.pt, spec.toml, recipe.toml, policy.onnx and the logs go (default runs/reference)")
    p.add_argument("--recipe", type=Path, default=None, metavar="TOML",
                   help="the run's configuration from this file (a run's recipe.toml, or any of its keys); the "
                        "flags below override it")
    p.add_argument("--minutes", type=_minutes, default=None,
                   help="wall-time budget on a 2-core machine; sets the policy steps collected per iteration "
                        "(default 50, or the recipe's steps_per_iteration)")
    p.add_argument("--seed", type=argtypes.seed, default=None, help="seed of everything random (default 0)")
    p.add_argument("--workers", type=_workers, default=None,
                   help="collection processes (default 2; 0 collects in this process); results do not depend on it")
    p.add_argument("--hidden", type=_hidden, default=None, help="MLP width and GRU size H (default 128)")
    p.add_argument("--shards", type=_shards, default=None, dest="grad_shards", metavar="N",
                   help="gradient shards per batch, side by side on the cores (default 1; 2 trains about 1.3 times "
                        "faster on two cores, and gives other weights)")
    p.add_argument("--no-eval", action="store_true", help="skip the scenario table on the exported policy")
    p.add_argument("--expert", choices=("plain", "privileged"), default=None,
                   help="the teacher: plain (default), the gait controller on the model's dynamics, as the bundled "
                        "policy was distilled; privileged, which reads each episode's robot's true dynamics")
    p.add_argument("--dynamics-set", choices=("nominal", "wide"), default=None,
                   help="draw each episode's robot from these dynamics ranges, as 'evaluate --gauntlet' does "
                        "(default: the model's dynamics, as the bundled policy was distilled)")
    p.add_argument("--dynamics-prob", type=argtypes.number(at_least=0.0, at_most=1.0), default=None,
                   help="the share of episodes on a drawn robot (default 1)")


_shards = argtypes.whole_number(1, 8)
_trials = argtypes.whole_number(1, 1000)
_minutes = argtypes.number(above=0.0, unit="minutes")
_workers = argtypes.whole_number(0, 64)
_hidden = argtypes.whole_number(1, 4096)


@command("train-reference", help="distil the gait controller into a MASQ actor (DAgger) and export it",
         add_arguments=_add_train)
def train(args: argparse.Namespace) -> int:
    """Plan from the budget, train, export, print the table."""
    # Imported when the verb runs: the trainer loads torch, and `masq-deploy --help` imports every verb's module.
    from masq_deploy.training.distill import train_reference

    cfg = _train_config(args)
    print(f"masq-deploy train-reference: {cfg.iterations} DAgger iterations of {cfg.steps_per_iteration} policy steps "
          f"(episodes up to {cfg.episode_s:g} s), H = {cfg.hidden}, seed {cfg.seed}, {cfg.expert} teacher, robots "
          f"{cfg.randomization.dynamics_set or 'of the model'}; planned "
          f"{cfg.estimate_s() / 60:.0f} min", flush=True)
    result = train_reference(args.out, cfg, evaluate=not args.no_eval)
    print(f"wrote {result.actor_path}, {result.spec_path}, {result.onnx_path} (parity {result.parity:.2g}) in "
          f"{result.wall_s / 60:.1f} min")
    if result.evaluation is not None:
        print(result.evaluation.table())
        return 0 if result.evaluation.passed else 1
    return 0


def _train_config(args: argparse.Namespace) -> Any:
    """The run's TrainConfig: the defaults, the recipe file over them, the flags over both."""
    import dataclasses

    from masq_deploy.training.recipe import TrainConfig, read_recipe

    fields = read_recipe(args.recipe) if args.recipe is not None else {}
    fields.update({k: v for k, v in (("seed", args.seed), ("workers", args.workers), ("hidden", args.hidden),
                                     ("grad_shards", args.grad_shards), ("expert", args.expert)) if v is not None})
    if args.dynamics_set is not None or args.dynamics_prob is not None:
        base = fields.get("randomization", TrainConfig().randomization)
        changed = {k: v for k, v in (("dynamics_set", args.dynamics_set), ("dynamics_prob", args.dynamics_prob))
                   if v is not None}
        fields["randomization"] = dataclasses.replace(base, **changed)
    if "steps_per_iteration" in fields:
        if args.minutes is not None:
            raise ConfigError(f"{args.recipe}: steps_per_iteration: the recipe sets the steps per iteration; "
                              "expected no --minutes with it (or a recipe without that key)")
        return TrainConfig(**fields)
    seed = fields.pop("seed", 0)
    return TrainConfig.for_budget(args.minutes if args.minutes is not None else 50.0, seed=seed, **fields)


def _add_eval(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", type=Path, default=None, help="exported policy (.onnx); default: the bundled one")
    p.add_argument("--hil", action="store_true",
                   help="real time over DDS against 'masq-deploy sim' in its own process (default: lockstep)")
    p.add_argument("--scenario", action="append", default=None, metavar="NAME",
                   help="run only these scenarios (repeatable)")
    p.add_argument("--runs", type=Path, default=None, help="keep the HIL run directories here (default: discard)")
    p.add_argument("--clock", choices=CLOCKS, default="sim",
                   help="HIL: sim (default), the fake robot's simulated clock, in lockstep over DDS, so the host's "
                        "timing changes nothing; wall: real time, as on the robot")
    p.add_argument("--no-rt", action="store_true", help="HIL with --clock wall: do not ask for real-time priority")
    p.add_argument("--policy-inline", action="store_true",
                   help="HIL: step the policy on the control thread, its actions out the same tick (default: on its "
                        "own thread, as 'run' does)")
    p.add_argument("--robot", default="go2", help="robot config name or .toml path (default go2)")
    p.add_argument("--model", type=Path, default=None, metavar="MJCF",
                   help="run the fake robot on another Go2 MuJoCo model (joints matched by name, as 'masq-deploy "
                        "sim --model'; a file without a ground plane gets one at z = 0), in lockstep or over DDS "
                        "(default: the bundled model)")
    p.add_argument("--start-pose", choices=REST_POSES, default=START_POSE,
                   help="the fake robot's pose before STAND stands it up (default lying, as a robot is powered on)")
    p.add_argument("--no-heading-hold", action="store_true",
                   help="pass the scenario's yaw-rate command to the policy unchanged (default: the config's hold)")
    p.add_argument("--velocity-hold", type=argtypes.switch, default=None, metavar="on|off",
                   help="the velocity hold on or off (default: the config's [velocity] hold)")
    p.add_argument("--trials", type=_trials, default=None, metavar="N",
                   help="run each scenario N times and print how many passed: in lockstep each trial on a robot "
                        "drawn from the training's randomization (noise, latency, friction, payload), over DDS "
                        "(--hil) a fresh fake robot each time")
    p.add_argument("--seed", type=argtypes.seed, default=None,
                   help="--trials in lockstep: seed of the robots drawn (default 0)")
    p.add_argument("--expert", nargs="?", const="plain", choices=("plain", "privileged"), default=None,
                   help="score the gait controller the reference policy is distilled from, in the policy's place "
                        "on the same lockstep rig: whether a failure is the student's or its teacher's (not with "
                        "--policy or --hil); 'privileged' scores the teacher that reads the robot's true "
                        "dynamics (train-reference --expert privileged)")
    p.add_argument("--dynamics", default=None, metavar="NAME|FILE",
                   help="lockstep on another robot: a named one (nominal, or a held-out robot of the gauntlet; an "
                        "unknown name lists them) or a robot a gauntlet drew (DIR/draws/<robot>.json)")
    g = p.add_argument_group("gauntlet (--gauntlet)")
    g.add_argument("--gauntlet", action="store_true",
                   help="each scenario (default: every gait, a fast trot and a turn) on --robots robots drawn from "
                        "the dynamics ranges and on the held-out robots, in lockstep; exit 0 when the policy met "
                        "the bar")
    g.add_argument("--robots", type=_trials, default=30, metavar="N", help="robots drawn (default 30)")
    g.add_argument("--set", choices=("nominal", "wide"), default="wide", dest="dynamics_set",
                   help="the ranges drawn from: nominal (a well-made model's errors) or wide (default)")
    g.add_argument("--bar", type=argtypes.number(at_least=0.0, at_most=1.0), default=0.9,
                   help="share of drawn robots each scenario must pass (default 0.9)")
    g.add_argument("--no-held-out", action="store_true", help="skip the held-out robots")
    g.add_argument("--workers", type=_workers, default=None, dest="gauntlet_workers", metavar="N",
                   help="worker processes (default: this machine's cores; 1 runs in this process)")
    g.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run the cases on a Ray cluster (host:port of its head; needs the ray extra)")
    g.add_argument("--out", type=Path, default=Path("runs/gauntlet"),
                   help="where the summary, the plot, each robot's draw and every result go (default runs/gauntlet)")



@command("evaluate", help="score a policy on the reference scenario table (lockstep, or HIL with --hil)",
         add_arguments=_add_eval)
def evaluate(args: argparse.Namespace) -> int:
    """Run the table (or each scenario ``--trials`` times), print it; exit 1 if any row (of any trial) fails."""
    # Imported when the verb runs: the rigs load mujoco and cyclonedds, and `masq-deploy --help` imports every
    # verb's module.
    from masq_deploy.evaluation.hil import evaluate_hil, refuse_lockstep_latency
    from masq_deploy.evaluation.lockstep import evaluate_lockstep
    from masq_deploy.evaluation.scoring import model_note
    from masq_deploy.evaluation.sweep import sweep_hil, sweep_lockstep
    from masq_deploy.runtime.session import DEFAULT_POLICY
    from masq_deploy.training.dagger import expert_policy
    from masq_deploy.training.gait_controller_config import teacher_config
    from masq_deploy.training.recipe import reference_contract

    table = {sc.name: sc for sc in SCENARIOS}
    names = args.scenario or [sc.name for sc in (HIL_SCENARIOS if args.hil else SCENARIOS)]
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ConfigError(f"--scenario: unknown {', '.join(unknown)}; known: {', '.join(table)}")
    scenarios = [table[n] for n in names]
    if args.hil:
        try:
            refuse_lockstep_latency(scenarios)
        except ValueError as exc:
            raise ConfigError(f"--scenario: {exc}") from None

    def progress(name: str) -> None:
        print(f"  {name} done", file=sys.stderr, flush=True)

    if args.model is not None and not args.model.is_file():
        raise ConfigError(f"--model: no such file {args.model}")
    robot = load_robot_config(args.robot).with_velocity_hold(args.velocity_hold)
    if args.no_heading_hold:
        robot = robot.with_heading_hold(False)
    if args.expert:
        if args.policy is not None:
            raise ConfigError("--expert: scores the gait controller in the policy's place; drop --policy")
        if args.hil:
            raise ConfigError("--expert: lockstep only; the gait controller reads the loop's own state, and over "
                              "DDS the loop runs an ONNX file")
        policy = expert_policy(robot, reference_contract(robot), teacher_config(args.expert))
    else:
        policy = args.policy or DEFAULT_POLICY
    if args.gauntlet:
        from masq_deploy.cli.gauntlet_run import run_gauntlet_cli

        return run_gauntlet_cli(args, f"expert ({args.expert})" if args.expert else str(policy),
                                names if args.scenario else None)
    draw, noise_seed = _dynamics_draw(args)
    if args.clock != "sim" and not args.hil:
        raise ConfigError("--clock: only HIL (--hil) has a choice of clocks; lockstep runs on its own")
    if args.policy_inline and (not args.hil or args.trials is not None):
        raise ConfigError("--policy-inline: only a HIL table (--hil) runs the policy on a thread; the lockstep rig "
                          "steps it inline, its latency drawn or set per scenario")
    if draw is not None and args.hil:
        raise ConfigError("--dynamics: lockstep only for now; 'masq-deploy sim --dynamics FILE' runs a drawn robot "
                          "over DDS")
    if args.seed is not None and (args.trials is None or args.hil):
        raise ConfigError("--seed: only a lockstep sweep (--trials without --hil) draws robots")
    if args.trials is not None:
        if args.hil:
            sweep = sweep_hil(policy, scenarios, trials=args.trials, progress=progress, robot_name=args.robot,
                              robot=robot, realtime=not args.no_rt, run_root=args.runs, start_pose=args.start_pose,
                              clock=args.clock, model=args.model)
            # evaluate_hil hands the model to the fake robot's process but its notes do not name it.
            if args.model is not None:
                sweep.notes.append(model_note(args.model))
        else:
            sweep = sweep_lockstep(policy, scenarios, trials=args.trials, seed=args.seed or 0, robot=robot,
                                   start_pose=args.start_pose, progress=progress, model=args.model,
                                   dynamics=None if draw is None else draw.dynamics)
        print(f"heading hold: {'on' if robot.heading.hold else 'off'}")
        print(sweep.table())
        return 0 if sweep.passed else 1
    if args.hil:
        report = evaluate_hil(policy, scenarios, robot_name=args.robot, robot=robot, realtime=not args.no_rt,
                              run_root=args.runs, progress=progress, start_pose=args.start_pose, clock=args.clock,
                              model=args.model, policy_thread=not args.policy_inline)
        if args.model is not None:
            report.notes.append(model_note(args.model))
    else:
        report = evaluate_lockstep(policy, scenarios, robot=robot, progress=progress, start_pose=args.start_pose,
                                   model=args.model, draw=draw, seed=noise_seed)
    print(f"heading hold: {'on' if robot.heading.hold else 'off'}")
    print(report.table())
    return 0 if report.passed else 1


def _dynamics_draw(args: argparse.Namespace) -> tuple[Any, int]:
    """``--dynamics``: a named robot or a drawn one's file, as a rig draw and its noise seed; (None, 0) without."""
    if args.dynamics is None:
        return None, 0
    from masq_deploy.evaluation.gauntlet import resolve_draw

    return resolve_draw(args.dynamics)
