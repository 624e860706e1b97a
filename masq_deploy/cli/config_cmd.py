"""``masq-deploy config show``: print the resolved robot config."""

from __future__ import annotations

import argparse
import json

from masq_deploy.cli import command
from masq_deploy.config import PACKAGED_CONFIG, departures, load_robot_config


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["show"], help="what to do with the config")
    p.add_argument("--robot", default="go2", help="robot name (firmware_configs/<robot>.toml) or a .toml path")
    p.add_argument("--json", action="store_true", help="print JSON instead of TOML-like text")


@command("config", help="show the resolved robot configuration", add_arguments=_add)
def run(args: argparse.Namespace) -> int:
    """Print the validated config, SDK joint order, with the joint map and the departures from the packaged one."""
    cfg = load_robot_config(args.robot)
    data = cfg.to_dict()
    if args.json:
        print(json.dumps(data, indent=2))
        return 0
    for section, values in data.items():
        print(f"[{section}]")
        for key, value in values.items():
            print(f"{key} = {json.dumps(value)}")
        print()
    print("# policy joint -> SDK motor")
    names = cfg.robot.joint_names
    for i, (pname, sdk) in enumerate(zip(cfg.joint_map.policy_joint_names, cfg.joint_map.policy_to_sdk, strict=True)):
        print(f"#   policy[{i:2d}] {pname:16s} -> motor[{sdk:2d}] {names[sdk]}")
    found = departures(cfg)
    print(f"# departures from the packaged {PACKAGED_CONFIG.name}: {len(found) or 'none'}")
    for line in found:
        print(f"#   {line}")
    return 0
