"""Build a policy's observation from the robot's state, declared once as named terms.

The contract lists terms in order with sizes and scales; each term reads one input (``_TERM_SOURCES``). No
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


#: The inputs :meth:`ObservationBuilder.build` packs into its source vector, in this order.
_INPUTS = ("q", "dq", "projected_gravity", "base_ang_vel", "base_lin_vel", "commands", "director", "last_action",
           "last_last_action")

#: Term -> (the source values it reads, how they spread over the agents): ``joints`` in the policy's joint order
#: (each agent its own leg's), ``rows`` one block per agent, ``body`` the same values for every agent.
_TERM_SOURCES = {
    "dof_pos": ("q", "joints"),
    "dof_vel": ("dq", "joints"),
    "last_action": ("last_action", "rows"),
    "last_last_action": ("last_last_action", "rows"),
    "director": ("director", "rows"),
    "projected_gravity": ("projected_gravity", "body"),
    "base_ang_vel": ("base_ang_vel", "body"),
    "base_lin_vel": ("base_lin_vel", "body"),
    "commands": ("commands", "body"),
    "agent_id": ("agent_ids", "rows"),
}


def _is_plus_zero(a: np.ndarray) -> bool:
    """True when every value is +0.0: subtracting it is exact (x - 0.0 is x, -0.0 included)."""
    return not a.any() and not np.signbit(a).any()


class ObservationBuilder:
    """Fills a preallocated [num_agents, obs_dim] float32 array from :class:`ObsInputs`.

    The contract is compiled once into per-value tables, so a build is a handful of numpy calls whatever the number
    of terms: the inputs are packed into one source vector, one gather lays out this step's frame (every term's
    values once, per agent in contract order), and the frame is offset (the default pose), scaled and clipped value
    by value. The arithmetic is the term-by-term recipe's, in float64 and in the same order (``q - default``, the
    command scale, the term's clip before or after its scale, the global clip), so the values are bit for bit those
    of building each term on its own.

    Without history the frame is the observation and lands straight in it. With history the frames go to a ring of
    the last ``H`` (the longest history), and one more gather, with a table per ring position, lays out every term's
    frames in its order.
    """

    def __init__(self, contract: PolicyContract, robot: RobotConfig) -> None:
        self.contract = contract
        self.joints = JointMap.build(robot, contract)
        self.default_pos = np.array(contract.default_pose(), dtype=np.float64)
        self.command_scales = np.array(contract.commands.scales, dtype=np.float64)
        self.agent_ids = np.array(contract.policy.agent_ids, dtype=np.float64).reshape(4, 1)
        self.obs = np.zeros((contract.num_agents, contract.obs_dim), dtype=np.float32)
        self._compile(contract)

    def _compile(self, c: PolicyContract) -> None:
        n_agents = c.num_agents
        rows = n_agents * c.act_dim
        sizes = dict(zip(_INPUTS, (12, 12, 3, 3, 3, len(c.commands.defaults), 4, rows, rows), strict=True))
        at, n_in = {}, 0
        for name, size in sizes.items():
            at[name] = n_in
            n_in += size
        at["agent_ids"] = n_in
        # The source vector: the inputs (repacked each build), then the constants.
        self._src = np.zeros(n_in + 4)
        self._src[n_in:] = c.policy.agent_ids
        self._src_inputs = self._src[:n_in]

        inf = np.inf
        g = c.obs_clip or inf
        index, offset, pre, post_scale, raw_clip, clip, fill = [], [], [], [], [], [], []
        for term in c.observation:
            size = term.size
            assert size is not None
            shape = (n_agents, size)
            name, spread = _TERM_SOURCES[term.term]
            if spread == "joints":
                idx = at[name] + self.joints.policy_to_sdk
            elif spread == "rows":
                idx = at[name] + np.arange(n_agents * size)
            else:
                idx = np.tile(at[name] + np.arange(size), n_agents)
            index.append(idx.reshape(shape))
            offset.append(self.default_pos.reshape(shape) if term.term == "dof_pos" else np.zeros(shape))
            cs = np.broadcast_to(self.command_scales[:size] if term.term == "commands" else 1.0, shape)
            s = np.broadcast_to(np.array(term.scales(), dtype=np.float64), shape)
            if term.clip and term.clip_first:
                raw_clip.append(np.full(shape, term.clip))
                pre.append(cs)
                post_scale.append(s)
            else:
                raw_clip.append(np.full(shape, inf))
                # With no clip between them and one factor 1.0, the two products are one: (v * a) * 1.0 == v * a.
                one = (cs == 1.0) | (s == 1.0)
                pre.append(np.where(one, 1.0, cs))
                post_scale.append(np.where(one, cs * s, s))
            clip.append(np.full(shape, min(term.clip if term.clip and not term.clip_first else inf, g)))
            fill.append(np.full(shape, term.history > 1 and term.history_fill == "first"))

        def flat(parts: list[np.ndarray], dtype: type = np.float64) -> np.ndarray:
            return np.ascontiguousarray(np.concatenate(parts, axis=1), dtype=dtype).reshape(-1)

        self._index = flat(index, np.intp)
        self._f64 = np.zeros(self._index.size)  # this step's frame, before the last operation
        # Stages that change nothing (subtract +0.0, multiply by 1.0, clip to +-inf) are left out.
        self._offset = None if _is_plus_zero(o := flat(offset)) else o
        self._pre = None if ((p := flat(pre)) == 1.0).all() else p
        self._scale = flat(post_scale)
        self._raw_clip = None if np.isinf(r := flat(raw_clip)).all() else (-r, r)
        self._clip = None if np.isinf(k := flat(clip)).all() else (-k, k)

        terms = c.observation
        self._depth = max(t.history for t in terms)
        self._slot = 0  # the ring position this build writes
        self._fresh = True  # no frame since the last reset
        if self._depth == 1:
            self._ring = None
            self._frames = [self.obs.reshape(-1)]  # the frame is the observation
            return
        frame_dim = self._index.size
        self._ring = np.zeros((self._depth, frame_dim), dtype=np.float32)
        self._ring_flat = self._ring.reshape(-1)
        self._frames = list(self._ring)
        self._fill = flat(fill, np.bool_)
        self._obs_flat = self.obs.reshape(-1)
        # Gather tables: for each ring position of the newest frame, where each observation value comes from.
        per_agent = frame_dim // n_agents
        agents = np.arange(n_agents)[:, None] * per_agent
        self._gather = np.zeros((self._depth, n_agents, c.obs_dim), dtype=np.intp)
        start = 0
        for term, sl in zip(terms, c.term_slices().values(), strict=True):
            size, n = term.size, term.history
            assert size is not None
            cols = agents + start + np.arange(size)
            for newest in range(self._depth):
                for age in range(n):
                    place = age if term.history_order == "newest_first" else n - 1 - age
                    at0 = sl.start + place * size
                    slot = (newest - age) % self._depth
                    self._gather[newest, :, at0:at0 + size] = slot * frame_dim + cols
            start += size
        self._gather = self._gather.reshape(self._depth, -1)

    def reset(self) -> None:
        """Forget the history: the next :meth:`build` is the first of an episode."""
        self._slot = 0
        self._fresh = True
        if self._ring is not None:
            self._ring.fill(0.0)

    def build(self, inputs: ObsInputs) -> np.ndarray:
        """The observation for these inputs. The returned array is reused by the next call.

        With history, each call is one policy step: it pushes a frame.
        """
        x = inputs
        np.concatenate((x.q, x.dq, x.projected_gravity, x.base_ang_vel, x.base_lin_vel, x.commands, x.director,
                        x.last_action.reshape(-1), x.last_last_action.reshape(-1)), out=self._src_inputs)
        f = self._f64
        # The method, positional: np.take's wrapper costs twice the gather. Indices are in range, so "clip" skips
        # the checked (and buffered) take.
        self._src.take(self._index, None, f, "clip")
        if self._offset is not None:
            np.subtract(f, self._offset, out=f)
        if self._pre is not None:
            np.multiply(f, self._pre, out=f)
        if self._raw_clip is not None:
            np.maximum(f, self._raw_clip[0], out=f)
            np.minimum(f, self._raw_clip[1], out=f)
        slot = self._slot
        out = self._frames[slot]  # float32: the last operation casts, as the final cast of a float64 frame would
        if self._clip is None:
            np.multiply(f, self._scale, out=out)
        else:
            np.multiply(f, self._scale, out=f)
            np.maximum(f, self._clip[0], out=f)
            np.minimum(f, self._clip[1], out=out)
        if self._ring is not None:
            if self._fresh:
                # The first frame of an episode also stands for the frames before it ("first" fill); the
                # other slots keep the zeros of the reset.
                np.copyto(self._ring, out.copy(), where=self._fill)
            self._ring_flat.take(self._gather[slot], None, self._obs_flat, "clip")
            self._slot = (slot + 1) % self._depth
        self._fresh = False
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
        # The scale and default pose in the actions' own layout, and where each SDK joint's value lies in it.
        self._shape = (contract.num_agents, contract.act_dim)
        self._scale = self.scale.reshape(self._shape)
        self._default = self.default_pos.reshape(self._shape)
        # The clip bounds as arrays of the actions' dtype: the value np.clip gives with Python floats (cast to
        # float32 for float32 actions), at the cost of a plain array operation.
        self._bounds_clip = self.clip
        self._bounds = {np.dtype(t): (np.full(self._shape, -self.clip, t), np.full(self._shape, self.clip, t))
                        for t in (np.float32, np.float64)}
        self._pol = np.zeros(self._shape)
        self._pol_flat = self._pol.reshape(-1)
        self._to_sdk = self.joints.sdk_to_policy
        self.q_des = np.zeros(12)

    def decode(self, actions: np.ndarray) -> np.ndarray:
        """Joint targets (rad), SDK order. The returned array is reused by the next call.

        ``actions`` is clipped in place: the clipped action is what the training stacks feed back as the previous
        action (legged_gym, Isaac Lab's clip_actions), so the loop feeds back the array it passed here.
        """
        shaped = actions.shape == self._shape
        if self.clip:
            bounds = self._bounds.get(actions.dtype) if shaped and self.clip == self._bounds_clip else None
            lo, hi = bounds or (-self.clip, self.clip)
            np.maximum(actions, lo, out=actions)  # np.clip's value, without its Python wrapper
            np.minimum(actions, hi, out=actions)
        a = actions if shaped else actions.reshape(self._shape)
        np.multiply(a, self._scale, out=self._pol)  # in float64, as the cast before the scale did
        np.add(self._pol, self._default, out=self._pol)
        self._pol_flat.take(self._to_sdk, None, self.q_des, "clip")
        return self.q_des
