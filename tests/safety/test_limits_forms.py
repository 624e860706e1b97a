"""Every form of the supervisor's per-tick limits against the same limits written with np.clip: the array methods,
the one pass on Python floats, and the one pass into a command, compiled (safety/_limits.c) and through the Python
one. All must give the same bits and the same flags, NaN and infinite values and zero gains included."""

from __future__ import annotations

import numpy as np
import pytest

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.base import JointCommand
from masq_deploy.safety import limits
from masq_deploy.safety.limits import TargetLimiter

ROBOT = load_robot_config("go2")


def _random_joints(rng: np.random.Generator, scale: float) -> np.ndarray:
    """12 values with NaN, +-Inf and zeros sprinkled in."""
    x = rng.normal(0.0, scale, 12)
    pick = rng.random(12)
    x[pick < 0.03] = np.nan
    x[(pick >= 0.03) & (pick < 0.06)] = np.inf
    x[(pick >= 0.06) & (pick < 0.08)] = -np.inf
    x[(pick >= 0.08) & (pick < 0.1)] = 0.0
    return x



def test_every_form_of_the_limits_gives_the_same_bits_and_clamps_like_np_clip() -> None:
    lim = TargetLimiter(ROBOT)
    compiled, python = TargetLimiter(ROBOT, compiled=True), TargetLimiter(ROBOT, compiled=False)
    assert compiled.compiled and not python.compiled
    rng = np.random.default_rng(3)
    step = ROBOT.safety.max_target_step
    with np.errstate(all="ignore"):
        for k in range(3000):
            q_des, q_prev, q, dq = (_random_joints(rng, s) for s in (2.0, 2.0, 2.0, 10.0))
            kp, kd = np.abs(_random_joints(rng, 60.0)), np.abs(_random_joints(rng, 3.0))
            kp[rng.random(12) < 0.2] = 0.0
            # The array methods, against the same limits written with np.clip.
            ref = np.clip(q_des, lim.pos_lo, lim.pos_hi)
            hit = [(q_des < lim.pos_lo) | (q_des > lim.pos_hi)]
            ref = q_prev + np.clip(ref - q_prev, -step, step)
            hit.append(np.abs(np.clip(q_des, lim.pos_lo, lim.pos_hi) - q_prev) > step)
            tau = kp * (ref - q) - kd * dq
            hit.append(np.abs(tau) > lim.tau_max)
            stiff = hit[2] & (kp > 0)
            tau_c = np.clip(tau, -lim.tau_max, lim.tau_max)
            ref[stiff] = q[stiff] + (tau_c[stiff] + kd[stiff] * dq[stiff]) / kp[stiff]
            got = q_des.copy()
            masks = [lim.clamp_position(got).copy(), lim.rate_limit(got, q_prev).copy(),
                     lim.clamp_torque(got, q, dq, kp, kd).copy()]
            assert got.tobytes() == ref.tobytes(), k
            for mask, want in zip(masks, hit, strict=True):
                np.testing.assert_array_equal(mask, want)
            # The one pass on Python floats: the same bits and flags (with and without a previous target).
            out, *flags = lim.apply(q_des.tolist(), q_prev.tolist(), q.tolist(), dq.tolist(), kp.tolist(),
                                    kd.tolist())
            assert np.array(out).tobytes() == ref.tobytes() and flags == [bool(m.any()) for m in hit], k
            plain = q_des.copy()
            lim.clamp_position(plain)
            lim.clamp_torque(plain, q, dq, kp, kd)
            out, _, rated, _ = lim.apply(q_des.tolist(), None, q.tolist(), dq.tolist(), kp.tolist(), kd.tolist())
            assert np.array(out).tobytes() == plain.tobytes() and not rated, k
            # Into a command, compiled and through apply(): the same bits again, in cmd.q and in the reference.
            for limiter in (compiled, python):
                cmd = JointCommand(kp=kp, kd=kd, dq=np.ones(12), tau=np.ones(12))
                prev = q_prev.copy()
                flags = limiter.command(cmd, q_des, prev, True, q, dq)
                assert cmd.q.tobytes() == prev.tobytes() == ref.tobytes(), (k, limiter.compiled)
                assert flags == sum(bit for bit, m in zip((1, 2, 4), hit, strict=True) if m.any()), k
                assert not cmd.dq.any() and not cmd.tau.any() and cmd.kp.tobytes() == kp.tobytes()
                prev = np.full(12, np.nan)  # not read without a previous target
                limiter.command(cmd, q_des, prev, False, q, dq)
                assert cmd.q.tobytes() == prev.tobytes() == plain.tobytes(), (k, limiter.compiled)
            assert lim.fast_joints(dq.tolist()) == np.flatnonzero(lim.velocity_exceeded(dq)).tolist()


def test_the_compiled_command_refuses_what_does_not_fit() -> None:
    lim = TargetLimiter(ROBOT, compiled=True)
    cmd, z = JointCommand(), np.zeros(12)
    with pytest.raises(ValueError, match="target must be 12 float64 values"):
        lim.command(cmd, np.zeros(11), z.copy(), True, z, z)
    with pytest.raises(ValueError, match="target must be 12 float64 values"):
        lim.command(cmd, np.zeros(12, dtype=np.float32), z.copy(), True, z, z)
    with pytest.raises(ValueError, match="prev must be 12 float64 values"):
        lim.command(cmd, z, np.zeros(13), True, z, z)


def test_compiled_true_where_it_is_not_built_says_so(monkeypatch) -> None:
    monkeypatch.setattr(limits, "_LIMITS", None)
    with pytest.raises(RuntimeError, match=r"compiled=True\): the compiled limits are not there"):
        TargetLimiter(ROBOT, compiled=True)
    assert not TargetLimiter(ROBOT).compiled
