"""The joint and foot maps between a policy's order and the SDK's motor order, derived by name.

Joint-order mistakes are the most common cause of a robot kicking on its first real run, so the maps
are computed from names, never typed by hand, and checked against the explicit map in the robot config.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from masq_deploy.config import RobotConfig
from masq_deploy.contract import PolicyContract
from masq_deploy.errors import ContractError


@dataclasses.dataclass(frozen=True)
class JointMap:
    """Index arrays between the policy's joint/leg order and the SDK's.

    Attributes:
        policy_to_sdk: (12,) int; ``sdk_array[policy_to_sdk]`` gives values in policy order.
        sdk_to_policy: (12,) int; ``policy_array[sdk_to_policy]`` gives values in SDK order.
        leg_policy_to_sdk: (4,) int; SDK leg index of each policy leg (for foot forces).
    """

    policy_to_sdk: np.ndarray
    sdk_to_policy: np.ndarray
    leg_policy_to_sdk: np.ndarray

    @classmethod
    def build(cls, robot: RobotConfig, contract: PolicyContract) -> JointMap:
        """Derive the maps from the robot's SDK joint names and the policy's leg order."""
        sdk_names = robot.robot.joint_names
        pol_names = contract.policy_joint_names()
        missing = [n for n in pol_names if n not in sdk_names]
        if missing:
            raise ContractError(f"policy joints {missing} are not joints of robot {robot.robot.name} ({sdk_names})")
        p2s = np.array([sdk_names.index(n) for n in pol_names], dtype=np.intp)
        s2p = np.empty_like(p2s)
        s2p[p2s] = np.arange(len(p2s))
        legs = np.array([robot.robot.legs.index(leg) for leg in contract.policy.leg_order], dtype=np.intp)
        return cls(policy_to_sdk=p2s, sdk_to_policy=s2p, leg_policy_to_sdk=legs)

    def to_policy(self, sdk_values: np.ndarray) -> np.ndarray:
        """Reorder a (12,) SDK-order array into policy order."""
        return sdk_values[self.policy_to_sdk]

    def to_sdk(self, policy_values: np.ndarray) -> np.ndarray:
        """Reorder a (12,) policy-order array into SDK order."""
        return policy_values[self.sdk_to_policy]
