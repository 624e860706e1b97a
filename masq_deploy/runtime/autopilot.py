"""Unattended runs: stand up, walk by a constant command or a timed profile, stop, sit down, finish.

When the time is up in POLICY the velocity command goes to zero and the policy walks to a halt for
``stop_s`` before SIT: sitting down from a fast trot throws the robot over its own momentum.

A command profile is a TOML file of segments run in order once the policy is active::

    [[segment]]
    duration = 3.0          # s
    gait = "trot"           # optional: keeps the previous gait when absent
    velocity = [0.5, 0.0, 0.0]  # vx (m/s), vy (m/s), wz (rad/s)
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from masq_deploy.config_schema import check, from_dict, read_toml
from masq_deploy.runtime.operator import OperatorInput
from masq_deploy.safety.supervisor import Mode, Supervisor


@dataclasses.dataclass(kw_only=True)
class Segment:
    """One piece of a command profile."""

    duration: float = dataclasses.field(metadata={"min": 0.0})
    velocity: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0], metadata={"length": 3})
    gait: str | None = None


@dataclasses.dataclass(kw_only=True)
class CommandProfile:
    """Timed command segments."""

    segment: list[Segment]

    def __post_init__(self) -> None:
        check(len(self.segment) > 0, "segment", "at least one [[segment]]")

    @property
    def duration(self) -> float:
        """Total length (s)."""
        return sum(s.duration for s in self.segment)

    def at(self, t: float) -> Segment | None:
        """The segment active ``t`` seconds into the profile (None once it is over)."""
        for seg in self.segment:
            if t < seg.duration:
                return seg
            t -= seg.duration
        return None

    def gaits(self) -> set[str]:
        """Every gait the profile names."""
        return {s.gait for s in self.segment if s.gait}


def load_profile(path: str | Path) -> CommandProfile:
    """Load and validate a command profile file."""
    return from_dict(CommandProfile, read_toml(path), str(path))


class AutoPilot:
    """Drives the operator input through stand -> policy -> (profile) -> sit -> done.

    Args:
        op: Where the commands go.
        supervisor: Read for its mode; requests go through ``op``.
        duration_s: Run length from the start (s); then SIT. None: until the profile ends (or forever).
        use_policy: Enter POLICY after standing (False: just stand, then sit).
        velocity: Constant (vx, vy, wz) command while walking.
        gait: Gait to select when walking starts.
        profile: Timed segments, overriding ``velocity``/``gait`` while they last.
        stop_s: Time (s) the policy gets at zero velocity to come to a halt before SIT.
    """

    def __init__(
        self,
        op: OperatorInput,
        supervisor: Supervisor,
        *,
        duration_s: float | None,
        use_policy: bool = True,
        velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
        gait: str | None = None,
        profile: CommandProfile | None = None,
        stop_s: float = 1.0,
    ) -> None:
        self.op, self.sup = op, supervisor
        self.duration_s = duration_s
        self.use_policy = use_policy
        self.velocity = velocity
        self.gait = gait
        self.profile = profile
        self.stop_s = stop_s
        self.phase = "start"
        self.done = False
        self._t0: float | None = None
        self._t_walk: float | None = None
        self._t_stop: float | None = None

    def _time_up(self, now: float) -> bool:
        if self.duration_s is not None and now - self._t0 >= self.duration_s:
            return True
        return self.profile is not None and self._t_walk is not None and now - self._t_walk >= self.profile.duration

    def step(self, now: float) -> None:
        """Call once per tick, after the supervisor's tick."""
        if self._t0 is None:
            self._t0 = now
        mode = self.sup.mode
        if mode is Mode.DAMPING and self.phase != "start":
            self.phase, self.done = "fault", True
            return
        if self.phase == "start":
            self.op.request("stand", "auto: stand up")
            self.phase = "standing"
        elif self.phase == "standing":
            if mode is Mode.STAND and self.sup.interpolation_done():
                if self.use_policy:
                    # The policy's first step already runs on the profile's first segment.
                    first = self.profile.at(0.0) if self.profile is not None else None
                    gait = first.gait if first is not None and first.gait else self.gait
                    if gait:
                        self.op.set_gait(gait)
                    self.op.set_velocity(*(first.velocity if first is not None else self.velocity))
                    self.op.request("policy", "auto: stood up")
                    self.phase = "walking"
                    self._t_walk = now
                elif self._time_up(now):
                    self._sit()
        elif self.phase == "walking":
            if self.profile is not None:
                seg = self.profile.at(now - self._t_walk)
                if seg is not None:
                    self.op.set_velocity(*seg.velocity)
                    if seg.gait:
                        self.op.set_gait(seg.gait)
            if self._time_up(now):
                self.op.set_velocity(0.0, 0.0, 0.0)
                self.phase, self._t_stop = "stopping", now
        elif self.phase == "stopping":
            self.op.set_velocity(0.0, 0.0, 0.0)
            if mode is not Mode.POLICY or now - self._t_stop >= self.stop_s:
                self._sit()
        elif self.phase == "sitting" and mode is Mode.PASSIVE:
            self.phase, self.done = "finished", True

    def _sit(self) -> None:
        self.op.request("sit", "auto: run time is up")
        self.phase = "sitting"
