"""The rerun sink: every run recorded to ``runs/<ts>/telemetry.rrd``, and a live viewer on demand.

Two halves. :class:`RerunSink`, on the run's telemetry thread, packs each tick into a fixed binary record and
writes it down a pipe; a writer process (:func:`writer_main`) turns the records into the rerun recording, the
live server and, in dry runs, the fake robot's ground truth. The run process never executes rerun's logging
code, so rerun cannot take the interpreter lock away from the control thread. The writer runs at SCHED_IDLE:
it gets only the CPU time nothing else wants, and the pipe holds seconds of ticks while it waits.

Rates: foot forces, contacts and the period error every tick; joints, body state, commands and phases at
``joint_hz``; contact agreement at 50 Hz in POLICY; the 3D scene at ``scene_hz``.

What reaches the file: the sink hands records over every 5 ticks (10 ms at 500 Hz). When the run process dies, even by
SIGKILL, the writer reads what is in the pipe, finalizes the file and exits. When the writer itself dies, the
file keeps what was sent, at most ``send_period_s + flush_period_s`` behind (the tests kill both and check).

Every server started here binds 127.0.0.1.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import operator
import os
import select
import signal
import struct
import subprocess
import sys
import time
import urllib.parse
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from masq_deploy.errors import ConfigError
from masq_deploy.telemetry import paths

if TYPE_CHECKING:
    from masq_deploy.config import RobotConfig
    from masq_deploy.contract import PolicyContract
    from masq_deploy.telemetry.tap import TickSnapshot

log = logging.getLogger(__name__)

#: The recording's file name inside a run directory.
RECORDING_NAME = "telemetry.rrd"
#: Application id of every masq-deploy recording (viewers group recordings by it).
APP_ID = "masq_deploy"
#: Every server the sink or the view verb starts listens here only.
LOOPBACK = "127.0.0.1"

#: Supervisor event kinds that latch DAMPING, logged as errors; transitions are info; the rest warnings.
FAULT_KINDS = frozenset({"estop", "tilt", "bad_state", "state_timeout", "joint_velocity", "policy_nan", "driver_error"})

#: One tick on the pipe: these TickSnapshot fields, in order, as float64.
TICK_FIELDS = (
    ("t", 1), ("tick", 1), ("q", 12), ("q_des", 12), ("tau_est", 12), ("tau_pred", 12), ("quat", 4), ("gyro", 3),
    ("lin_vel", 3), ("projected_gravity", 3), ("foot_force", 4), ("contact", 4), ("expected_stance", 4),
    ("phases", 4), ("commands", 3),
)
TICK_WIDTH = sum(n for _, n in TICK_FIELDS)
#: The array fields (all but t and tick), fetched in one call.
_ARRAY_FIELDS = operator.attrgetter(*(name for name, _ in TICK_FIELDS[2:]))
#: Ticks per pipe frame: 5 ticks (10 ms) keep a frame below PIPE_BUF, so a frame is written whole or not at all.
TICKS_PER_FRAME = 5
#: Frame header: a kind byte and the payload length.
_HEADER = struct.Struct("<cI")
#: Longest wait for room in the pipe before a frame of ticks is dropped (s).
_PIPE_WAIT_S = 0.5
#: Longest wait for the writer to start, and to finish after the run (s).
_START_TIMEOUT_S = 20.0
_CLOSE_TIMEOUT_S = 20.0


def rerun_executable() -> str:
    """The ``rerun`` viewer binary shipped in rerun-sdk (``RERUN_CLI_PATH`` overrides it)."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    try:
        import rerun_cli

        bundled = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if bundled.exists():
            return str(bundled)
    except ImportError:
        pass
    return "rerun"


def viewer_env() -> dict[str, str]:
    """The environment for a viewer process: no first-run analytics prompt on its console."""
    return {**os.environ, "RERUN_APP_ONLY": "true"}


def grpc_url(port: int) -> str:
    """The address a viewer opens to connect to a recording served on loopback."""
    return f"rerun+http://{LOOPBACK}:{port}/proxy"


def web_viewer_url(web_port: int, grpc: str) -> str:
    """The browser address of a web viewer on loopback that opens the gRPC address ``grpc``."""
    return f"http://{LOOPBACK}:{web_port}/?url={urllib.parse.quote(grpc, safe='')}"


@dataclasses.dataclass(frozen=True)
class LiveView:
    """A live view of the run, always on loopback.

    Spec strings (``--view``): ``grpc[:PORT]`` serves the recording over gRPC for a viewer to connect to
    (default port 9876); ``web[:PORT]`` does that and also serves the web viewer (default port 9090);
    ``spawn`` serves gRPC and starts the native viewer connected to it (needs a display).

    Attributes:
        kind: ``grpc``, ``web`` or ``spawn``.
        grpc_port: Port of the gRPC server.
        web_port: Port of the web viewer (``web`` only).
    """

    kind: str = "grpc"
    grpc_port: int = 9876
    web_port: int = 9090

    @classmethod
    def parse(cls, spec: str) -> LiveView:
        """Parse a spec string; a bad one raises :class:`~masq_deploy.errors.ConfigError` naming the forms."""
        kind, _, port = spec.strip().partition(":")
        forms = "grpc[:PORT], web[:PORT] or spawn"
        if kind not in ("grpc", "web", "spawn") or (port and kind == "spawn"):
            raise ConfigError(f"live view {spec!r}: expected {forms}")
        if not port:
            return cls(kind=kind)
        try:
            number = int(port)
        except ValueError:
            raise ConfigError(f"live view {spec!r}: the port must be a number, expected {forms}") from None
        if not 0 < number < 65536:
            raise ConfigError(f"live view {spec!r}: port {number} is outside 1-65535")
        return cls(kind=kind, web_port=number) if kind == "web" else cls(kind=kind, grpc_port=number)

    def urls(self) -> list[str]:
        """What a viewer can open: the gRPC address, and for ``web`` the browser address."""
        url = grpc_url(self.grpc_port)
        return [url, web_viewer_url(self.web_port, url)] if self.kind == "web" else [url]


@dataclasses.dataclass(frozen=True)
class GroundTruth:
    """Where the fake robot publishes ground truth (rt/sportmodestate) during a dry run.

    Attributes:
        domain: DDS domain id of the run.
        interface: Network interface of the run (``lo`` for the fake robot).
    """

    domain: int
    interface: str = "lo"


def _describe(run_dir: Path, robot: RobotConfig, contract: PolicyContract | None, truth: bool) -> list[str]:
    lines = [
        f"# run {run_dir.name}",
        f"- robot: {robot.robot.name}, legs {', '.join(robot.robot.legs)}, {robot.rates.command_hz} Hz",
    ]
    if contract is not None:
        gaits = ", ".join(sorted(contract.gait.table))
        lines += [
            f"- policy: {contract.policy.name} ({contract.policy.kind}) at {1.0 / contract.policy.dt:.0f} Hz",
            f"- gaits: {gaits} (default {contract.gait.default})",
        ]
    if truth:
        lines.append("- ground truth: the fake robot's rt/sportmodestate")
    return lines


class RerunSink:
    """Records a run with rerun, and optionally serves it live on loopback, from a writer process.

    Args:
        run_dir: The run directory; the recording goes to ``run_dir/telemetry.rrd``.
        robot: The robot config (leg and joint names, command rate, DDS topics).
        contract: The policy contract (for the run description), or None.
        live: A :class:`LiveView` spec string (``grpc[:PORT]``, ``web[:PORT]``, ``spawn``), or None for no live view.
        record: Write the ``.rrd`` file. ``record=False`` needs ``live``.
        joint_hz: Rate of joints, body state, commands and phases (Hz); foot signals are logged every tick.
        scene_hz: Rate of the 3D scene (Hz).
        send_period_s: Longest time the writer holds rows before it sends them (s).
        flush_period_s: How often the writer flushes the recording to the file (s).
        ground_truth: Where to subscribe to the fake robot's ground truth (dry runs), or None.
        recording_id: The recording id; the run directory's name when None.

    Raises:
        ConfigError: a bad ``live`` spec, neither a file nor a live view, or a writer that did not start (a port
            in use, an unwritable directory); the message carries the writer's reason.
    """

    def __init__(
        self,
        run_dir: Path | str,
        robot: RobotConfig,
        contract: PolicyContract | None = None,
        *,
        live: str | None = None,
        record: bool = True,
        joint_hz: float = 100.0,
        scene_hz: float = 25.0,
        send_period_s: float = 0.25,
        flush_period_s: float = 0.5,
        ground_truth: GroundTruth | None = None,
        recording_id: str | None = None,
    ) -> None:
        if not record and live is None:
            raise ConfigError("the rerun sink needs a file to record to or a live view (got neither)")
        self.run_dir = Path(run_dir)
        self.live = LiveView.parse(live) if live is not None else None
        #: Addresses a viewer can open, empty without a live view.
        self.urls = self.live.urls() if self.live is not None else []
        self.path = self.run_dir / RECORDING_NAME if record else None
        spec = {
            "run_dir": str(self.run_dir),
            "record": record,
            "live": live,
            "legs": list(robot.robot.legs),
            "joint_names": list(robot.robot.joint_names),
            "command_hz": robot.rates.command_hz,
            "sportstate_topic": robot.dds.sportstate_topic,
            "description": _describe(self.run_dir, robot, contract, ground_truth is not None),
            "joint_hz": joint_hz,
            "scene_hz": scene_hz,
            "send_period_s": send_period_s,
            "flush_period_s": flush_period_s,
            "ground_truth": dataclasses.asdict(ground_truth) if ground_truth is not None else None,
            "recording_id": recording_id or self.run_dir.name,
        }
        code = "from masq_deploy.telemetry.rerun_sink import writer_main; writer_main()"
        # Its own session: a Ctrl-C meant for the run must not kill the writer before it has finalized the file.
        self._proc = subprocess.Popen([sys.executable, "-c", code, json.dumps(spec)], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, start_new_session=True)
        ready = ""
        if select.select([self._proc.stdout], [], [], _START_TIMEOUT_S)[0]:
            ready = self._proc.stdout.readline().decode(errors="replace").strip()
        if ready != "ready":
            self._proc.kill()
            self._proc.wait()
            raise ConfigError(f"the telemetry writer did not start: {ready or 'it exited without a word'}")
        self._proc.stdout.close()
        self._fd = self._proc.stdin.fileno()
        os.set_blocking(self._fd, False)
        if hasattr(__import__("fcntl"), "F_SETPIPE_SZ"):
            import fcntl

            try:  # about 3 s of ticks, so a writer busy with a large send never makes the run drop ticks
                fcntl.fcntl(self._fd, fcntl.F_SETPIPE_SZ, 1 << 20)
            except OSError:
                pass
        self._batch = np.zeros((TICKS_PER_FRAME, TICK_WIDTH))
        self._n = 0
        self._mode = ("", "")
        self._broken = False
        #: Counters: ticks handed to the writer, ticks dropped because the pipe stayed full, events.
        self.counts = {"ticks": 0, "dropped": 0, "events": 0}
        for url in self.urls[-1:]:
            print(f"telemetry: live at {url}", flush=True)

    @property
    def writer_pid(self) -> int:
        """The writer process's id."""
        return self._proc.pid

    # ---- the telemetry thread ---------------------------------------------------------------------
    def handle(self, snap: TickSnapshot) -> None:
        """Pack one tick; every 5 ticks (10 ms) the batch goes down the pipe."""
        if (snap.mode, snap.gait) != self._mode:
            self._send_ticks()
            self._mode = (snap.mode, snap.gait)
            self._send(b"M", json.dumps({"mode": snap.mode, "gait": snap.gait}).encode())
        # Two C calls for the whole record: this runs holding the interpreter lock the control thread needs.
        row = self._batch[self._n]
        row[0] = snap.t
        row[1] = snap.tick
        np.concatenate(_ARRAY_FIELDS(snap), out=row[2:])
        self._n += 1
        if self._n == TICKS_PER_FRAME:
            self._send_ticks()

    def event(self, ev: Any) -> None:
        """One supervisor event (it keeps its place among the ticks)."""
        self._send_ticks()
        mode = getattr(ev.mode, "value", ev.mode)
        self._send(b"E", json.dumps({"t": ev.t, "kind": ev.kind, "reason": ev.reason, "mode": str(mode)}).encode())
        self.counts["events"] += 1

    def close(self, summary: dict) -> None:
        """Hand over the summary, then wait for the writer to finalize the file."""
        try:
            self._send_ticks()
            self._send(b"C", json.dumps(summary, default=str).encode(), wait_s=_CLOSE_TIMEOUT_S)
        finally:
            try:
                self._proc.stdin.close()
            except OSError:
                pass
            try:
                self._proc.wait(timeout=_CLOSE_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                log.warning("the telemetry writer did not finish within %.0f s; stopping it", _CLOSE_TIMEOUT_S)
                self._proc.kill()
                self._proc.wait()
            if self._proc.returncode not in (0, None):
                log.warning("the telemetry writer exited with code %s", self._proc.returncode)

    def _send_ticks(self) -> None:
        if self._n:
            n, self._n = self._n, 0
            if self._send(b"T", self._batch[:n].tobytes()):
                self.counts["ticks"] += n
            else:
                self.counts["dropped"] += n

    def _send(self, kind: bytes, payload: bytes, wait_s: float = _PIPE_WAIT_S) -> bool:
        """Write one frame; False if it was dropped (pipe full for ``wait_s``, or the writer is gone)."""
        if self._broken:
            return False
        frame = memoryview(_HEADER.pack(kind, len(payload)) + payload)
        view = frame
        give_up = time.monotonic() + wait_s
        while view:
            try:
                view = view[os.write(self._fd, view) :]
                continue
            except BlockingIOError:
                pass
            except OSError as exc:
                self._broken = True
                log.warning("the telemetry writer is gone (%s); telemetry stops, the run goes on", exc)
                return False
            now = time.monotonic()
            if len(view) == len(frame):  # nothing of it written yet: the frame may be dropped whole
                left = give_up - now
            else:  # a frame started must be finished, or the stream would lose its framing
                left = give_up + _CLOSE_TIMEOUT_S - now
            if left <= 0:
                if len(view) != len(frame):
                    self._broken = True
                    log.warning("the telemetry writer stopped reading; telemetry stops, the run goes on")
                return False
            select.select([], [self._fd], [], left)
        return True

    def __repr__(self) -> str:
        return f"RerunSink({self.path or 'no file'}, live={self.live}, writer pid {self._proc.pid})"


def rerun_sink_factory(
    *, live: str | None = None, record: bool = True, ground_truth: GroundTruth | None = None, **options: Any
) -> Callable[[Path, RobotConfig, PolicyContract], RerunSink]:
    """A sink factory for :func:`~masq_deploy.runtime.session.run_session` (``sinks=[factory]``).

    Args:
        live: A :class:`LiveView` spec, or None.
        record: Write ``telemetry.rrd`` in the run directory.
        ground_truth: The fake robot's DDS domain and interface in a dry run, or None.
        **options: More :class:`RerunSink` keyword arguments (rates, periods).
    """
    if live is not None:
        LiveView.parse(live)  # a bad spec fails before the run starts

    def make(run_dir: Path, robot: RobotConfig, contract: PolicyContract) -> RerunSink:
        return RerunSink(run_dir, robot, contract, live=live, record=record, ground_truth=ground_truth, **options)

    return make


# ---- the writer process ---------------------------------------------------------------------------------
#: Rolling window of the contact agreement (s).
AGREEMENT_WINDOW_S = 0.5
#: Rate of the contact agreement series (Hz).
AGREEMENT_HZ = 50.0
#: Arrow length per unit of foot force reading in the 3D view (m per unit; the fake robot reads newtons).
FORCE_ARROW_SCALE = 0.004


def _rr() -> Any:
    """rerun, imported in the writer process only: the run process never loads it."""
    import rerun

    return rerun


def _bp() -> Any:
    """The blueprint module (it imports rerun), for the writer process only."""
    from masq_deploy.telemetry import blueprint

    return blueprint


class _Rows:
    """Rows of scalar entities that share a rate: preallocated, filled per tick, sent as one record batch.

    Args:
        entities: ``(path, columns)`` pairs: each entity's series are the columns ``columns`` of a row.
        width: Numbers per row.
        capacity: Rows per batch; a full buffer is sent at once.
    """

    def __init__(self, entities: list[tuple[str, slice]], width: int, capacity: int) -> None:
        import pyarrow as pa

        self.entities = entities
        self.capacity = max(1, capacity)
        self.t = np.zeros(self.capacity)
        self.tick = np.zeros(self.capacity, dtype=np.int64)
        self.data = np.zeros((self.capacity, width))
        self.n = 0

        def field(name: str, typ: Any, meta: dict[str, str]) -> Any:
            return pa.field(name, typ, metadata={k.encode(): v.encode() for k, v in meta.items()})

        fields = [
            field(paths.TIME, pa.duration("ns"), {"rerun:kind": "index", "rerun:index_name": paths.TIME}),
            field(paths.TICK, pa.int64(), {"rerun:kind": "index", "rerun:index_name": paths.TICK}),
        ]
        for path, _ in entities:
            fields.append(field(f"/{path}:Scalars:scalars", pa.list_(pa.float64()), {
                "rerun:entity_path": f"/{path}", "rerun:archetype": "rerun.archetypes.Scalars",
                "rerun:component": "Scalars:scalars", "rerun:component_type": "rerun.components.Scalar",
                "rerun:kind": "data"}))
        self._schema = pa.schema(fields)
        self._pa = pa

    def row(self, t: float, tick: int) -> np.ndarray:
        """The next row to fill, stamped ``t`` (s since the first tick) and ``tick``."""
        i = self.n
        self.t[i] = t
        self.tick[i] = tick
        self.n += 1
        return self.data[i]

    @property
    def full(self) -> bool:
        """No room for another row."""
        return self.n >= self.capacity

    def send(self, rec: Any) -> None:
        """Send the rows so far, every entity in one record batch, and start over."""
        n, self.n = self.n, 0
        if n == 0:
            return
        pa = self._pa
        # Copies throughout: arrow wraps numpy memory without copying, rerun encodes it later on its own thread,
        # and these buffers are refilled right away.
        arrays = [pa.array(np.round(self.t[:n] * 1e9).astype(np.int64), type=pa.duration("ns")),
                  pa.array(self.tick[:n].copy())]
        for _, cols in self.entities:
            block = self.data[:n, cols].copy()
            width = block.shape[1]
            offsets = pa.array(np.arange(0, n * width + 1, width, dtype=np.int32))
            arrays.append(pa.ListArray.from_arrays(offsets, pa.array(block.ravel())))
        _rr().send_record_batch(pa.RecordBatch.from_arrays(arrays, schema=self._schema), recording=rec)


class _Scene:
    """The 3D scene (trunk pose, leg strips, feet, force arrows) at one rate."""

    def __init__(self, capacity: int) -> None:
        self.capacity = c = max(1, capacity)
        self.t = np.zeros(c)
        self.tick = np.zeros(c, dtype=np.int64)
        self.translation = np.zeros((c, 3))
        self.quat = np.zeros((c, 4))
        self.strips = np.zeros((c, 4, 4, 3), dtype=np.float32)
        self.colors = np.zeros((c, 4, 4), dtype=np.uint8)
        self.arrows = np.zeros((c, 4, 3), dtype=np.float32)
        self.n = 0

    @property
    def full(self) -> bool:
        return self.n >= self.capacity

    def send(self, rec: Any) -> None:
        n, self.n = self.n, 0
        if n == 0:
            return
        rr = _rr()
        # Copies: the buffers are refilled while rerun may still hold what it was given (see _Rows.send).
        t, tick = self.t[:n].copy(), self.tick[:n].copy()
        idx = [rr.TimeColumn(paths.TIME, duration=t), rr.TimeColumn(paths.TICK, sequence=tick)]
        per_row = [4] * n
        strips = self.strips[:n].copy()
        feet = strips[:, :, 3].reshape(n * 4, 3)
        rec.send_columns(paths.SCENE_TRUNK, indexes=idx, columns=rr.Transform3D.columns(
            translation=self.translation[:n].copy(), quaternion=self.quat[:n].copy()))
        rec.send_columns(paths.SCENE_LEGS, indexes=idx, columns=rr.LineStrips3D.columns(
            strips=strips.reshape(n * 4, 4, 3)).partition(per_row))
        rec.send_columns(paths.SCENE_FEET, indexes=idx, columns=rr.Points3D.columns(
            positions=feet, colors=self.colors[:n].reshape(n * 4, 4).copy()).partition(per_row))
        rec.send_columns(paths.SCENE_FOOT_FORCES, indexes=idx, columns=rr.Arrows3D.columns(
            vectors=self.arrows[:n].reshape(n * 4, 3).copy(), origins=feet).partition(per_row))


class _TruthReader:
    """A reader of the fake robot's rt/sportmodestate on a participant of its own.

    The samples carry the fake robot's clock; they are placed on the loop's clock (``time.monotonic``, which
    every DDS run uses and which all processes of the machine share) by the smallest arrival-minus-stamp
    offset seen so far: the clock offset plus the smallest delivery latency.
    """

    def __init__(self, topic: str, domain: int, interface: str) -> None:
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        from masq_deploy.drivers.go2.codec import SportModeStateBuffer
        from masq_deploy.drivers.go2.msgs import SportModeState_
        from masq_deploy.drivers.go2.rpc import READER_QOS
        from masq_deploy.drivers.go2.transport import configure_cyclonedds

        configure_cyclonedds(interface)
        self._dp = DomainParticipant(domain)
        self._reader = DataReader(self._dp, Topic(self._dp, topic, SportModeState_), qos=READER_QOS)
        self._buf = SportModeStateBuffer()
        self._offset = float("inf")

    def poll(self) -> list[tuple[float, np.ndarray, np.ndarray, np.ndarray]]:
        """Samples since the last call: ``(loop time, position (3,), world velocity (3,), quat wxyz (4,))``."""
        from masq_deploy.drivers.go2.codec import take_raw

        out = []
        now = time.monotonic()
        for raw in take_raw(self._reader, max_samples=32):
            try:
                b = self._buf.update(raw)
            except ValueError:
                continue
            stamp = b.stamp_sec + 1e-9 * b.stamp_nanosec
            self._offset = min(self._offset, now - stamp)
            out.append((stamp + self._offset, b.position.copy(), b.velocity.copy(), b.quaternion.copy()))
        return out

    def close(self) -> None:
        """Drop the participant (which deletes its reader)."""
        self._reader = None
        self._dp = None


class Recorder:
    """The writer process's recording: buffers, static styles, text logs, live server, ground truth.

    Args:
        spec: What :class:`RerunSink` passes on the command line (paths, names, rates, live view, truth).
    """

    def __init__(self, spec: dict) -> None:
        from masq_deploy.runtime.kinematics import Go2Kinematics

        rr = _rr()
        self.spec = spec
        self.run_dir = Path(spec["run_dir"])
        self.legs = list(spec["legs"])
        hz = float(spec["command_hz"])
        self.period = 1.0 / hz
        self.joint_every = max(1, round(hz / spec["joint_hz"]))
        self.scene_every = max(1, round(hz / spec["scene_hz"]))
        self.agree_every = max(1, round(hz / AGREEMENT_HZ))
        self.send_period_s = spec["send_period_s"]
        self.flush_period_s = spec["flush_period_s"]
        self.kin = Go2Kinematics(legs=tuple(self.legs))
        self.live = LiveView.parse(spec["live"]) if spec["live"] else None
        self._viewer: subprocess.Popen | None = None

        self.rec = rr.RecordingStream(APP_ID, recording_id=spec["recording_id"])
        sinks: list[Any] = []
        if spec["record"]:
            sinks.append(rr.FileSink(str(self.run_dir / RECORDING_NAME)))
        if self.live is not None:
            sinks.append(rr.GrpcServerSink(bind_ip=LOOPBACK, port=self.live.grpc_port, server_memory_limit="512MiB"))
        self.rec.set_sinks(*sinks, default_blueprint=_bp().build(self.legs, self.period))
        if self.live is not None and self.live.kind != "grpc":
            self._start_viewer()
        gt = spec.get("ground_truth")
        self._truth = _TruthReader(spec["sportstate_topic"], gt["domain"], gt["interface"]) if gt else None
        self._build_rows(hz)
        self._log_static()

        self._origin: float | None = None
        self._anchor = 0.0
        self._reanchor = False
        self._last_t = 0.0
        self._last_tick = -1
        self._mode = ("", "")
        self._pending_events: list[dict] = []
        self._last_send = self._last_flush = time.monotonic()
        self._last_send_t = 0.0
        window = max(1, round(AGREEMENT_WINDOW_S * hz))
        self._agree_ring = np.zeros((window, 4), dtype=bool)
        self._agree_sum = np.zeros(4)
        self._agree_n = self._agree_i = 0
        self._match = np.zeros(4, dtype=bool)
        self._pos_est = np.zeros(3)
        self._pos_true: np.ndarray | None = None

    # ---- set-up -----------------------------------------------------------------------------------
    def _build_rows(self, hz: float) -> None:
        def cap(rate: float) -> int:
            return int(np.ceil(self.send_period_s * rate))

        fast: list[tuple[str, slice]] = []
        for i, leg in enumerate(self.legs):
            fast += [(paths.foot_force(leg), slice(i, i + 1)), (paths.contact_measured(leg), slice(4 + i, 5 + i)),
                     (paths.contact_expected(leg), slice(8 + i, 9 + i))]
        fast.append((paths.TIMING_PERIOD_ERROR, slice(12, 13)))
        self._fast = _Rows(fast, 13, cap(hz))
        # Joint-rate row: q | q_des | tau_est | tau_cmd (12 each) | rpy | gyro | gravity | velocity | cmd | phases
        slow: list[tuple[str, slice]] = []
        for i, leg in enumerate(self.legs):
            for k, sig in enumerate(paths.JOINT_SIGNALS):
                slow.append((paths.joints(leg, sig), slice(12 * k + 3 * i, 12 * k + 3 * i + 3)))
        slow += [(paths.BODY_ORIENTATION, slice(48, 51)), (paths.BODY_ANGULAR_VELOCITY, slice(51, 54)),
                 (paths.BODY_GRAVITY, slice(54, 57)), (paths.BODY_VELOCITY_ESTIMATED, slice(57, 60)),
                 (paths.COMMAND_LINEAR, slice(60, 62)), (paths.COMMAND_YAW_RATE, slice(62, 63))]
        slow += [(paths.phase(leg), slice(63 + i, 64 + i)) for i, leg in enumerate(self.legs)]
        self._slow = _Rows(slow, 67, cap(hz / self.joint_every))
        self._agree = _Rows([(paths.contact_agreement(leg), slice(i, i + 1)) for i, leg in enumerate(self.legs)], 4,
                            cap(AGREEMENT_HZ))
        self._true = _Rows([(paths.BODY_POSITION_TRUE, slice(0, 3)), (paths.BODY_VELOCITY_TRUE, slice(3, 6))], 6,
                           cap(200.0))
        self._scene = _Scene(cap(hz / self.scene_every))

    def _log_static(self) -> None:
        lines = list(self.spec["description"]) + [
            f"- logged: foot signals every tick, joints and body every {self.joint_every} ticks, "
            f"3D every {self.scene_every} ticks"]
        _bp().log_styles(self.rec, self.legs, self.spec["joint_names"], "\n".join(lines) + "\n")

    def _start_viewer(self) -> None:
        url = grpc_url(self.live.grpc_port)
        if self.live.kind == "web":
            cmd = [rerun_executable(), url, "--web-viewer", "--bind", LOOPBACK, "--web-viewer-port",
                   str(self.live.web_port)]
        else:
            cmd = [rerun_executable(), "--bind", LOOPBACK, "--port", "0", url]
        try:
            self._viewer = subprocess.Popen(cmd, env=viewer_env(), stdout=subprocess.DEVNULL,
                                            stderr=subprocess.DEVNULL, start_new_session=True)
        except OSError as exc:
            print(f"telemetry: could not start the rerun viewer ({exc}); {url} stays up", file=sys.stderr)

    # ---- ticks ------------------------------------------------------------------------------------
    def handle(self, snap: _Packed) -> None:
        """One tick: fill the row buffers; send what is due; flush the file when due."""
        rr = _rr()
        if self._origin is None:
            self._origin = snap.t
            self._anchor = snap.t - snap.tick * self.period
            self.rec.log(paths.RUN_INFO, rr.AnyValues(**{paths.CLOCK_ORIGIN: snap.t}), static=True)
            for ev in self._pending_events:
                self._log_event(ev)
            self._pending_events.clear()
        t, k = snap.t - self._origin, snap.tick
        self._last_t, self._last_tick = t, k
        if (snap.mode, snap.gait) != self._mode:
            self._log_mode(snap, t)
        # Period error: tick k's deadline is the first tick's start + k periods (the loop's schedule). A start
        # before that means the schedule was restarted (a resync): measure from there on.
        err = snap.t - self._anchor - k * self.period
        if err < 0.0 or self._reanchor:
            self._anchor = snap.t - k * self.period
            self._reanchor = False
            err = 0.0
        in_policy = snap.mode == "POLICY"
        row = self._fast.row(t, k)
        row[0:4] = snap.foot_force
        row[4:8] = snap.contact
        # Outside POLICY the gait clock stands still: its frozen schedule is no expectation of the feet.
        row[8:12] = snap.expected_stance if in_policy else 0.0
        row[12] = err * 1e6
        if self._fast.full:
            self._fast.send(self.rec)
        self._track_agreement(snap, in_policy)
        if in_policy and k % self.agree_every == 0 and self._agree_n:
            self._agree.row(t, k)[:] = self._agree_sum / self._agree_n
            if self._agree.full:
                self._agree.send(self.rec)
        if k % self.joint_every == 0:
            self._slow_row(snap, t, k)
            if self._truth is not None:
                self._poll_truth()
        self._integrate(snap)
        if k % self.scene_every == 0:
            self._scene_row(snap, t, k)
        now = time.monotonic()
        if now - self._last_send >= self.send_period_s or t - self._last_send_t >= self.send_period_s:
            self._send_all()
            self._last_send, self._last_send_t = now, t
        if self.spec["record"] and now - self._last_flush >= self.flush_period_s:
            self._last_flush = now
            self._flush(0.0)

    def _slow_row(self, snap: _Packed, t: float, k: int) -> None:
        row = self._slow.row(t, k)
        row[0:12], row[12:24], row[24:36], row[36:48] = snap.q, snap.q_des, snap.tau_est, snap.tau_pred
        w, x, y, z = snap.quat
        row[48] = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        row[49] = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
        row[50] = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        row[51:54], row[54:57], row[57:60] = snap.gyro, snap.projected_gravity, snap.lin_vel
        row[60:63], row[63:67] = snap.commands, snap.phases
        if self._slow.full:
            self._slow.send(self.rec)

    def _track_agreement(self, snap: _Packed, in_policy: bool) -> None:
        if not in_policy:
            if self._agree_n:
                self._agree_ring[:] = False
                self._agree_sum[:] = 0.0
                self._agree_n = self._agree_i = 0
            return
        np.equal(snap.contact > 0.5, snap.expected_stance > 0.5, out=self._match)
        i = self._agree_i
        if self._agree_n == len(self._agree_ring):
            self._agree_sum -= self._agree_ring[i]
        else:
            self._agree_n += 1
        self._agree_ring[i] = self._match
        self._agree_sum += self._match
        self._agree_i = (i + 1) % len(self._agree_ring)

    def _integrate(self, snap: _Packed) -> None:
        """Dead-reckon the trunk position from the estimated velocity, for the 3D view when there is no truth."""
        w, x, y, z = snap.quat
        yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        c, s = np.cos(yaw), np.sin(yaw)
        vx, vy = snap.lin_vel[0], snap.lin_vel[1]
        self._pos_est[0] += (c * vx - s * vy) * self.period
        self._pos_est[1] += (s * vx + c * vy) * self.period

    def _scene_row(self, snap: _Packed, t: float, k: int) -> None:
        sc = self._scene
        i = sc.n
        sc.t[i], sc.tick[i] = t, k
        pts = _bp().leg_points(self.kin, snap.q)
        rot = _bp().rotation(snap.quat)
        if self._pos_true is not None:
            sc.translation[i] = self._pos_true
        else:
            # No truth: the lowest foot stands on the ground (z = 0).
            lowest = float(-(pts[:, 3] @ rot.T)[:, 2].min())
            sc.translation[i] = (self._pos_est[0], self._pos_est[1],
                                 max(lowest + self.kin.geometry.foot_radius, 0.06))
        sc.quat[i] = (snap.quat[1], snap.quat[2], snap.quat[3], snap.quat[0])
        sc.strips[i] = pts
        sc.colors[i] = np.where((snap.contact > 0.5)[:, None], (40, 190, 60, 255), (170, 170, 170, 255))
        # Arrows point up in the world: the world z axis in the trunk frame is the last row of the rotation.
        sc.arrows[i] = np.outer(np.maximum(snap.foot_force, 0.0) * FORCE_ARROW_SCALE, rot[2])
        sc.n += 1
        if sc.full:
            sc.send(self.rec)

    def _poll_truth(self) -> None:
        for t_loop, pos, vel, quat in self._truth.poll():
            row = self._true.row(t_loop - self._origin, round((t_loop - self._anchor) / self.period))
            row[0:3] = pos
            row[3:6] = _bp().rotation(quat).T @ vel
            self._pos_true = pos
            if self._true.full:
                self._true.send(self.rec)

    def _send_all(self) -> None:
        for rows in (self._fast, self._slow, self._agree, self._true, self._scene):
            rows.send(self.rec)

    def _flush(self, timeout_s: float) -> None:
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except Exception as exc:  # a slow disk must not end the recording
            print(f"telemetry: flushing the recording: {exc}", file=sys.stderr)

    # ---- text -------------------------------------------------------------------------------------
    def _at(self, t: float, tick: int) -> None:
        self.rec.set_time(paths.TIME, duration=max(t, 0.0))
        self.rec.set_time(paths.TICK, sequence=max(tick, 0))

    def _log_mode(self, snap: _Packed, t: float) -> None:
        rr = _rr()
        self._mode = (snap.mode, snap.gait)
        self._at(t, snap.tick)
        text = snap.mode + (f" (gait {snap.gait})" if snap.gait else "")
        level = rr.TextLogLevel.WARN if snap.mode == "DAMPING" else rr.TextLogLevel.INFO
        self.rec.log(paths.MODE, rr.TextLog(text, level=level))

    def event(self, ev: dict) -> None:
        """One supervisor event (a dict: t, kind, reason, mode) to the ``robot/events`` text log."""
        if ev["kind"] == "resync":
            self._reanchor = True
        if self._origin is None:
            self._pending_events.append(ev)
        else:
            self._log_event(ev)

    def _log_event(self, ev: dict) -> None:
        rr = _rr()
        kind = ev["kind"]
        if kind in FAULT_KINDS:
            level = rr.TextLogLevel.ERROR
        elif kind == "transition":
            level = rr.TextLogLevel.INFO
        else:
            level = rr.TextLogLevel.WARN
        # An event is handed over before the snapshot of the tick it happened in.
        self._at(ev["t"] - self._origin, self._last_tick + 1)
        self.rec.log(paths.EVENTS, rr.TextLog(f"{kind}: {ev['reason']} [{ev['mode']}]", level=level))

    # ---- the end ----------------------------------------------------------------------------------
    def close(self, summary: dict | None) -> None:
        """Send what is buffered, log the timing summary (text and scalars), flush and finalize the file.

        Args:
            summary: The run's summary, or None when the run process ended without one (it died).
        """
        try:
            if self._origin is None:
                self._origin = 0.0
                for ev in self._pending_events:
                    self._log_event(ev)
            self._send_all()
            self._log_summary(summary)
            self._flush(10.0)
        finally:
            if self._truth is not None:
                self._truth.close()
            self.rec.disconnect()
            if self._viewer is not None and self.live.kind == "web" and self._viewer.poll() is None:
                self._viewer.terminate()
                try:
                    self._viewer.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    self._viewer.kill()

    def _log_summary(self, summary: dict | None) -> None:
        from masq_deploy.runtime.timing import LoopTiming

        rr = _rr()
        self._at(self._last_t, self._last_tick)
        if summary is None:
            doc = "# loop timing\n\nnone: the run process ended without a summary (it was killed or crashed)\n"
            self.rec.log(paths.TIMING_SUMMARY, rr.TextDocument(doc, media_type="text/markdown"))
            return
        loop = {k: v for k, v in summary.items() if k not in ("telemetry", "events")}
        try:
            text = LoopTiming.format_dict(loop)
        except (KeyError, TypeError, ZeroDivisionError):  # a partial summary: show what there is
            text = "\n".join(f"{k}: {v}" for k, v in loop.items())
        parts = ["# loop timing", "", "```", text, "```"]
        if summary.get("telemetry"):
            parts += ["", "telemetry: " + ", ".join(f"{k} {v}" for k, v in summary["telemetry"].items())]
        if summary.get("events"):
            parts += ["", "events: " + ", ".join(f"{k} {v}" for k, v in sorted(summary["events"].items()))]
        self.rec.log(paths.TIMING_SUMMARY, rr.TextDocument("\n".join(parts) + "\n", media_type="text/markdown"))
        pe = summary.get("period_error")
        if pe:
            self.rec.log(paths.TIMING_STATS, rr.Scalars([pe["p50_us"], pe["p99_us"], pe["max_us"],
                                                         float(summary.get("overruns", 0))]))


class _Packed:
    """A tick record read back as TickSnapshot-like attributes (views into one row)."""

    def __init__(self) -> None:
        self.mode = ""
        self.gait = ""
        self.t = 0.0
        self.tick = 0

    def load(self, row: np.ndarray) -> _Packed:
        i = 0
        for name, n in TICK_FIELDS:
            setattr(self, name, row[i : i + n])
            i += n
        self.t = float(self.t[0])
        self.tick = int(self.tick[0])
        return self


def _read_exact(stream: Any, n: int) -> bytes | None:
    data = b""
    while len(data) < n:
        part = stream.read(n - len(data))
        if not part:
            return None
        data += part
    return data


def writer_main() -> None:
    """The writer process: read frames on stdin until the summary or end of file, then finalize the recording.

    Its first line on stdout is ``ready`` once the recording (and any live server) is open, or the reason it
    could not start.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Below everything else: the writer can always wait (the pipe holds seconds of ticks), the run cannot.
    # Threads inherit the policy, so rerun's own threads, started later, run idle too.
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        try:
            os.nice(19)
        except OSError:
            pass
    try:
        rec = Recorder(json.loads(sys.argv[1]))
    except Exception as exc:
        print(f"{exc.__class__.__name__}: {exc}", flush=True)
        sys.exit(1)
    print("ready", flush=True)
    sys.stdout = sys.stderr  # nobody reads stdout from here on
    stream = sys.stdin.buffer
    snap = _Packed()
    summary: dict | None = None
    while True:
        head = _read_exact(stream, _HEADER.size)
        if head is None:
            break
        kind, length = _HEADER.unpack(head)
        payload = _read_exact(stream, length)
        if payload is None:
            break
        if kind == b"T":
            for row in np.frombuffer(payload, dtype=np.float64).reshape(-1, TICK_WIDTH):
                rec.handle(snap.load(row))
        elif kind == b"M":
            m = json.loads(payload)
            snap.mode, snap.gait = m["mode"], m["gait"]
        elif kind == b"E":
            rec.event(json.loads(payload))
        elif kind == b"C":
            summary = json.loads(payload)
            break
    rec.close(summary)
