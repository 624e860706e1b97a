"""``masq-deploy view --remote``: a robot's zenoh telemetry into a local rerun viewer or recording.

The entities are those of the recording the robot writes (:mod:`masq_deploy.telemetry.paths`), at the
link's rate (~50 Hz state) rather than every tick, so a remote view and a run's ``.rrd`` line up in one
viewer.
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

from masq_deploy.errors import MasqDeployError
from masq_deploy.remote.link_config import LinkConfig, open_session
from masq_deploy.remote.operator_link import TelemetryListener
from masq_deploy.remote.tls import add_tls_arguments, tls_from_args
from masq_deploy.telemetry import paths
from masq_deploy.telemetry.rerun_sink import LOOPBACK, grpc_url, rerun_executable, viewer_env

log = logging.getLogger(__name__)

#: Leg names of ``telemetry/state`` arrays, in their order (the SDK's).
LEGS = ("FR", "FL", "RR", "RL")

#: A viewer still running after this long has started (s); one without a display exits sooner.
_VIEWER_START_S = 1.0
#: Longest wait for the last data to reach the viewer or the file at the end (s).
_FLUSH_TIMEOUT_S = 5.0


class RerunFeed:
    """Logs telemetry messages to one rerun recording stream.

    Args:
        rec: The recording (already connected to a viewer or a file).
    """

    def __init__(self, rec: Any) -> None:
        import rerun as rr  # rerun loads only where a remote view is opened

        self.rr, self.paths, self.rec = rr, paths, rec
        self._t0: float | None = None
        self._mode: tuple[str, str] | None = None
        # Protects the time cursor: state and event callbacks may come from different zenoh threads, and
        # set_time followed by log must not interleave.
        self._lock = threading.Lock()
        #: State messages logged.
        self.states = 0
        self._static()

    def _static(self) -> None:
        rr, p, rec = self.rr, self.paths, self.rec
        for entity, names in (
            (p.BODY_VELOCITY_ESTIMATED, list(p.VELOCITY)),
            (p.BODY_ORIENTATION, list(p.RPY)),
            (p.COMMAND_LINEAR, ["vx", "vy"]),
            (p.COMMAND_YAW_RATE, ["wz"]),
        ):
            rec.log(entity, rr.SeriesLines(names=names), static=True)
        try:
            from masq_deploy.telemetry import blueprint  # imports rerun

            rec.send_blueprint(blueprint.build(LEGS, period_s=0.02))
        except Exception:  # the layout is a convenience; the data matters
            log.warning("no blueprint sent; the viewer picks its own layout", exc_info=True)

    def _at(self, t: float, tick: int | None = None) -> None:
        if self._t0 is None:
            self._t0 = t
        self.rec.set_time(self.paths.TIME, duration=max(0.0, t - self._t0))
        if tick is not None:
            self.rec.set_time(self.paths.TICK, sequence=tick)

    def state(self, msg: dict) -> None:
        """One ``telemetry/state`` message."""
        rr, p, rec = self.rr, self.paths, self.rec

        def vals(key: str) -> list[float]:
            return [float("nan") if v is None else v for v in msg[key]]

        vel, cmd, contact, stance, force = vals("vel"), vals("cmd"), vals("contact"), vals("stance"), vals("force")
        with self._lock:
            self._at(msg["t"], msg["tick"])
            rec.log(p.BODY_VELOCITY_ESTIMATED, rr.Scalars(vel))
            rec.log(p.BODY_ORIENTATION, rr.Scalars(vals("rpy")))
            rec.log(p.COMMAND_LINEAR, rr.Scalars(cmd[:2]))
            rec.log(p.COMMAND_YAW_RATE, rr.Scalars(cmd[2:]))
            for i, leg in enumerate(LEGS):
                rec.log(p.foot_force(leg), rr.Scalars([force[i]]))
                rec.log(p.contact_measured(leg), rr.Scalars([contact[i]]))
                rec.log(p.contact_expected(leg), rr.Scalars([stance[i]]))
            mode = (msg["mode"], msg["gait"])
            if mode != self._mode:
                self._mode = mode
                rec.log(p.MODE, rr.TextLog(f"{mode[0]} ({mode[1] or 'no gait'})", level="INFO"))
            self.states += 1

    def event(self, msg: dict) -> None:
        """One ``telemetry/event`` message."""
        level = "INFO" if msg["kind"] == "transition" else "WARN"
        with self._lock:
            self._at(msg["t"])
            self.rec.log(
                self.paths.EVENTS, self.rr.TextLog(f"[{msg['mode']}] {msg['kind']}: {msg['reason']}", level=level)
            )

    def summary(self, msg: dict) -> None:
        """The ``telemetry/summary`` at the end of the run."""
        with self._lock:
            self.rec.log(self.paths.TIMING_SUMMARY, self.rr.TextLog(json.dumps(msg["summary"], indent=1)[:20000]))


def add_view_remote_arguments(p: argparse.ArgumentParser) -> None:
    """The flags :func:`view_remote` reads besides ``--remote`` (for the ``view`` verb to add)."""
    g = p.add_argument_group("remote view (with --remote)")
    g.add_argument("--robot-id", default="go2", metavar="ID", help="the robot to view: keys masq/ID/... (default go2)")
    g.add_argument(
        "--zenoh-credentials",
        type=Path,
        default=None,
        metavar="FILE",
        help="file of user:password lines for zenoh authentication",
    )
    add_tls_arguments(g)
    g.add_argument(
        "--save",
        type=Path,
        default=None,
        metavar="FILE.rrd",
        help="record the remote telemetry to FILE.rrd instead of opening a viewer",
    )
    g.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds (default: when the robot's run ends, or Ctrl-C)",
    )


def _spawn_viewer(rec: Any, grpc_port: int) -> subprocess.Popen:
    """Start a native viewer whose gRPC server listens on loopback only, and stream ``rec`` to it.

    ``RecordingStream.spawn`` would start one listening on every interface.

    Raises:
        MasqDeployError: The viewer did not start, or exited at once (no display).
    """
    try:
        proc = subprocess.Popen(
            [rerun_executable(), "--bind", LOOPBACK, "--port", str(grpc_port)],
            env=viewer_env(),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # the viewer outlives Ctrl-C here, so the operator keeps the plots
        )
    except OSError as exc:
        raise MasqDeployError(f"could not start the rerun viewer ({exc}); use --save FILE.rrd") from None
    try:
        proc.wait(timeout=_VIEWER_START_S)
    except subprocess.TimeoutExpired:
        rec.connect_grpc(grpc_url(grpc_port))
        return proc
    raise MasqDeployError(
        f"the rerun viewer exited at once (code {proc.returncode}; no display?); use --save FILE.rrd instead"
    )


def view_remote(args: argparse.Namespace) -> int:
    """Show a robot's telemetry from the zenoh link; returns an exit code.

    Reads from ``args``: ``remote`` (the endpoint, e.g. ``tcp/192.168.123.20:7447``), and where present
    ``robot_id`` (default ``go2``), ``zenoh_credentials`` (a ``user:password`` file), ``zenoh_tls_ca``,
    ``zenoh_tls_cert`` and ``zenoh_tls_key`` (PEM files for a ``tls/`` endpoint), ``save`` (an ``.rrd``
    path: record to it instead of opening a viewer), ``duration`` (s; default until the robot's run ends
    or Ctrl-C) and ``grpc_port`` (the viewer's port on 127.0.0.1, default 9876); see
    :func:`add_view_remote_arguments`.
    """
    import rerun as rr  # rerun loads only where a remote view is opened

    robot_id = getattr(args, "robot_id", None) or "go2"
    creds = getattr(args, "zenoh_credentials", None)
    save = getattr(args, "save", None)
    duration = getattr(args, "duration", None)
    cfg = LinkConfig.for_operator(args.remote, credentials=Path(creds) if creds else None, tls=tls_from_args(args))
    session = open_session(cfg)  # first: a refused link fails before a viewer window opens
    rec = None
    listener = None
    try:
        rec = rr.RecordingStream(f"masq_deploy_{robot_id}")
        if save:
            rec.save(str(save))
        else:
            _spawn_viewer(rec, int(getattr(args, "grpc_port", None) or 9876))
        feed = RerunFeed(rec)
        listener = TelemetryListener(
            session, robot_id=robot_id, on_state=feed.state, on_event=feed.event, on_summary=feed.summary
        )
        print(f"masq-deploy view: listening to masq/{robot_id}/telemetry on {args.remote} (Ctrl-C to stop)", flush=True)
        deadline = None if duration is None else time.monotonic() + float(duration)
        while not listener.finished.is_set():
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                break
            listener.finished.wait(0.2 if left is None else min(0.2, left))
        if listener.finished.is_set():
            print("masq-deploy view: the robot's run ended", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        if listener is not None:
            listener.close()
        session.close()
        if rec is not None:
            try:
                rec.flush(timeout_sec=_FLUSH_TIMEOUT_S)
            except RuntimeError as exc:  # the viewer went away: what it showed is all there is
                log.warning("rerun: %s", exc)
            rec.disconnect()
    dropped = dict(listener.dropped) if listener is not None else {}
    received = dict(listener.received) if listener is not None else {}
    print(f"masq-deploy view: received {received or 'nothing'}" + (f", dropped {dropped}" if dropped else ""))
    return 0
