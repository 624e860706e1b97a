"""Go2 leg kinematics: foot positions, foot Jacobians and analytic inverse kinematics, all four legs at once.

Frames and conventions (the Go2 description, as MuJoCo and the URDF use it):

- Body frame: the trunk origin, x forward, y left, z up.
- Each leg is a chain hip (about x) -> thigh (about y) -> calf (about y). The hip joint sits at
  ``(+-hip_x, +-hip_y, 0)``, the thigh joint ``+-thigh_offset`` further out along y, the calf joint
  ``thigh_length`` below the thigh joint, and the foot sphere's centre at ``(foot_x, 0, -calf_length)`` in
  the calf frame. Left legs take the + sign on y, front legs on x.
- Angles arrive as ``(..., 12)`` in SDK order (FR, FL, RR, RL, each hip, thigh, calf) or as
  ``(..., 4, 3)``; positions are ``(..., 4, 3)`` in m, body frame, relative to the trunk origin.

In the leg's plane (after the hip rotation) the foot lies at ``(vx, side * thigh_offset, vz)`` with
``vx = -l1 sin(q2) - l2 sin(q2 + q3 + beta)`` and ``vz = -l1 cos(q2) - l2 cos(q2 + q3 + beta)``, where ``l2`` and
``beta`` are the length and angle of the calf-to-foot vector (the foot's small x offset makes ``beta`` about
0.0094 rad). The inverse takes the branch the Go2 lives on: knee backward (calf angle negative, which the calf's
whole joint range is) and the foot below the thigh axis in the leg plane (``vz < 0``).
"""

from __future__ import annotations

import dataclasses
import math
import struct
from math import cos, sin

import numpy as np

#: SDK leg order.
SDK_LEGS = ("FR", "FL", "RR", "RL")


@dataclasses.dataclass(kw_only=True, frozen=True)
class LegGeometry:
    """Go2 leg dimensions (m), from the Go2 description."""

    #: Hip joint distance from the trunk origin along x (front +, rear -).
    hip_x: float = 0.1934
    #: Hip joint distance from the trunk origin along y (left +, right -).
    hip_y: float = 0.0465
    #: Thigh joint offset outward of the hip joint along y.
    thigh_offset: float = 0.0955
    #: Thigh joint to calf joint, along the thigh's -z.
    thigh_length: float = 0.213
    #: Calf joint to the foot sphere's centre, along the calf's -z.
    calf_length: float = 0.213
    #: Foot sphere centre's x offset in the calf frame.
    foot_x: float = -0.002
    #: Foot sphere radius; the contact point lies this far below the centre.
    foot_radius: float = 0.022

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name != "foot_x" and not getattr(self, f.name) > 0.0:
                raise ValueError(f"LegGeometry.{f.name} must be > 0 m, got {getattr(self, f.name)}")


def _as_legs(q: np.ndarray) -> np.ndarray:
    """View ``(..., 12)`` or ``(..., 4, 3)`` joint data as ``(..., 4, 3)``."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] == 12:
        return q.reshape(q.shape[:-1] + (4, 3))
    if q.shape[-2:] != (4, 3):
        raise ValueError(f"joint array must be (..., 12) or (..., 4, 3), got shape {q.shape}")
    return q


class _Plan:
    """Views and temporaries for one call of the batch API (:meth:`Go2Kinematics.forward` and ``jacobian``).

    Args:
        q: (..., 4, 3) joint angles the plan reads (rad).
        pos: (..., 4, 3) destination of the foot positions.
        jac: (..., 4, 3, 3) destination of the Jacobians, or None for positions only.
    """

    def __init__(self, q: np.ndarray, pos: np.ndarray, jac: np.ndarray | None) -> None:
        shape = q.shape
        self.q, self.pos, self.jac = q, pos, jac
        # Angles whose sines and cosines the chain needs: hip, thigh, and thigh + calf + beta.
        self.ang = np.empty(shape)
        self.ang_hip_thigh, self.ang_sum = self.ang[..., 0:2], self.ang[..., 2]
        self.q_hip_thigh, self.q_thigh, self.q_calf = q[..., 0:2], q[..., 1], q[..., 2]
        # Sines and cosines stacked, so a and b below come from one product and one sum.
        self.trig = np.empty((2,) + shape)
        self.sin, self.cos = self.trig[0], self.trig[1]
        self.s1, self.c1 = self.sin[..., 0], self.cos[..., 0]
        self.ns1 = np.empty(shape[:-1])
        # a = l1 sin(q2) + l2 sin(q2 + q3 + beta) = -vx and b = l1 cos(q2) + l2 cos(q2 + q3 + beta) = -vz.
        self.terms = np.empty((2,) + shape)
        self.ab = np.empty((2,) + shape[:-1])
        self.a, self.b = self.ab[0], self.ab[1]
        self.tmp = np.empty(shape[:-1])
        self.m = np.empty(shape[:-1])
        self.s23, self.c23 = self.sin[..., 2], self.cos[..., 2]
        self.px, self.py, self.pz = pos[..., 0], pos[..., 1], pos[..., 2]
        if jac is None:
            self.py_rel = np.empty(shape[:-1])
            self.pz_neg = np.empty(shape[:-1])
            return
        jac[..., 0, 0] = 0.0
        self.py_rel, self.pz_neg = jac[..., 2, 0], jac[..., 1, 0]
        self.j01, self.j11, self.j21 = jac[..., 0, 1], jac[..., 1, 1], jac[..., 2, 1]
        self.j02, self.j12, self.j22 = jac[..., 0, 2], jac[..., 1, 2], jac[..., 2, 2]


def _leg(q_hip: float, q_thigh: float, q_calf: float, dq_hip: float, dq_thigh: float, dq_calf: float,
         const: tuple[float, ...]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """One leg's Jacobian (9, row-major) and its leg_state row (pos, foot_vel, calf_omega) from its joint angles
    and rates as Python floats: :meth:`Go2Kinematics._core`'s arithmetic, operation for operation, then J dq.

    The zero terms of the sums there (0 * sin(q_hip) in a and b, 0 * dq_hip in the foot's x velocity) are left
    out: they only carry a non-finite hip angle or rate, which :meth:`Go2Kinematics.update` handles apart.

    Args:
        const: The leg's (l1, l2, -l2, beta, hip x, hip y, signed thigh offset).
    """
    l1, l2, nl2, beta, hip_x, hip_y, y0 = const
    s1 = sin(q_hip)
    c1 = cos(q_hip)
    q23 = (q_thigh + q_calf) + beta
    s23 = sin(q23)
    c23 = cos(q23)
    a = l1 * sin(q_thigh) + l2 * s23
    b = l1 * cos(q_thigh) + l2 * c23
    ns1 = -s1
    py_rel = y0 * c1 - b * ns1
    pz_neg = b * c1 - y0 * s1
    m = s23 * l2
    # The thigh column (-b, a ns1, a c1) and the calf column (-l2 c23, m ns1, m c1); the hip's is (0, pz_neg, py_rel).
    j01 = -b
    j02 = c23 * nl2
    j11 = a * ns1
    j12 = m * ns1
    j21 = a * c1
    j22 = m * c1
    knee_rate = dq_thigh + dq_calf
    # The foot velocity J dq row by row, in column order.
    return ((0.0, j01, j02, pz_neg, j11, j12, py_rel, j21, j22),
            (hip_x - a, py_rel + hip_y, -pz_neg,
             j01 * dq_thigh + j02 * dq_calf,
             (pz_neg * dq_hip + j11 * dq_thigh) + j12 * dq_calf,
             (py_rel * dq_hip + j21 * dq_thigh) + j22 * dq_calf,
             dq_hip, c1 * knee_rate, s1 * knee_rate))


class Go2Kinematics:
    """Forward kinematics, Jacobians and inverse kinematics of the four Go2 legs.

    The batch functions (:meth:`forward`, :meth:`jacobian`, :meth:`inverse`) take any leading batch shape and
    fill ``out`` when given. :meth:`update` is the control-loop path: one robot, every result written into arrays
    owned by this object (:attr:`pos`, :attr:`jac`, :attr:`foot_vel`, :attr:`calf_omega`), no allocation. An
    instance is not thread-safe: :meth:`update` reuses its buffers.

    Args:
        geometry: Leg dimensions; the Go2's when omitted.
        legs: Leg names in the order the joint arrays use ("FR", "FL", "RR", "RL" for the SDK): a name's first
            letter says front/rear, its second left/right.
    """

    def __init__(self, geometry: LegGeometry | None = None, legs: tuple[str, ...] | list[str] = SDK_LEGS) -> None:
        self.geometry = geometry if geometry is not None else LegGeometry()
        if len(legs) != 4 or any(len(n) < 2 or n[0] not in "FR" or n[1] not in "LR" for n in legs):
            raise ValueError(f"legs must be 4 names like 'FR', 'FL', 'RR', 'RL', got {list(legs)}")
        if len({n[:2] for n in legs}) != 4:
            raise ValueError(f"legs must name each of FR, FL, RR, RL once, got {list(legs)}")
        self.legs = tuple(legs)
        g = self.geometry
        #: (4,) +1 for left legs, -1 for right legs.
        self.side = np.array([1.0 if n[1] == "L" else -1.0 for n in legs])
        front = np.array([1.0 if n[0] == "F" else -1.0 for n in legs])
        #: (4, 3) hip joint positions in the body frame (m).
        self.hip_pos = np.stack([front * g.hip_x, self.side * g.hip_y, np.zeros(4)], axis=1)
        self._hip_x = self.hip_pos[:, 0].copy()
        self._hip_y = self.hip_pos[:, 1].copy()
        #: (4,) signed thigh joint offset along y from the hip joint (m).
        self.y0 = self.side * g.thigh_offset
        self._l1 = g.thigh_length
        # The calf-to-foot vector (foot_x, 0, -calf_length) as a length and an angle, so the chain is two plain
        # links in the leg plane.
        self._l2 = math.hypot(g.foot_x, g.calf_length)
        self._beta = math.atan2(-g.foot_x, g.calf_length)
        self._links = np.array([0.0, self._l1, self._l2])
        # One buffer behind the Jacobians and the leg states, so update() writes both with one pack of floats.
        self._buf = np.zeros(36 + 36)
        #: (4, 9) per leg [pos | foot_vel | calf_omega], written by :meth:`update`; the three attributes below are
        #: views of it, so a weighted sum over legs of all three is one product.
        self.leg_state = self._buf[36:].reshape(4, 9)
        #: (4, 3) foot sphere centres (m), body frame.
        self.pos = self.leg_state[:, 0:3]
        #: (4, 3) foot centre velocities relative to the trunk, J dq (m/s), body frame.
        self.foot_vel = self.leg_state[:, 3:6]
        #: (4, 3) calf angular velocity relative to the trunk (rad/s), body frame.
        self.calf_omega = self.leg_state[:, 6:9]
        #: (4, 3, 3) d pos / d (hip, thigh, calf) (m/rad), written by :meth:`update`.
        self.jac = self._buf[:36].reshape(4, 3, 3)
        self._pack = struct.Struct("72d").pack_into
        # Per leg what _leg needs besides its joints.
        self._legs_const = [(self._l1, self._l2, -self._l2, self._beta, float(hx), float(hy), float(y0))
                            for hx, hy, y0 in zip(self._hip_x, self._hip_y, self.y0, strict=True)]

    @property
    def buffer(self) -> np.ndarray:
        """(72,) the buffer :meth:`update` writes: :attr:`jac` (4 x 3 x 3), then :attr:`leg_state` (4 x 9)."""
        return self._buf

    @property
    def leg_constants(self) -> list[tuple[float, ...]]:
        """Per leg what one leg's update needs besides its joints: (l1, l2, -l2, beta, hip x, hip y, signed thigh
        offset)."""
        return list(self._legs_const)

    # ---- control-loop path ------------------------------------------------------------------------
    def update(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Compute :attr:`pos`, :attr:`jac`, :attr:`foot_vel` and :attr:`calf_omega` for one robot.

        On Python floats (a numpy call costs more than a dozen float operations on these few numbers), with the
        operations of :meth:`forward` and :meth:`jacobian` in the same order, so the two agree to the bit (NaNs
        included). No array is allocated, but for a sample with an infinite angle.

        Args:
            q: (12,) joint positions (rad), SDK order.
            dq: (12,) joint velocities (rad/s), SDK order.
        """
        q0, q1, q2, q3, q4, q5, q6, q7, q8, q9, q10, q11 = qs = q.tolist()
        d0, d1, d2, d3, d4, d5, d6, d7, d8, d9, d10, d11 = ds = dq.tolist()
        k0, k1, k2, k3 = self._legs_const
        try:
            j0, g0 = _leg(q0, q1, q2, d0, d1, d2, k0)
            j1, g1 = _leg(q3, q4, q5, d3, d4, d5, k1)
            j2, g2 = _leg(q6, q7, q8, d6, d7, d8, k2)
            j3, g3 = _leg(q9, q10, q11, d9, d10, d11, k3)
        except ValueError:
            # math.sin of an infinite angle raises where numpy's gives NaN: make those angles NaN (a thigh angle too
            # where thigh + calf is infinite; its leg's a and b are NaN either way) and start again.
            qs = [v if math.isfinite(v) else math.nan for v in qs]
            for i in (1, 4, 7, 10):
                if not math.isfinite(qs[i] + qs[i + 1]):
                    qs[i] = math.nan
            self.update(np.array(qs), dq)
            return
        self._pack(self._buf, 0, *j0, *j1, *j2, *j3, *g0, *g1, *g2, *g3)
        if not math.isfinite(q0 + q3 + q6 + q9 + d0 + d3 + d6 + d9):
            self._nan_hips(qs, ds)

    def _nan_hips(self, q: list[float], dq: list[float]) -> None:
        """The NaNs that the zero terms :func:`_leg` leaves out carry in :meth:`forward` and J dq: a non-finite hip
        angle makes a and b NaN, and with them the foot's x, the thigh column's x and the foot's x velocity; a
        non-finite hip rate that velocity."""
        for leg in range(4):
            if not math.isfinite(q[3 * leg]):
                self.pos[leg, 0] = self.jac[leg, 0, 1] = math.nan
            if not (math.isfinite(q[3 * leg]) and math.isfinite(dq[3 * leg])):
                self.foot_vel[leg, 0] = math.nan

    # ---- batch API ----------------------------------------------------------------------------------
    def forward(self, q: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Foot sphere centres from joint angles.

        Args:
            q: (..., 12) SDK-order or (..., 4, 3) joint angles (rad).
            out: Optional (..., 4, 3) destination.

        Returns:
            (..., 4, 3) foot positions (m), body frame.
        """
        q4 = _as_legs(q)
        if out is None:
            out = np.empty(q4.shape)
        self._core(_Plan(q4, out, None))
        return out

    def jacobian(self, q: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Foot Jacobians: ``out[..., leg, i, j] = d pos_i / d q_j`` over the leg's own joints (hip, thigh, calf).

        Args:
            q: (..., 12) SDK-order or (..., 4, 3) joint angles (rad).
            out: Optional (..., 4, 3, 3) destination.

        Returns:
            (..., 4, 3, 3) Jacobians (m/rad), body frame.
        """
        q4 = _as_legs(q)
        if out is None:
            out = np.empty(q4.shape + (3,))
        self._core(_Plan(q4, np.empty(q4.shape), out))
        return out

    def inverse(self, pos: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Joint angles that put the foot sphere centres at ``pos`` (knee backward, foot below the thigh axis).

        A target out of reach is replaced by the nearest pose of the same branch: beyond full extension the leg
        points straight at it, closer than the thigh offset to the hip's x axis the foot goes straight below.

        Args:
            pos: (..., 4, 3) foot positions (m), body frame.
            out: Optional (..., 4, 3) destination.

        Returns:
            (..., 4, 3) joint angles (rad): hip in (-pi, pi], thigh in (-pi/2, 3 pi/2), calf in (-pi, 0]
            (reshape to (..., 12) for SDK order).
        """
        p = np.asarray(pos, dtype=np.float64)
        if p.shape[-2:] != (4, 3):
            raise ValueError(f"foot positions must be (..., 4, 3), got shape {p.shape}")
        if out is None:
            out = np.empty(p.shape)
        l1, l2 = self._l1, self._l2
        rel = p - self.hip_pos
        px, py, pz = rel[..., 0], rel[..., 1], rel[..., 2]
        # The hip rotation keeps the foot's distance from the hip's x axis: py^2 + pz^2 = y0^2 + vz^2.
        vz = -np.sqrt(np.maximum(py * py + pz * pz - self.y0 * self.y0, 0.0))
        q1 = np.arctan2(pz, py) - np.arctan2(vz, self.y0)
        # Into (-pi, pi]: the difference of two atan2 can leave it.
        out[..., 0] = np.pi - np.mod(np.pi - q1, 2.0 * np.pi)
        # Two links l1, l2 in the leg plane: the knee angle from the foot distance, negative for knee backward.
        cos_k = np.clip((px * px + vz * vz - l1 * l1 - l2 * l2) / (2.0 * l1 * l2), -1.0, 1.0)
        gamma = -np.arccos(cos_k)
        out[..., 2] = gamma - self._beta
        out[..., 1] = np.arctan2(-px, -vz) - np.arctan2(l2 * np.sin(gamma), l1 + l2 * cos_k)
        return out

    # ---- shared math --------------------------------------------------------------------------------
    def _core(self, p: _Plan) -> None:
        """Positions, and Jacobians when the plan has a destination for them, from the plan's angles."""
        p.ang_hip_thigh[...] = p.q_hip_thigh
        np.add(p.q_thigh, p.q_calf, out=p.ang_sum)
        p.ang_sum += self._beta
        np.sin(p.ang, out=p.sin)
        np.cos(p.ang, out=p.cos)
        # In the leg plane the foot is at (-a, y0, -b); the hip turns that about x. a and b are summed term by term
        # in order, (0 * s1 + l1 * s2) + l2 * s23, as update() sums them (the zero term only carries a NaN).
        a, b, tmp = p.a, p.b, p.tmp
        np.multiply(p.trig, self._links, out=p.terms)
        np.add.reduce(p.terms, axis=-1, out=p.ab)
        s1, c1, ns1 = p.s1, p.c1, p.ns1
        np.negative(s1, out=ns1)
        np.subtract(self._hip_x, a, out=p.px)
        # y relative to the hip: y0 c1 + b s1; z: y0 s1 - b c1.
        np.multiply(b, ns1, out=p.py_rel)
        np.multiply(self.y0, c1, out=tmp)
        np.subtract(tmp, p.py_rel, out=p.py_rel)
        np.add(p.py_rel, self._hip_y, out=p.py)
        np.multiply(self.y0, s1, out=p.pz)
        np.multiply(b, c1, out=tmp)
        np.subtract(tmp, p.pz, out=p.pz_neg)
        np.negative(p.pz_neg, out=p.pz)
        if p.jac is None:
            return
        # Hip column: x cross (foot - hip) = (0, -z, y), written above through the py_rel and pz_neg views.
        # Thigh column: the hip's turn of d(vx, 0, vz)/dq2 = (vz, 0, -vx) = (-b, 0, a).
        np.negative(b, out=p.j01)
        np.multiply(a, ns1, out=p.j11)
        np.multiply(a, c1, out=p.j21)
        # Calf column: the hip's turn of (-l2 cos(q2 + q3 + beta), 0, l2 sin(q2 + q3 + beta)).
        np.multiply(p.c23, -self._l2, out=p.j02)
        np.multiply(p.s23, self._l2, out=p.m)
        np.multiply(p.m, ns1, out=p.j12)
        np.multiply(p.m, c1, out=p.j22)
