"""Lockstep real-time factor of the fake Go2 (``Go2Sim``): simulated seconds per wall-clock second.

Three runs on the same model, each over ``--sim-s`` simulated seconds:

- ``raw``: a bare ``mujoco.mj_step`` loop with constant ctrl, standing: the ceiling for this model.
- ``hold``: reset standing, one PD hold command, then ``step()`` + ``state()`` every physics step.
- ``stepping``: a new command every physics step (as a 500 Hz LowCmd stream), sinusoidal joint targets
  in a diagonal (trot-like) pattern, with ``step()`` + ``state()`` every physics step.

The last line is the headline, the slower of the two lockstep runs against the 10x target:
``sim_rtf <rtf> x ratio <rtf / 10>``.

Usage: ``python benchmarks/sim_rtf.py [--sim-s 20] [--model path/to/go2.xml]``
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from masq_deploy.drivers.mujoco_sim import Go2Sim

TARGET_RTF = 10.0


def run_raw(sim: Go2Sim, steps: int) -> float:
    """Wall seconds of ``steps`` bare mj_step calls from the standing pose."""
    sim.reset("standing")
    model, data = sim.model, sim.data
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return time.perf_counter() - t0


def run_hold(sim: Go2Sim, steps: int) -> float:
    """Wall seconds of ``steps`` lockstep step() + state() calls under one PD hold command."""
    sim.reset("standing")
    gains = sim.robot.gains
    zeros = np.zeros(12)
    kp, kd = np.full(12, gains.stand_kp), np.full(12, gains.stand_kd)
    sim.set_command(sim.robot.joints.default_pos, zeros, kp, kd, zeros)
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step()
        sim.state()
    elapsed = time.perf_counter() - t0
    height = sim.ground_truth().base_pos[2]
    print(f"  hold: trunk height at the end {height:.3f} m")
    return elapsed


def run_stepping(sim: Go2Sim, steps: int) -> float:
    """Wall seconds of ``steps`` lockstep set_command() + step() + state() calls with moving targets."""
    sim.reset("standing")
    default = np.asarray(sim.robot.joints.default_pos)
    kp, kd, zeros = np.full(12, 30.0), np.full(12, 1.0), np.zeros(12)
    # Legs FR, FL, RR, RL: diagonal pairs (FR, RL) and (FL, RR) in antiphase.
    phase = np.repeat([0.0, np.pi, np.pi, 0.0], 3)
    amplitude = np.tile([0.0, 0.25, -0.5], 4)
    omega = 2.0 * np.pi * 2.0
    dt = sim.physics_dt
    t0 = time.perf_counter()
    for i in range(steps):
        s = np.sin(omega * i * dt + phase)
        target = default + amplitude * np.maximum(s, 0.0)
        sim.set_command(target, zeros, kp, kd, zeros)
        sim.step()
        sim.state()
    elapsed = time.perf_counter() - t0
    gt = sim.ground_truth()
    print(f"  stepping: trunk height {gt.base_pos[2]:.3f} m, roll/pitch {np.degrees(sim.state().rpy[:2]).round(1)} deg")
    return elapsed


def main() -> None:
    """Run the three cases and print their real-time factors, headline last."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sim-s", type=float, default=20.0, help="simulated seconds per run")
    parser.add_argument("--model", default=None, help="a Go2 MJCF (default: the bundled model)")
    args = parser.parse_args()

    sim = Go2Sim(model_path=args.model)
    steps = round(args.sim_s / sim.physics_dt)
    opt = sim.model.opt
    print(f"model {sim.map.path.name}: dt {sim.physics_dt} s ({1 / sim.physics_dt:.0f} Hz), "
          f"cone {mujoco.mjtCone(opt.cone).name}, impratio {opt.impratio}, "
          f"integrator {mujoco.mjtIntegrator(opt.integrator).name}, {steps} steps per run")
    results = {}
    for name, fn in (("raw", run_raw), ("hold", run_hold), ("stepping", run_stepping)):
        elapsed = fn(sim, steps)
        results[name] = args.sim_s / elapsed
        print(f"{name:9s} rtf {results[name]:7.1f} x  ({elapsed / steps * 1e6:.1f} us per physics step)")
    headline = min(results["hold"], results["stepping"])
    print(f"sim_rtf {headline:.1f} x ratio {headline / TARGET_RTF:.2f}")


if __name__ == "__main__":
    main()
