"""The gait report: numbers computed from a real recording whose contents are known, and a real run's report."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from masq_deploy.cli import main
from masq_deploy.config import load_robot_config
from masq_deploy.drivers.mujoco_sim.driver import SimDriver
from masq_deploy.runtime.clock import FakeClock
from masq_deploy.runtime.onnx_policy import OnnxPolicy
from masq_deploy.runtime.session import RunOptions, run_session
from masq_deploy.safety.supervisor import Mode, SafetyEvent
from masq_deploy.telemetry.analysis import analyze
from masq_deploy.telemetry.recording import Recording
from masq_deploy.telemetry.report import write_report
from masq_deploy.telemetry.rerun_sink import RerunSink, rerun_sink_factory
from masq_deploy.telemetry.tap import TickSnapshot

pytest.importorskip("matplotlib")

ROBOT = load_robot_config("go2")
LEGS = ROBOT.robot.legs
PERIOD = 1.0 / ROBOT.rates.command_hz
T0 = 50.0


def _png_size(path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


@pytest.fixture(scope="module")
def synthetic_run(tmp_path_factory):
    """A recording of known ticks: 1 s STAND, 2 s POLICY walking at 0.5 m/s, then a tilt fault into DAMPING.

    In POLICY the schedule is a 2 Hz trot; FR's foot never leaves the ground (so agrees half the time), RL's
    measured contact lags the schedule by 25 ms (a 10 % disagreement), FL and RR follow it exactly.
    """
    run_dir = tmp_path_factory.mktemp("synthetic") / "20260101-000000"
    run_dir.mkdir()
    sink = RerunSink(run_dir, ROBOT)
    snap = TickSnapshot()
    stand, policy, damp = 500, 1000, 250
    lag = round(0.025 / PERIOD)
    sdk = {leg: i for i, leg in enumerate(LEGS)}
    for k in range(stand + policy + damp):
        t = T0 + k * PERIOD
        mode = "STAND" if k < stand else "POLICY" if k < stand + policy else "DAMPING"
        if k == stand:
            sink.event(SafetyEvent(t, "transition", "STAND -> POLICY: test", Mode.POLICY))
        if k == stand + policy:
            sink.event(SafetyEvent(t, "transition", "POLICY -> DAMPING: tilt: test", Mode.DAMPING))
            sink.event(SafetyEvent(t, "tilt", "roll +0.90 pitch +0.00 rad beyond 0.8 rad", Mode.DAMPING))
        snap.t, snap.tick, snap.mode, snap.gait = t, k, mode, "trot" if mode == "POLICY" else ""
        snap.quat[:] = (1.0, 0.0, 0.0, 0.0)
        walking = mode == "POLICY"
        snap.lin_vel[:] = (0.5, 0.0, 0.0) if walking else (0.0, 0.0, 0.0)
        snap.commands[:] = (0.6, 0.0, 0.0) if walking else (0.0, 0.0, 0.0)

        def stance(j: int, leg: str) -> float:
            phase = (j - stand) * PERIOD * 2.0 + (0.5 if leg in ("FR", "RL") else 0.0)
            return float(phase % 1.0 < 0.5)

        for leg, i in sdk.items():
            snap.expected_stance[i] = stance(k, leg) if walking else 0.0
            if not walking or leg == "FR":
                snap.contact[i] = 1.0
            elif leg == "RL":
                snap.contact[i] = stance(max(k - lag, stand), leg)
            else:
                snap.contact[i] = snap.expected_stance[i]
            snap.foot_force[i] = 40.0 * snap.contact[i]
        sink.handle(snap)
    sink.close({"ticks": stand + policy + damp, "overruns": 3, "period_error": {"p50_us": 1.0, "p99_us": 2.0,
                                                                               "max_us": 3.0}})
    return run_dir, {"stand": stand, "policy": policy, "lag": lag}


def test_numbers_come_from_the_recording(synthetic_run) -> None:
    run_dir, known = synthetic_run
    a = analyze(run_dir)
    assert a.legs == ["FL", "FR", "RL", "RR"]
    assert a.policy_s == pytest.approx(2.0, abs=0.01)
    assert a.agreement["FL"] == pytest.approx(100.0) and a.agreement["RR"] == pytest.approx(100.0)
    assert a.agreement["FR"] == pytest.approx(50.0, abs=0.2)
    # RL lags by 12 ticks at each of the 8 schedule edges of 2 s of a 2 Hz trot, the first one excepted
    rl = 100.0 * (1.0 - 7 * known["lag"] / known["policy"])
    assert a.agreement["RL"] == pytest.approx(rl, abs=0.2)
    assert a.agreement_all == pytest.approx((200.0 + 50.0 + rl) / 4, abs=0.1)
    # 2 s at 0.5 m/s, integrated from the estimate (no truth in this recording)
    assert a.distance_m == pytest.approx(1.0, rel=0.01) and a.displacement_m == pytest.approx(1.0, rel=0.01)
    assert "estimated" in a.distance_source and not a.has_truth
    assert a.tracking_error_est == pytest.approx(0.1, abs=1e-9) and a.tracking_error_true is None
    assert a.overruns == 3
    assert [(k, r.split(" ")[0]) for _, k, r in a.events][-1] == ("tilt", "roll")
    assert a.events[-1][0] == pytest.approx((known["stand"] + known["policy"]) * PERIOD)
    assert [m for _, _, m in a.modes] == ["STAND", "POLICY", "DAMPING"]


def test_report_files_are_written_and_sane(synthetic_run) -> None:
    run_dir, _ = synthetic_run
    png, txt, a = write_report(run_dir)
    width, height = _png_size(png)
    assert 900 < width < 2500 and 1000 < height < 3000 and png.stat().st_size > 50_000
    text = txt.read_text()
    assert f"contact-schedule agreement (POLICY): {a.agreement_all:.1f} %" in text
    assert "distance: 1.00" in text and "integrated estimated velocity" in text
    assert "tilt: roll +0.90" in text and "events: tilt 1, transition 2" in text


def test_report_of_a_lockstep_run_through_the_cli(tmp_path, example_policy_path, capsys) -> None:
    clock = FakeClock(100.0)
    opts = RunOptions(auto=True, duration=3, run_root=tmp_path, realtime=False, keyboard=False, command=(0.3, 0, 0))
    result = run_session(opts, driver=SimDriver(ROBOT, clock=clock.now), clock=clock, install_signals=False,
                         policy=OnnxPolicy.load(example_policy_path), sinks=[rerun_sink_factory()])
    assert main(["report", str(result.run_dir), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert f"wrote {result.run_dir / 'report.png'}" in out
    text = (result.run_dir / "report.txt").read_text()
    # the agreement in the text is the recording's: recompute it from the contact series directly
    rec = Recording.load(result.run_dir / "telemetry.rrd")
    from masq_deploy.telemetry import paths

    same = total = 0
    for leg in LEGS:
        m, e = rec.series(paths.contact_measured(leg)), rec.series(paths.contact_expected(leg))
        policy = _policy_ticks(rec, m)
        same += int(((m.values[:, 0] > 0.5) == (e.values[:, 0] > 0.5))[policy].sum())
        total += int(policy.sum())
    assert f"agreement (POLICY): {100.0 * same / total:.1f} %" in text
    assert "ended: finished (exit 0, mode PASSIVE)" in text
    assert _png_size(result.run_dir / "report.png")[0] > 900


def _policy_ticks(rec: Recording, series) -> np.ndarray:
    """Ticks between the recorded STAND -> POLICY and POLICY -> SIT transitions."""
    from masq_deploy.telemetry import paths

    events = rec.texts[paths.EVENTS]
    start = next(r.t for r in events if "STAND -> POLICY" in r.text)
    stop = next(r.t for r in events if "POLICY -> SIT" in r.text)
    return (series.t >= start - 1e-9) & (series.t < stop - 1e-9)


def test_report_refuses_a_directory_without_a_recording(tmp_path, capsys) -> None:
    assert main(["report", str(tmp_path)]) == 1
    assert "no telemetry.rrd" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "nope")]) == 1
    assert "not a run directory" in capsys.readouterr().err
