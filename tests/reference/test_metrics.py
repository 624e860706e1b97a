"""The scenario metrics on traces whose answers are known by construction."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from masq_deploy.evaluation.hil import _clip, evaluate_hil
from masq_deploy.evaluation.scenarios import HIL_SCENARIOS, METRICS, SCENARIOS, Scenario, Trace


def _trace(path: np.ndarray, yaw0: float = 0.0, height: float = 0.3) -> Trace:
    n = len(path)
    rpy = np.zeros((n, 3))
    rpy[:, 2] = yaw0
    pos = np.column_stack([path, np.full(n, height)])
    z3, z4 = np.zeros((n, 3)), np.zeros((n, 4), dtype=bool)
    return Trace(time=np.linspace(0.0, 10.0, n), base_pos=pos, rpy=rpy, est_lin_vel=z3, true_lin_vel=z3,
                 contact=z4, expected_stance=z4, wall_s=0.0)


def _line(d_world: tuple[float, float], n: int = 101) -> np.ndarray:
    return np.linspace(0.0, 1.0, n)[:, None] * np.asarray(d_world)[None, :]


@pytest.mark.parametrize(
    ("command", "yaw0", "moved", "passed", "target"),
    [
        ((0.3, 0.0, 0.0), 0.0, (2.0, 0.0), True, "forward >= 50 % of 3.0 m"),
        ((0.3, 0.0, 0.0), 0.0, (1.2, 0.0), False, "forward >= 50 % of 3.0 m"),
        ((-0.5, 0.0, 0.0), 0.0, (-4.0, 0.3), True, "backward >= 50 % of 5.0 m"),
        ((0.0, 0.3, 0.0), 0.0, (0.0, -2.0), False, "left >= 50 % of 3.0 m"),  # the wrong way
        # Facing +y, moving +x in the world is moving right of the start heading.
        ((0.0, -0.3, 0.0), math.pi / 2, (2.5, 0.0), True, "right >= 50 % of 3.0 m"),
    ],
)
def test_tracking_measures_along_the_commanded_axis_of_the_start_heading(
    command: tuple[float, float, float], yaw0: float, moved: tuple[float, float], passed: bool, target: str
) -> None:
    sc = Scenario(name="t", command=command, metrics=("tracking",))
    value, text, ok = METRICS["tracking"](_trace(_line(moved), yaw0), sc)
    axis = 0 if command[0] else 1
    c, s = math.cos(yaw0), math.sin(yaw0)
    along = (c * moved[0] + s * moved[1], -s * moved[0] + c * moved[1])[axis]
    assert value == pytest.approx(along) and ok is passed and text == target


def test_tracking_fails_a_run_that_fell_even_if_it_got_far() -> None:
    sc = Scenario(name="t", command=(0.3, 0.0, 0.0), metrics=("tracking",))
    tr = _trace(_line((3.0, 0.0)))
    tr.base_pos[50, 2] = 0.1  # the trunk down on the floor half way
    assert METRICS["tracking"](tr, sc)[2] is False


def test_the_hil_table_leaves_out_the_lockstep_latency_scenarios() -> None:
    lagged = [sc for sc in SCENARIOS if sc.delay_ticks]
    assert [sc.name for sc in lagged] == ["trot_0.8_lag"] and lagged[0].delay_ticks == 3
    assert [sc.name for sc in HIL_SCENARIOS] == [sc.name for sc in SCENARIOS if not sc.delay_ticks]
    with pytest.raises(ValueError, match="^trot_0.8_lag adds a latency in lockstep only; over DDS"):
        evaluate_hil("unused.onnx", lagged)
    # On the command line: one line, before anything starts.
    proc = subprocess.run([sys.executable, "-m", "masq_deploy.cli", "evaluate", "--hil", "--scenario", "trot_0.8_lag"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and proc.stderr.strip().count("\n") == 0, proc.stderr
    assert "--scenario: trot_0.8_lag adds a latency in lockstep only" in proc.stderr


def test_a_sessions_reason_stays_whole_in_the_hil_table_unless_it_is_long() -> None:
    trip = ("damping: state_timeout: no fresh LowState for 21.2 ms (limit 20 ms); "
            "this tick started 18.4 ms late")
    assert _clip(trip) == trip  # how late the loop's own tick was is the part that tells a host stall apart
    long = "RuntimeError: " + "x" * 400
    assert len(_clip(long)) == 160 and _clip(long).endswith("...") and _clip(long).startswith("RuntimeError: x")
