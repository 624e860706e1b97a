"""Build a policy's observation from the robot's state, declared once as named terms.

The contract lists terms in order with sizes and scales; each term has one source function here. No
slice offsets are written by hand: a term's place in the vector comes from the contract.

Per-leg terms (joint positions and velocities, previous actions, director, agent id) cover the agent's
own leg for a multi-agent (MASQ) policy, one row per leg, and all legs in leg order for a single-agent
policy. Body terms (gravity, velocities, commands) are the same for every agent.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from masq_deploy.config import RobotConfig
from masq_deploy.contract import PolicyContract
from masq_deploy.joints import JointMap


@dataclasses.dataclass
class ObsInputs:
    """Everything an observation is built from. Arrays are overwritten in place by the control loop.

    Attributes:
        q: (12,) joint positions (rad), SDK order.
        dq: (12,) joint velocities (rad/s), SDK order.
        projected_gravity: (3,) unit gravity direction in the body frame.
        base_ang_vel: (3,) body angular velocity (rad/s), body frame.
        base_lin_vel: (3,) estimated body linear velocity (m/s), body frame.
        commands: (C,) command vector, unscaled, contract order.
        director: (4,) temporal director, policy leg order.
        last_action: (A, a) the previous action, the policy's own shape.
        last_last_action: (A, a) the one before.
    """

    q: np.ndarray
    dq: np.ndarray
    projected_gravity: np.ndarray
    base_ang_vel: np.ndarray
    base_lin_vel: np.ndarray
    commands: np.ndarray
    director: np.ndarray
    last_action: np.ndarray
    last_last_action: np.ndarray

    @classmethod
    def zeros(cls, contract: PolicyContract) -> ObsInputs:
        """Inputs of the right shapes, gravity pointing down, commands at their defaults."""
        shape = (contract.num_agents, contract.act_dim)
        return cls(
            q=np.zeros(12),
            dq=np.zeros(12),
            projected_gravity=np.array([0.0, 0.0, -1.0]),
            base_ang_vel=np.zeros(3),
            base_lin_vel=np.zeros(3),
            commands=np.array(contract.commands.defaults, dtype=np.float64),
            director=np.zeros(4),
            last_action=np.zeros(shape, dtype=np.float32),
            last_last_action=np.zeros(shape, dtype=np.float32),
        )


#: A term source: fills ``out`` of shape (num_agents, size) from the inputs (before scaling).
_Source = Callable[["ObservationBuilder", ObsInputs, np.ndarray], None]
_SOURCES: dict[str, _Source] = {}


def _source(name: str) -> Callable[[_Source], _Source]:
    def deco(fn: _Source) -> _Source:
        _SOURCES[name] = fn
        return fn

    return deco


@_source("dof_pos")
def _dof_pos(b: ObservationBuilder, x: ObsInputs, out: np.ndarray) -> None:
    np.subtract(x.q[b.joints.policy_to_sdk], b.default_pos, out=b._tmp12)
    out[:] = b._tmp12.reshape(out.shape)


@_source("dof_vel")
def _dof_vel(b: ObservationBuilder, x: ObsInputs, out: np.ndarray) -> None:
    out[:] = x.dq[b.joints.policy_to_sdk].reshape(out.shape)


@_source("last_action")
def _last_action(b: ObservationBuilder, x: ObsInputs, out: np.ndarray) -> None:
    out[:] = x.last_action.reshape(out.shape)


@_source("last_last_action")
def _last_last_action(b: ObservationBuilder, x: ObsInputs, out: np.ndarray) -> None:
    out[:] = x.last_last_action.reshape(out.shape)


@_source("director")
def _director(b: ObservationBuilder, x: ObsInputs, out: np.ndarray) -> None:
    out[:] = x.director.reshape(out.shape)


@_source("projected_gravity")
def _gravity(b: ObservationBuilder, x: ObsInputs, out: np.ndarray) -> None:
    out[:] = x.projected_gravity


@_source("base_ang_vel")
def _ang_vel(b: ObservationBuilder, x: ObsInputs, out: np.ndarray) -> None:
    out[:] = x.base_ang_vel


@_source("base_lin_vel")
def _lin_vel(b: ObservationBuilder, x: ObsInputs, out: np.ndarray) -> None:
    out[:] = x.base_lin_vel


@_source("commands")
def _commands(b: ObservationBuilder, x: ObsInputs, out: np.ndarray) -> None:
    out[:] = x.commands[: out.shape[1]] * b.command_scales[: out.shape[1]]


@_source("agent_id")
def _agent_id(b: ObservationBuilder, x: ObsInputs, out: np.ndarray) -> None:
    out[:] = b.agent_ids


class ObservationBuilder:
    """Fills a preallocated [num_agents, obs_dim] float32 array from :class:`ObsInputs`."""

    def __init__(self, contract: PolicyContract, robot: RobotConfig) -> None:
        self.contract = contract
        self.joints = JointMap.build(robot, contract)
        self.default_pos = np.array(
            [v for leg in contract.policy.leg_order for v in contract.action.default_pos[leg]], dtype=np.float64
        )
        self.command_scales = np.array(contract.commands.scales, dtype=np.float64)
        self.agent_ids = np.array(contract.policy.agent_ids, dtype=np.float64).reshape(4, 1)
        self._tmp12 = np.zeros(12)
        self.obs = np.zeros((contract.num_agents, contract.obs_dim), dtype=np.float32)
        self._raw = np.zeros_like(self.obs, dtype=np.float64)
        self._terms = []
        scales = []
        for term, sl in zip(contract.observation, contract.term_slices().values(), strict=True):
            self._terms.append((_SOURCES[term.term], self._raw[:, sl], term.clip))
            scales.extend(term.scales())
        self._scales = np.array(scales, dtype=np.float64)
        self._clip = contract.obs_clip

    def build(self, inputs: ObsInputs) -> np.ndarray:
        """The observation for these inputs. The returned array is reused by the next call."""
        for fill, view, _clip in self._terms:
            fill(self, inputs, view)
        np.multiply(self._raw, self._scales, out=self._raw)
        for _fill, view, clip in self._terms:
            if clip:
                np.clip(view, -clip, clip, out=view)
        if self._clip:
            np.clip(self._raw, -self._clip, self._clip, out=self._raw)
        self.obs[:] = self._raw
        return self.obs

    def term(self, name: str) -> np.ndarray:
        """A view of one term in the last built observation, shape (num_agents, size)."""
        return self.obs[:, self.contract.term_slices()[name]]


class ActionDecoder:
    """Actions [num_agents, act_dim] -> joint targets q_des (12,) in SDK order: default + scale * clip(a)."""

    def __init__(self, contract: PolicyContract, robot: RobotConfig) -> None:
        self.joints = JointMap.build(robot, contract)
        legs = contract.policy.leg_order
        act = contract.action
        self.default_pos = np.array([v for leg in legs for v in act.default_pos[leg]], dtype=np.float64)
        self.scale = np.tile(act.joint_scale(), 4).astype(np.float64)
        self.clip = act.clip
        #: Gains per joint in SDK order.
        self.kp = self.joints.to_sdk(np.tile(act.leg_gain("kp"), 4).astype(np.float64))
        self.kd = self.joints.to_sdk(np.tile(act.leg_gain("kd"), 4).astype(np.float64))
        #: The default pose in SDK order.
        self.default_pos_sdk = self.joints.to_sdk(self.default_pos)
        self._pol = np.zeros(12)
        self.q_des = np.zeros(12)

    def decode(self, actions: np.ndarray) -> np.ndarray:
        """Joint targets (rad), SDK order. The returned array is reused by the next call."""
        a = actions.reshape(12)
        if self.clip:
            np.clip(a, -self.clip, self.clip, out=self._pol)
        else:
            self._pol[:] = a
        np.multiply(self._pol, self.scale, out=self._pol)
        np.add(self._pol, self.default_pos, out=self._pol)
        self.q_des[self.joints.policy_to_sdk] = self._pol
        return self.q_des
