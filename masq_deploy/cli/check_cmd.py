"""``masq-deploy check``: will this policy run on this robot? Contract, joints, rates, observation sources."""

from __future__ import annotations

import argparse
from pathlib import Path

from masq_deploy.cli import command

#: Where each observation term comes from on the robot: every term must have a deployable source.
SOURCES = {
    "dof_pos": "LowState motor q, minus the contract's default pose",
    "dof_vel": "LowState motor dq",
    "last_action": "the policy's own previous output",
    "last_last_action": "the policy's own output two steps back",
    "director": "the gait clock (contract gait table)",
    "projected_gravity": "the IMU quaternion",
    "base_ang_vel": "the IMU gyroscope",
    "base_lin_vel": "the state estimator (leg odometry + IMU); the robot does not measure it",
    "commands": "the operator (velocity) and the gait table (gait commands)",
    "agent_id": "the contract's agent ids",
}


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", type=Path, default=None, help="exported policy (.onnx); default: the bundled one")
    p.add_argument("--robot", default="go2", help="robot config name or .toml path")


@command("check", help="check that a policy fits a robot, and where each observation comes from", add_arguments=_add)
def run(args: argparse.Namespace) -> int:
    """Load both, run the startup checks that need no robot, print the observation's sources."""
    from masq_deploy.config import load_robot_config
    from masq_deploy.joints import JointMap
    from masq_deploy.runtime.session import load_policy
    from masq_deploy.safety.checks import check_contract

    robot = load_robot_config(args.robot)
    policy = load_policy(args.policy)
    c = policy.contract
    check_contract(c, robot)
    jm = JointMap.build(robot, c)
    print(f"policy {policy.path} ({c.policy.name}, {c.policy.kind}) fits robot {robot.robot.name}")
    print(
        f"  rates: policy every {round(c.policy.dt * robot.rates.command_hz)} command ticks "
        f"({1 / c.policy.dt:.0f} Hz of {robot.rates.command_hz} Hz)"
    )
    print(
        "  joints (policy -> motor): "
        + ", ".join(
            f"{n.removesuffix('_joint')}->{int(i)}"
            for n, i in zip(c.policy_joint_names(), jm.policy_to_sdk, strict=True)
        )
    )
    print("  observation sources:")
    for term, sl in zip(c.observation, c.term_slices().values(), strict=True):
        print(f"    [{sl.start:2d}:{sl.stop:2d}] {term.term:18s} {SOURCES[term.term]}")
    return 0
