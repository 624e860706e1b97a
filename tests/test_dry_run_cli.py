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
from dds_helpers import lost_steps_allowed, on_a_quiet_host, patient_config_file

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


#: What the dry run prints when the host, holding up the fake robot or the loop, tripped the state watchdog.
HOST_STALL_NOTE = "itself was held up"


def test_dry_run_auto_stands_walks_sits_and_exits_zero(tmp_path: Path, example_policy_path: Path) -> None:
    # The Go2's config but for a 250 ms state watchdog: the subject is the run path, and a shared or virtual host
    # holds the fake robot or the loop up past 20 ms at times (see `masq-deploy check --latency`).
    args = _cli("dry-run", "--robot", str(patient_config_file(tmp_path)), "--policy", str(example_policy_path),
                "--auto", "--duration", "8", "--runs", str(tmp_path))
    # A host that held a side up past even that says so, and that run tells nothing about the run path: it is run
    # again.
    proc = on_a_quiet_host(
        lambda i: subprocess.run(args, capture_output=True, text=True, timeout=90, cwd=REPO),
        lambda p: next((line for line in p.stderr.splitlines() if HOST_STALL_NOTE in line), None)
        if p.returncode == 1 else None,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert "timing summary:" in out and "period error" in out and "overruns" in out
    assert "ended: finished (mode PASSIVE)" in out
    # The fake robot's command log joined with what the loop sent: the policy steps' targets reached the motors
    # (see `lost_steps_allowed` for the few a shared host loses).
    latency = next(line for line in out.splitlines() if line.startswith("command latency (LowState tick to motors"))
    counted = re.search(r"max (\d+) ticks over (\d+) policy steps(?:, (\d+) never applied)?$", latency)
    assert counted and int(counted[2]) > 50, latency
    assert int(counted[3] or 0) <= lost_steps_allowed(int(counted[2])), latency
    run_dir = Path(next(line.split(": ", 1)[1] for line in out.splitlines() if line.startswith("run directory:")))
    kinds = [
        json.loads(line)["reason"].split(":")[0]
        for line in (run_dir / "events.jsonl").read_text().splitlines()
        if json.loads(line)["kind"] == "transition"
    ]
    assert kinds == ["PASSIVE -> STAND", "STAND -> POLICY", "POLICY -> SIT", "SIT -> PASSIVE"]
    assert json.loads((run_dir / "timing.json").read_text())["ticks"] > 4000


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
    summary = json.loads(next(line for line in proc.stdout.splitlines() if "sim: stopped" in line).split("stopped ")[1])
    assert summary["fault_stall"] == 1 and summary["stalls_over_state_timeout"] >= 1


def test_on_sim_time_a_stalled_fake_robot_pauses_the_clock_and_the_dry_run_finishes(
    tmp_path: Path, example_policy_path: Path
) -> None:
    # The same 400 ms freeze on the simulated clock (the default), against the Go2's own 20 ms watchdog: a host that
    # does not run the fake robot stops its time too, so the controller sees no silence at all.
    proc = subprocess.run(
        _cli("dry-run", "--policy", str(example_policy_path), "--auto", "--duration", "10", "--runs", str(tmp_path),
             "--no-record", "--sim-arg=--fault=6:stall:0.4"),
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "ended: finished (mode PASSIVE)" in proc.stdout
    summary = json.loads(next(line for line in proc.stdout.splitlines() if "sim: stopped" in line).split("stopped ")[1])
    assert summary["fault_stall"] == 1
    assert "state_timeout" not in proc.stdout
    assert "max 0 ticks" in next(line for line in proc.stdout.splitlines() if line.startswith("command latency"))


def _entered_policy(runs: Path) -> bool:
    """Whether a dry run writing under ``runs`` has logged its STAND -> POLICY transition."""
    return any("STAND -> POLICY" in events.read_text() for events in runs.glob("*/events.jsonl"))


def _interrupted_dry_run(runs: Path, policy: Path) -> tuple[subprocess.Popen, str, str]:
    """A dry run with a 250 ms state watchdog, Ctrl-C'd once it walks; returns the process and its output."""
    runs.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen(
        _cli("dry-run", "--robot", str(patient_config_file(runs)), "--policy", str(policy), "--auto", "--runs",
             str(runs)),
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
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc, out, err


def test_ctrl_c_sits_then_exits_and_the_fake_robot_goes_with_it(tmp_path: Path, example_policy_path: Path) -> None:
    # The host can hold a side up past even that watchdog before the Ctrl-C (the dry run says which): run it again.
    proc, out, err = on_a_quiet_host(
        lambda i: _interrupted_dry_run(tmp_path / f"try{i}", example_policy_path),
        lambda run: next((line for line in run[2].splitlines() if HOST_STALL_NOTE in line), None)
        if run[0].returncode == 1 else None,
    )
    assert proc.returncode == 130, out + err
    assert "ended: interrupted" in out
    run_dir = Path(next(line.split(": ", 1)[1] for line in out.splitlines() if line.startswith("run directory:")))
    reasons = [json.loads(line)["reason"] for line in (run_dir / "events.jsonl").read_text().splitlines()]
    assert any("-> SIT: interrupted" in r for r in reasons), reasons
    time.sleep(0.5)
    assert not _sim_processes(proc.pid), "the fake robot outlived the run"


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
