"""Gains and geometry of the expert gait controller (:mod:`masq_deploy.training.gait_controller`), per gait."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


@dataclasses.dataclass(kw_only=True)
class GaitControllerConfig:
    """Gains and geometry of the expert. Lengths in m, velocities in m/s, angles in rad."""

    #: Motor stiffness (N m/rad) per joint of a leg: hip, thigh, calf. They become the contract's action.kp.
    kp: tuple[float, float, float] = (40.0, 40.0, 40.0)
    #: Motor damping (N m s/rad) per joint of a leg: hip, thigh, calf. They become the contract's action.kd.
    kd: tuple[float, float, float] = (1.0, 1.0, 1.0)
    #: Trunk origin height above the floor that the stance legs hold.
    body_height: float = 0.30
    #: Peak foot rise during swing, above the straight line from lift-off to landing.
    swing_height: float = 0.08
    #: Lateral distance of each nominal foot from the body's centre line (hip y + thigh offset = 0.142).
    stance_width: float = 0.142
    #: Forward shift of every nominal foot from under its hip.
    stance_x_shift: float = 0.0
    #: Fraction of the way the stance plan jumps to the measured foot at touchdown (0 keeps the plan). A swing
    #: foot lags its target and lands short; holding it to the plan would drag the body back.
    touchdown_blend: float = 0.5
    #: Raibert gain k on the velocity error (s); sqrt(h / g) = 0.175 is the classic value.
    raibert_gain: float = 0.3
    #: Bound on the Raibert correction per axis, so a bad estimate cannot throw a foot out of reach.
    raibert_max: float = 0.08
    #: Proportional gain on the velocity error in the stance sweep (1).
    vel_gain: float = 2.0
    #: Integral gain on the velocity error in the stance sweep (1/s): removes the steady lag.
    vel_int: float = 2.0
    #: Bound on the sweep's velocity correction per axis (m/s), so a start from rest or a push cannot ask for a
    #: runaway sweep.
    vel_max: float = 0.2
    #: Proportional gain on the yaw-rate error in the stance sweep (1).
    yaw_gain: float = 1.0
    #: Integral gain on the yaw-rate error (1/s): holds the heading against a steady turning bias.
    yaw_int: float = 1.0
    #: Bound on the sweep's yaw-rate correction (rad/s). A larger one lets a lagging turn wind the sweep up to a
    #: stride the legs cannot follow (the fall at |wz| >= 0.7 rad/s); :attr:`yaw_torque_gain` carries the turn.
    yaw_max: float = 0.5
    #: Levelling gain (1): the level plan of a stance foot is turned into the body frame by the tilt minus
    #: (gain * tilt + rate_gain * rate). 0 holds any tilt, 1 holds the plan fixed in the body frame, above 1
    #: over-corrects, so the stance legs push the trunk back toward level.
    tilt_gain: float = 2.0
    #: Gain on the roll/pitch rate in the levelling (s).
    tilt_rate_gain: float = 0.1
    #: Fraction of the stance feet's levelling correction a swing foot takes (0 = placed in the level frame).
    swing_tilt: float = 0.5
    #: Time after reset over which the swing height ramps up from 0 (s): the first steps from a standstill shuffle
    #: instead of dropping the trunk onto the far side of a wide stance.
    start_ramp_s: float = 1.0
    #: Robot mass carried by the stance legs (kg).
    mass: float = 15.2
    #: Fraction of the stance legs' weight share folded into the position target (1 = full compensation).
    weight_ff: float = 1.0
    #: Fraction of the planned stance joint velocity folded into the target, cancelling the kd drag.
    vel_ff: float = 1.0
    #: Fraction of the motors' kd times a swing leg's planned joint velocity (the swing path's), folded into its
    #: target. Off in the plain controller (:meth:`privileged_teacher` turns it on): without it a bound or a
    #: pronk falls on joints damped 0.65 N m s/rad or more.
    swing_vel_ff: float = 0.0
    #: Fraction of the joints' passive damping (:attr:`KnownDynamics.joint_damping`) times the planned joint
    #: velocity, every leg, folded into the target. Off in the plain controller.
    damping_ff: float = 0.0
    #: The same for the joints' friction loss, along a smooth sign of the planned velocity. Off in the plain
    #: controller.
    friction_ff: float = 0.0
    #: Where the drivers' true kd falls short of this multiple of the commanded kd, the target makes up the
    #: difference as damping about the plan: ``(c kd - kd_true)+ (dq_ref - dq)``, every leg. A driver whose velocity
    #: loop is weak leaves a pace or a bound underdamped; 0 (the plain controller) adds nothing.
    kd_restore: float = 0.0
    #: Forward speeds (m/s) over which :attr:`damping_ff`, :attr:`friction_ff` and :attr:`kd_restore` fade out,
    #: linearly from all of them at the first to none at the second; (0, 0) never fades.
    passive_fade_vx: tuple[float, float] = (0.0, 0.0)
    #: Where the robot walks short of its command, the faded terms come back: by how much the measured forward
    #: speed falls short of the forward command lagged by :attr:`passive_short_lag_s` (m/s), from none at the
    #: first to all at the second; (0, 0) never. The fade is there because on most robots making up the losses at
    #: speed made the trot at 1 m/s fall; on joints damped 2 N m s/rad it left the trot at 1 m/s slower (0.34 m/s)
    #: than at 0.8 (0.56 m/s).
    passive_short_vx: tuple[float, float] = (0.0, 0.0)
    #: Lag (s) of the forward command the shortfall is taken against: what the trot takes to follow it.
    passive_short_lag_s: float = 1.0
    #: Mean joint damping (N m s/rad) over which the shortfall's share comes in, from none at the first to all at
    #: the second: a robot slow for its damping, not for a slope, a low kd or a forward centre of mass, on which
    #: the terms made the trot fall.
    passive_short_damping: tuple[float, float] = (0.0, 0.0)
    #: Share per policy step by which the plan follows the ground's gradient, fitted through the legs' latest
    #: stance feet, so that on a slope its feet land on the ground (0: a level plane through the body's height).
    #: Off in the plain controller.
    ground_follow: float = 0.0
    #: Largest ground gradient the plan follows (rise over run).
    ground_grade_max: float = 0.25
    #: Read the true dynamics of the simulated robot it drives (:meth:`KnownDynamics.from_loop`) and plan with
    #: them: a privileged teacher, for training only. The plain controller plans with the bundled model's.
    privileged: bool = False
    #: Planned joint speed (rad/s) at which the friction compensation reaches tanh(1) = 76 % of its full value.
    friction_vel: float = 0.5
    #: Fraction of stance at each end over which a leg's weight share ramps in and out.
    load_ramp: float = 0.15
    #: Lead of the plan (policy steps): a target held for a step is right at the middle of its interval.
    lead_steps: float = 0.5
    #: Largest rate of change of the velocity command the plan follows: vx, vy (m/s^2) and wz (rad/s^2). A step
    #: command from rest otherwise throws the first strides at full length and leaves a roll the gait never loses.
    cmd_accel: tuple[float, float, float] = (1.5, 1.0, 2.0)
    #: Attitude stiffness (N m/rad): the stance legs' vertical forces are shared out so that, besides carrying
    #: the weight, they push the trunk level with this torque per radian of roll and pitch.
    att_kp: float = 40.0
    #: Attitude damping (N m s/rad) on the roll and pitch rates, in the same force sharing.
    att_kd: float = 3.0
    #: Centre of mass ahead of the trunk origin (m), about which the stance forces balance.
    com_x: float = 0.0
    #: Yaw torque per unit yaw-rate error (N m s/rad), pushed by tangential stance forces. The stance legs are too
    #: soft at the contract's gains to follow a short tangential sweep; this carries the turn that their lag loses.
    yaw_torque_gain: float = 30.0
    #: Largest distance (m) a stance foot's plan may run ahead of the measured foot along x; 0 leaves it
    #: unbounded. At speed the soft legs lag the sweep, and an unbounded plan runs out past the leg's reach (the
    #: calf at its stop by the end of every stance): the fall at vx 1.0 m/s. 0.06 walks 1.0 m/s at 0.9 m/s. Off
    #: here; the trot's override turns it on from 0.5 m/s (``stance_lead_min_vx``), as the bundled policy was
    #: distilled.
    stance_lead_max: float = 0.0
    #: The bound above acts only while the commanded forward speed (after the rate limit) is at least this (m/s).
    #: Bounded at 0.06 the expert trots 0.8 m/s with the motors 1-3 ticks behind, where unbounded it falls after
    #: about 3 s; in 24 trot episodes with a command of 0.6 m/s or more, drawn as the collection draws them,
    #: bounded from 0.5 m/s on it fell in 1, unbounded in 5. Bounded at all speeds it fell at (0.4, 0.15, 0.5) on
    #: the deployed loop, which it walks unbounded. Off here, as the bound is; the trot's override sets both.
    stance_lead_min_vx: float = 0.0

    #: Per-gait changes of the fields above, keyed by the name
    #: :func:`~masq_deploy.training.gait_controller.classify_gait` gives the phases. The motor gains cannot change
    #: per gait: they are the contract's. The trot bounds its stance plan from 0.5 m/s on: the expert then trots
    #: 0.8 m/s with the motors 1-3 ticks behind, and so do its students. The bound follows a forward command at a
    #: third of the trot's rate: with the trot's 1.5 m/s^2 its first strides from rest threw it over in bound_0.3
    #: started lying, and in 20 of 20 lockstep runs with the collection's randomization (noise, latency,
    #: friction, payload); at 0.5 m/s^2 it walked 29 of 30 such runs at 0.3 m/s and 28 of 30 at 0.35 m/s.
    gait_overrides: dict[str, dict[str, object]] = dataclasses.field(default_factory=lambda: {
        "trot": {"stance_lead_max": 0.06, "stance_lead_min_vx": 0.5},
        "pronk": {"swing_height": 0.05, "body_height": 0.32, "swing_tilt": 1.0, "tilt_gain": 1.5,
                  "tilt_rate_gain": 0.05, "start_ramp_s": 0.0},
        "bound": {"swing_height": 0.05, "att_kp": 0.0, "att_kd": 0.0, "cmd_accel": (0.5, 1.0, 2.0)},
        "pace": {"stance_width": 0.06, "swing_tilt": 0.0, "swing_height": 0.06, "start_ramp_s": 1.0, "att_kp": 0.0,
                 "att_kd": 0.0},
    })

    def __post_init__(self) -> None:
        for gait, fields in self.gait_overrides.items():
            bad = sorted(set(fields) - _TUNABLE)
            if bad:
                raise ValueError(f"GaitControllerConfig.gait_overrides[{gait!r}]: cannot override {bad}; "
                                 f"these can be: {sorted(_TUNABLE)}")
        if len(self.kp) != 3 or len(self.kd) != 3:
            raise ValueError("GaitControllerConfig.kp and .kd need 3 values [hip, thigh, calf]")
        if not all(k > 0.0 for k in self.kp) or not all(k >= 0.0 for k in self.kd):
            raise ValueError(f"GaitControllerConfig: kp must be > 0 and kd >= 0, got kp {self.kp}, kd {self.kd}")
        if not 0.15 <= self.body_height <= 0.40:
            raise ValueError(f"GaitControllerConfig.body_height must be in [0.15, 0.40] m, got {self.body_height}")
        if not 0.0 <= self.load_ramp < 0.5:
            raise ValueError(f"GaitControllerConfig.load_ramp must be in [0, 0.5), got {self.load_ramp}")
        if self.friction_vel <= 0.0:
            raise ValueError(f"GaitControllerConfig.friction_vel must be > 0, got {self.friction_vel}")
        if not 0.0 <= self.touchdown_blend <= 1.0:
            raise ValueError(f"GaitControllerConfig.touchdown_blend must be in [0, 1], got {self.touchdown_blend}")


    @classmethod
    def privileged_teacher(cls) -> GaitControllerConfig:
        """The privileged teacher: the plain controller, plus what the robot's true joint damping, friction loss,
        motor strength, gain error and mass ask of each target.

        Every leg's target folds in the velocity it plans against the motors' kd and the joints' damping, and its
        friction loss; a swing leg's kd term only in part (half in the trot: at all of it a trot at 1 m/s fell on
        joints damped at 2 N m s/rad and on motors at 0.85 of their strength; none in the bound, whose stride it
        shortened from 1.0 m to 0.06 m in 10 s on the model while the rest kept it on its feet). Over the probes
        of 14 robots (damping 0.05-2.0, armature 0.005-0.04, friction loss 0.05-0.7, motor strength 0.85-1.1,
        payload -0.5-2.5 kg) by 6 scenarios it walked 75 of 84 against the plain controller's 59.

        Its bound lifts its feet as high as a trot does and steps with a firmer hold on its speed
        (:data:`PRIVILEGED_BOUND`), its pace levels the trunk harder (:data:`PRIVILEGED_PACE`), and where the
        drivers' kd is low it makes up the damping about its plan (:data:`PRIVILEGED_KD_RESTORE`, the trot's
        :data:`PRIVILEGED_TROT_KD_RESTORE`).
        """
        cfg = cls(swing_vel_ff=1.0, damping_ff=1.0, friction_ff=1.0, privileged=True, ground_follow=GROUND_FOLLOW,
                  kd_restore=PRIVILEGED_KD_RESTORE)
        overrides = {gait: dict(fields) for gait, fields in cfg.gait_overrides.items()}
        overrides["trot"]["swing_vel_ff"] = 0.5
        overrides["trot"]["passive_fade_vx"] = TROT_PASSIVE_FADE_VX
        overrides["trot"]["passive_short_vx"] = TROT_PASSIVE_SHORT_VX
        overrides["trot"]["passive_short_damping"] = TROT_PASSIVE_SHORT_DAMPING
        overrides["trot"]["kd_restore"] = PRIVILEGED_TROT_KD_RESTORE
        overrides["bound"]["swing_vel_ff"] = 0.0
        overrides["bound"].update(PRIVILEGED_BOUND)
        overrides["pace"].update(PRIVILEGED_PACE)
        return dataclasses.replace(cfg, gait_overrides=overrides)


#: The teachers by name: the plain controller (the bundled policy's) and the privileged one.
TEACHERS = ("plain", "privileged")


def teacher_config(name: str) -> GaitControllerConfig:
    """The config of a teacher of :data:`TEACHERS`.

    Raises:
        ValueError: An unknown name.
    """
    if name not in TEACHERS:
        raise ValueError(f"unknown teacher {name!r}, expected one of {', '.join(TEACHERS)}")
    return GaitControllerConfig.privileged_teacher() if name == "privileged" else GaitControllerConfig()


#: Fields a gait may override: everything but the motor gains, the privilege and the overrides themselves.
_TUNABLE = {f.name for f in dataclasses.fields(GaitControllerConfig)} - {"kp", "kd", "gait_overrides", "privileged"}


#: Forward speeds over which the privileged trot's damping and friction compensation fade out. On 30 robots of
#: the wide set, all of it at 1.0 m/s made 18 of them fall in trot_1.0 (4 with none), while none of it at 0.5 m/s
#: left 21 short of 4.0 m in trot_0.5 (5 with all of it); fading from 0.5 to 1.0 m/s fell in 4 and left 5 short.
TROT_PASSIVE_FADE_VX = (0.5, 1.0)

#: The privileged trot's shortfall past which its faded terms come back, and the joint damping they come back on
#: (:attr:`GaitControllerConfig.passive_short_vx`). trot_1.0 on the held-out soft_joints robot: 3.46 m without,
#: 6.55 m with. On 30 robots of the wide set (``evaluate --gauntlet --expert privileged --scenario trot_1.0``) it
#: passed 24 and fell on 3 (seed 0; 19 and 3 without) and passed 18 and fell on 7 (seed 1; 16 and 6). Without the
#: damping's share the shortfall alone passed 23 and fell on 7 (seed 0): the robots slow for other reasons fell.
TROT_PASSIVE_SHORT_VX = (0.15, 0.4)
TROT_PASSIVE_SHORT_DAMPING = (0.8, 1.5)

#: The privileged teacher's bound: its feet rise 0.08 m, not the plain bound's 0.05. In bound_0.3 on 30 robots of the
#: wide set (``evaluate --gauntlet --expert privileged``) it fell on 4 and passed 20 (seed 0; 0.05 m: fell on 20,
#: passed 9) and fell on 8, passed 14 (seed 1; 0.05 m: 20 and 7), and both held-out robots passed (0.05 m: one).
#: 0.07 m passed 13 and 0.09 m 21 (seed 0). Most of the rest drifted backward on slippery feet, not fell: a Raibert
#: gain of 0.2 (not 0.3) with a sweep correction of up to 0.4 m/s (not 0.2) then passed 22 and 21 (seeds 0 and 1),
#: falling on 3 of each. The gain alone passed 15 and fell on 1; 0.2 m/s with an integral gain of 4 passed 14 (seed 0).
PRIVILEGED_BOUND = {"swing_height": 0.08, "raibert_gain": 0.2, "vel_max": 0.4}
#: The privileged teacher's pace: the stance legs over-correct the tilt 2.5 times with 0.15 s of rate, not 2 and
#: 0.1. In pace_0.3 on the same robots it fell on 6, passed 24 (seed 0; before: 14 and 16) and fell on 11, passed 19
#: (seed 1; before: 14 and 16); a gain of 1.5 passed 4, 3.0 passed 18.
PRIVILEGED_PACE = {"tilt_gain": 2.5, "tilt_rate_gain": 0.15}

#: The privileged teacher's :attr:`GaitControllerConfig.kd_restore`. Its falls depended most on the drivers' kd: in
#: pace_0.3 on 30 robots of the wide set every one of the 6 that fell had a kd_scale of 0.89 or less. Restoring the
#: damping to 1.0, 1.3, 1.6 and 2.0 times the commanded kd passed 26, 28, 27 and 27 (fell on 4, 2, 3, 2; none: 24
#: and 6), heavy_weak passing from 1.6 on. At 1.6 in every gait (seed 0) trot_0.5 passed 30/30, bound_0.3 27 (none
#: fell) and pronk_0.3 30, but trot_1.0 fell on 7 (4 without it) and the model's own yaw_1.0 fell: above 1.0 the
#: trot takes damping the model's drivers already have, and it turns worse for it (1.3 fell in yaw_1.0 too).
PRIVILEGED_KD_RESTORE = 1.6
#: The trot's: only what weak drivers leave out of the commanded kd, fading out with the passive terms. At 1.0 on the
#: same robots trot_0.5 passed 27 (none fell), trot_1.0 19 (fell on 3) and yaw_0.5 27 (3), and the model's table
#: 66/66.
PRIVILEGED_TROT_KD_RESTORE = 1.0

#: The privileged teacher's ground following (:attr:`GaitControllerConfig.ground_follow`).
GROUND_FOLLOW = 0.02

#: The bundled model's passive joint dynamics, every leg joint: damping (N m s/rad), rotor inertia (kg m^2) and
#: friction loss (N m).
MODEL_JOINT_DAMPING = 0.1
MODEL_ARMATURE = 0.01
MODEL_FRICTIONLOSS = 0.2


@dataclasses.dataclass(kw_only=True, frozen=True)
class KnownDynamics:
    """What the expert knows of the robot it drives, beyond its config: the privileged part of a training expert.

    The defaults are the bundled model's (the robot the config is tuned on). :meth:`from_loop` reads the true ones
    of a simulated robot (:class:`~masq_deploy.drivers.mujoco_sim.physics.Go2Sim`); only the expert reads them, the
    deployed student never does.
    """

    #: (12,) viscous joint damping (N m s/rad), SDK order.
    joint_damping: tuple[float, ...] = (MODEL_JOINT_DAMPING,) * 12
    #: (12,) rotor inertia reflected through the gearbox (kg m^2), SDK order.
    armature: tuple[float, ...] = (MODEL_ARMATURE,) * 12
    #: (12,) Coulomb friction of the joint (N m), SDK order.
    frictionloss: tuple[float, ...] = (MODEL_FRICTIONLOSS,) * 12
    #: Scale of every torque the motors make (their torque constant).
    motor_strength: float = 1.0
    #: The drivers' kp and kd against those commanded.
    kp_scale: float = 1.0
    kd_scale: float = 1.0
    #: Whole robot mass (kg); None keeps :attr:`GaitControllerConfig.mass`. (A shifted centre of mass is not
    #: used: balancing the stance forces about the true one made the pace and the fast trot fall with a payload.)
    mass: float | None = None

    @classmethod
    def from_sim(cls, sim: Any) -> KnownDynamics:
        """The true dynamics of a :class:`~masq_deploy.drivers.mujoco_sim.physics.Go2Sim` (its model as changed
        by its :class:`~masq_deploy.drivers.mujoco_sim.dynamics.SimDynamics`)."""
        model, mp, dyn = sim.model, sim.map, sim.dynamics
        adr = np.asarray(mp.dof_adr)
        return cls(joint_damping=tuple(float(v) for v in model.dof_damping[adr]),
                   armature=tuple(float(v) for v in model.dof_armature[adr]),
                   frictionloss=tuple(float(v) for v in model.dof_frictionloss[adr]),
                   motor_strength=float(getattr(dyn, "motor_strength", 1.0)),
                   kp_scale=float(getattr(dyn, "kp_scale", 1.0)), kd_scale=float(getattr(dyn, "kd_scale", 1.0)),
                   mass=float(np.sum(model.body_mass)))

    @classmethod
    def from_loop(cls, loop: Any) -> KnownDynamics:
        """The dynamics of the simulated robot under ``loop`` (``loop.driver.sim``); the bundled model's when the
        loop drives no simulated robot whose dynamics can be read."""
        sim = getattr(getattr(loop, "driver", None), "sim", None)
        if sim is None or not all(hasattr(sim, a) for a in ("model", "map", "dynamics")):
            return cls()
        return cls.from_sim(sim)
