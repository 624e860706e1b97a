"""A model-based gait controller for the Go2 that acts through exactly the interface a MASQ policy has.

Every policy step (50 Hz) it turns what a deployed policy observes (joint q/dq, projected gravity, body angular
velocity, the estimated body linear velocity, the velocity command and the gait clock's leg phases) into 12 joint
position targets. The motors then run PD at fixed gains with no torque feed-forward, as they will under the
distilled policy, so a student network can imitate this controller action for action.

Per leg, from its phase (stance while phase < duration):

- Stance: the foot, planted at touchdown, moves backward under the body at the hip's reference velocity
  ``-(v_ref + w_ref x p)``, which carries the body at the command. The reference is the command plus a bounded
  proportional-integral correction on the measured velocity and yaw-rate errors: position-held legs lag their
  targets, so sweeping at exactly the command would walk slower than commanded.
- Swing: the foot travels from its lift-off point to a Raibert landing target
  ``p_land = p_hip + v_hip T_stance / 2 + k (v_est - v_cmd)`` along a smooth-step in x/y, raised by a bump that
  starts and ends with zero vertical velocity.

Feet are planned in a yaw-aligned, gravity-levelled frame at the body height, then turned into the body frame
through a rotation that over-corrects the measured tilt, so the stance legs push the trunk level. Analytic IK gives
joint angles. Because the motors only run a PD law, the stance legs' share of the weight and the joint velocity of
the plan are folded into the position target as ``q_des = q_ik + (-J^T f + kd dq_ref) / kp``: the target at which
the PD law produces the wanted torque.

The gait comes from the phases alone (which legs move together, :func:`classify_gait`); a few parameters differ
per gait (:attr:`GaitControllerConfig.gait_overrides`): a pace steps narrower, because its support line along one
side would otherwise leave the centre of mass 0.14 m off it; a pronk and a bound raise their feet less, because
their unsupported phases drop the trunk onto the feet; a bound and a pace share no attitude torque out over
their stance legs (:attr:`GaitControllerConfig.att_kp`), whose two-foot support lines cannot make it without
fighting the gait's own rocking.

In a trot the stance legs' vertical forces are shared out so that they level the trunk as well as carry it
(:meth:`GaitController._stance_forces`), tangential stance forces carry a commanded turn that the soft legs'
lag would lose, and the plan follows the velocity command through a rate limit.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from masq_deploy.config import RobotConfig
from masq_deploy.contract import PolicyContract
from masq_deploy.joints import JointMap
from masq_deploy.runtime.kinematics import Go2Kinematics
from masq_deploy.training.gait_controller_config import GaitControllerConfig, KnownDynamics

#: Gravitational acceleration (m/s^2).
G = 9.81

#: Gaits :func:`classify_gait` knows, as the pairs of legs that move together.
_GAIT_PAIRS = {
    "trot": (("FL", "RR"), ("FR", "RL")),
    "pace": (("FL", "RL"), ("FR", "RR")),
    "bound": (("FL", "FR"), ("RL", "RR")),
}


def classify_gait(phases: np.ndarray, legs: tuple[str, ...] | list[str], tol: float = 0.05) -> str:
    """Name the gait that leg phases describe, from which legs move in phase.

    Args:
        phases: (4,) leg phases (cycles).
        legs: The legs' names in the order of ``phases``.
        tol: Largest phase difference (cycles) between legs that count as moving together.

    Returns:
        "pronk" (all legs together), "trot", "pace" or "bound" (two pairs half a cycle apart), else "other".
    """
    ph = {leg: float(p) for leg, p in zip(legs, phases, strict=True)}

    def apart(a: str, b: str) -> float:
        return abs((ph[a] - ph[b] + 0.5) % 1.0 - 0.5)

    if max(apart("FL", leg) for leg in ("FR", "RL", "RR")) <= tol:
        return "pronk"
    for name, ((a, b), (c, d)) in _GAIT_PAIRS.items():
        if apart(a, b) <= tol and apart(c, d) <= tol and abs(apart(a, c) - 0.5) <= tol:
            return name
    return "other"


def _smoothstep(s: np.ndarray) -> np.ndarray:
    """3 s^2 - 2 s^3 on [0, 1]: zero slope at both ends."""
    return s * s * (3.0 - 2.0 * s)


def _bump(s: np.ndarray) -> np.ndarray:
    """16 s^2 (1 - s)^2 on [0, 1]: 1 at the middle, zero value and slope at both ends."""
    u = s * (1.0 - s)
    return 16.0 * u * u


def roll_pitch(gravity: np.ndarray) -> tuple[float, float]:
    """Roll and pitch (rad) from projected gravity, as the IMU's ZYX angles (yaw aside).

    Args:
        gravity: (3,) gravity direction in the body frame ((0, 0, -1) when level); need not be unit.

    Returns:
        (roll, pitch): positive roll lifts the left side, positive pitch lowers the nose.
    """
    g = np.asarray(gravity, dtype=np.float64)
    g = g / max(float(np.linalg.norm(g)), 1e-9)
    return math.atan2(-g[1], -g[2]), math.asin(max(-1.0, min(1.0, float(g[0]))))


def tilt_rotation(roll: float, pitch: float) -> np.ndarray:
    """The rotation ``Ry(pitch) Rx(roll)`` taking body vectors into the yaw-aligned level frame.

    Args:
        roll: Roll (rad).
        pitch: Pitch (rad).

    Returns:
        (3, 3) rotation matrix.
    """
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    return np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])


class GaitController:
    """The expert: observation in, 12 joint position targets out, once per policy step.

    The controller keeps a small plan between steps (each foot's planned position, where each swing began, and the
    integrals of the velocity errors); :meth:`reset` clears it and the next :meth:`act` seeds it from the measured
    feet.

    Args:
        robot: Robot config (joint names, legs and limits in SDK order).
        contract: The policy contract (leg order of the phases, action scaling and default pose, policy dt).
        config: Gains and geometry; the tuned defaults when omitted.
        dynamics: What it knows of the robot's joints, motors and mass; the bundled model's when omitted.
            :meth:`bind` reads the true ones of a simulated robot.
    """

    def __init__(self, robot: RobotConfig, contract: PolicyContract,
                 config: GaitControllerConfig | None = None, dynamics: KnownDynamics | None = None) -> None:
        self.robot = robot
        self.contract = contract
        self.config = config if config is not None else GaitControllerConfig()
        cfg = self.config
        self.joints = JointMap.build(robot, contract)
        #: Leg kinematics in SDK leg order.
        self.kin = Go2Kinematics(legs=robot.robot.legs)
        #: Policy period (s): the time between two act() calls.
        self.dt = float(contract.policy.dt)
        #: (12,) motor stiffness (N m/rad), SDK order.
        self.kp = np.tile(np.asarray(cfg.kp, dtype=np.float64), 4)
        #: (12,) motor damping (N m s/rad), SDK order.
        self.kd = np.tile(np.asarray(cfg.kd, dtype=np.float64), 4)
        self.set_dynamics(dynamics if dynamics is not None else KnownDynamics())
        # SDK leg index of each contract leg: phases arrive in the contract's leg order.
        self._leg_sdk = self.joints.leg_policy_to_sdk
        #: (12,) the contract's default pose (rad), SDK order: actions are offsets from it.
        self.default_pos = self.joints.to_sdk(np.array(contract.default_pose(), dtype=np.float64))
        #: (12,) rad per unit action, SDK order (the hip's reduced scale included).
        self.action_scale = self.joints.to_sdk(np.array(contract.joint_values("scale"), dtype=np.float64))
        # Per-gait parameters, made on first use: (config, nominal feet, their yaw tangents).
        self._params: dict[str, tuple[GaitControllerConfig, np.ndarray, np.ndarray]] = {}
        #: The gait the last act() recognised in the phases.
        self.gait = "other"
        #: (4, 3) nominal foot centres in the level frame (m), SDK leg order, of the base config.
        self.nominal = self._gait_params("other")[1]
        # Targets stay a little inside the joint ranges, so the PD law never pushes a joint into its stop.
        self._pos_min = np.asarray(robot.joints.pos_min, dtype=np.float64) + 0.02
        self._pos_max = np.asarray(robot.joints.pos_max, dtype=np.float64) - 0.02
        #: (12,) the last joint targets (rad), SDK order; the array act() returns.
        self.q_des = np.zeros(12)
        #: (4, 3) the last planned foot centres in the body frame (m), SDK leg order, before the torque terms.
        self.foot_target = np.zeros((4, 3))
        self.reset()

    def _gait_params(self, gait: str) -> tuple[GaitControllerConfig, np.ndarray, np.ndarray]:
        """The config for a gait (the base one with the gait's overrides), its nominal feet and their tangents."""
        got = self._params.get(gait)
        if got is None:
            cfg = self.config
            changes = cfg.gait_overrides.get(gait)
            if changes:
                cfg = dataclasses.replace(cfg, **changes)
            hip = self.kin.hip_pos
            foot_z = -(cfg.body_height - self.kin.geometry.foot_radius)
            nominal = np.stack([hip[:, 0] + cfg.stance_x_shift, self.kin.side * cfg.stance_width, np.full(4, foot_z)],
                               axis=1)
            # The hip's tangential direction for a yaw rate: w x p = w (-y, x, 0).
            tangent = np.stack([-nominal[:, 1], nominal[:, 0], np.zeros(4)], axis=1)
            got = self._params[gait] = (cfg, nominal, tangent)
        return got

    def set_dynamics(self, dynamics: KnownDynamics) -> None:
        """Drive a robot with these joint, motor and mass properties (the torque terms of the targets use them)."""
        self.dynamics = dynamics
        #: (12,) the stiffness and damping the motors really apply (N m/rad, N m s/rad), SDK order.
        self.kp_true = self.kp * (dynamics.motor_strength * dynamics.kp_scale)
        self.kd_true = self.kd * (dynamics.motor_strength * dynamics.kd_scale)
        self._damping = np.asarray(dynamics.joint_damping, dtype=np.float64).reshape(12)
        self._friction = np.asarray(dynamics.frictionloss, dtype=np.float64).reshape(12)

    def bind(self, loop: object) -> None:
        """Run in ``loop``: a privileged controller (:attr:`GaitControllerConfig.privileged`) reads the true
        dynamics of the simulated robot it drives (:meth:`KnownDynamics.from_loop`; the bundled model's when it
        cannot); a plain one keeps the model's."""
        if self.config.privileged:
            self.set_dynamics(KnownDynamics.from_loop(loop))

    # ---- state ------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the plan; the next :meth:`act` seeds it from the measured feet."""
        self._seeded = False
        self._stance = np.zeros(4, dtype=bool)
        # Planned foot centres, level frame (m), SDK leg order.
        self._foot = np.zeros((4, 3))
        # Where each swing began, level frame (m).
        self._liftoff = np.zeros((4, 3))
        # Integrals of the velocity error (m/s, level frame) and of the yaw-rate error (rad/s).
        self._v_int = np.zeros(3)
        self._wz_int = 0.0
        self._steps = 0
        # The velocity command as the plan follows it, rate-limited (m/s, m/s, rad/s).
        self._cmd = np.zeros(3)
        # The forward speed command lagged (m/s), and how far the measured speed falls short of it.
        self._cmd_lagged = 0.0
        self._short = 0.0
        # Each leg's latest stance foot, level frame (m), and the ground's gradient fitted through them
        # (dz/dx, dz/dy in the level frame), low-passed.
        self._ground_feet = np.zeros((4, 3))
        self._grad = np.zeros(2)

    def contract_gains(self) -> dict[str, list[float]]:
        """The gains this controller is tuned for, as the contract's ``action.kp`` / ``action.kd`` values."""
        return {"kp": [float(k) for k in self.config.kp], "kd": [float(k) for k in self.config.kd]}

    # ---- the step -----------------------------------------------------------------------------------
    def act(self, q: np.ndarray, dq: np.ndarray, projected_gravity: np.ndarray, base_ang_vel: np.ndarray,
            base_lin_vel: np.ndarray, command: tuple[float, float, float] | np.ndarray, phases: np.ndarray,
            duration: float, frequency: float) -> np.ndarray:
        """One policy step: joint position targets from the observation.

        Args:
            q: (12,) joint positions (rad), SDK order.
            dq: (12,) joint velocities (rad/s), SDK order. The plan does not use them; only the damping made up
                for weak drivers (:attr:`GaitControllerConfig.kd_restore`) does.
            projected_gravity: (3,) unit gravity direction, body frame.
            base_ang_vel: (3,) body angular velocity (rad/s), body frame.
            base_lin_vel: (3,) estimated body linear velocity (m/s), body frame.
            command: (vx, vy, wz) in m/s, m/s, rad/s, body frame.
            phases: (4,) leg phases (cycles), the contract's leg order.
            duration: Stance fraction of the cycle, in (0, 1).
            frequency: Gait frequency (Hz).

        Returns:
            (12,) joint position targets (rad), SDK order; the array is reused by the next call.
        """
        self.gait = classify_gait(phases, self.contract.policy.leg_order)
        cfg, nominal, tangent = self._gait_params(self.gait)
        dt = self.dt
        q = np.asarray(q, dtype=np.float64)
        omega = np.asarray(base_ang_vel, dtype=np.float64)
        step_max = np.asarray(cfg.cmd_accel, dtype=np.float64) * dt
        self._cmd += np.clip(np.asarray(command, dtype=np.float64) - self._cmd, -step_max, step_max)
        vx, vy, wz_cmd = (float(c) for c in self._cmd)
        v_cmd = np.array([vx, vy, 0.0])
        phase = np.empty(4)
        phase[self._leg_sdk] = np.asarray(phases, dtype=np.float64) % 1.0
        duration = min(max(float(duration), 0.05), 0.95)
        freq = max(float(frequency), 1e-3)
        t_stance = duration / freq
        stance = phase < duration

        roll, pitch = roll_pitch(projected_gravity)
        r_level = tilt_rotation(roll, pitch)
        # Measured foot centres in the level frame: rows p^T R^T = (R p)^T.
        feet = self.kin.forward(q) @ r_level.T
        if not self._seeded:
            self._foot[:] = feet
            self._liftoff[:] = feet
            self._stance[:] = stance
            self._ground_feet[:] = feet
            self._seeded = True
        ground = self._follow_ground(feet, stance, cfg) if cfg.ground_follow > 0.0 else None

        # Velocity errors: ground-plane velocity in the level frame, and yaw rate (the gyro's z is close enough
        # to the vertical at the tilts this controller allows).
        v_level = r_level @ np.asarray(base_lin_vel, dtype=np.float64)
        v_err = v_level - v_cmd
        v_err[2] = 0.0
        self._cmd_lagged += min(1.0, dt / max(cfg.passive_short_lag_s, dt)) * (abs(vx) - self._cmd_lagged)
        if math.isfinite(float(v_level[0])):
            self._short = self._cmd_lagged - abs(float(v_level[0]))
        wz_err = float(omega[2]) - wz_cmd
        lim, wlim = cfg.vel_max, cfg.yaw_max
        self._v_int = np.clip(self._v_int - cfg.vel_int * dt * v_err, -lim, lim)
        self._wz_int = min(wlim, max(-wlim, self._wz_int - cfg.yaw_int * dt * wz_err))
        v_ref = v_cmd + np.clip(self._v_int - cfg.vel_gain * v_err, -lim, lim)
        wz_ref = wz_cmd + min(wlim, max(-wlim, self._wz_int - cfg.yaw_gain * wz_err))

        foot = self._foot
        # Stance: a planted foot moves at -(v + w x p) in the body frame.
        touchdown = stance & ~self._stance
        foot[touchdown, :2] += cfg.touchdown_blend * (feet[touchdown, :2] - foot[touchdown, :2])
        sweep = v_ref + wz_ref * np.stack([-foot[:, 1], foot[:, 0], np.zeros(4)], axis=1)
        foot[stance, :2] -= sweep[stance, :2] * dt
        foot[stance, 2] = nominal[stance, 2]
        if ground is not None:
            foot[stance, 2] += foot[stance, :2] @ ground
        if cfg.stance_lead_max > 0.0 and abs(vx) >= cfg.stance_lead_min_vx:
            d = cfg.stance_lead_max
            foot[stance, 0] = np.clip(foot[stance, 0], feet[stance, 0] - d, feet[stance, 0] + d)

        # Swing: from lift-off to the Raibert target, raised by the bump.
        swing = ~stance
        liftoff = swing & self._stance
        self._liftoff[liftoff] = foot[liftoff]
        v_hip = v_cmd + wz_cmd * tangent
        raibert = np.clip(cfg.raibert_gain * v_err, -cfg.raibert_max, cfg.raibert_max)
        land = nominal + v_hip * (0.5 * t_stance) + raibert
        land[:, 2] = nominal[:, 2]
        if ground is not None:
            land[:, 2] += land[:, :2] @ ground
        lead = cfg.lead_steps * dt * freq
        s_raw = (phase - duration + lead) / (1.0 - duration)
        s = np.clip(s_raw, 0.0, 1.0)[:, None]
        path = self._liftoff + _smoothstep(s) * (land - self._liftoff)
        self._steps += 1
        ramp = 1.0 if cfg.start_ramp_s <= 0.0 else min(1.0, self._steps * dt / cfg.start_ramp_s)
        path[:, 2] += ramp * cfg.swing_height * _bump(s[:, 0])
        # The path's velocity (level frame), for the swing legs' velocity terms: d/dt = s' d/ds.
        s_dot = np.where((s_raw > 0.0) & (s_raw < 1.0), freq / (1.0 - duration), 0.0)[:, None]
        u = s * (1.0 - s)
        path_vel = s_dot * 6.0 * u * (land - self._liftoff)
        path_vel[:, 2] += s_dot[:, 0] * ramp * cfg.swing_height * 32.0 * u[:, 0] * (1.0 - 2.0 * s[:, 0])
        foot[swing] = path[swing]
        self._stance[:] = stance

        # The held target leads the stance plan by part of a step, so it is right mid-interval.
        target = foot.copy()
        target[stance, :2] -= sweep[stance, :2] * (cfg.lead_steps * dt)

        # The plan is level; R^T takes it into the body frame as tilted now, which alone would hold any tilt (the
        # feet stay in a level plane). Stance feet are turned by less than the tilt, so the stance legs push the
        # trunk level; swing feet take only a fraction of that correction, so a tilt does not throw a landing
        # sideways.
        k, kr = cfg.tilt_gain, cfg.tilt_rate_gain
        roll_fix = k * roll + kr * omega[0]
        pitch_fix = k * pitch + kr * omega[1]
        r_stance = tilt_rotation(roll - roll_fix, pitch - pitch_fix)
        a = cfg.swing_tilt
        r_swing = tilt_rotation(roll - a * roll_fix, pitch - a * pitch_fix)
        body = np.where(stance[:, None], target @ r_stance, target @ r_swing)
        self.foot_target[:] = body
        q_ik = self.kin.inverse(body)

        # Fold the wanted torque into the target: kp (q_des - q) - kd dq = kp (q_ik - q) + tau + kd (dq_ref - dq).
        jac = self.kin.jacobian(q_ik)
        extra = np.zeros((4, 3))
        share = self._load_share(phase, duration, cfg.load_ramp)
        total = float(share.sum())
        if total > 1e-6 and cfg.weight_ff > 0.0:
            # The ground pushes each stance foot up with its share f of the weight; the joints hold it with
            # tau = -J^T f.
            mass = cfg.mass if self.dynamics.mass is None else self.dynamics.mass
            fz = self._stance_forces(target, share / total, mass * G * cfg.weight_ff,
                                     -cfg.att_kp * roll - cfg.att_kd * omega[0],
                                     -cfg.att_kp * pitch - cfg.att_kd * omega[1], cfg.com_x)
            f_level = np.zeros((4, 3))
            f_level[:, 2] = fz
            if cfg.yaw_torque_gain > 0.0:
                # Tangential forces, each leg's share times its lever: together the torque, no net push.
                w = share / total
                arm = np.stack([-target[:, 1], target[:, 0]], axis=1)
                inertia = float((w * (arm ** 2).sum(axis=1)).sum())
                if inertia > 1e-6:
                    # Bounded by the command itself: the trot's own yaw wobble is no error to push against
                    # (pushing it throws a fast walk off its feet), a lagging turn is.
                    lim_w = abs(wz_cmd)
                    tau = cfg.yaw_torque_gain * min(lim_w, max(-lim_w, wz_cmd - float(omega[2])))
                    f_level[:, :2] = (tau / inertia) * w[:, None] * arm
            forces = f_level @ r_level
            extra -= np.einsum("lij,li->lj", jac, forces)
        extra += self._velocity_torques(jac, stance, np.where(stance[:, None], -sweep @ r_stance, path_vel @ r_swing),
                                        np.asarray(dq, dtype=np.float64).reshape(12), cfg)
        np.clip(q_ik.reshape(12) + extra.reshape(12) / self.kp_true, self._pos_min, self._pos_max, out=self.q_des)
        return self.q_des

    def _follow_ground(self, feet: np.ndarray, stance: np.ndarray, cfg: GaitControllerConfig) -> np.ndarray:
        """The ground's gradient (dz/dx, dz/dy, level frame) under the legs: a plane through each leg's latest
        stance foot, followed at ``ground_follow`` per step and bounded by ``ground_grade_max``.

        On a slope the plan's feet then land and stand on the ground, not on a level plane through the body's
        height; the trunk stays level.
        """
        self._ground_feet[stance] = feet[stance]
        a = np.column_stack([np.ones(4), self._ground_feet[:, :2]])
        fit = np.linalg.lstsq(a, self._ground_feet[:, 2], rcond=None)[0][1:]
        lim = cfg.ground_grade_max
        self._grad += cfg.ground_follow * (np.clip(fit, -lim, lim) - self._grad)
        return self._grad

    def _velocity_torques(self, jac: np.ndarray, stance: np.ndarray, v_body: np.ndarray, dq: np.ndarray,
                          cfg: GaitControllerConfig) -> np.ndarray:
        """(4, 3) joint torques (N m) that move the joints at the plan's velocity against the motors' kd and the
        joints' own damping and friction: ``(c kd_true + c_b b) dq_ref + c_f f tanh(dq_ref / v_f)``, plus
        ``(c_r kd - kd_true)+ (dq_ref - dq)``, the damping about the plan that weak drivers leave out.

        The plain controller has ``c`` (``vel_ff``) on stance legs alone and no ``c_b``, ``c_f`` or ``c_r``: its
        stance sweep's kd drag, as it was tuned. The privileged teacher turns the rest on.

        Args:
            jac: (4, 3, 3) leg Jacobians at the planned joint angles.
            stance: (4,) which legs stand.
            v_body: (4, 3) each foot's planned velocity in the body frame (m/s).
            dq: (12,) measured joint velocities (rad/s), SDK order (the kd_restore term's only use of them).
            cfg: The gait's config (its fractions of each term: ``c`` of the kd term, stance and swing).
        """
        out = np.zeros((4, 3))
        gain = np.where(stance, cfg.vel_ff, cfg.swing_vel_ff)
        lo, hi = cfg.passive_fade_vx
        fade = 1.0 if hi <= lo else min(1.0, max(0.0, (hi - abs(float(self._cmd[0]))) / (hi - lo)))
        s_lo, s_hi = cfg.passive_short_vx
        if fade < 1.0 and s_hi > s_lo:
            d_lo, d_hi = cfg.passive_short_damping
            damped = 1.0 if d_hi <= d_lo else min(1.0, max(0.0, (float(np.mean(self._damping)) - d_lo) / (d_hi - d_lo)))
            fade = max(fade, damped * min(1.0, max(0.0, (self._short - s_lo) / (s_hi - s_lo))))
        passive = fade > 0.0 and (cfg.damping_ff != 0.0 or cfg.friction_ff != 0.0 or cfg.kd_restore != 0.0)
        # Damping made up about the plan where the drivers' kd falls short (none in the plain controller).
        restore = fade * np.maximum(cfg.kd_restore * self.kd - self.kd_true, 0.0) if cfg.kd_restore else None
        for leg in range(4):
            if gain[leg] == 0.0 and not passive:
                continue  # no term for this leg (the plain controller's swing legs): no solve either
            try:
                dq_ref = np.linalg.solve(jac[leg], v_body[leg])
            except np.linalg.LinAlgError:
                continue
            j = slice(3 * leg, 3 * leg + 3)
            out[leg] = (gain[leg] * self.kd_true[j] + fade * cfg.damping_ff * self._damping[j]) * dq_ref
            out[leg] += fade * cfg.friction_ff * self._friction[j] * np.tanh(dq_ref / cfg.friction_vel)
            if restore is not None:
                out[leg] += restore[j] * (dq_ref - dq[j])
        return out

    @staticmethod
    def _stance_forces(feet: np.ndarray, share: np.ndarray, weight: float, torque_x: float, torque_y: float,
                       com_x: float) -> np.ndarray:
        """(4,) vertical ground forces (N) on the feet that carry the weight and push the wanted roll/pitch torque.

        The forces stay as close to the weight split by ``share`` as the constraints allow (least squares, each
        leg's deviation weighted by its share, so a leg out of contact takes none): they sum to ``weight`` and
        their moment about the centre of mass is the wanted torque, or its part that the stance feet can make
        (two diagonal feet cannot turn the trunk about their own line).

        Args:
            feet: (4, 3) foot positions in the level frame (m).
            share: (4,) each leg's share of the weight, summing to 1.
            weight: Total vertical force (N).
            torque_x: Wanted torque about the level x axis (N m); positive lifts the left side.
            torque_y: Wanted torque about the level y axis (N m); positive lowers the nose.
            com_x: Centre of mass ahead of the trunk origin (m).

        Returns:
            (4,) vertical forces (N), none below zero.
        """
        f0 = share * weight
        if torque_x == 0.0 and torque_y == 0.0 and com_x == 0.0:
            return f0
        a = np.stack([np.ones(4), feet[:, 1], -(feet[:, 0] - com_x)])
        b = np.array([weight, torque_x, torque_y])
        aw = a * share
        m = aw @ a.T + 1e-9 * np.eye(3)
        f = f0 + aw.T @ np.linalg.lstsq(m, b - a @ f0, rcond=1e-6)[0]
        return np.clip(f, 0.0, 2.0 * weight)

    @staticmethod
    def _load_share(phase: np.ndarray, duration: float, ramp: float) -> np.ndarray:
        """(4,) each leg's weight in carrying the body: 1 mid-stance, ramping at touchdown and lift-off, 0 in swing."""
        share = (phase < duration).astype(np.float64)
        if ramp > 0.0:
            s = phase / duration
            share *= np.clip(s / ramp, 0.0, 1.0) * np.clip((1.0 - s) / ramp, 0.0, 1.0)
        return share

    # ---- the contract's action form -----------------------------------------------------------------
    def to_action(self, q_des: np.ndarray) -> np.ndarray:
        """Joint targets as the contract's normalized action, ``a = (q_des - default) / scale``.

        The inverse of :class:`~masq_deploy.runtime.observation.ActionDecoder` (before its clip).

        Args:
            q_des: (12,) joint targets (rad), SDK order.

        Returns:
            (4, 3) actions in the policy layout: legs in the contract's leg order, each hip, thigh, calf.
        """
        a_sdk = (np.asarray(q_des, dtype=np.float64) - self.default_pos) / self.action_scale
        return self.joints.to_policy(a_sdk).reshape(4, 3)

    def act_normalized(self, *args: object, **kwargs: object) -> np.ndarray:
        """:meth:`act`, returned as the contract's normalized action (4, 3); see :meth:`to_action`."""
        return self.to_action(self.act(*args, **kwargs))
