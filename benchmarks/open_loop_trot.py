"""An open-loop trot of the fake robot's feet, for benchmarks that need realistic states without a policy.

The diagonal pairs swing in turn at 2.5 Hz; the stride grows to 0.4 m/s over the first second, and a swinging foot
lifts 8 cm. ``estimator_cost.py`` and ``supervisor_cost.py`` record their states from it.
"""

from __future__ import annotations

import numpy as np

#: Step frequency (Hz), each leg's phase offset, the speed the stride grows to (m/s) and the swing height (m).
FREQUENCY_HZ = 2.5
OFFSETS = (0.0, 0.5, 0.5, 0.0)
SPEED = 0.4
LIFT_M = 0.08


def trot_feet(feet0: np.ndarray, t: float) -> np.ndarray:
    """Foot positions (4, 3) in the body frame at time ``t`` (s) of the trot, from the standing ones ``feet0``."""
    feet = feet0.copy()
    half = 0.25 * SPEED * min(t, 1.0) / FREQUENCY_HZ
    for leg, offset in enumerate(OFFSETS):
        phase = (FREQUENCY_HZ * t + offset) % 1.0
        if phase < 0.5:
            feet[leg, 0] += half * (1.0 - 4.0 * phase)
        else:
            s = 2.0 * phase - 1.0
            feet[leg, 0] += half * (2.0 * s - 1.0)
            feet[leg, 2] += LIFT_M * np.sin(np.pi * s)
    return feet
