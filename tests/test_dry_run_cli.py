"""``masq-deploy dry-run`` as a user runs it: a subprocess that starts the fake robot, stands, walks, sits."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from dds_helpers import patient_config_file

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.go2.go2 import Go2Driver
from masq_deploy.drivers.mujoco_sim.command_latency import load_command_log
from masq_deploy.drivers.mujoco_sim.sim_summary import SimSummary

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "masq_deploy.cli", *args]


def _sim_processes(parent: int) -> list[int]:
    """Fake robots started by the dry run with process id ``parent``."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            args = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if (
            b"masq_deploy.cli" in args
            and b"sim" in args
            and b"--parent-pid" in args
            and args[args.index(b"--parent-pid") + 1] == str(parent).encode()
        ):
            pids.append(int(proc.name))
    return pids


#: The command latency line of a dry run: the matched policy steps, their largest latency and how many never acted.
LATENCY = re.compile(r"max (\d+) ticks over (\d+) policy steps(?:, (\d+) never applied)?$")


def _latency(out: str) -> tuple[str, re.Match]:
    line = next(line for line in out.splitlines() if line.startswith("command latency (LowState tick to motors"))
    counted = LATENCY.search(line)
    assert counted, line
    return line, counted


def _transitions(run_dir: Path) -> list[str]:
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    return [f"{e['from']} -> {e['to']}" for e in events if e["kind"] == "transition"]


def _run_dir(out: str) -> Path:
    return Path(next(line.split(": ", 1)[1] for line in out.splitlines() if line.startswith("run directory:")))


def _sim_summary(out: str) -> SimSummary:
    """The fake robot's summary, as the dry run kept it in the run directory."""
    return SimSummary.read(_run_dir(out) / "sim_summary.json")


#: A console line about one limit or overrun event: detail the run directory keeps, not the console.
DETAIL_LINE = re.compile(r"\b(rate_limit|joint_limit|torque_limit|overrun):")


def _detail_on_console(proc: subprocess.CompletedProcess) -> list[str]:
    return [line for line in (proc.stdout + proc.stderr).splitlines() if DETAIL_LINE.search(line)]


def _walked(*flags: str, timeout: float) -> str:
    """Run ``masq-deploy dry-run --auto`` with ``flags``; assert that it stood, walked, sat and exited 0 with a
    timing summary and no per-event detail on the console, and return what it printed."""
    proc = subprocess.run(_cli("dry-run", "--auto", *flags), capture_output=True, text=True, timeout=timeout, cwd=REPO)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert not _detail_on_console(proc), proc.stdout + proc.stderr
    out = proc.stdout
    assert "timing summary:" in out and "period error" in out and "overruns" in out
    assert "ended: finished (mode PASSIVE)" in out
    assert _transitions(_run_dir(out)) == ["PASSIVE -> STAND", "STAND -> POLICY", "POLICY -> SIT", "SIT -> PASSIVE"]
    return out


def test_dry_run_auto_stands_walks_sits_and_exits_zero(tmp_path: Path, example_policy_path: Path) -> None:
    # On the fake robot's simulated clock (the default) with the Go2's own config and 20 ms state watchdog: however
    # busy the host, the run is the same run.
    out = _walked("--policy", str(example_policy_path), "--duration", "8", "--runs", str(tmp_path), timeout=180)
    assert "overruns 0 (0.0 %)" in out
    # The 8 s run is 2 s of STAND and 6 s of walking, then 1 s at zero velocity before SIT: 7 s of POLICY at 50 Hz.
    # Every one of those 350 policy steps' targets reached the fake robot's motors on the tick after the state it was
    # computed from (the policy thread's), the first on that state's own tick (its command log joined with what the
    # loop sent); so does the 'policy' line of the summary.
    line, counted = _latency(out)
    assert line.endswith("median 1, p95 1, max 1 ticks over 350 policy steps"), line
    assert "policy        350 steps on its own thread, actions one tick after the observation; 0 late" in out
    run_dir = _run_dir(out)
    # 11 s of simulated time (STAND 2 s, POLICY 7 s, SIT 2 s) in 2 ms ticks, and the two ticks that ask for STAND
    # (it starts on the next) and that find SIT done; every tick started on its deadline and read a fresh state.
    timing = json.loads((run_dir / "timing.json").read_text())
    assert timing["ticks"] == 5502, timing
    assert timing["period_error"]["max_us"] == 0.0, timing["period_error"]
    assert timing["states"] == {"used": 5502, "late": 0, "unseen": 0, "imu_skipped": 0}, timing["states"]
    # The targets the limits held back were counted, and are in events.jsonl, not on the console (_walked).
    counts = json.loads((run_dir / "summary.json").read_text())["events"]
    assert counts.get("rate_limit", 0) > 0, counts
    kinds = {json.loads(line)["kind"] for line in (run_dir / "events.jsonl").read_text().splitlines()}
    assert "rate_limit" in kinds, kinds
    assert "limits and overruns (each in events.jsonl): " in out


def test_a_dry_run_prints_its_mode_changes_and_a_fault_but_no_detail(tmp_path: Path) -> None:
    # A joint reads NaN 3 s in, while walking: the run damps and exits 1, and the console says so.
    applied = tmp_path / "applied.npz"
    proc = subprocess.run(
        _cli("dry-run", "--auto", "--duration", "8", "--runs", str(tmp_path), "--no-record",
             "--sim-arg=--fault=3:nan_joint:4", f"--sim-arg=--command-log={applied}"),
        capture_output=True, text=True, timeout=180, cwd=REPO,
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr
    err = proc.stderr.splitlines()
    assert [line for line in err if line.startswith("mode ")] == [
        "mode PASSIVE -> STAND: auto: stand up",
        "mode STAND -> POLICY: auto: stood up",
        "mode POLICY -> DAMPING: bad_state: q holds NaN or Inf",
    ], proc.stderr
    assert "WARNING masq_deploy.safety.supervisor: [DAMPING] bad_state: q holds NaN or Inf" in err, proc.stderr
    assert not _detail_on_console(proc), proc.stdout + proc.stderr
    assert "ended: damping: bad_state: q holds NaN or Inf (mode DAMPING)" in proc.stdout
    run_dir = _run_dir(proc.stdout)
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    assert {"kind": "bad_state", "reason": "q holds NaN or Inf"}.items() <= next(
        e for e in events if e["kind"] == "bad_state").items()
    # Every record at INFO and up is in run.log, the limits' detail too.
    log = (run_dir / "run.log").read_text()
    assert "rate_limit: target change limited per tick" in log and "bad_state: q holds NaN or Inf" in log
    # The command log asked of the fake robot is the one the dry run read (its latency line) and it is kept: from
    # the fault's instant on, its motors acted only on the driver's damping frame.
    assert "command latency (LowState tick to motors" in proc.stdout, proc.stdout
    log = load_command_log(applied)
    fault_ms = round(next(e for e in events if e["kind"] == "bad_state")["t"] * 1e3)
    after = log.crc[log.applied_ms >= fault_ms]
    assert after.size >= 1 and set(after.tolist()) == {Go2Driver(load_robot_config("go2")).watchdog_crc}
    assert log.crc[log.applied_ms < fault_ms].size > 100


@pytest.mark.realtime
def test_a_real_time_dry_run_stands_walks_sits_and_exits_zero(tmp_path: Path, example_policy_path: Path) -> None:
    # Keeps the real-time path (--clock wall: both sides on this host's monotonic clock, as on the robot) honest.
    # Needs a host that holds either process up no longer than a 250 ms state watchdog: a shared 2-vCPU VM, whose
    # hypervisor takes the CPU away 5-20 ms at times, does. Checks that the run stands, walks and sits, and that the
    # policy's targets reach the motors over DDS in real time.
    out = _walked("--clock", "wall", "--robot", str(patient_config_file(tmp_path)), "--policy",
                  str(example_policy_path), "--duration", "8", "--runs", str(tmp_path), timeout=90)
    # 7 s of POLICY at 50 Hz is 350 steps, give or take the one whose tick a late start moves across either end. A
    # step's targets go out ten times over 20 ms, so a host that holds the loop up 5-20 ms loses at most the one or
    # two steps whose frames fall in its catch-up burst, each time: a tenth of them covers many such stalls in one
    # 11 s run.
    line, counted = _latency(out)
    matched, lost = int(counted[2]), int(counted[3] or 0)
    assert abs(matched + lost - 350) <= 2 and lost <= 35, line
    # On absolute deadlines the loop catches up on such stalls instead of skipping ticks: 11 s is about 5500.
    assert json.loads((_run_dir(out) / "timing.json").read_text())["ticks"] > 5400


@pytest.mark.realtime
def test_a_stalled_fake_robot_trips_the_watchdog_and_the_dry_run_names_the_cause(
    tmp_path: Path, example_policy_path: Path
) -> None:
    # In real time: the fake robot freezes for 400 ms (physics and publishing) while walking, as a host that does
    # not run it would, past a 250 ms state watchdog that the test host's own stalls do not reach.
    proc = subprocess.run(
        _cli(
            "dry-run",
            "--clock",
            "wall",
            "--robot",
            str(patient_config_file(tmp_path)),
            "--policy",
            str(example_policy_path),
            "--auto",
            "--duration",
            "10",
            "--runs",
            str(tmp_path),
            "--no-record",
            "--sim-arg=--fault=6:stall:0.4",
        ),
        capture_output=True,
        text=True,
        timeout=90,
        cwd=REPO,
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "ended: damping: state_timeout" in proc.stdout
    note = next(line for line in proc.stderr.splitlines() if line.startswith("note: the fake robot itself was held up"))
    held_ms = float(note.split("held up ", 1)[1].split(" ms", 1)[0])
    assert 395.0 < held_ms < 450.0, note
    assert "check --latency" in note
    summary = _sim_summary(proc.stdout)
    assert summary.fault_count("stall") == 1 and summary.stalls_over_state_timeout >= 1


def test_on_sim_time_a_stalled_fake_robot_pauses_the_clock_and_the_dry_run_finishes(
    tmp_path: Path, example_policy_path: Path
) -> None:
    # The same 400 ms freeze on the simulated clock (the default), against the Go2's own 20 ms watchdog: a host that
    # does not run the fake robot stops its time too, so the controller sees no silence at all.
    out = _walked("--policy", str(example_policy_path), "--duration", "10", "--runs", str(tmp_path),
                  "--no-record", "--sim-arg=--fault=6:stall:0.4", timeout=120)
    assert _sim_summary(out).fault_count("stall") == 1
    assert "state_timeout" not in json.loads((_run_dir(out) / "summary.json").read_text())["events"]
    # 2 s of STAND, 8 s walking and 1 s stopping: 9 s of POLICY, 450 policy steps, every one on the tick after its
    # state's (the policy thread's).
    line, _ = _latency(out)
    assert line.endswith("median 1, p95 1, max 1 ticks over 450 policy steps"), line


def test_policy_inline_puts_each_step_out_on_its_own_states_tick(tmp_path: Path, example_policy_path: Path) -> None:
    out = _walked("--policy", str(example_policy_path), "--duration", "3", "--runs", str(tmp_path), "--no-record",
                  "--policy-inline", timeout=120)
    # 2 s of STAND, 1 s walking and 1 s stopping: 100 steps, each computed and sent on the tick of the state it
    # observed.
    line, _ = _latency(out)
    assert line.endswith("median 0, p95 0, max 0 ticks over 100 policy steps"), line
    assert "policy        100 steps inline; 0 late" in out
    assert json.loads((_run_dir(out) / "options.json").read_text())["policy_thread"] is False


def _entered_policy(runs: Path) -> bool:
    """Whether a dry run writing under ``runs`` has logged its STAND -> POLICY transition."""
    return any("STAND -> POLICY" in events.read_text() for events in runs.glob("*/events.jsonl"))


def _halting(runs: Path) -> bool:
    return any('"kind": "stopping"' in events.read_text() for events in runs.glob("*/events.jsonl"))


def _interrupted_dry_run(
    runs: Path, policy: Path, signum: int = signal.SIGINT, then: int | None = None
) -> tuple[subprocess.Popen, str, str]:
    """A dry run (simulated time, the Go2's config) sent ``signum`` once it walks, and ``then`` once it has begun to
    halt when given; returns the process and its output."""
    runs.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen(
        _cli("dry-run", "--policy", str(policy), "--auto", "--runs", str(runs)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        deadline = time.monotonic() + 20
        while not _sim_processes(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        if not _sim_processes(proc.pid):
            proc.kill()
            raise AssertionError("the fake robot did not start: " + " ".join(proc.communicate()))
        # Walking: the run directory's events (flushed as they happen) show POLICY entered, or the run already
        # ended by itself. A fixed wait lost the race on a slow host, whose dry run was still starting at 5 s.
        deadline = time.monotonic() + 40
        while proc.poll() is None and not _entered_policy(runs) and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        proc.send_signal(signum)
        if then is not None:
            # As soon as the walk is halting: the halt lasts 1 s of the loop's clock, and on simulated time that can
            # pass in a fraction of a second of the host's (a fixed wait of 0.3 s once let the sit begin first).
            deadline = time.monotonic() + 20
            while not _halting(runs) and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.005)
            proc.send_signal(then)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc, out, err


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGHUP, signal.SIGQUIT, signal.SIGTERM])
def test_a_stop_signal_halts_sits_then_exits_and_the_fake_robot_goes_with_it(
    tmp_path: Path, example_policy_path: Path, signum: int
) -> None:
    # SIGHUP is an ssh session that dropped; SIGQUIT, Ctrl-\. Each once killed the controller at full stiffness.
    name = signal.Signals(signum).name
    proc, out, err = _interrupted_dry_run(tmp_path, example_policy_path, signum)
    assert proc.returncode == 130, out + err
    assert "ended: interrupted" in out
    run_dir = _run_dir(out)
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    stopping = [e for e in events if e["kind"] == "stopping"]
    to_sit = [e for e in events if e["reason"].startswith("POLICY -> SIT")]
    assert len(stopping) == 1 and name in stopping[0]["reason"], events
    # The walk halts at zero velocity for a second of the loop's clock before it sits, then the run ends passive.
    assert len(to_sit) == 1 and to_sit[0]["t"] - stopping[0]["t"] == pytest.approx(1.0, abs=0.005)
    assert events[-1]["reason"].startswith("SIT -> PASSIVE"), events[-1]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["final_mode"] == "PASSIVE" and summary["driver"]["commands_sent"] > 0
    time.sleep(0.5)
    assert not _sim_processes(proc.pid), "the fake robot outlived the run"


def test_a_second_stop_signal_damps_at_once(tmp_path: Path, example_policy_path: Path) -> None:
    proc, out, err = _interrupted_dry_run(tmp_path, example_policy_path, signal.SIGTERM, then=signal.SIGHUP)
    run_dir = _run_dir(out)
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert proc.returncode == 1 and summary["final_mode"] == "DAMPING", out + err
    assert any(e["kind"] == "estop" and "SIGHUP again" in e["reason"] for e in events), events
    assert not any(e["reason"].startswith("POLICY -> SIT") for e in events), events


def test_killed_dry_run_takes_the_fake_robot_down(tmp_path: Path, example_policy_path: Path) -> None:
    proc = subprocess.Popen(
        _cli("dry-run", "--policy", str(example_policy_path), "--auto", "--runs", str(tmp_path)),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=REPO,
    )
    deadline = time.monotonic() + 20
    while not _sim_processes(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    sims = _sim_processes(proc.pid)
    assert sims
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=5)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and any(_alive(p) for p in sims):
        time.sleep(0.1)
    assert not any(_alive(p) for p in sims), "the fake robot outlived a killed run"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill(0); it is gone for our purpose
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split()[2] != "Z"


def test_unknown_flag_is_a_one_line_usage_error() -> None:
    proc = subprocess.run(_cli("dry-run", "--bogus"), capture_output=True, text=True, timeout=30, cwd=REPO)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "unrecognized arguments: --bogus" in proc.stderr


@pytest.mark.parametrize("text", ["nan,0,0", "0,inf,0", "0.5,0"])
def test_a_velocity_command_that_is_not_three_finite_numbers_is_a_usage_error(text: str) -> None:
    proc = subprocess.run(_cli("dry-run", "--command", text), capture_output=True, text=True, timeout=30, cwd=REPO)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "argument --command: expected" in proc.stderr
    assert repr(text) in proc.stderr


@pytest.mark.parametrize(
    ("profile", "expected"),
    [
        ("[[segment]]\nduration = 1.0\nvelocity = [nan, 0.0, 0.0]\n", "segment[0].velocity[0]: expected a finite"),
        ('[[segment]]\nduration = 1.0\ngait = "gallop"\n', "profile.toml: a segment's gait 'gallop' is not in"),
    ],
)
def test_a_bad_command_profile_is_refused_before_the_fake_robot_starts(
    tmp_path: Path, example_policy_path: Path, profile: str, expected: str
) -> None:
    path = tmp_path / "profile.toml"
    path.write_text(profile)
    args = _cli("dry-run", "--policy", str(example_policy_path), "--auto", "--commands", str(path), "--runs",
                str(tmp_path / "runs"))
    proc = subprocess.run(args, capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and expected in proc.stderr
    # Nothing started: no fake robot's ready line or summary, no run directory.
    assert "masq-deploy sim" not in proc.stdout and "fake robot" not in proc.stdout + proc.stderr
    assert not (tmp_path / "runs").exists()


def test_a_dry_run_on_another_robot_runs_the_fake_robot_as_it_and_keeps_it(tmp_path: Path) -> None:
    from masq_deploy.evaluation.dynamics_ranges import HELD_OUT

    out = _walked("--dynamics", "heavy_weak", "--duration", "4", "--runs", str(tmp_path), timeout=180)
    ready = next(line for line in out.splitlines() if line.startswith("masq-deploy sim: ready"))
    assert f"robot: {HELD_OUT['heavy_weak'].describe()})" in ready, ready
    assert json.loads((_run_dir(out) / "dynamics.json").read_text()) == HELD_OUT["heavy_weak"].to_dict()
    bad = tmp_path / "robot.json"
    bad.write_text(json.dumps({"dynamics": {"motor_strength": 9.0}}))
    proc = subprocess.run(_cli("dry-run", "--auto", "--dynamics", str(bad), "--runs", str(tmp_path / "none")),
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 1 and proc.stderr.strip().count("\n") == 0, proc.stderr
    assert "robot.json: dynamics.motor_strength: expected a number in [0.3, 1.5], got 9.0" in proc.stderr
    assert "masq-deploy sim" not in proc.stdout and not (tmp_path / "none").exists()
