"""The zenoh operator link on loopback: real sessions, explicit tcp/127.0.0.1 endpoints, no multicast.

Robot and operators run in this process (a second process where the test is about crossing one); each
session is closed by its fixture or test, and every wait is bounded.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from link_helpers import free_endpoint

from masq_deploy.cli import main
from masq_deploy.errors import ConfigError
from masq_deploy.remote import messages as m
from masq_deploy.remote.link_config import LinkConfig, RemoteLinkError, open_session
from masq_deploy.remote.operator_link import OperatorLink, TelemetryListener, TeleopStreamer
from masq_deploy.remote.robot import RobotLink
from masq_deploy.runtime.keyboard import handle_key
from masq_deploy.runtime.operator import OperatorInput
from masq_deploy.safety.supervisor import Mode, SafetyEvent
from masq_deploy.telemetry.tap import TickSnapshot, wait_until

HERE = Path(__file__).resolve().parent


@pytest.fixture
def credentials(tmp_path: Path) -> Path:
    p = tmp_path / "zenoh_users"
    p.write_text("operator:correct-horse\n", encoding="utf-8")
    p.chmod(0o600)
    return p


def _robot(closing, ep: str, **kw) -> RobotLink:
    # Requests that keep for 30 s: these tests pop them after network waits on a shared host (the link's own
    # input drops a request after 0.5 s of loop time; tests/runtime/test_operator.py covers that).
    kw.setdefault("operator", OperatorInput(streaming=True, request_ttl_s=30.0))
    creds = kw.pop("credentials", None)
    link = RobotLink(LinkConfig.for_robot(listen=[ep], credentials=creds), **kw)
    closing(link)
    return link.open()


def _operator(closing, ep: str, **kw) -> OperatorLink:
    creds = kw.pop("credentials", None)
    link = OperatorLink(LinkConfig.for_operator(ep, credentials=creds), **kw)
    closing(link)
    return link.open()


#: The session id of the commands these tests put by hand.
SID = "0123456789abcdef"
_seq = iter(range(1, 1 << 30))


def _cmd(suffix: str, **fields) -> bytes:
    """A valid command, numbered after every other one this module made."""
    return m.encode(suffix, **fields, sid=SID, seq=next(_seq))


def _tail() -> str:
    """The replay fields for a hand-written command's JSON."""
    return f', "sid": "{SID}", "seq": {next(_seq)}'


# ---- configuration ------------------------------------------------------------------------------------
def test_listening_off_loopback_needs_credentials(credentials: Path) -> None:
    with pytest.raises(ConfigError, match="needs authentication"):
        LinkConfig.for_robot(listen=["tcp/0.0.0.0:7447"])
    with pytest.raises(ConfigError, match="needs authentication"):
        LinkConfig.for_robot(listen=["tcp/[::]:7447"])
    with pytest.raises(ConfigError, match="needs authentication"):
        LinkConfig.for_robot(connect=["tcp/10.1.2.3:7447"])  # a router elsewhere relays anyone's commands
    with pytest.raises(ConfigError, match="expected PROTOCOL/HOST:PORT"):
        LinkConfig.for_robot(listen=["127.0.0.1:7447"])
    exposed = LinkConfig.for_robot(listen=["tcp/0.0.0.0:7447"], credentials=credentials).to_json()
    assert exposed["transport"]["auth"]["usrpwd"]["user"] == "operator"
    default = LinkConfig.for_robot().to_json()
    assert default["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert default["scouting"]["multicast"]["enabled"] is False
    for bad in ("", "no-colon\n", "user:pw\n\n", " user:pw\n"):
        (credentials.parent / "bad").write_text(bad, encoding="utf-8")
        with pytest.raises(ConfigError):
            LinkConfig.for_robot(credentials=credentials.parent / "bad")


def test_run_refuses_an_exposed_listener_in_one_line(capsys) -> None:
    code = main(["run", "--zenoh-listen", "tcp/0.0.0.0:7447", "--no-rt"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and len(err.splitlines()) == 1
    assert "needs authentication" in err and "--zenoh-credentials" in err


# ---- telemetry ----------------------------------------------------------------------------------------
def _snap(t: float, tick: int) -> TickSnapshot:
    s = TickSnapshot(t=t, tick=tick, mode="POLICY", gait="trot")
    s.lin_vel[:] = (0.31, -0.02, 0.0)
    s.commands[:] = (0.4, 0.0, 0.1)
    s.contact[:] = (1, 0, 0, 1)
    s.expected_stance[:] = (1, 0, 0, 1)
    s.foot_force[:] = (30.0, 2.0, 1.0, np.nan)
    return s


def test_telemetry_reaches_a_second_process(closing, tmp_path: Path) -> None:
    ep = free_endpoint()
    robot = _robot(closing, ep, robot_id="rex")
    probe = subprocess.Popen(
        [sys.executable, str(HERE / "telemetry_probe.py"), ep, "rex"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert probe.stdout.readline().strip() == "ready"
        assert robot.operators == set()  # a watcher is no operator
        tick, t = 0, 100.0
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:  # 500 ticks per second of loop time, as the tap hands them over
            robot.handle(_snap(t, tick))
            tick, t = tick + 1, t + 0.002
            time.sleep(0.002)
        robot.event(SafetyEvent(t, "operator_left", "a test", Mode.POLICY))
        time.sleep(0.2)
        robot.close({"ticks": tick, "telemetry": {"dropped": 0}})
        out, err = probe.communicate(timeout=20)
    finally:
        if probe.poll() is None:
            probe.kill()
            probe.communicate()
    assert probe.returncode == 0, err
    lines = [json.loads(line) for line in out.splitlines()]
    states = [x["msg"] for x in lines if x["key"] == "state"]
    assert len(states) >= 20
    ts = [s["t"] for s in states]
    assert all(b - a >= 0.0199 for a, b in zip(ts, ts[1:], strict=False)), "state is decimated to 50 Hz"
    s = states[-1]
    assert s["mode"] == "POLICY" and s["gait"] == "trot" and s["cmd"] == [0.4, 0.0, 0.1]
    assert s["contact"] == [1, 0, 0, 1] and s["force"][3] is None  # NaN travels as null
    assert s["rpy"] == [0.0, 0.0, 0.0]
    events = [x["msg"] for x in lines if x["key"] == "event"]
    assert events == [{"t": pytest.approx(t), "kind": "operator_left", "reason": "a test", "mode": "POLICY"}]
    summary = next(x["msg"] for x in lines if x["key"] == "summary")
    assert summary["summary"]["ticks"] == tick and summary["link"]["published"]["telemetry/state"] >= len(states)
    assert next(x["msg"] for x in lines if x["key"] == "dropped") == {}


# ---- commands -----------------------------------------------------------------------------------------
def test_teleop_keys_reach_the_robots_operator_input(closing) -> None:
    ep = free_endpoint()
    robot = _robot(closing, ep)
    op_link = _operator(closing, ep, name="alice")
    assert op_link.wait_for_robot(5.0)
    local = OperatorInput()
    streamer = TeleopStreamer(op_link, local).start()
    try:
        for key in "wwwa1t":
            handle_key(local, key, time.monotonic())
        assert wait_until(lambda: abs(robot.operator.snapshot().vx - 0.3) < 1e-9, 5.0), robot.stats()
        assert robot.operator.snapshot().vy == pytest.approx(0.05)
        assert wait_until(lambda: robot.operator.snapshot().gait == "trot", 5.0)
        assert wait_until(lambda: robot.received["cmd/mode"] == 1, 5.0)
        assert robot.operator.pop_requests() == [("stand", "remote stand")]
        handle_key(local, " ", time.monotonic())
        assert wait_until(lambda: robot.received["cmd/estop"] == 1, 5.0)
        assert robot.operator.pop_estops() == ["remote e-stop: keyboard space (e-stop)"]
        # The stream is the heartbeat: it keeps coming while no key is pressed.
        n = robot.received["cmd/twist"]
        heard = robot.operator.snapshot().last_heard
        assert wait_until(lambda: robot.received["cmd/twist"] >= n + 5, 5.0)
        assert robot.operator.snapshot().last_heard > heard
        # Holding a key does not wind the command up past the limit the robot accepts.
        for _ in range(30):
            handle_key(local, "w", time.monotonic())
        assert wait_until(lambda: robot.operator.snapshot().vx == 1.0 and local.snapshot().vx == 1.0, 5.0)
    finally:
        streamer.stop()
    assert robot.dropped == {}


def _raw_put(session, key: str, payload: bytes | str) -> None:
    session.put(key, payload.encode() if isinstance(payload, str) else payload)


def test_malformed_messages_are_dropped_and_counted_never_acted_on(closing) -> None:
    ep = free_endpoint()
    robot = _robot(closing, ep)
    raw = open_session(LinkConfig.for_operator(ep))
    closing(raw)
    token = raw.liveliness().declare_token("masq/go2/operator/raw")
    assert wait_until(lambda: robot.operators == {"raw"}, 5.0)
    t = _tail
    cases = [
        ("cmd/twist", b"{not json", "bad_json"),
        ("cmd/twist", b"\xff\xfe", "bad_json"),
        ("cmd/twist", "[1, 2, 3]", "not_object"),
        ("cmd/twist", '{"vx": 0.5, "vy": 0, "wz": 0' + t() + "}", "bad_version"),
        ("cmd/twist", '{"v": 2, "vx": 0.5, "vy": 0, "wz": 0' + t() + "}", "bad_version"),
        ("cmd/twist", '{"v": true, "vx": 0.5, "vy": 0, "wz": 0' + t() + "}", "bad_version"),
        ("cmd/twist", '{"v": 1, "vx": "0.5", "vy": 0, "wz": 0' + t() + "}", "bad_type"),
        ("cmd/twist", '{"v": 1, "vx": true, "vy": 0, "wz": 0' + t() + "}", "bad_type"),
        ("cmd/twist", '{"v": 1, "vx": NaN, "vy": 0, "wz": 0' + t() + "}", "not_finite"),
        ("cmd/twist", '{"v": 1, "vx": 1e999, "vy": 0, "wz": 0' + t() + "}", "not_finite"),
        ("cmd/twist", '{"v": 1, "vx": -Infinity, "vy": 0, "wz": 0' + t() + "}", "not_finite"),
        ("cmd/twist", '{"v": 1, "vx": 50.0, "vy": 0, "wz": 0' + t() + "}", "out_of_range"),
        ("cmd/twist", '{"v": 1, "vx": 1' + "0" * 400 + ', "vy": 0, "wz": 0' + t() + "}", "out_of_range"),
        ("cmd/twist", '{"v": 1, "vx": 1' + "0" * 4400 + ', "vy": 0, "wz": 0' + t() + "}", "too_large"),
        ("cmd/twist", '{"v": 1, "vx": 0.5, "vy": 0' + t() + "}", "missing_field"),
        ("cmd/twist", '{"v": 1, "vx": 0.5, "vy": 0, "wz": 0}', "missing_field"),  # no sid, seq
        ("cmd/twist", '{"v": 1, "vx": 0.5, "vy": 0, "wz": 0, "sid": "short", "seq": 1}', "out_of_range"),
        ("cmd/twist", '{"v": 1, "vx": 0.5, "vy": 0, "wz": 0, "sid": "' + SID + '", "seq": 0}', "out_of_range"),
        ("cmd/twist", '{"v": 1, "vx": 0.5, "vy": 0, "wz": 0, "turbo": 1' + t() + "}", "unknown_field"),
        ("cmd/twist", b"{" + b" " * 5000 + b"}", "too_large"),
        ("cmd/gait", '{"v": 1, "name": "moonwalk"' + t() + "}", "unknown_gait"),
        ("cmd/gait", '{"v": 1, "name": 3' + t() + "}", "bad_type"),
        ("cmd/mode", '{"v": 1, "action": "fly"' + t() + "}", "unknown_action"),
        ("cmd/estop", '{"v": 1, "reason": 7' + t() + "}", "bad_type"),
        ("cmd/estop", '{"v": 1, "reason": "' + "x" * 300 + '"' + t() + "}", "out_of_range"),
    ]
    expected: dict[str, int] = {}
    for suffix, payload, reason in cases:
        _raw_put(raw, f"masq/go2/{suffix}", payload)
        expected[reason] = expected.get(reason, 0) + 1
        # One at a time: unnumbered, a message shed by the link's buffer would go uncounted.
        assert wait_until(lambda: dict(robot.dropped) == expected, 5.0), (dict(robot.dropped), expected)
    raw.delete("masq/go2/cmd/estop")
    expected["delete"] = 1
    _raw_put(raw, "masq/go2/cmd/launch", '{"v": 1}')  # no such command: nobody listens on that key
    assert wait_until(lambda: dict(robot.dropped) == expected, 5.0), (dict(robot.dropped), expected)
    snap = robot.operator.snapshot()
    assert (snap.vx, snap.vy, snap.wz, snap.gait, snap.last_heard) == (0.0, 0.0, 0.0, None, None)
    assert robot.operator.pop_requests() == [] and robot.operator.pop_estops() == []
    assert sum(robot.received.values()) == 0
    # The link still works, and a plausible but large command is clipped rather than dropped.
    _raw_put(raw, "masq/go2/cmd/twist", '{"v": 1, "vx": 3.0, "vy": -2.0, "wz": 0.2' + t() + "}")
    assert wait_until(lambda: robot.received["cmd/twist"] == 1, 5.0)
    snap = robot.operator.snapshot()
    assert (snap.vx, snap.vy, snap.wz) == (1.0, -0.5, 0.2)
    token.undeclare()


def test_a_client_without_credentials_cannot_command_the_robot(
    closing, credentials: Path, tmp_path: Path, capsys
) -> None:
    ep = free_endpoint()
    robot = _robot(closing, ep, credentials=credentials)
    with pytest.raises(RemoteLinkError, match="refused the credentials"):
        _operator(closing, ep)
    wrong = tmp_path / "wrong"
    wrong.write_text("operator:battery-staple\n", encoding="utf-8")
    with pytest.raises(RemoteLinkError):
        _operator(closing, ep, credentials=wrong)
    assert main(["teleop", "--remote", ep]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "refused the credentials" in err
    # A peer opens even when nobody accepts it (peers keep retrying), but nothing it sends arrives.
    peer = open_session(LinkConfig(mode="peer", connect=(ep,)))
    closing(peer)
    token = peer.liveliness().declare_token("masq/go2/operator/mallory")
    for _ in range(5):
        peer.put("masq/go2/cmd/twist", _cmd("cmd/twist", vx=0.5, vy=0.0, wz=0.0))
        peer.put("masq/go2/cmd/estop", _cmd("cmd/estop", reason="mallory"))
        time.sleep(0.05)
    time.sleep(0.5)
    assert robot.operators == set() and sum(robot.received.values()) == 0 and robot.dropped == {}
    assert robot.operator.pop_estops() == [] and robot.operator.snapshot().vx == 0.0
    token.undeclare()
    # With the right credentials it works.
    good = _operator(closing, ep, credentials=credentials, name="trusted")
    good.send_twist(0.2, 0.0, 0.0)
    assert wait_until(lambda: robot.operator.snapshot().vx == 0.2, 5.0)
    assert robot.operators == {"trusted"}


# ---- operator liveliness ------------------------------------------------------------------------------
def test_operator_leaving_zeroes_velocity_and_gates_motion_commands(closing) -> None:
    ep = free_endpoint()
    robot = _robot(closing, ep)
    first = _operator(closing, ep, name="first")
    second = _operator(closing, ep, name="second")
    assert wait_until(lambda: robot.operators == {"first", "second"}, 5.0)
    first.send_twist(0.4, 0.0, 0.0)
    assert wait_until(lambda: robot.operator.snapshot().vx == 0.4, 5.0)
    second.close()  # another operator is still there: nothing happens
    assert wait_until(lambda: robot.operators == {"first"}, 5.0)
    assert robot.operator.snapshot().vx == 0.4 and not robot._pending
    first.close()
    assert wait_until(lambda: robot.operator.snapshot().vx == 0.0, 5.0)
    assert list(robot._pending) == ["first"]
    # A twist still in flight, or from a session without a token, cannot bring the motion back...
    raw = open_session(LinkConfig.for_operator(ep))
    closing(raw)
    raw.put("masq/go2/cmd/twist", _cmd("cmd/twist", vx=0.6, vy=0.0, wz=0.0))
    raw.put("masq/go2/cmd/mode", _cmd("cmd/mode", action="policy"))
    raw.put("masq/go2/cmd/estop", _cmd("cmd/estop", reason="still honoured"))
    assert wait_until(lambda: robot.dropped["no_operator"] == 2 and robot.received["cmd/estop"] == 1, 5.0)
    assert robot.operator.snapshot().vx == 0.0 and robot.operator.pop_requests() == []
    assert robot.operator.pop_estops() == ["remote e-stop: still honoured"]
    # ...until an operator is back.
    back = _operator(closing, ep, name="back")
    assert wait_until(lambda: robot.operators == {"back"}, 5.0)
    back.send_twist(0.1, 0.0, 0.0)
    assert wait_until(lambda: robot.operator.snapshot().vx == 0.1, 5.0)


@pytest.mark.parametrize("require_operator", [False, True])
def test_lockstep_run_takes_commands_from_teleop_and_reacts_to_the_operator_leaving(
    closing, tmp_path: Path, example_policy_path, require_operator: bool
) -> None:
    from masq_deploy.config import load_robot_config
    from masq_deploy.drivers.mujoco_sim.driver import SimDriver
    from masq_deploy.runtime.clock import FakeClock
    from masq_deploy.runtime.onnx_policy import OnnxPolicy
    from masq_deploy.runtime.session import RunOptions, run_session

    robot_cfg = load_robot_config("go2")
    clock = FakeClock(100.0)
    ep = free_endpoint()
    link = _robot(closing, ep, clock=clock.now, require_operator=require_operator)
    op_link = _operator(closing, ep, name="teleop")
    local = OperatorInput()
    # Not started: the test calls the streamer's step() (what its thread does every 50 ms) at chosen ticks,
    # so the heartbeat is as fresh as the test needs in loop time.
    streamer = TeleopStreamer(op_link, local)
    log: dict = {"phase": "start"}

    def sync(pred, what: str) -> None:
        # The loop runs on a fake clock, so waiting here for the network costs no loop time.
        if not wait_until(pred, 5.0):
            raise AssertionError(f"timed out waiting for {what}: {link.stats()}")

    def on_tick(loop) -> None:
        link.on_tick(loop)
        mode, phase, now = loop.sup.mode, log["phase"], loop.clock.now()
        if phase == "start":
            sync(lambda: link.operators == {"teleop"}, "the operator token")
            handle_key(local, "1", now)
            streamer.step()
            sync(lambda: link.received["cmd/mode"] == 1, "stand")
            log["phase"] = "standing"
        elif phase == "standing" and mode is Mode.STAND and loop.sup.interpolation_done():
            handle_key(local, "2", now)
            streamer.step()
            sync(lambda: link.received["cmd/mode"] == 2, "policy")
            log["phase"] = "entering"
        elif phase == "entering" and mode is Mode.POLICY:
            for _ in range(4):
                handle_key(local, "w", now)
            streamer.step()
            sync(lambda: abs(link.operator.snapshot().vx - 0.4) < 1e-9, "the twist")
            log["phase"] = "walking"
        elif phase == "walking" and abs(loop.commands.get("lin_vel_x") - 0.4) < 1e-9:
            log["walked_at"] = now
            n = link.received["cmd/twist"]
            streamer.step()
            sync(lambda: link.received["cmd/twist"] > n, "a fresh heartbeat")
            # The operator vanishes without a last zero twist, as a laptop that dies: only its token goes.
            op_link.close()
            sync(lambda: link.operator.snapshot().vx == 0.0, "the operator token's removal")
            log["left_at"], log["phase"] = now, "left"
        elif phase == "left":
            if "zero_at" not in log and loop.commands.get("lin_vel_x") == 0.0:
                log["zero_at"], log["lost_by_timeout"] = now, loop.operator_lost
            if "sit_at" not in log and mode is Mode.SIT:
                log["sit_at"] = now

    opts = RunOptions(auto=False, duration=4.5, run_root=tmp_path, realtime=False, keyboard=False)
    result = run_session(
        opts,
        driver=SimDriver(robot_cfg, clock=clock.now),
        clock=clock,
        install_signals=False,
        operator=link.operator,
        sinks=[link.sink],
        on_tick=on_tick,
        policy=OnnxPolicy.load(example_policy_path),
    )
    assert "walked_at" in log, log
    if require_operator:
        # The walk halts at zero velocity for 1 s of the loop's clock from the tick that noted the token gone, then
        # sits (the sit request is applied on the tick after the halt ends).
        assert log["sit_at"] - log["left_at"] == pytest.approx(1.0, abs=0.005)
    else:
        # The next policy step (every 20 ms) after the token went already walks with zero velocity, long
        # before the 0.5 s heartbeat timeout could have done it.
        assert log["zero_at"] - log["left_at"] <= 0.021 and not log["lost_by_timeout"]
        assert log["sit_at"] - log["left_at"] > 1.0  # only when the duration is up
    events = [json.loads(x) for x in (result.run_dir / "events.jsonl").read_text().splitlines()]
    left = [e for e in events if e["kind"] == "operator_left"]
    assert len(left) == 1 and "teleop" in left[0]["reason"] and "velocity command set to zero" in left[0]["reason"]
    transitions = [e["reason"] for e in events if e["kind"] == "transition"]
    sit = [r for r in transitions if r.startswith("POLICY -> SIT")]
    if require_operator:
        assert "halting, then sitting down" in left[0]["reason"]
        assert sit and "teleop left (--require-operator)" in sit[0]
    else:
        assert sit and "duration reached" in sit[0]
    assert result.exit_code == 0 and result.final_mode == "PASSIVE", result.reason
    stats = json.loads((result.run_dir / "remote.json").read_text())
    assert stats["received"]["cmd/mode"] == 2 and stats["dropped"] == {}
    assert stats["published"]["telemetry/state"] > 100  # ~50 Hz of loop time over the run


# ---- several robots -----------------------------------------------------------------------------------
def test_robot_ids_keep_robots_on_one_router_apart(closing) -> None:
    ep = free_endpoint()
    router = open_session(LinkConfig(mode="router", listen=(ep,)))
    closing(router)
    alpha = RobotLink(
        LinkConfig.for_robot(connect=[ep]), robot_id="alpha", operator=OperatorInput(streaming=True, request_ttl_s=30.0)
    )
    closing(alpha)
    alpha.open()
    bravo = RobotLink(LinkConfig.for_robot(connect=[ep]), robot_id="bravo")
    closing(bravo)
    bravo.open()
    with pytest.raises(RemoteLinkError, match="already holds masq/alpha/robot"):
        RobotLink(LinkConfig.for_robot(connect=[ep]), robot_id="alpha").open()
    to_alpha = _operator(closing, ep, robot_id="alpha", name="pilot")
    assert to_alpha.wait_for_robot(5.0)
    seen: dict[str, list] = {"alpha": [], "bravo": []}
    listeners = [TelemetryListener(to_alpha.session, robot_id=r, on_state=seen[r].append) for r in seen]
    to_alpha.send_twist(0.3, 0.0, 0.0)
    to_alpha.send_mode("stand")
    tick = 0
    deadline = time.monotonic() + 5.0
    while len(seen["alpha"]) < 5 and time.monotonic() < deadline:  # until the subscription has reached alpha
        alpha.handle(_snap(1.0 + 0.02 * tick, tick))
        tick += 1
        time.sleep(0.02)
    assert len(seen["alpha"]) >= 5 and all(s["tick"] < tick for s in seen["alpha"])
    assert wait_until(lambda: alpha.operator.snapshot().vx == 0.3, 5.0), alpha.stats()
    to_alpha.close()
    assert wait_until(lambda: list(alpha._pending) == ["pilot"], 5.0)
    time.sleep(0.3)
    assert alpha.operator.pop_requests() == [("stand", "remote stand")]
    assert bravo.operator.snapshot().vx == 0.0 and bravo.operator.pop_requests() == []
    assert sum(bravo.received.values()) == 0 and not bravo.operators and not bravo._pending
    assert seen["bravo"] == []
    for lst in listeners:
        lst.close()


# ---- the CLI and the remote view ----------------------------------------------------------------------
def test_teleop_cli_streams_keys_from_stdin(closing) -> None:
    ep = free_endpoint()
    robot = _robot(closing, ep, robot_id="cli")
    proc = subprocess.Popen(
        [sys.executable, "-m", "masq_deploy.cli", "teleop", "--remote", ep, "--robot-id", "cli", "--name", "shell"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert wait_until(lambda: robot.operators == {"shell"}, 15.0)
        proc.stdin.write("wwd")
        proc.stdin.flush()
        assert wait_until(lambda: robot.operator.snapshot().vx == pytest.approx(0.2), 5.0), robot.stats()
        assert robot.operator.snapshot().vy == pytest.approx(-0.05)
        out, err = proc.communicate(timeout=15)  # closes stdin: the end of the input ends teleop
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "sent {" in out
    assert wait_until(lambda: robot.operators == set() and robot.operator.snapshot().vx == 0.0, 5.0)


def test_view_remote_records_the_robots_telemetry(closing, tmp_path: Path, capsys) -> None:
    import argparse

    from masq_deploy.remote.viewer import view_remote

    ep = free_endpoint()
    robot = _robot(closing, ep, robot_id="viewed")
    rrd = tmp_path / "remote.rrd"
    args = argparse.Namespace(remote=ep, robot_id="viewed", save=rrd, duration=20.0)
    result: dict = {}
    viewer = threading.Thread(target=lambda: result.update(code=view_remote(args)), daemon=True)
    viewer.start()
    # Publish until the viewer has subscribed and received a few, then end the run.
    tick = 0
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and "listening" not in capsys.readouterr().out:
        time.sleep(0.02)
    while time.monotonic() < deadline and tick < 100:
        robot.handle(_snap(10.0 + 0.02 * tick, tick))
        tick += 1
        time.sleep(0.01)
    robot.event(SafetyEvent(12.0, "transition", "POLICY -> SIT: test", Mode.SIT))
    robot.close({"ticks": tick})
    viewer.join(timeout=20.0)
    assert result.get("code") == 0
    out = capsys.readouterr().out
    assert "the robot's run ended" in out and "telemetry/state" in out
    stats = subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "stats", str(rrd)], capture_output=True, text=True, timeout=60
    ).stdout
    entities = {line.split(":")[0].lstrip("/") for line in stats.splitlines() if line.startswith("/robot")}
    from masq_deploy.telemetry import paths

    assert {
        paths.contact_measured("FL"),
        paths.contact_expected("RR"),
        paths.foot_force("FR"),
        paths.BODY_VELOCITY_ESTIMATED,
        paths.COMMAND_LINEAR,
        paths.EVENTS,
        paths.MODE,
    } <= entities, stats
