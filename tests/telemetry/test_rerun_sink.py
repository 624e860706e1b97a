"""The rerun sink: real recordings of real runs, read back from the .rrd file."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from dds_helpers import FakeRobotProcess, free_domain, loopback_dds

from masq_deploy.cli import main
from masq_deploy.config import load_robot_config
from masq_deploy.drivers.mujoco_sim.driver import SimDriver
from masq_deploy.errors import ConfigError
from masq_deploy.runtime.clock import FakeClock
from masq_deploy.runtime.kinematics import Go2Kinematics
from masq_deploy.runtime.onnx_policy import OnnxPolicy
from masq_deploy.runtime.session import RunOptions, run_session
from masq_deploy.telemetry import paths
from masq_deploy.telemetry.blueprint import leg_points
from masq_deploy.telemetry.recording import Recording
from masq_deploy.telemetry.report import write_report
from masq_deploy.telemetry.rerun_sink import TICKS_PER_FRAME, GroundTruth, LiveView, RerunSink, rerun_sink_factory

ROBOT = load_robot_config("go2")
LEGS = ROBOT.robot.legs


class Capture:
    """A second sink in the same run: what the tap handed over, to compare the recording against."""

    def __init__(self) -> None:
        self.ticks: list[int] = []
        self.modes: list[str] = []
        self.force: list[np.ndarray] = []
        self.events: list = []

    def handle(self, snap) -> None:
        self.ticks.append(snap.tick)
        self.modes.append(snap.mode)
        self.force.append(snap.foot_force.copy())

    def event(self, ev) -> None:
        self.events.append(ev)

    def close(self, summary) -> None:
        self.summary = summary


class OneWildStep:
    """A real policy whose step ``at`` asks a hip to go far past its limit: a clamp the run must log as a warning."""

    def __init__(self, inner: OnnxPolicy, at: int) -> None:
        self.inner, self.contract, self.at, self.steps = inner, inner.contract, at, 0

    def reset(self) -> None:
        self.inner.reset()

    def step(self, obs: np.ndarray) -> np.ndarray:
        self.steps += 1
        act = self.inner.step(obs)
        if self.steps == self.at:
            act = act.copy()
            act[0, 0] = 50.0
        return act


def _transitions(events) -> list[str]:
    return [e for e in events if e.kind == "transition"]


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory, example_policy_path):
    """One 4 s auto run in lockstep (stand, policy with one wild step, sit), recorded."""
    cap = Capture()
    clock = FakeClock(100.0)
    opts = RunOptions(auto=True, duration=4, run_root=tmp_path_factory.mktemp("runs"), realtime=False,
                      keyboard=False, command=(0.4, 0.0, 0.0))
    result = run_session(opts, driver=SimDriver(ROBOT, clock=clock.now), clock=clock, install_signals=False,
                         policy=OneWildStep(OnnxPolicy.load(example_policy_path), at=20),
                         sinks=[rerun_sink_factory(), lambda *a: cap])
    return result, cap, Recording.load(result.run_dir / "telemetry.rrd")


def test_foot_signals_are_recorded_every_tick_for_all_four_legs(lockstep_run) -> None:
    result, cap, rec = lockstep_run
    n = len(cap.ticks)
    assert n == result.timing["ticks"] and n > 2500
    for leg in LEGS:
        force = rec.series(paths.foot_force(leg))
        assert force is not None and force.values.shape == (n, 1), leg
        assert np.array_equal(force.tick, np.array(cap.ticks))
        np.testing.assert_allclose(force.values[:, 0], [f[LEGS.index(leg)] for f in cap.force])
        for path in (paths.contact_measured(leg), paths.contact_expected(leg)):
            s = rec.series(path)
            assert s is not None and len(s.t) == n and set(np.unique(s.values)) <= {0.0, 1.0}, path
        # The schedule is only live in POLICY, where a trot wants each leg down about half the time.
        expected = rec.series(paths.contact_expected(leg)).values[:, 0]
        in_policy = np.array(cap.modes) == "POLICY"
        assert 0.3 < expected[in_policy].mean() < 0.7 and not expected[~in_policy].any()
    # The timeline is loop time since the first tick: exactly one period per tick on the fake clock.
    t = rec.series(paths.foot_force("FL")).t
    np.testing.assert_allclose(t, (np.array(cap.ticks) - cap.ticks[0]) / ROBOT.rates.command_hz, atol=1e-9)
    assert np.abs(rec.series(paths.TIMING_PERIOD_ERROR).values).max() < 1e-3  # us: float rounding only


def test_decimated_groups_have_their_rates_and_names(lockstep_run) -> None:
    _, cap, rec = lockstep_run
    n = len(cap.ticks)
    q = rec.series(paths.joints("FR", "q"))
    assert len(q.t) == math.ceil(n / 5) and q.values.shape[1] == 3
    assert q.names == ["hip q", "thigh q", "calf q"]
    assert len(rec.series(paths.BODY_VELOCITY_ESTIMATED).t) == math.ceil(n / 5)
    for path in (paths.SCENE_TRUNK, paths.SCENE_LEGS, paths.SCENE_FEET, paths.SCENE_FOOT_FORCES):
        assert rec.rows[path] == math.ceil(n / 20), path
    agreement = rec.series(paths.contact_agreement("FL"))
    in_policy = sum(m == "POLICY" for m in cap.modes)
    assert agreement is not None and abs(len(agreement.t) - in_policy / 10) <= 2
    assert ((agreement.values >= 0) & (agreement.values <= 1)).all()
    cmd = rec.series(paths.COMMAND_LINEAR)
    assert cmd.values[:, 0].max() == pytest.approx(0.4)
    # about fifty time series entities: far from the ~150 where the viewer slows down
    assert 40 <= len(rec.scalars) <= 60


def test_events_and_modes_reach_the_text_logs(lockstep_run) -> None:
    result, cap, rec = lockstep_run
    logged = [r for r in rec.texts[paths.EVENTS] if r.text.startswith("transition: ")]
    want = [e.reason for e in _transitions(cap.events)]
    assert [r.text.split(": ", 1)[1].rsplit(" [", 1)[0] for r in logged] == want
    assert [(e.transition.frm.value, e.transition.to.value) for e in _transitions(cap.events)] == [
        ("PASSIVE", "STAND"), ("STAND", "POLICY"), ("POLICY", "SIT"), ("SIT", "PASSIVE")]
    assert all(r.level == "INFO" for r in logged)
    clamps = [r for r in rec.texts[paths.EVENTS] if r.text.startswith("joint_limit")]
    assert clamps and all(r.level == "WARN" for r in clamps)
    # Events sit on the recording's timeline at the loop time they happened.
    origin = rec.values[paths.RUN_INFO][paths.CLOCK_ORIGIN]
    assert origin == pytest.approx(100.0)
    for r, e in zip(logged, _transitions(cap.events), strict=True):
        assert r.t == pytest.approx(e.t - origin, abs=1e-9)
    modes = [r.text.split()[0] for r in rec.texts[paths.MODE]]
    assert modes == ["PASSIVE", "STAND", "POLICY", "SIT", "PASSIVE"]
    assert "period error" in rec.documents[paths.TIMING_SUMMARY]
    stats = rec.series(paths.TIMING_STATS)
    assert stats.values.shape == (1, 4) and stats.values[0, 3] == result.timing["overruns"]


def test_the_blueprint_travels_in_the_file(lockstep_run) -> None:
    from rerun.chunk import RrdReader

    result, _, _ = lockstep_run
    reader = RrdReader(result.run_dir / "telemetry.rrd")
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1


def test_leg_points_are_a_chain_of_the_real_link_lengths() -> None:
    kin = Go2Kinematics(legs=tuple(LEGS))
    rng = np.random.default_rng(0)
    g = kin.geometry
    for _ in range(20):
        q = np.array(ROBOT.joints.default_pos) + rng.uniform(-0.4, 0.4, 12)
        pts = leg_points(kin, q)
        np.testing.assert_allclose(np.linalg.norm(pts[:, 1] - pts[:, 0], axis=1), g.thigh_offset, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(pts[:, 2] - pts[:, 1], axis=1), g.thigh_length, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(pts[:, 3] - pts[:, 2], axis=1),
                                   math.hypot(g.foot_x, g.calf_length), atol=1e-9)
        np.testing.assert_allclose(pts[:, 3], kin.forward(q))


_RECORDING_RUN = textwrap.dedent(
    """
    import sys, time
    from masq_deploy.config import load_robot_config
    from masq_deploy.telemetry.rerun_sink import RerunSink
    from masq_deploy.telemetry.tap import TickSnapshot

    sink = RerunSink(sys.argv[1], load_robot_config("go2"))
    print("writer", sink.writer_pid, flush=True)
    snap = TickSnapshot(mode="STAND")
    t0 = time.monotonic()
    k = 0
    while True:
        deadline = t0 + k * 0.002
        while time.monotonic() < deadline:
            time.sleep(0.0005)
        snap.t, snap.tick = time.monotonic(), k
        snap.foot_force[:] = k
        sink.handle(snap)
        print(k, flush=True)
        k += 1
    """
)


def _start_recording_run(run_dir):
    """A process that feeds a RerunSink 500 ticks a second; returns it and its writer's pid."""
    proc = subprocess.Popen([sys.executable, "-c", _RECORDING_RUN, str(run_dir)], stdout=subprocess.PIPE, text=True)
    first = proc.stdout.readline().split()
    assert first[:1] == ["writer"], first
    return proc, int(first[1])


def _read_ticks(proc, until: int) -> int:
    last = -1
    while last < until:
        line = proc.stdout.readline()
        assert line, "the recording process died"
        last = int(line)
    return last


def _gone(pid: int, timeout_s: float) -> bool:
    import os
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":  # exited, not yet reaped by its parent
                    return True
        except (ProcessLookupError, FileNotFoundError):
            return True
        time.sleep(0.05)
    return False


def _kept(run_dir) -> np.ndarray:
    force = Recording.load(run_dir / "telemetry.rrd").series(paths.foot_force("FL"))
    assert force is not None
    # what was kept is whole: every tick from the first to the last kept one, with its value
    assert np.array_equal(force.tick, np.arange(len(force.tick)))
    np.testing.assert_array_equal(force.values[:, 0], force.tick)
    return force.tick


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc for process states")
def test_a_killed_run_process_loses_only_the_ticks_not_yet_handed_over(tmp_path) -> None:
    proc, writer = _start_recording_run(tmp_path)
    try:
        last = _read_ticks(proc, 1500)  # 3 s at 500 Hz
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        last = max([last] + [int(x) for x in proc.stdout.read().split()])
    finally:
        if proc.poll() is None:
            proc.kill()
    # the writer sees the pipe close, writes what it has, finalizes the file and exits
    assert _gone(writer, 20.0)
    kept = int(_kept(tmp_path).max())
    print(f"run process killed after tick {last}: the file holds up to tick {kept}")
    assert last - kept < TICKS_PER_FRAME


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc for process states")
def test_a_killed_writer_loses_at_most_the_last_second(tmp_path) -> None:
    proc, writer = _start_recording_run(tmp_path)
    try:
        _read_ticks(proc, 1500)
        import os

        os.kill(writer, signal.SIGKILL)
        last = _read_ticks(proc, 0)  # the tick handed over when the writer died
        assert _gone(writer, 5.0)
        _read_ticks(proc, last + 50)  # the run goes on without its writer
    finally:
        proc.kill()
        proc.wait(timeout=10)
    kept = int(_kept(tmp_path).max())
    lost_s = (last - kept) * 0.002
    print(f"writer killed at tick {last}: the file holds up to tick {kept}, {lost_s:.3f} s lost")
    assert lost_s <= 1.0


def _listening(port: int) -> list[str]:
    """Local addresses listening on ``port`` (IPv4 and IPv6), from /proc/net."""
    found = []
    for name in ("tcp", "tcp6"):
        try:
            lines = open(f"/proc/net/{name}").read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.rsplit(":", 1)
            if state == "0A" and int(p, 16) == port:
                found.append(addr)
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/net")
def test_live_view_serves_on_loopback_only(tmp_path) -> None:
    port = 20000 + free_domain() * 7
    sink = RerunSink(tmp_path, ROBOT, live=f"grpc:{port}", record=False)
    try:
        assert sink.urls == [f"rerun+http://127.0.0.1:{port}/proxy"]
        assert _listening(port) == ["0100007F"]  # 127.0.0.1, and nothing else
    finally:
        sink.close({})
    assert not (tmp_path / "telemetry.rrd").exists()


def test_live_view_specs() -> None:
    assert LiveView.parse("grpc") == LiveView("grpc", 9876, 9090)
    assert LiveView.parse("web:9100") == LiveView("web", 9876, 9100)
    assert LiveView.parse("grpc:9900").grpc_port == 9900
    for bad in ("tcp", "web:x", "grpc:70000", "spawn:3"):
        with pytest.raises(ConfigError):
            LiveView.parse(bad)
    with pytest.raises(ConfigError):
        RerunSink("/nonexistent", ROBOT, record=False)


def test_view_fails_in_one_line_on_a_bad_target(tmp_path, capsys) -> None:
    (tmp_path / "policy.onnx").write_bytes(b"\x08\x01")
    (tmp_path / "fake.rrd").write_bytes(b"not a recording")
    for target, why in (
        (tmp_path / "missing.rrd", "no such file"),
        (tmp_path / "policy.onnx", "not a rerun recording"),
        (tmp_path / "fake.rrd", "bad header"),
        (tmp_path, "no telemetry.rrd"),
    ):
        assert main(["view", str(target)]) == 1
        err = capsys.readouterr().err.strip()
        assert why in err and len(err.splitlines()) == 1, err


def test_viewer_command_binds_loopback(tmp_path) -> None:
    from masq_deploy.cli.view_cmd import viewer_command

    cmd = viewer_command(tmp_path / "x.rrd", web=True, web_port=9191, grpc_port=9877)
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1"
    assert "--web-viewer" in cmd and cmd[cmd.index("--web-viewer-port") + 1] == "9191"


@pytest.mark.slow
def test_hil_dry_run_records_over_dds_with_ground_truth(tmp_path, example_policy_path) -> None:
    # On the fake robot's simulated clock, as a dry run by default: the loop's clock and the ground truth's stamps are
    # one clock, and the Go2's own config and 20 ms watchdog.
    loopback_dds()
    domain = free_domain()
    cap = Capture()
    with FakeRobotProcess(domain, duration=120) as robot:
        opts = RunOptions(interface="lo", domain=domain, auto=True, duration=4.0, run_root=tmp_path, realtime=False,
                          keyboard=False, policy=example_policy_path, command=(0.3, 0.0, 0.0), clock="sim")
        result = run_session(opts, install_signals=False,
                             sinks=[rerun_sink_factory(ground_truth=GroundTruth(domain, "lo", same_clock=True)),
                                    lambda *a: cap])
        robot.stop()
    assert result.exit_code == 0, result.reason
    delivered = json.loads((result.run_dir / "telemetry.json").read_text())["delivered"]
    rec = Recording.load(result.run_dir / "telemetry.rrd")
    for leg in LEGS:
        assert len(rec.series(paths.foot_force(leg)).t) == delivered == len(cap.ticks)
        assert len(rec.series(paths.contact_expected(leg)).t) == delivered
    # simulated time: every tick starts on its deadline, in the loop's own record (timing.json) and in the
    # recorder's, which measures it from the snapshots' times (to within float rounding: a deadline is a sum of
    # float periods)
    pe = rec.series(paths.TIMING_PERIOD_ERROR).values[:, 0]
    loop = result.timing["period_error"]
    assert np.abs(pe).max() < 1e-3 and loop["max_us"] == 0.0, (np.abs(pe).max(), loop)
    # ground truth at 100 Hz on the same clock, every sample of the run from its first tick: the fake robot publishes
    # one every fifth tick, the first after the tick that the first command answered. (It keeps stepping, slowly,
    # after the loop has gone, until it is stopped: the samples past the run's end depend on the host.)
    true_vel, true_pos = rec.series(paths.BODY_VELOCITY_TRUE), rec.series(paths.BODY_POSITION_TRUE)
    duration = rec.series(paths.foot_force("FL")).t[-1]
    assert true_vel is not None and np.allclose(np.diff(true_vel.t), 0.01, atol=1e-6), np.diff(true_vel.t)
    in_run = true_vel.t[true_vel.t <= duration + 1e-6]
    assert in_run[0] == pytest.approx(0.0, abs=1e-6) and len(in_run) == int(duration / 0.01 + 1e-6) + 1, (
        true_vel.t[[0, -1]], duration)
    assert 0.15 < np.median(true_pos.values[:, 2]) < 0.45  # the trunk height while standing and walking
    logged = [r.text for r in rec.texts[paths.EVENTS] if r.text.startswith("transition")]
    events = [json.loads(line) for line in (result.run_dir / "events.jsonl").read_text().splitlines()]
    moves = [e for e in events if e["kind"] == "transition"]
    assert [(e["from"], e["to"]) for e in moves] == [
        ("PASSIVE", "STAND"), ("STAND", "POLICY"), ("POLICY", "SIT"), ("SIT", "PASSIVE")]
    assert logged == [f"transition: {e['reason']} [{e['mode']}]" for e in moves]
    # the report prefers the truth for the distance
    png, txt, a = write_report(result.run_dir)
    assert a.has_truth and a.distance_source.startswith("true position")
    xy = true_pos.values[:, :2]
    assert a.distance_m == pytest.approx(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
    assert a.tracking_error_true is not None and png.stat().st_size > 50_000
