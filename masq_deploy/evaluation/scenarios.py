"""The scenario table: what each scenario runs, the trace it records, and the metrics that score it.

A scenario starts with the fake robot lying at rest, as a robot is powered on; the supervisor's STAND stands it
up, and ``duration_s`` of POLICY follow with the scenario's gait and velocity command. The trace holds the ground
truth beside what the robot side measured; the metrics score it. Recording and the rigs that run the scenarios
are in :mod:`masq_deploy.evaluation.scoring`, :mod:`~masq_deploy.evaluation.lockstep` and
:mod:`~masq_deploy.evaluation.hil`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

#: The fake robot's pose at rest before STAND stands it up, in every scenario unless told otherwise: lying, as a
#: robot is powered on. From lying the feet grip the floor as the legs unfold, so STAND leaves the joints off the
#: default pose; a policy must walk from there.
START_POSE = "lying"
#: Trunk height (m) below which the robot counts as fallen.
FALL_HEIGHT_M = 0.18
#: |roll| or |pitch| (rad) beyond which the robot counts as fallen.
FALL_TILT_RAD = 0.6
#: Seconds of walking left out of the contact-schedule score: the first steps from a standstill.
SCHEDULE_WARMUP_S = 1.0


@dataclasses.dataclass(kw_only=True)
class Push:
    """A push on the trunk during a scenario."""

    #: Time after POLICY entry (s).
    at_s: float
    #: Force in the world frame (N).
    force: tuple[float, float, float]
    #: How long it acts (s).
    duration_s: float


@dataclasses.dataclass(kw_only=True)
class Scenario:
    """One evaluation run and the metrics it is scored on."""

    name: str
    #: Gait name in the contract's gait table.
    gait: str = "trot"
    #: (vx, vy, wz) command (m/s, m/s, rad/s), body frame.
    command: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: Time in POLICY (s), after STAND.
    duration_s: float = 10.0
    pushes: tuple[Push, ...] = ()
    #: Metric names scored for this scenario, each a key of :data:`METRICS`.
    metrics: tuple[str, ...] = ("min_height", "max_tilt")
    #: Command ticks between the loop sending a command and the motors acting on it, in lockstep. Over DDS the
    #: link has a latency of its own, so the HIL table leaves such scenarios out.
    delay_ticks: int = 0


@dataclasses.dataclass(kw_only=True)
class Row:
    """One scored metric of one scenario."""

    scenario: str
    metric: str
    value: float
    #: The target as text, e.g. ">= 4.0".
    target: str
    passed: bool


@dataclasses.dataclass(kw_only=True)
class Trace:
    """What one run recorded over its POLICY phase, one row per ground-truth sample."""

    #: (T,) time since POLICY entry (s).
    time: np.ndarray
    #: (T, 3) trunk position (m), world frame.
    base_pos: np.ndarray
    #: (T, 3) roll, pitch and unwrapped yaw (rad).
    rpy: np.ndarray
    #: (T, 3) estimated body velocity (m/s), body frame, as the policy saw it.
    est_lin_vel: np.ndarray
    #: (T, 3) true body velocity (m/s), body frame.
    true_lin_vel: np.ndarray
    #: (T, 4) bool true foot contacts, the contract's leg order.
    contact: np.ndarray
    #: (T, 4) bool stance the gait clock expects, the contract's leg order.
    expected_stance: np.ndarray
    #: Wall-clock seconds the run took, STAND included.
    wall_s: float


Metric = Callable[[Trace, Scenario], tuple[float, str, bool]]
#: Metric name -> function (trace, scenario) -> (value, target text, passed).
METRICS: dict[str, Metric] = {}


def _metric(name: str) -> Callable[[Metric], Metric]:
    def deco(fn: Metric) -> Metric:
        METRICS[name] = fn
        return fn

    return deco


def is_down(height: Any, rpy: Any) -> Any:
    """The fall test: the trunk down to :data:`FALL_HEIGHT_M` or tilted to :data:`FALL_TILT_RAD` (roll or pitch).

    Args:
        height: Trunk height (m): one sample, or an array of them.
        rpy: Roll, pitch, yaw (rad): shape (3,), or (..., 3) beside ``height``.

    Returns:
        A bool per sample (a numpy bool for one sample).
    """
    tilt = np.abs(np.asarray(rpy, dtype=np.float64)[..., :2]).max(axis=-1)
    return (np.asarray(height) <= FALL_HEIGHT_M) | (tilt >= FALL_TILT_RAD)


def fall_time(trace: Trace) -> float | None:
    """Time (s) of the first sample that :func:`is_down`; None when none was."""
    hits = np.flatnonzero(is_down(trace.base_pos[:, 2], trace.rpy))
    return float(trace.time[hits[0]]) if len(hits) else None


def fell(trace: Trace) -> bool:
    """Whether the trunk ever got down to :data:`FALL_HEIGHT_M` or tilted to :data:`FALL_TILT_RAD` (roll or pitch)."""
    return fall_time(trace) is not None


@_metric("min_height")
def _min_height(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    low = float(trace.base_pos[:, 2].min())
    return low, f"> {FALL_HEIGHT_M} m (trunk, lowest)", low > FALL_HEIGHT_M


@_metric("max_tilt")
def _max_tilt(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    tilt = float(np.abs(trace.rpy[:, :2]).max())
    return tilt, f"< {FALL_TILT_RAD} rad (|roll|, |pitch|, largest)", tilt < FALL_TILT_RAD


def _displacement_body0(trace: Trace) -> np.ndarray:
    """(2,) trunk displacement over the run in the start heading's frame (forward, left) (m)."""
    d = trace.base_pos[-1, :2] - trace.base_pos[0, :2]
    yaw = trace.rpy[0, 2]
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


@_metric("forward_4m")
def _forward(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    fwd = float(_displacement_body0(trace)[0])
    return fwd, ">= 4.0 m", fwd >= 4.0 and not fell(trace)


@_metric("lateral_drift")
def _lateral(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    lat = float(abs(_displacement_body0(trace)[1]))
    return lat, "<= 0.5 m", lat <= 0.5


@_metric("drift")
def _drift(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    d = float(np.linalg.norm(trace.base_pos[-1, :2] - trace.base_pos[0, :2]))
    return d, "<= 0.2 m", d <= 0.2 and not fell(trace)


@_metric("heading")
def _heading(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    want = scenario.command[2] * scenario.duration_s
    got = float(trace.rpy[-1, 2] - trace.rpy[0, 2])
    lo, hi = sorted((0.75 * want, 1.25 * want))
    return got, f"{want:.2f} rad +- 25 %", lo <= got <= hi and not fell(trace)


@_metric("forward_info")
def _forward_info(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    fwd = float(_displacement_body0(trace)[0])
    want = scenario.command[0] * scenario.duration_s
    return fwd, f"> 0 m (commanded {want:.1f})", fwd > 0.0


@_metric("tracking")
def _tracking(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    """Distance along the one commanded axis (forward or left, start heading's frame) against the commanded."""
    axis = 0 if scenario.command[0] else 1
    got = float(_displacement_body0(trace)[axis])
    want = scenario.command[axis] * scenario.duration_s
    name = (("backward", "forward"), ("right", "left"))[axis][want > 0]
    passed = got * want > 0 and abs(got) >= 0.5 * abs(want) and not fell(trace)
    return got, f"{name} >= 50 % of {abs(want):.1f} m", passed


@_metric("schedule")
def _schedule(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    keep = trace.time >= SCHEDULE_WARMUP_S
    agree = float((trace.contact[keep] == trace.expected_stance[keep]).mean())
    return agree, ">= 0.80", agree >= 0.80


@_metric("vel_estimate")
def _velocity_error(trace: Trace, scenario: Scenario) -> tuple[float, str, bool]:
    keep = trace.time >= SCHEDULE_WARMUP_S
    err = float(np.abs(trace.est_lin_vel[keep, :2] - trace.true_lin_vel[keep, :2]).mean())
    return err, "<= 0.1 m/s (mean |estimate - truth|, x and y)", err <= 0.1


#: The standard scenario table.
_FALL = ("min_height", "max_tilt")
SCENARIOS: tuple[Scenario, ...] = (
    Scenario(name="trot_0.5", gait="trot", command=(0.5, 0.0, 0.0),
             metrics=("forward_4m", "lateral_drift", *_FALL, "vel_estimate")),
    Scenario(name="zero", gait="trot", command=(0.0, 0.0, 0.0), metrics=("drift", *_FALL)),
    Scenario(name="yaw_0.5", gait="trot", command=(0.0, 0.0, 0.5), metrics=("heading", *_FALL)),
    Scenario(name="trot_0.3", gait="trot", command=(0.3, 0.0, 0.0), metrics=(*_FALL, "schedule", "forward_info")),
    Scenario(name="pace_0.3", gait="pace", command=(0.3, 0.0, 0.0), metrics=(*_FALL, "forward_info")),
    Scenario(name="bound_0.3", gait="bound", command=(0.3, 0.0, 0.0), metrics=(*_FALL, "forward_info")),
    Scenario(name="pronk_0.3", gait="pronk", command=(0.3, 0.0, 0.0), metrics=(*_FALL, "forward_info")),
    Scenario(name="push_30N", gait="trot", command=(0.5, 0.0, 0.0),
             pushes=(Push(at_s=4.0, force=(0.0, 30.0, 0.0), duration_s=0.1),), metrics=(*_FALL, "lateral_drift")),
    # The edges of the trained command ranges, one axis at a time.
    Scenario(name="trot_0.8", gait="trot", command=(0.8, 0.0, 0.0), metrics=("tracking", *_FALL)),
    Scenario(name="trot_1.0", gait="trot", command=(1.0, 0.0, 0.0), metrics=("tracking", *_FALL)),
    Scenario(name="back_0.5", gait="trot", command=(-0.5, 0.0, 0.0), metrics=("tracking", *_FALL)),
    Scenario(name="left_0.3", gait="trot", command=(0.0, 0.3, 0.0), metrics=("tracking", *_FALL)),
    Scenario(name="right_0.3", gait="trot", command=(0.0, -0.3, 0.0), metrics=("tracking", *_FALL)),
    Scenario(name="yaw_1.0", gait="trot", command=(0.0, 0.0, 1.0), metrics=("heading", *_FALL)),
    Scenario(name="yaw_-1.0", gait="trot", command=(0.0, 0.0, -1.0), metrics=("heading", *_FALL)),
    # A fast trot with the motors 3 ticks (6 ms) behind, the most the training draws: a student that
    # walked trot_0.8 in lockstep but fell there with 2 ticks of latency fell in HIL as well.
    Scenario(name="trot_0.8_lag", gait="trot", command=(0.8, 0.0, 0.0), delay_ticks=3, metrics=("tracking", *_FALL)),
)
#: The scenarios the HIL table runs: those without an added latency.
HIL_SCENARIOS: tuple[Scenario, ...] = tuple(sc for sc in SCENARIOS if not sc.delay_ticks)


def score_scenario(trace: Trace, scenario: Scenario) -> list[Row]:
    """Score a trace on the scenario's metrics.

    Raises:
        ValueError: A metric name that is not in :data:`METRICS`.
    """
    rows = []
    for name in scenario.metrics:
        if name not in METRICS:
            raise ValueError(f"unknown metric {name!r}; known: {', '.join(sorted(METRICS))}")
        value, target, passed = METRICS[name](trace, scenario)
        rows.append(Row(scenario=scenario.name, metric=name, value=value, target=target, passed=passed))
    return rows


def format_table(rows: Sequence[Row], walls: dict[str, float] | None = None) -> str:
    """The rows as a fixed-width text table; a wall-time column when ``walls`` is given."""
    head = f"{'scenario':<11} {'metric':<15} {'value':>9}  {'target':<46} {'pass':<4}"
    if walls is not None:
        head += "  wall s"
    lines = [head, "-" * len(head)]
    last = None
    for r in rows:
        line = f"{r.scenario:<11} {r.metric:<15} {r.value:>9.3f}  {r.target:<46} {'yes' if r.passed else 'NO':<4}"
        if walls is not None:
            line += f"  {walls.get(r.scenario, float('nan')):6.2f}" if r.scenario != last else ""
        last = r.scenario
        lines.append(line)
    return "\n".join(lines)
