"""The gait report of one run: ``report.png`` and ``report.txt`` from the run's ``telemetry.rrd`` and run files.

The figure: the gait diagram (stance bars per leg, the gait schedule's expected stance above the measured
one, over the whole run and zoomed on a few cycles of the policy), foot forces, velocity command against the
estimate (and the fake robot's truth when recorded), and the loop's period error histogram; safety events are
marked on every time axis. The numbers: distance walked, velocity tracking error, contact-schedule
agreement, overruns, events.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from masq_deploy.errors import MasqDeployError, MissingDependencyError
from masq_deploy.telemetry import paths
from masq_deploy.telemetry.rerun_sink import FAULT_KINDS, RECORDING_NAME


class RecordingError(MasqDeployError, ValueError):
    """A recording that is missing or is not a rerun recording."""


@dataclasses.dataclass
class Series:
    """One scalar entity's rows, sorted by time.

    Attributes:
        t: (n,) time (s since the recording's first tick).
        tick: (n,) tick index (-1 where the row has none).
        values: (n, k) the k series.
        names: The series names (from the entity's static style), or empty.
    """

    t: np.ndarray
    tick: np.ndarray
    values: np.ndarray
    names: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class TextRow:
    """One text log row."""

    t: float
    level: str
    text: str


class Recording:
    """What a ``telemetry.rrd`` holds, as arrays per entity path (paths without the leading ``/``)."""

    def __init__(self) -> None:
        self.scalars: dict[str, Series] = {}
        self.texts: dict[str, list[TextRow]] = {}
        self.documents: dict[str, str] = {}
        self.values: dict[str, dict[str, Any]] = {}
        #: Rows logged over time per entity, whatever their kind (static rows not counted).
        self.rows: dict[str, int] = {}

    @classmethod
    def load(cls, path: str | Path) -> Recording:
        """Read every chunk of the file's first recording (a file cut short by a crash reads up to the cut).

        Raises:
            RecordingError: the file is missing or is not a rerun recording.
        """
        from rerun.chunk import RrdReader

        path = Path(path)
        if not path.is_file():
            raise RecordingError(f"{path}: no such recording")
        parts: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
        names: dict[str, list[str]] = {}
        texts: dict[str, list[TextRow]] = {}
        out = cls()
        try:
            with warnings.catch_warnings():
                # A recording still being written, or cut by a crash, has no footer; a whole-file scan is fine here.
                warnings.simplefilter("ignore")
                chunks = list(RrdReader(path).stream())
        except Exception as exc:
            raise RecordingError(f"{path}: not a readable rerun recording ({exc})") from None
        for ch in chunks:
            entity = ch.entity_path.lstrip("/")
            rb = ch.to_record_batch()
            cols = rb.schema.names
            if "SeriesLines:names" in cols:
                names[entity] = [str(n) for n in rb.column("SeriesLines:names")[0].as_py() or []]
            if "TextDocument:text" in cols:
                out.documents[entity] = rb.column("TextDocument:text")[0].as_py()[0]
            for c in cols:
                if c == paths.CLOCK_ORIGIN:
                    out.values.setdefault(entity, {})[c] = rb.column(c)[0].as_py()[0]
            n = rb.num_rows
            if not ch.is_static:
                out.rows[entity] = out.rows.get(entity, 0) + n
            t = _seconds(rb, paths.TIME, n)
            tick = rb.column(paths.TICK).to_numpy(zero_copy_only=False) if paths.TICK in cols else np.full(n, -1)
            if "Scalars:scalars" in cols:
                parts.setdefault(entity, []).append((t, np.asarray(tick, dtype=np.int64), _matrix(rb, n)))
            if "TextLog:text" in cols:
                text = rb.column("TextLog:text").to_pylist()
                level = rb.column("TextLog:level").to_pylist() if "TextLog:level" in cols else [None] * n
                rows = texts.setdefault(entity, [])
                for i in range(n):
                    rows.append(TextRow(float(t[i]), (level[i] or ["INFO"])[0], text[i][0]))
        for entity, chunks_of in parts.items():
            t = np.concatenate([p[0] for p in chunks_of])
            order = np.argsort(t, kind="stable")
            out.scalars[entity] = Series(
                t[order],
                np.concatenate([p[1] for p in chunks_of])[order],
                np.concatenate([p[2] for p in chunks_of])[order],
                names.get(entity, []),
            )
        for entity, rows in texts.items():
            out.texts[entity] = sorted(rows, key=lambda r: r.t)
        return out

    def series(self, path: str) -> Series | None:
        """The scalar entity at ``path``, or None if the recording has none."""
        return self.scalars.get(path)

    def legs(self) -> list[str]:
        """Leg names that have measured contact, front-left first."""
        found = [p.split("/")[2] for p in self.scalars if p.startswith(paths.LEGS_ROOT) and p.endswith("/measured")]
        return paths.display_order(found)


def _seconds(rb: Any, name: str, n: int) -> np.ndarray:
    if name not in rb.schema.names:
        return np.zeros(n)
    col = rb.column(name).to_numpy(zero_copy_only=False)
    return col.astype("timedelta64[ns]").astype(np.int64) / 1e9


def _matrix(rb: Any, n: int) -> np.ndarray:
    col = rb.column("Scalars:scalars")
    flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
    width = len(flat) // n if n else 0
    if width * n != len(flat):  # rows of unequal width: pad with NaN
        rows = col.to_pylist()
        width = max(len(r) for r in rows)
        return np.array([list(r) + [math.nan] * (width - len(r)) for r in rows], dtype=np.float64)
    return flat.reshape(n, width)


# ---- analysis ----------------------------------------------------------------------------------------
@dataclasses.dataclass
class Analysis:
    """Numbers and curves of one run (times in s on the recording's timeline)."""

    legs: list[str]
    duration_s: float
    ticks: int
    modes: list[tuple[float, float, str]]
    policy_s: float
    agreement: dict[str, float] | None
    agreement_all: float | None
    distance_m: float | None
    displacement_m: float | None
    distance_source: str
    tracking_error_est: float | None
    tracking_error_true: float | None
    period_error_us: np.ndarray
    period_us: float
    late_ticks: int
    overruns: int | None
    timing: dict
    summary: dict
    events: list[tuple[float, str, str]]
    event_counts: dict[str, int]
    has_truth: bool


def _mode_spans(rec: Recording, end: float) -> list[tuple[float, float, str]]:
    rows = rec.texts.get(paths.MODE, [])
    spans = []
    for i, r in enumerate(rows):
        stop = rows[i + 1].t if i + 1 < len(rows) else end
        spans.append((r.t, stop, r.text.split()[0] if r.text else "?"))
    return spans


#: Times on the two sides of a comparison may differ by the nanosecond rounding of each timeline entry.
_EPS_S = 1e-6


def _in_modes(t: np.ndarray, spans: list[tuple[float, float, str]], mode: str) -> np.ndarray:
    mask = np.zeros(len(t), dtype=bool)
    for a, b, m in spans:
        if m == mode:
            mask |= (t >= a - _EPS_S) & (t < b - _EPS_S)
    return mask


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _events(run_dir: Path, rec: Recording) -> list[tuple[float, str, str]]:
    """(t, kind, reason) from events.jsonl placed on the recording's timeline, else the recording's own log."""
    origin = rec.values.get(paths.RUN_INFO, {}).get(paths.CLOCK_ORIGIN)
    path = run_dir / "events.jsonl"
    if origin is not None and path.is_file():
        out = []
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                e = json.loads(line)
                out.append((float(e["t"]) - origin, str(e["kind"]), str(e["reason"])))
            except (ValueError, KeyError):
                continue
        return out
    out = []
    for r in rec.texts.get(paths.EVENTS, []):
        kind, _, reason = r.text.partition(": ")
        out.append((r.t, kind, reason))
    return out


def analyze(run_dir: str | Path, rec: Recording | None = None) -> Analysis:
    """Compute the report's numbers for a run directory (its ``telemetry.rrd`` unless ``rec`` is given).

    Raises:
        RecordingError: the recording is missing, unreadable or holds no foot contacts.
    """
    run_dir = Path(run_dir)
    rec = rec or Recording.load(run_dir / RECORDING_NAME)
    legs = rec.legs()
    if not legs:
        raise RecordingError(f"{run_dir / RECORDING_NAME}: no foot contact series in the recording")
    meas = {leg: rec.scalars[paths.contact_measured(leg)] for leg in legs}
    exp = {leg: rec.scalars.get(paths.contact_expected(leg)) for leg in legs}
    t = meas[legs[0]].t
    end = float(t[-1]) if len(t) else 0.0
    modes = _mode_spans(rec, end)
    policy = _in_modes(t, modes, "POLICY")
    period_us = 0.0
    pe = rec.series(paths.TIMING_PERIOD_ERROR)
    if len(t) > 1:
        period_us = float(np.median(np.diff(t))) * 1e6

    agreement = None
    agreement_all = None
    if policy.any() and all(exp[leg] is not None for leg in legs):
        agreement = {}
        hits = total = 0
        for leg in legs:
            m, e = meas[leg], exp[leg]
            n = min(len(m.t), len(e.t))
            mask = _in_modes(m.t[:n], modes, "POLICY")
            same = (m.values[:n, 0] > 0.5) == (e.values[:n, 0] > 0.5)
            agreement[leg] = 100.0 * float(same[mask].mean()) if mask.any() else math.nan
            hits += int(same[mask].sum())
            total += int(mask.sum())
        agreement_all = 100.0 * hits / total if total else None

    truth_pos = rec.series(paths.BODY_POSITION_TRUE)
    truth_vel = rec.series(paths.BODY_VELOCITY_TRUE)
    has_truth = truth_pos is not None and len(truth_pos.t) > 1
    distance = displacement = None
    source = "none recorded"
    if has_truth:
        xy = truth_pos.values[:, :2]
        distance = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
        displacement = float(np.linalg.norm(xy[-1] - xy[0]))
        source = "true position (fake robot ground truth)"
    else:
        vel, ori = rec.series(paths.BODY_VELOCITY_ESTIMATED), rec.series(paths.BODY_ORIENTATION)
        if vel is not None and ori is not None and len(vel.t) > 1:
            n = min(len(vel.t), len(ori.t))
            yaw = ori.values[:n, 2]
            dt = np.diff(vel.t[:n], prepend=vel.t[0])
            vx, vy = vel.values[:n, 0], vel.values[:n, 1]
            step = np.stack([np.cos(yaw) * vx - np.sin(yaw) * vy, np.sin(yaw) * vx + np.cos(yaw) * vy], axis=1)
            step *= dt[:, None]
            distance = float(np.linalg.norm(step, axis=1).sum())
            displacement = float(np.linalg.norm(step.sum(axis=0)))
            source = "integrated estimated velocity (no ground truth recorded)"

    track_est = track_true = None
    cmd, vel = rec.series(paths.COMMAND_LINEAR), rec.series(paths.BODY_VELOCITY_ESTIMATED)
    if cmd is not None and vel is not None:
        n = min(len(cmd.t), len(vel.t))
        mask = _in_modes(cmd.t[:n], modes, "POLICY")
        if mask.any():
            err = np.linalg.norm(cmd.values[:n, :2] - vel.values[:n, :2], axis=1)
            track_est = float(err[mask].mean())
            if truth_vel is not None and len(truth_vel.t) > 1:
                tt = cmd.t[:n][mask]
                inside = (tt >= truth_vel.t[0]) & (tt <= truth_vel.t[-1])
                if inside.any():
                    tv = np.stack([np.interp(tt, truth_vel.t, truth_vel.values[:, i]) for i in range(2)], axis=1)
                    e = np.linalg.norm(cmd.values[:n, :2][mask] - tv, axis=1)
                    track_true = float(e[inside].mean())

    errors = pe.values[:, 0] if pe is not None else np.zeros(0)
    timing = _read_json(run_dir / "timing.json") or {}
    summary = _read_json(run_dir / "summary.json") or {}
    overruns = timing.get("overruns")
    if overruns is None:
        stats = rec.series(paths.TIMING_STATS)
        if stats is not None and stats.values.shape[1] >= 4:
            overruns = int(stats.values[-1, 3])
    events = _events(run_dir, rec)
    counts = dict(summary.get("events") or {})
    if not counts:
        for _, kind, _ in events:
            counts[kind] = counts.get(kind, 0) + 1
    return Analysis(
        legs=legs,
        duration_s=end,
        ticks=len(t),
        modes=modes,
        policy_s=float(sum(b - a for a, b, m in modes if m == "POLICY")),
        agreement=agreement,
        agreement_all=agreement_all,
        distance_m=distance,
        displacement_m=displacement,
        distance_source=source,
        tracking_error_est=track_est,
        tracking_error_true=track_true,
        period_error_us=errors,
        period_us=period_us,
        late_ticks=int((errors >= period_us).sum()) if period_us else 0,
        overruns=overruns,
        timing=timing,
        summary=summary,
        events=events,
        event_counts=counts,
        has_truth=has_truth,
    )


def _fmt(v: float | None, unit: str, digits: int = 3) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f} {unit}".rstrip()


def format_text(a: Analysis, run_dir: Path) -> str:
    """The report's numbers as text."""
    lines = [f"gait report: {run_dir}", ""]
    s = a.summary
    if s:
        lines.append(f"ended: {s.get('reason', '?')} (exit {s.get('exit_code', '?')}, mode {s.get('final_mode', '?')})")
    lines += [
        f"duration: {a.duration_s:.2f} s recorded, {a.ticks} ticks; POLICY {a.policy_s:.2f} s",
        "modes: " + ", ".join(f"{m} {a0:.2f}-{b:.2f} s" for a0, b, m in a.modes),
        "",
        f"distance: {_fmt(a.distance_m, 'm')} path, {_fmt(a.displacement_m, 'm')} net, from {a.distance_source}",
        f"velocity tracking error (mean |cmd - v| in xy, POLICY): {_fmt(a.tracking_error_est, 'm/s')} vs estimate, "
        f"{_fmt(a.tracking_error_true, 'm/s')} vs truth",
    ]
    if a.agreement is not None:
        per_leg = ", ".join(f"{leg} {v:.1f} %" for leg, v in a.agreement.items())
        lines.append(f"contact-schedule agreement (POLICY): {_fmt(a.agreement_all, '%', 1)} ({per_leg})")
    else:
        lines.append("contact-schedule agreement: n/a (no POLICY ticks with a gait schedule)")
    pe = a.period_error_us
    if len(pe):
        p50, p99 = np.percentile(pe, [50, 99])
        lines.append(
            f"period error per tick: p50 {p50:.1f} us, p99 {p99:.1f} us, max {pe.max():.1f} us; "
            f"ticks started a period or more late: {a.late_ticks}"
        )
    t = a.timing
    if t:
        over = f"{t.get('overruns', '?')} ({t.get('overrun_pct', '?')} %)"
        lines.append(f"loop: {t.get('ticks', '?')} ticks, overruns {over}")
    elif a.overruns is not None:
        lines.append(f"loop overruns: {a.overruns}")
    counts = ", ".join(f"{k} {v}" for k, v in sorted(a.event_counts.items())) or "none"
    lines += ["", f"events: {counts}"]
    for t0, kind, reason in a.events:
        if kind != "transition":
            lines.append(f"  {t0:8.3f} s  {kind}: {reason}")
    return "\n".join(lines) + "\n"


# ---- the figure -------------------------------------------------------------------------------------
_MODE_COLORS = {"PASSIVE": "#d9d9d9", "STAND": "#c6dbef", "POLICY": "#c7e9c0", "SIT": "#fdd0a2", "DAMPING": "#fcae91"}


def _runs(t: np.ndarray, on: np.ndarray, dt: float) -> list[tuple[float, float]]:
    """(start, width) of each run of True in ``on``."""
    if not len(t):
        return []
    edges = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return [(float(t[a]), float(t[b] - t[a] + dt)) for a, b in zip(starts, stops, strict=True)]


def _mark_events(ax: Any, a: Analysis) -> None:
    for t0, kind, _ in a.events:
        if kind == "transition":
            ax.axvline(t0, color="0.45", lw=0.6, ls=":")
        elif kind in FAULT_KINDS:
            ax.axvline(t0, color="#cb181d", lw=1.4)
        elif kind in ("overrun", "resync", "operator_lost", "refused"):
            ax.axvline(t0, color="#fd8d3c", lw=0.9, ls="--")


def _gait(ax: Any, rec: Recording, a: Analysis, window: tuple[float, float] | None) -> None:
    dt = a.period_us * 1e-6 or 0.002
    for i, leg in enumerate(reversed(a.legs)):
        m = rec.scalars[paths.contact_measured(leg)]
        e = rec.scalars.get(paths.contact_expected(leg))
        if e is not None:
            on = (e.values[:, 0] > 0.5) & _in_modes(e.t, a.modes, "POLICY")
            ax.broken_barh(_runs(e.t, on, dt), (i + 0.05, 0.4), facecolors="#9ecae1",
                           label="expected" if i == 0 else None)
        ax.broken_barh(_runs(m.t, m.values[:, 0] > 0.5, dt), (i - 0.45, 0.4), facecolors="#08306b",
                       label="measured" if i == 0 else None)
    ax.set_yticks(range(len(a.legs)), list(reversed(a.legs)))
    ax.set_ylim(-0.55, len(a.legs) - 0.45)
    if window is not None:
        ax.set_xlim(*window)
    ax.set_xlabel("time (s)")


def render(
    run_dir: str | Path, out_png: str | Path | None = None, rec: Recording | None = None
) -> tuple[Path, Analysis]:
    """Draw ``report.png`` for a run directory.

    Returns:
        The PNG's path and the analysis it shows.

    Raises:
        MissingDependencyError: matplotlib is not installed.
        RecordingError: the recording is missing or unusable.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise MissingDependencyError(
            "the report needs matplotlib: pip install 'masq-deploy[report]' (or pip install matplotlib)"
        ) from None
    run_dir = Path(run_dir)
    rec = rec or Recording.load(run_dir / RECORDING_NAME)
    a = analyze(run_dir, rec)
    out_png = Path(out_png) if out_png is not None else run_dir / "report.png"

    fig = plt.figure(figsize=(15, 17), dpi=90)
    grid = fig.add_gridspec(7, 3, height_ratios=[0.35, 2.2, 2.2, 1.8, 1.8, 1.8, 0.1], hspace=0.55, wspace=0.25,
                         top=0.955, bottom=0.03, left=0.06, right=0.98)
    fig.suptitle(f"masq-deploy gait report: {run_dir.name}", fontsize=15, y=0.985)

    ax_mode = fig.add_subplot(grid[0, :])
    for a0, b, m in a.modes:
        ax_mode.broken_barh([(a0, max(b - a0, 1e-3))], (0, 1), facecolors=_MODE_COLORS.get(m, "#eeeeee"))
        if b - a0 > 0.04 * max(a.duration_s, 1e-3):
            ax_mode.text((a0 + b) / 2, 0.5, m, ha="center", va="center", fontsize=9)
    ax_mode.set_xlim(0, max(a.duration_s, 1e-3))
    ax_mode.set_yticks([])
    ax_mode.set_title("supervisor mode (red lines: faults, orange: warnings, dotted: transitions)", fontsize=10)
    _mark_events(ax_mode, a)

    ax_gait = fig.add_subplot(grid[1, :], sharex=ax_mode)
    _gait(ax_gait, rec, a, None)
    _mark_events(ax_gait, a)
    ax_gait.set_title("gait diagram, whole run: expected stance (light, upper) vs measured contact (dark, lower)",
                      fontsize=11)
    ax_gait.legend(loc="upper right", fontsize=8)

    ax_zoom = fig.add_subplot(grid[2, :])
    window = _zoom_window(a)
    _gait(ax_zoom, rec, a, window)
    _mark_events(ax_zoom, a)
    agree = f", agreement {a.agreement_all:.1f} %" if a.agreement_all is not None else ""
    ax_zoom.set_title(f"gait diagram, {window[1] - window[0]:.1f} s of POLICY{agree}", fontsize=11)

    ax_force = fig.add_subplot(grid[3, :], sharex=ax_mode)
    for leg in a.legs:
        f = rec.series(paths.foot_force(leg))
        if f is not None:
            ax_force.plot(f.t, f.values[:, 0], lw=0.8, label=leg)
    _mark_events(ax_force, a)
    ax_force.set_ylabel("foot force")
    ax_force.set_title("foot forces", fontsize=11)
    ax_force.legend(loc="upper right", fontsize=8, ncol=4)

    _velocity_axes(fig, grid, rec, a)

    ax_hist = fig.add_subplot(grid[5, 0:2])
    ax_text = fig.add_subplot(grid[5, 2])
    pe = a.period_error_us
    if len(pe):
        top = max(float(pe.max()), 1.0)
        ax_hist.hist(pe, bins=np.linspace(0.0, top, 80), color="#6baed6", log=True)
        p99 = float(np.percentile(pe, 99))
        ax_hist.axvline(p99, color="k", lw=1, ls="--", label=f"p99 {p99:.0f} us")
        if a.period_us and top >= a.period_us:
            ax_hist.axvline(a.period_us, color="#cb181d", lw=1, label=f"one period ({a.period_us:.0f} us)")
        ax_hist.legend(fontsize=8)
    ax_hist.set_xlabel("period error per tick (us)")
    ax_hist.set_ylabel("ticks")
    ax_hist.set_title("loop timing", fontsize=11)
    ax_text.axis("off")
    ax_text.text(0.0, 1.0, _panel_text(a), va="top", ha="left", family="monospace", fontsize=8.5, wrap=True)

    fig.savefig(out_png, bbox_inches="tight")
    plt.close(fig)
    return out_png, a


def _zoom_window(a: Analysis, seconds: float = 2.0) -> tuple[float, float]:
    """A window of ``seconds`` in the middle of the longest POLICY span (or of the run)."""
    spans = [(b - a0, a0, b) for a0, b, m in a.modes if m == "POLICY"]
    a0, b = (max(spans)[1:] if spans else (0.0, a.duration_s))
    mid = 0.5 * (a0 + b)
    half = 0.5 * min(seconds, max(b - a0, 1e-3))
    return mid - half, mid + half


def _velocity_axes(fig: Any, grid: Any, rec: Recording, a: Analysis) -> None:
    cmd, yaw_cmd = rec.series(paths.COMMAND_LINEAR), rec.series(paths.COMMAND_YAW_RATE)
    est, gyro = rec.series(paths.BODY_VELOCITY_ESTIMATED), rec.series(paths.BODY_ANGULAR_VELOCITY)
    true = rec.series(paths.BODY_VELOCITY_TRUE)
    panels = [("vx (m/s)", cmd, 0, est, 0, true), ("vy (m/s)", cmd, 1, est, 1, true), ("wz (rad/s)", yaw_cmd, 0, gyro,
                                                                                         2, None)]
    first = None
    for i, (label, c, ci, e, ei, tr) in enumerate(panels):
        ax = fig.add_subplot(grid[4, i], sharex=first) if first is not None else fig.add_subplot(grid[4, i])
        first = first or ax
        # Truth wide and pale underneath, so an estimate that tracks it stays visible on top.
        if tr is not None:
            ax.plot(tr.t, tr.values[:, ei], lw=2.8, color="#31a354", alpha=0.45, label="true")
        if e is not None:
            ax.plot(e.t, e.values[:, ei], lw=0.8, color="#3182bd", label="estimate" if ei < 2 else "gyro")
        if c is not None:
            ax.step(c.t, c.values[:, ci], where="post", lw=1.6, color="k", label="command")
        _mark_events(ax, a)
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("time (s)")
        ax.legend(fontsize=7, loc="upper left")


def _panel_text(a: Analysis) -> str:
    def num(v: float | None, unit: str, d: int = 2) -> str:
        return "n/a" if v is None else f"{v:.{d}f} {unit}"

    lines = [
        f"distance   {num(a.distance_m, 'm')}",
        f"  ({'truth' if a.has_truth else 'integrated estimate'})",
        f"net        {num(a.displacement_m, 'm')}",
        f"track err  {num(a.tracking_error_est, 'm/s', 3)} (est)",
        f"           {num(a.tracking_error_true, 'm/s', 3)} (true)",
        f"agreement  {num(a.agreement_all, '%', 1)}",
    ]
    if a.agreement:
        lines.append("  " + " ".join(f"{k} {v:.0f}" for k, v in a.agreement.items()))
    if len(a.period_error_us):
        lines.append(f"p99 error  {np.percentile(a.period_error_us, 99):.0f} us")
    lines.append(f"overruns   {a.overruns if a.overruns is not None else 'n/a'}")
    faults = {k: v for k, v in a.event_counts.items() if k in FAULT_KINDS}
    lines.append("faults     " + (", ".join(f"{k} {v}" for k, v in faults.items()) or "none"))
    if a.summary:
        lines.append(f"ended      {a.summary.get('final_mode', '?')}")
    return "\n".join(lines)


def write_report(run_dir: str | Path) -> tuple[Path, Path, Analysis]:
    """Write ``report.png`` and ``report.txt`` into the run directory; returns both paths and the analysis."""
    run_dir = Path(run_dir)
    png, a = render(run_dir)
    txt = run_dir / "report.txt"
    txt.write_text(format_text(a, run_dir), encoding="utf-8")
    return png, txt, a
