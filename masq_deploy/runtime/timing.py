"""Per-tick timing of the control loop: period error, compute time per section, overruns."""

from __future__ import annotations

import json

import numpy as np

SECTIONS = ("read", "estimate", "policy", "safety", "write", "telemetry")


class LoopTiming:
    """Preallocated ring buffers of per-tick timings (s).

    One row per tick holds the period error, the compute time and each section's share; :attr:`period_error`,
    :attr:`compute` and :attr:`sections` are column views of it. The loop hands a whole row over in
    :meth:`record` (one call per tick); :meth:`begin`, :meth:`section` and :meth:`end` fill it piece by piece.

    Args:
        period: The nominal tick period (s).
        capacity: Ticks kept for the percentiles (older ones are overwritten; counts stay exact).
    """

    def __init__(self, period: float, capacity: int = 1 << 17) -> None:
        self.period = period
        self.capacity = capacity
        self._rows = np.zeros((capacity, 2 + len(SECTIONS)))
        self.period_error = self._rows[:, 0]
        self.compute = self._rows[:, 1]
        self.sections = {name: self._rows[:, 2 + j] for j, name in enumerate(SECTIONS)}
        self._column = {name: 2 + j for j, name in enumerate(SECTIONS)}
        self.ticks = 0
        self.overruns = 0
        self._i = 0

    def record(self, deadline: float, start: float, end: float, compute: float, sections: tuple[float, ...]) -> bool:
        """One whole tick: it started at ``start`` for ``deadline`` and its work was done at ``end`` (the loop's
        clock), having cost ``compute`` seconds of wall time, split into ``sections`` (:data:`SECTIONS` order).
        Returns True when it overran (finished past the next deadline)."""
        self._i = i = self.ticks % self.capacity
        self._rows[i] = (start - deadline, compute, *sections)
        self.ticks += 1
        over = end > deadline + self.period
        if over:
            self.overruns += 1
        return over

    def begin(self, deadline: float, start: float) -> None:
        """A tick started at ``start`` for ``deadline``."""
        self._i = self.ticks % self.capacity
        row = self._rows[self._i]
        row[:] = 0.0
        row[0] = start - deadline

    def section(self, name: str, seconds: float) -> None:
        """Add ``seconds`` of compute to a section of the current tick."""
        self._rows[self._i, self._column[name]] += seconds

    def end(self, deadline: float, start: float, end: float, compute: float | None = None) -> bool:
        """The tick's work is done at ``end`` (the loop's clock); returns True when it overran (finished past the
        next deadline). ``compute`` is the tick's cost on the wall clock (s), when the loop's clock is another."""
        self.compute[self._i] = end - start if compute is None else compute
        self.ticks += 1
        over = end > deadline + self.period
        if over:
            self.overruns += 1
        return over

    def _valid(self, arr: np.ndarray) -> np.ndarray:
        return arr[: min(self.ticks, self.capacity)]

    def summary(self) -> dict:
        """p50/p99/max of the period error and of every section (microseconds), and the overrun count."""

        def stats(arr: np.ndarray) -> dict:
            a = self._valid(arr)
            if a.size == 0:
                return {"p50_us": 0.0, "p99_us": 0.0, "max_us": 0.0}
            p50, p99 = np.percentile(a, [50, 99])
            return {"p50_us": round(p50 * 1e6, 1), "p99_us": round(p99 * 1e6, 1), "max_us": round(a.max() * 1e6, 1)}

        return {
            "ticks": self.ticks,
            "period_us": round(self.period * 1e6, 1),
            "overruns": self.overruns,
            "overrun_pct": round(100.0 * self.overruns / max(self.ticks, 1), 3),
            "period_error": stats(np.abs(self.period_error)),
            "compute": stats(self.compute),
            "sections": {name: stats(arr) for name, arr in self.sections.items()},
        }

    @staticmethod
    def format_dict(s: dict) -> str:
        """A summary dict (from :meth:`summary`) as a few readable lines."""
        if not s:
            return "no ticks ran"
        pe, c = s["period_error"], s["compute"]
        lines = [
            f"ticks {s['ticks']} at {1e6 / s['period_us']:.0f} Hz, overruns {s['overruns']} ({s['overrun_pct']} %)",
            f"period error  p50 {pe['p50_us']:8.1f} us  p99 {pe['p99_us']:8.1f} us  max {pe['max_us']:8.1f} us",
            f"compute       p50 {c['p50_us']:8.1f} us  p99 {c['p99_us']:8.1f} us  max {c['max_us']:8.1f} us",
        ]
        for name, v in s["sections"].items():
            lines.append(
                f"  {name:11s} p50 {v['p50_us']:8.1f} us  p99 {v['p99_us']:8.1f} us  max {v['max_us']:8.1f} us"
            )
        if "wire_codec" in s:
            lines.append(f"wire codec    {s['wire_codec']}")
        if "estimator_update" in s:
            lines.append(f"estimator     {s['estimator_update']}")
        if "safety_limits" in s:
            lines.append(f"limits        {s['safety_limits']}")
        if "states" in s:
            st = s["states"]
            lines.append(f"states        {st['used']} used, {st['late']} after a missed sample ({st['unseen']} samples "
                         f"unseen), {st['imu_skipped']} with a non-finite IMU skipped")
        if "policy" in s:
            po = s["policy"]
            where = "on its own thread, actions one tick after the observation" if po["thread"] else "inline"
            lines.append(f"policy        {po['steps']} steps {where}; {po['late_steps']} late (by {po['late_ticks']} "
                         f"ticks in all), {po.get('skipped_steps', 0)} skipped behind a late one")
            if "thread_step_us" in po:
                t = po["thread_step_us"]
                lines.append(f"  on its thread p50 {t['p50']:8.1f} us  p99 {t['p99']:8.1f} us  max {t['max']:8.1f} us")
        return "\n".join(lines)

    def to_json(self) -> str:
        """The summary as JSON."""
        return json.dumps(self.summary(), indent=2)
