"""Body state estimation for the policy: gravity direction, angular and linear velocity, foot contacts.

The Go2 does not measure its linear velocity, so what the policy sees is estimated here every command tick
(500 Hz), on the robot and in the MuJoCo fake alike:

- Contacts: foot force with hysteresis, so a reading hovering near one threshold cannot chatter (thresholds one per
  foot, as ``masq-deploy calibrate contacts`` measures them on a Go2 whose sensors report raw counts). A foot whose
  sensor is off by config, or found dead while walking, takes its contact from the gait schedule gated by foot height
  instead (:mod:`~masq_deploy.runtime.contact_estimate`); the switch is a supervisor event.
- Leg odometry: a stance foot does not move on the ground, so each stance leg gives the trunk velocity
  ``v = -(J dq + omega x p_foot) + omega_calf x (r n)``, where the last term accounts for the foot sphere rolling
  on its contact point (``r`` the sphere radius, ``n`` the world up direction, ``omega_calf`` the calf's angular
  velocity). Legs are averaged with a weight that ramps from 0 to 1 after touchdown, because a foot that has
  just landed is still sliding and ringing.
- A Kalman filter fuses that with the IMU: the state is the world-frame velocity of the IMU point and the
  accelerometer bias; the prediction integrates the accelerometer rotated to the world minus gravity, the
  correction is the leg odometry moved to the IMU point. With no leg in stance the filter only predicts.

Process and measurement noise are isotropic, so the 6-state covariance is a 2x2 block (velocity, bias) times
the 3x3 identity in any frame: the filter runs on four floats and costs no matrix inverse.

The update below is the reference. Where the package was built with a C compiler, the same update runs compiled
(``_estimate.c``, one call per tick on the estimator's own buffers) and gives the same bits; see
:mod:`masq_deploy.native`.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from typing import Protocol

import numpy as np

from masq_deploy import native
from masq_deploy.config import EstimatorConfig, RobotConfig
from masq_deploy.drivers.base import STATE_FLOAT_SLICES, RobotState
from masq_deploy.runtime.contact_estimate import DeadSensorWatch, GaitSchedule, ScheduleContacts
from masq_deploy.runtime.kinematics import Go2Kinematics, LegGeometry


@dataclasses.dataclass
class BodyEstimate:
    """What the estimator knows after one update. Every array is owned by the estimator and overwritten in place
    by the next :meth:`StateEstimator.update`: copy what must outlive a tick.

    Attributes:
        projected_gravity: (3,) unit gravity direction in the body frame ((0, 0, -1) when level).
        base_ang_vel: (3,) body angular velocity (rad/s), body frame (the gyro).
        base_lin_vel: (3,) trunk origin velocity (m/s), body frame: leg odometry fused with the IMU.
        contacts: (4,) bool, SDK leg order: foot force with hysteresis (the gait schedule for a sensorless foot).
        foot_pos: (4, 3) foot sphere centres (m), body frame, SDK leg order.
        stance_weight: (4,) weight of each leg in the odometry, 0..1 (0 in swing and right after touchdown).
        leg_lin_vel: (3,) weighted leg-odometry velocity of the trunk origin (m/s), body frame, before fusion;
            holds its last value while no leg is weighted.
        acc_bias: (3,) estimated accelerometer bias (m/s^2), body frame.
        lin_vel_std: Std of the velocity estimate per axis (m/s).
    """

    projected_gravity: np.ndarray = dataclasses.field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))
    base_ang_vel: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    base_lin_vel: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    contacts: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(4, dtype=bool))
    foot_pos: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((4, 3)))
    stance_weight: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(4))
    leg_lin_vel: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    acc_bias: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    lin_vel_std: float = 0.0


class Estimator(Protocol):
    """What the control loop needs of a state estimator (:class:`StateEstimator`, or a test's stand-in)."""

    #: Updates made, updates after a missed sample, samples never seen, states skipped for a non-finite IMU.
    updates: int
    late: int
    unseen: int
    skipped: int

    def update(self, state: RobotState) -> BodyEstimate:
        """The estimate after one new state."""


def projected_gravity(quat: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Gravity's direction in the body frame: ``R(quat)^T (0, 0, -1)``.

    Args:
        quat: (4,) body orientation (w, x, y, z); need not be exactly unit.
        out: Optional (3,) destination.

    Returns:
        (3,) unit vector; (0, 0, -1) when level.
    """
    w, x, y, z = (float(v) for v in quat)
    n = w * w + x * x + y * y + z * z
    s = 2.0 / n if n > 0.0 else 0.0
    if out is None:
        out = np.empty(3)
    # The third row of the rotation matrix, negated.
    out[0] = -s * (x * z - w * y)
    out[1] = -s * (y * z + w * x)
    out[2] = -(1.0 - s * (x * x + y * y))
    return out


#: Most command periods one update integrates over (20 ms at 500 Hz); a longer gap counts this many.
MAX_SPAN = 10

_ESTIMATE_NAME = "masq_deploy.runtime._estimate"
#: The compiled update's module (built from ``_estimate.c`` at install), or None where the Python update runs.
_ESTIMATE = native.load(_ESTIMATE_NAME)
#: Float64 values in a RobotState's buffer (``RobotState.f``).
STATE_FLOAT_LEN = RobotState().f.size


def describe_update() -> str:
    """Which estimator update runs by default, in words (for run summaries and benchmark reports)."""
    return native.describe(_ESTIMATE, _ESTIMATE_NAME)


class StateEstimator:
    """Estimates what the policy observes about the trunk, once per new state (every command tick).

    Call :meth:`update` with each new state (the robot sends one every ``dt``). An update spans as many periods as
    the state's :attr:`~masq_deploy.drivers.base.RobotState.seq` advanced since the last one: when the loop's tick
    missed a sample (two arrived in one tick, only the newest kept), the IMU is integrated over both periods, not
    one. Such updates are counted in :attr:`late`, the samples not seen in :attr:`unseen`. A state whose IMU values
    are not finite is skipped (counted in :attr:`skipped`); one with non-finite joints or forces is not used to
    correct the velocity.

    Args:
        robot: The robot config; its leg names give the legs' order and sides.
        dt: Update period (s): the command tick.
        config: Filter parameters; defaults when omitted.
        geometry: Leg dimensions; the Go2's when omitted.
        compiled: Run the compiled update (True: it must be there), the Python one (False), or the compiled one
            where it was built (None, the default; see :mod:`masq_deploy.native`). Both give the same bits.
    """

    def __init__(
        self,
        robot: RobotConfig,
        *,
        dt: float = 0.002,
        config: EstimatorConfig | None = None,
        geometry: LegGeometry | None = None,
        compiled: bool | None = None,
    ) -> None:
        if not dt > 0.0:
            raise ValueError(f"StateEstimator: dt must be > 0 s, got {dt}")
        self.config = config if config is not None else EstimatorConfig()
        self.dt = float(dt)
        #: Leg kinematics of the latest update (positions, foot velocities, Jacobians).
        self.kin = Go2Kinematics(geometry, robot.robot.legs)
        cfg = self.config
        self._r_foot = self.kin.geometry.foot_radius
        self._imu = tuple(float(v) for v in cfg.imu_pos)
        self._delay_ticks = cfg.touchdown_delay_s / self.dt
        self._inv_ramp = 1.0 / max(cfg.touchdown_ramp_s / self.dt, 1.0)
        # Discrete process noise per tick: velocity from accelerometer noise, bias from its random walk.
        self._qv = (cfg.acc_noise_std * self.dt) ** 2
        self._qb = cfg.acc_bias_walk**2 * self.dt
        self._r_leg = cfg.leg_vel_std**2
        # The estimate's float vectors are views of one buffer: stance_weight first (written as soon as known, the
        # odometry's product reads it), then the other five, written with one pack of floats at the end of an update.
        self._out = np.zeros(19)
        out = self._out
        #: The estimate, overwritten by every update; foot_pos is a view of the kinematics' foot positions.
        self.estimate = BodyEstimate(stance_weight=out[0:4], projected_gravity=out[4:7], base_ang_vel=out[7:10],
                                     base_lin_vel=out[10:13], acc_bias=out[13:16], leg_lin_vel=out[16:19],
                                     foot_pos=self.kin.pos)
        self._out_view = memoryview(out)
        self._contacts_view = memoryview(self.estimate.contacts)
        self._pack_out = struct.Struct("15d").pack_into
        on, off = cfg.thresholds()
        self._on, self._off = tuple(float(v) for v in on), tuple(float(v) for v in off)
        self._legs = tuple(robot.robot.legs)
        #: (4,) bool, SDK order: the feet whose contact comes from the gait schedule, not the sensor (every foot with
        #: ``foot_sensors = "off"``; with "auto" those found dead). Never cleared within a run.
        self.sensorless = np.full(4, cfg.foot_sensors == "off")
        self._any_sensorless = bool(self.sensorless.any())
        self._fallback = ScheduleContacts(cfg)
        self._watch = DeadSensorWatch(cfg, self.dt) if cfg.foot_sensors == "auto" else None
        #: The gait schedule of the loop this estimator is bound to (:meth:`bind`), or None.
        self.schedule: GaitSchedule | None = None
        self._sup = None
        self._stance_ticks = (0.0, 0.0, 0.0, 0.0)
        self._leg_flat = self.kin.leg_state.reshape(-1)
        # The compiled update (runtime/_estimate.c) on this estimator's own buffers, or None for the Python one.
        self._core = self._make_core(robot, compiled)
        #: Ticks skipped because the IMU sample was not finite (since construction).
        self.skipped = 0
        #: Updates made (since construction); those that came more than one sample after the last, and the samples
        #: between them that the estimator never saw.
        self.updates = 0
        self.late = 0
        self.unseen = 0
        self.reset()

    def _make_core(self, robot: RobotConfig, compiled: bool | None) -> object | None:
        """The compiled update on this estimator's buffers, as ``compiled`` asks (see :meth:`__init__`)."""
        mod = native.pick(_ESTIMATE, _ESTIMATE_NAME, compiled, "StateEstimator", "the compiled update is not there")
        if mod is None:
            return None
        cfg = self.config
        consts = (self.dt, cfg.gravity, self._qv, self._qb, self._r_leg, cfg.acc_bias_max, self._r_foot, *self._imu,
                  self._delay_ticks, self._inv_ramp, *self._on, *self._off,
                  *(v for leg in self.kin.leg_constants for v in leg))
        offsets = tuple(STATE_FLOAT_SLICES[name].start for name in ("q", "dq", "quat", "gyro", "acc", "foot_force"))
        #: The compiled update's own state (see _estimate.c): last contacts, stance ticks, velocity, covariance; and
        #: where in it the covariance's two diagonal terms are, which a reset sets.
        self._mem = np.zeros(mod.MEM)
        self._mem_diag = (mod.MEM_PVV, mod.MEM_PBB)
        return mod.Core(consts, offsets, STATE_FLOAT_LEN, self._mem, self._out, self.estimate.contacts,
                              self.kin.buffer)

    @property
    def compiled(self) -> bool:
        """Whether the compiled update runs (else the Python one)."""
        return self._core is not None

    def describe(self) -> str:
        """Which update this estimator runs, in words (for run summaries and benchmark reports)."""
        return native.describe_choice(self._core is not None, _ESTIMATE, _ESTIMATE_NAME)

    def bind(self, loop: object) -> None:
        """Follow a control loop's gait schedule (for contacts without sensors) and record where contacts come from
        as its supervisor's events; :class:`~masq_deploy.runtime.loop.ControlLoop` calls it."""
        self._sup = loop.sup  # type: ignore[attr-defined]
        if getattr(loop, "policy", None) is not None:
            self.schedule = self._fallback.schedule = GaitSchedule(loop, self.dt)
        if self.sensorless.all():
            self._sup.note("contacts_from_schedule", 'foot_sensors = "off": every foot\'s contact comes from the gait '
                           "schedule and the legs' kinematics")

    def _sensors_dead(self, found: np.ndarray, force: np.ndarray) -> None:
        """Take the feet ``found`` off their sensors for the rest of the run, and say so (rare: allocation is fine)."""
        self.sensorless |= found
        self._any_sensorless = True
        feet = [f"{self._legs[i]} (reads {force[i]:g})" for i in np.flatnonzero(found)]
        if self._sup is not None:
            its = "its contact comes" if len(feet) == 1 else "their contacts come"
            self._sup.note("foot_sensor_dead", f"foot force of {', '.join(feet)} unchanged for "
                           f"{self.config.dead_sensor_s:g} s of walking through swing and stance: {its} from the gait "
                           "schedule from now on")

    def reset(self) -> None:
        """Forget everything: zero velocity and bias, no contacts, initial uncertainty. Feet found dead stay so."""
        cfg = self.config
        e = self.estimate
        e.projected_gravity[:] = (0.0, 0.0, -1.0)
        e.base_ang_vel[:] = 0.0
        e.base_lin_vel[:] = 0.0
        e.contacts[:] = False
        e.foot_pos[:] = 0.0
        e.stance_weight[:] = 0.0
        e.leg_lin_vel[:] = 0.0
        e.acc_bias[:] = 0.0
        # Per foot: ticks in contact since touchdown; the contacts and stance weights last written to the estimate
        # (an update writes them only when they change).
        self._stance_ticks = (0.0, 0.0, 0.0, 0.0)
        self._contacts = (False, False, False, False)
        self._weights = (0.0, 0.0, 0.0, 0.0)
        # World-frame velocity of the IMU point (m/s) and body-frame accelerometer bias (m/s^2).
        self._v = (0.0, 0.0, 0.0)
        self._b = (0.0, 0.0, 0.0)
        # The leg odometry's last reading (leg_lin_vel).
        self._leg_vel = (0.0, 0.0, 0.0)
        # Per-axis covariance of (velocity, bias): [[pvv, pvb], [pvb, pbb]].
        self._pvv = cfg.init_vel_std**2
        self._pvb = 0.0
        self._pbb = cfg.init_bias_std**2
        e.lin_vel_std = math.sqrt(self._pvv)
        self._seq: int | None = None
        if self._core is not None:
            m = self._mem
            m[:] = 0.0
            m[self._mem_diag[0]], m[self._mem_diag[1]] = self._pvv, self._pbb

    def update(self, state: RobotState) -> BodyEstimate:
        """Advance the estimate to a new state: by one period, or by every period since the last update.

        Args:
            state: The latest robot state (SDK order, SI units; foot force in the unit of the thresholds).

        Returns:
            :attr:`estimate`, updated in place.
        """
        if self._core is not None:
            return self._update_compiled(state)
        cfg = self.config
        e = self.estimate
        # Every small vector is handled as Python floats: a numpy call costs more than the arithmetic on them. The
        # per-foot steps are written out for the four feet, which is cheaper than a loop or a comprehension.
        w, x, y, z = state.quat.tolist()
        wx, wy, wz = state.gyro.tolist()
        ax, ay, az = state.acc.tolist()
        if not math.isfinite(w + x + y + z + wx + wy + wz + ax + ay + az):
            # A corrupt IMU sample would stay in the integrated velocity for good: skip the tick instead.
            self.skipped += 1
            return e
        span = self._span(state.seq)
        self._count(state.seq)
        dt = self.dt * span

        # Body -> world rotation from the quaternion (normalised on the way: the wire carries float32).
        n = w * w + x * x + y * y + z * z
        s = 2.0 / n if n > 0.0 else 0.0
        r00, r01, r02 = 1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)
        r10, r11, r12 = s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x)
        r20, r21, r22 = s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y)
        ix, iy, iz = self._imu
        # omega x p_imu: the IMU point's velocity relative to the trunk origin.
        ox, oy, oz = wy * iz - wz * iy, wz * ix - wx * iz, wx * iy - wy * ix

        # Contacts with hysteresis: in above the on threshold, out below the off threshold (NaN: out).
        f = state.foot_force
        f0, f1, f2, f3 = f.tolist()
        on0, on1, on2, on3 = self._on
        off0, off1, off2, off3 = self._off
        last = c0, c1, c2, c3 = self._contacts
        c0 = f0 > on0 or (f0 >= off0 and c0)
        c1 = f1 > on1 or (f1 >= off1 and c1)
        c2 = f2 > on2 or (f2 >= off2 and c2)
        c3 = f3 > on3 or (f3 >= off3 and c3)
        kin = self.kin
        kin.update(state.q, state.dq)
        if self._watch is not None and self.schedule is not None:
            self._watch_feet(f, span)
        if self._any_sensorless:
            # The gait schedule (gated by height and torque) for the feet without a working sensor.
            fb = self._fallback.contact_list(kin.pos, (r20, r21, r22), state.tau_est, span)
            sensor = (c0, c1, c2, c3)
            c0, c1, c2, c3 = (b if off else c for b, c, off in zip(fb, sensor, self.sensorless.tolist(), strict=True))
        contacts = c0, c1, c2, c3
        if contacts != last:
            self._contacts = contacts
            mc = self._contacts_view
            mc[0], mc[1], mc[2], mc[3] = contacts

        # Stance weight: ticks in contact (0 in swing), 0 until touchdown_delay_s, then a ramp to 1.
        t0, t1, t2, t3 = self._stance_ticks
        t0 = (t0 + span) * c0
        t1 = (t1 + span) * c1
        t2 = (t2 + span) * c2
        t3 = (t3 + span) * c3
        self._stance_ticks = (t0, t1, t2, t3)
        d, k = self._delay_ticks, self._inv_ramp
        w0 = (t0 - d) * k
        w1 = (t1 - d) * k
        w2 = (t2 - d) * k
        w3 = (t3 - d) * k
        w0 = 0.0 if w0 < 0.0 else 1.0 if w0 > 1.0 else w0
        w1 = 0.0 if w1 < 0.0 else 1.0 if w1 > 1.0 else w1
        w2 = 0.0 if w2 < 0.0 else 1.0 if w2 > 1.0 else w2
        w3 = 0.0 if w3 < 0.0 else 1.0 if w3 > 1.0 else w3
        weights = w0, w1, w2, w3
        if weights != self._weights:
            self._weights = weights
            mw = self._out_view
            mw[0], mw[1], mw[2], mw[3] = weights

        # Prediction: v += (R (acc - bias) - g) dt at the IMU point.
        bx, by, bz = self._b
        ax -= bx
        ay -= by
        az -= bz
        vx, vy, vz = self._v
        vx += (r00 * ax + r01 * ay + r02 * az) * dt
        vy += (r10 * ax + r11 * ay + r12 * az) * dt
        vz += (r20 * ax + r21 * ay + r22 * az - cfg.gravity) * dt
        pvv, pvb, pbb = self._pvv, self._pvb, self._pbb
        # One accelerometer sample stands for every period of the span: its noise grows with the span, squared.
        pvv += dt * (dt * pbb - 2.0 * pvb) + self._qv * (span * span)
        pvb -= dt * pbb
        pbb += self._qb * span

        w_sum = w0 + w1 + w2 + w3
        if w_sum > 0.0:
            # The leg reading is linear in per-leg terms, so weight-sum positions, foot velocities and calf rates
            # across the legs first and finish on 3-vectors:
            #   v_origin = -(sum w J dq + omega x sum w p - (sum w omega_c) x (r n)) / sum w,
            # omega_c = omega + calf rate relative to the trunk, n = the world's up in the body frame.
            # Summed leg by leg in this order, not by a BLAS product, whose order (and fused multiply-adds) depends
            # on the machine: this way every machine, and the compiled update, gets the same bits.
            ls = self._leg_flat.tolist()
            px, py, pz, fx, fy, fz, cx, cy, cz = sums = [
                w0 * a + w1 * b + w2 * c + w3 * d
                for a, b, c, d in zip(ls[0:9], ls[9:18], ls[18:27], ls[27:36], strict=True)]
            # A corrupt joint sample (NaN) must not reach the filter state either.
            finite = math.isfinite(sum(sums))
        else:
            finite = False
        if finite:
            cx += w_sum * wx
            cy += w_sum * wy
            cz += w_sum * wz
            r = self._r_foot
            nx, ny, nz = r * r20, r * r21, r * r22
            inv = 1.0 / w_sum
            leg_x = -(fx + wy * pz - wz * py - (cy * nz - cz * ny)) * inv
            leg_y = -(fy + wz * px - wx * pz - (cz * nx - cx * nz)) * inv
            leg_z = -(fz + wx * py - wy * px - (cx * ny - cy * nx)) * inv
            # Correction with the leg reading moved to the IMU point and turned into the world frame.
            lx, ly, lz = leg_x + ox, leg_y + oy, leg_z + oz
            dx = r00 * lx + r01 * ly + r02 * lz - vx
            dy = r10 * lx + r11 * ly + r12 * lz - vy
            dz = r20 * lx + r21 * ly + r22 * lz - vz
            s_inn = pvv + self._r_leg * inv
            kv = pvv / s_inn
            kb = pvb / s_inn
            vx += kv * dx
            vy += kv * dy
            vz += kv * dz
            # The bias lives in the body frame: turn the world innovation back, then clamp it to +-acc_bias_max.
            lim = cfg.acc_bias_max
            bx += kb * (r00 * dx + r10 * dy + r20 * dz)
            by += kb * (r01 * dx + r11 * dy + r21 * dz)
            bz += kb * (r02 * dx + r12 * dy + r22 * dz)
            bx = lim if bx > lim else -lim if bx < -lim else bx
            by = lim if by > lim else -lim if by < -lim else by
            bz = lim if bz > lim else -lim if bz < -lim else bz
            pbb -= kb * pvb
            pvb *= 1.0 - kv
            pvv *= 1.0 - kv
            self._leg_vel = (leg_x, leg_y, leg_z)
        self._v = (vx, vy, vz)
        self._b = (bx, by, bz)
        self._pvv, self._pvb, self._pbb = pvv, pvb, pbb
        e.lin_vel_std = math.sqrt(pvv)

        # Output: gravity, the gyro, the trunk origin's body-frame velocity R^T v_imu - omega x p_imu, the bias and
        # the leg reading (its last value while no leg is weighted).
        leg_x, leg_y, leg_z = self._leg_vel
        self._pack_out(self._out, 32, -r20, -r21, -r22, wx, wy, wz, r00 * vx + r10 * vy + r20 * vz - ox,
                       r01 * vx + r11 * vy + r21 * vz - oy, r02 * vx + r12 * vy + r22 * vz - oz, bx, by, bz,
                       leg_x, leg_y, leg_z)
        return e

    def _span(self, seq: int) -> int:
        """Periods the update of sample ``seq`` integrates over: one, or more where the loop missed samples (a skipped
        sample's period included). A sequence that went back (a new driver) counts one, and a long gap no more than
        MAX_SPAN, past which the newest sample says little about the periods before it."""
        span = 1 if self._seq is None else seq - self._seq
        return 1 if span < 1 else MAX_SPAN if span > MAX_SPAN else span

    def _count(self, seq: int) -> None:
        """Count the update of sample ``seq`` (once its IMU sample was found finite) and the samples missed before
        it."""
        if self._seq is not None and (missed := seq - self._seq - 1) > 0:
            self.late += 1
            self.unseen += missed
        self._seq = seq
        self.updates += 1

    def _watch_feet(self, force: np.ndarray, span: int) -> None:
        """The dead-sensor watch's look at this update's readings; feet it finds dead go on the schedule."""
        found = self._watch.update(force, self.schedule, span)
        if found is not None:
            self._sensors_dead(found, force)

    def _update_compiled(self, state: RobotState) -> BodyEstimate:
        """:meth:`update` by the compiled core: the same steps, in the same order, to the bit."""
        e, core = self.estimate, self._core
        span = self._span(state.seq)
        watch = self._watch is not None and self.schedule is not None
        if not watch and not self._any_sensorless:
            std = core.step(state.f, span)
            if std < 0.0:
                self.skipped += 1
                return e
        else:
            up = core.begin(state.f)
            if up is None:
                self.skipped += 1
                return e
            if watch:
                self._watch_feet(state.foot_force, span)
            override = None
            if self._any_sensorless:
                fb = self._fallback.contact_list(self.kin.pos, up, state.tau_est, span)
                override = [b if off else None for b, off in zip(fb, self.sensorless.tolist(), strict=True)]
            std = core.finish(state.f, span, override)
        self._count(state.seq)
        e.lin_vel_std = std
        return e
