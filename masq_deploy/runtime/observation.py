"""Build a policy's observation from the robot's state, declared once as named terms.

The contract lists terms in order with sizes and scales; each term has one source function here. No
slice offsets are written by hand: a term's place in the vector comes from the contract.

Per-leg terms (joint positions and velocities, previous actions, director, agent id) cover the agent's
own leg for a multi-agent (MASQ) policy, one row per leg, and all joints in the policy's joint order for a
single-agent policy. Body terms (gravity, velocities, commands) are the same for every agent.

A term with ``history`` > 1 keeps its last frames (each scaled and clipped as the term says) in a ring, and lays
them out oldest or newest first; :meth:`ObservationBuilder.reset` starts them again, as the training stack did at an
episode start.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from masq_deploy.config import RobotConfig
from masq_deploy.contract import ObsTerm, PolicyContract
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


class _History:
    """The last ``n`` frames of one term, laid out into its slice of the observation."""

    def __init__(self, term: ObsTerm, frame: np.ndarray, out: np.ndarray) -> None:
        self.frame = frame  # (agents, size): this step's frame, a view of the builder's frame buffer
        self.out = out  # (agents, size * n): the term's place in the observation
        self.n = term.history
        self.newest_first = term.history_order == "newest_first"
        self.fill_first = term.history_fill == "first"
        self.ring = np.zeros((self.n, *frame.shape))
        self.count = 0  # frames pushed since the last reset

    def reset(self) -> None:
        self.count = 0
        self.ring.fill(0.0)

    def push(self) -> None:
        """Add this step's frame and write every frame, in order, into the observation."""
        if self.count == 0 and self.fill_first:
            self.ring[:] = self.frame
        else:
            self.ring[self.count % self.n] = self.frame
        self.count += 1
        size = self.frame.shape[1]
        newest = (self.count - 1) % self.n
        for age in range(self.n):
            slot = self.ring[(newest - age) % self.n]
            place = age if self.newest_first else self.n - 1 - age
            self.out[:, place * size:(place + 1) * size] = slot


class ObservationBuilder:
    """Fills a preallocated [num_agents, obs_dim] float32 array from :class:`ObsInputs`."""

    def __init__(self, contract: PolicyContract, robot: RobotConfig) -> None:
        self.contract = contract
        self.joints = JointMap.build(robot, contract)
        self.default_pos = np.array(contract.default_pose(), dtype=np.float64)
        self.command_scales = np.array(contract.commands.scales, dtype=np.float64)
        self.agent_ids = np.array(contract.policy.agent_ids, dtype=np.float64).reshape(4, 1)
        self._tmp12 = np.zeros(12)
        self.obs = np.zeros((contract.num_agents, contract.obs_dim), dtype=np.float32)
        # One frame of every term (size values each); terms without history are their own slice of the output.
        frame_dim = sum(t.size or 0 for t in contract.observation)
        self._frame = np.zeros((contract.num_agents, frame_dim))
        self._raw = np.zeros((contract.num_agents, contract.obs_dim))
        self._terms = []
        self._history: list[_History] = []
        start = 0
        for term, sl in zip(contract.observation, contract.term_slices().values(), strict=True):
            assert term.size is not None
            if term.history == 1:
                view = self._raw[:, sl]
            else:
                view = self._frame[:, start:start + term.size]
                self._history.append(_History(term, view, self._raw[:, sl]))
            start += term.size
            scales = np.array(term.scales(), dtype=np.float64)
            self._terms.append((_SOURCES[term.term], view, scales, term.clip, term.clip_first))
        self._clip = contract.obs_clip

    def reset(self) -> None:
        """Forget the history: the next :meth:`build` is the first of an episode."""
        for h in self._history:
            h.reset()

    def build(self, inputs: ObsInputs) -> np.ndarray:
        """The observation for these inputs. The returned array is reused by the next call.

        With history, each call is one policy step: it pushes a frame.
        """
        for fill, view, scales, clip, clip_first in self._terms:
            fill(self, inputs, view)
            if clip and clip_first:
                np.clip(view, -clip, clip, out=view)
            np.multiply(view, scales, out=view)
            if clip and not clip_first:
                np.clip(view, -clip, clip, out=view)
        for h in self._history:
            h.push()
        if self._clip:
            np.clip(self._raw, -self._clip, self._clip, out=self._raw)
        self.obs[:] = self._raw
        return self.obs

    def term(self, name: str) -> np.ndarray:
        """A view of one term in the last built observation, shape (num_agents, size * history)."""
        return self.obs[:, self.contract.term_slices()[name]]


class ActionDecoder:
    """Actions [num_agents, act_dim] -> joint targets q_des (12,) in SDK order: default + scale * clip(a)."""

    def __init__(self, contract: PolicyContract, robot: RobotConfig) -> None:
        self.joints = JointMap.build(robot, contract)
        self.default_pos = np.array(contract.default_pose(), dtype=np.float64)
        self.scale = np.array(contract.joint_values("scale"), dtype=np.float64)
        self.clip = contract.action.clip
        #: Gains per joint in SDK order.
        self.kp = self.joints.to_sdk(np.array(contract.joint_values("kp"), dtype=np.float64))
        self.kd = self.joints.to_sdk(np.array(contract.joint_values("kd"), dtype=np.float64))
        #: The default pose in SDK order.
        self.default_pos_sdk = self.joints.to_sdk(self.default_pos)
        self._pol = np.zeros(12)
        self.q_des = np.zeros(12)

    def decode(self, actions: np.ndarray) -> np.ndarray:
        """Joint targets (rad), SDK order. The returned array is reused by the next call.

        ``actions`` is clipped in place: the clipped action is what the training stacks feed back as the previous
        action (legged_gym, Isaac Lab's clip_actions), so the loop feeds back the array it passed here.
        """
        if self.clip:
            np.clip(actions, -self.clip, self.clip, out=actions)
        self._pol[:] = actions.reshape(12)
        np.multiply(self._pol, self.scale, out=self._pol)
        np.add(self._pol, self.default_pos, out=self._pol)
        self.q_des[self.joints.policy_to_sdk] = self._pol
        return self.q_des
