"""The operator link under load and under attack: floods, e-stop authority, remote reset, replay, a twist that
stops coming, TLS and mutual TLS, access control per robot id.

Real zenoh sessions on 127.0.0.1 (a peer robot, client operators, explicit endpoints, no multicast). Certificates
are made once per test module with the openssl command line. Every wait is bounded; nothing here is timed.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import zenoh
from link_helpers import free_endpoint

from masq_deploy.cli import main
from masq_deploy.cli.remote_cmd import add_robot_link_arguments, robot_link_from_args
from masq_deploy.config import load_robot_config
from masq_deploy.errors import ConfigError
from masq_deploy.remote import messages as m
from masq_deploy.remote.command_intake import RATES
from masq_deploy.remote.grants import read_grants
from masq_deploy.remote.link_config import LinkConfig, RemoteLinkError, open_session
from masq_deploy.remote.operator_link import OperatorLink
from masq_deploy.remote.robot import RobotLink
from masq_deploy.remote.tls import TlsFiles
from masq_deploy.runtime.clock import FakeClock
from masq_deploy.runtime.operator import MAX_PENDING, MAX_PER_TICK, OperatorInput
from masq_deploy.safety.supervisor import Supervisor
from masq_deploy.telemetry.tap import wait_until

ROBOT = load_robot_config("go2")


def _robot(closing, ep: str, **kw) -> RobotLink:
    cfg = LinkConfig.for_robot(
        listen=[ep], credentials=kw.pop("credentials", None), tls=kw.pop("tls", None), grants=kw.pop("grants", None)
    )
    link = RobotLink(cfg, **kw)
    closing(link)
    return link.open()


def _operator(closing, ep: str, **kw) -> OperatorLink:
    cfg = LinkConfig.for_operator(ep, credentials=kw.pop("credentials", None), tls=kw.pop("tls", None))
    link = OperatorLink(cfg, **kw)
    closing(link)
    return link.open()


def _raw(closing, ep: str, *, token: str = "flood"):
    """A client session holding an operator token, for hand-made messages."""
    session = open_session(LinkConfig.for_operator(ep))
    closing(session)
    closing(session.liveliness().declare_token(f"masq/go2/operator/{token}"))  # kept: dropping it undeclares it
    return session


def _patient() -> OperatorInput:
    """The robot's input with requests that keep for 30 s: a test pops them after network waits on a shared host,
    and expiry has tests of its own."""
    return OperatorInput(streaming=True, request_ttl_s=30.0)


def _loop() -> SimpleNamespace:
    """What ``on_tick`` reads of the control loop: its supervisor (a real one)."""
    return SimpleNamespace(sup=Supervisor(ROBOT))


def _judged(robot: RobotLink) -> int:
    return sum(robot.received.values()) + sum(robot.dropped.values())


def _settled(robot: RobotLink, timeout: float = 20.0) -> bool:
    """Wait until the link has judged nothing new for 0.5 s (bounded by ``timeout``)."""
    deadline = time.monotonic() + timeout
    last, since = -1, time.monotonic()
    while time.monotonic() < deadline:
        n = _judged(robot)
        if n != last:
            last, since = n, time.monotonic()
        elif time.monotonic() - since > 0.5:
            return True
        time.sleep(0.05)
    return False


# ---- floods -------------------------------------------------------------------------------------------
def test_a_flood_of_30000_mode_messages_is_bounded_counted_and_capped_per_tick(closing) -> None:
    ep = free_endpoint()
    robot = _robot(closing, ep)
    raw = _raw(closing, ep)
    assert wait_until(lambda: robot.operators == {"flood"}, 5.0)
    pub = raw.declare_publisher("masq/go2/cmd/mode", congestion_control=zenoh.CongestionControl.BLOCK)
    t0 = time.monotonic()
    for seq in range(1, 30_001):
        pub.put(m.encode("cmd/mode", action=("stand", "sit", "policy")[seq % 3], sid="f100d0000000f100", seq=seq))
    assert _settled(robot), robot.stats()
    elapsed = time.monotonic() - t0
    rate, burst = RATES["cmd/mode"]
    # The bucket let through its burst and its rate; what zenoh's ring shed meanwhile is counted from the numbers.
    taken = robot.received["cmd/mode"]
    assert 1 <= taken <= burst + rate * elapsed + 1, (robot.stats(), elapsed)
    assert robot.dropped["rate_limited"] > 20_000
    assert taken + robot.dropped["rate_limited"] + robot.missed == 30_000, robot.stats()
    op = robot.operator
    assert op.stats()["pending"] <= MAX_PENDING
    assert len(op.pop_requests()) <= MAX_PER_TICK


def test_an_estop_gets_through_a_twist_flood(closing) -> None:
    ep = free_endpoint()
    robot = _robot(closing, ep)
    raw = _raw(closing, ep)
    assert wait_until(lambda: robot.operators == {"flood"}, 5.0)
    sid = "f100d0000000e570"
    for seq in range(1, 10_001):
        raw.put("masq/go2/cmd/twist", m.encode("cmd/twist", vx=0.3, vy=0.0, wz=0.0, sid=sid, seq=seq))
        if seq == 5000:
            raw.put("masq/go2/cmd/estop", m.encode("cmd/estop", reason="mid-flood", sid=sid, seq=1, mode_seq=0))
    assert wait_until(lambda: robot.received["cmd/estop"] == 1, 10.0), robot.stats()
    assert robot.operator.pop_estops() == ["remote e-stop: mid-flood"]
    assert _settled(robot)
    assert robot.dropped["rate_limited"] > 0
    assert robot.operator.snapshot().vx == 0.3


def test_the_rate_limit_is_judged_before_the_payload_is_read(closing) -> None:
    ep = free_endpoint()
    robot = _robot(closing, ep)
    raw = _raw(closing, ep)
    assert wait_until(lambda: robot.operators == {"flood"}, 5.0)
    t0 = time.monotonic()
    for _ in range(2000):
        raw.put("masq/go2/cmd/twist", b"{not json")
    assert _settled(robot)
    elapsed = time.monotonic() - t0
    # Decoding finds every one of them bad, but only those within the bucket were read at all.
    rate, burst = RATES["cmd/twist"]
    assert 0 < robot.dropped["bad_json"] <= burst + rate * elapsed + 2 < 2000, (robot.stats(), elapsed)


# ---- e-stop authority and the remote reset ------------------------------------------------------------
@pytest.mark.parametrize("estop_first", [False, True])
def test_reset_stand_estop_leaves_nothing_but_the_estop(closing, estop_first: bool) -> None:
    ep = free_endpoint()
    robot = _robot(closing, ep, allow_remote_reset=True, operator=_patient())
    raw = _raw(closing, ep)
    assert wait_until(lambda: robot.operators == {"flood"}, 5.0)
    sid = "5e55100000000001"
    estop = m.encode("cmd/estop", reason="stop", sid=sid, seq=1, mode_seq=2)
    if estop_first:  # the e-stop travels at a higher priority: it may overtake the mode requests sent before it
        raw.put("masq/go2/cmd/estop", estop)
        assert wait_until(lambda: robot.received["cmd/estop"] == 1, 5.0)
    raw.put("masq/go2/cmd/mode", m.encode("cmd/mode", action="reset", sid=sid, seq=1))
    raw.put("masq/go2/cmd/mode", m.encode("cmd/mode", action="stand", sid=sid, seq=2))
    if not estop_first:
        assert wait_until(lambda: robot.received["cmd/mode"] == 2, 5.0)
        raw.put("masq/go2/cmd/estop", estop)
    assert wait_until(lambda: robot.received["cmd/estop"] == 1 and _judged(robot) == 3, 5.0), robot.stats()
    # One tick of the loop: e-stops, then requests.
    assert robot.operator.pop_estops() == ["remote e-stop: stop"]
    assert robot.operator.pop_requests() == []
    assert robot.dropped["estopped"] == (2 if estop_first else 0)
    # A mode request the session sends after the e-stop is its next wish.
    raw.put("masq/go2/cmd/mode", m.encode("cmd/mode", action="reset", sid=sid, seq=3))
    assert wait_until(lambda: robot.operator.stats()["pending"] == 1, 5.0)
    assert robot.operator.pop_requests() == [("reset", "remote reset")]


def test_a_remote_reset_is_refused_unless_the_robot_allows_it(closing, caplog) -> None:
    ep = free_endpoint()
    robot = _robot(closing, ep, operator=_patient())
    op = _operator(closing, ep, name="pilot")
    assert wait_until(lambda: robot.operators == {"pilot"}, 5.0)
    with caplog.at_level("WARNING", logger="masq_deploy.remote.command_intake"):
        for _ in range(3):
            op.send_mode("reset")
        op.send_mode("stand")
        assert wait_until(lambda: robot.received["cmd/mode"] == 1, 5.0), robot.stats()
    assert robot.dropped["remote_reset"] == 3
    assert robot.operator.pop_requests() == [("stand", "remote stand")]
    assert sum("remote_reset" in r.getMessage() for r in caplog.records) == 1  # logged once, then counted
    allowing = _robot(closing, free_endpoint(), robot_id="lenient", allow_remote_reset=True, operator=_patient())
    op2 = _operator(closing, allowing.link.listen[0], robot_id="lenient", name="pilot")
    assert wait_until(lambda: allowing.operators == {"pilot"}, 5.0)
    op2.send_mode("reset")
    assert wait_until(lambda: allowing.received["cmd/mode"] == 1, 5.0)
    assert allowing.operator.pop_requests() == [("reset", "remote reset")]


def test_allow_remote_reset_is_a_robot_link_flag() -> None:
    def link(*argv: str) -> RobotLink:
        p = argparse.ArgumentParser()
        p.add_argument("--auto", action="store_true")
        add_robot_link_arguments(p)
        return robot_link_from_args(p.parse_args(["--zenoh-listen", free_endpoint(), *argv]))

    assert link().allow_remote_reset is False
    assert link("--allow-remote-reset").allow_remote_reset is True
    assert link("--auto").operator.streaming is False


# ---- replay -------------------------------------------------------------------------------------------
def test_a_replayed_command_is_dropped_and_counted(closing) -> None:
    ep = free_endpoint()
    robot = _robot(closing, ep, operator=_patient())
    raw = _raw(closing, ep)
    assert wait_until(lambda: robot.operators == {"flood"}, 5.0)
    captured = m.encode("cmd/mode", action="stand", sid="ca97ed0000000001", seq=7)
    raw.put("masq/go2/cmd/mode", captured)
    assert wait_until(lambda: robot.received["cmd/mode"] == 1, 5.0)
    raw.put("masq/go2/cmd/mode", captured)  # played back
    raw.put("masq/go2/cmd/mode", m.encode("cmd/mode", action="sit", sid="ca97ed0000000001", seq=3))  # older
    assert wait_until(lambda: robot.dropped["replayed"] == 2, 5.0), robot.stats()
    # Another session numbers its own messages; another key has its own numbering.
    raw.put("masq/go2/cmd/mode", m.encode("cmd/mode", action="sit", sid="0be4000000000002", seq=1))
    raw.put("masq/go2/cmd/gait", m.encode("cmd/gait", name="pace", sid="ca97ed0000000001", seq=1))
    assert wait_until(lambda: robot.received["cmd/mode"] == 2 and robot.received["cmd/gait"] == 1, 5.0)
    assert robot.operator.pop_requests() == [("stand", "remote stand"), ("sit", "remote sit")]
    assert robot.stats()["missed"] == 6  # seq 1 to 6 of the first session never came


# ---- a twist that stops coming ------------------------------------------------------------------------
def test_a_twist_not_refreshed_drops_to_zero_even_without_a_streaming_input(closing) -> None:
    clock = FakeClock(50.0)
    ep = free_endpoint()
    op = OperatorInput(streaming=False, clock=clock.now)  # what --auto builds
    robot = _robot(closing, ep, operator=op, clock=clock.now)
    robot.sink(None, ROBOT, None)
    assert robot.twist_timeout_s == ROBOT.safety.operator_timeout_s
    loop = _loop()
    op.set_velocity(0.3, 0.0, 0.0)  # the autopilot's command: no twist of the link, nothing to time out
    clock.advance(5.0)
    robot.on_tick(loop)
    assert op.snapshot().vx == 0.3
    pilot = _operator(closing, ep, name="pilot")
    pilot.send_twist(0.5, 0.1, 0.0)
    assert wait_until(lambda: op.snapshot().vx == 0.5, 5.0)
    clock.advance(ROBOT.safety.operator_timeout_s * 0.5)
    robot.on_tick(loop)
    assert op.snapshot().vx == 0.5
    clock.advance(ROBOT.safety.operator_timeout_s * 0.6)
    robot.on_tick(loop)
    snap = op.snapshot()
    assert (snap.vx, snap.vy, snap.wz) == (0.0, 0.0, 0.0)
    assert robot.stale_twists == 1 and loop.sup.counts["twist_timeout"] == 1
    robot.on_tick(loop)
    assert loop.sup.counts["twist_timeout"] == 1


_NICE_PROBE = """
import os, sys, time
from masq_deploy.remote.link_config import LinkConfig
from masq_deploy.remote.robot import RobotLink
robot = RobotLink(LinkConfig.for_robot(listen=[sys.argv[1]])).open()
print("ready", flush=True)
deadline = time.monotonic() + 20.0
while robot.operator.snapshot().vx != 0.1 and time.monotonic() < deadline:
    time.sleep(0.02)
for tid in os.listdir("/proc/self/task"):
    name = open(f"/proc/self/task/{tid}/comm").read().strip()
    print(name, os.getpriority(os.PRIO_PROCESS, int(tid)), flush=True)
robot.shutdown()
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="niceness per thread is Linux's")
def test_zenohs_threads_in_a_robot_process_yield_the_cpu(closing) -> None:
    ep = free_endpoint()
    proc = subprocess.Popen([sys.executable, "-c", _NICE_PROBE, ep], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        pilot = _operator(closing, ep, name="probe")  # from this process: the robot's has only its own session
        assert pilot.wait_for_robot(10.0)
        pilot.send_twist(0.1, 0.0, 0.0)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    rows = [line.rsplit(" ", 1) for line in out.splitlines()]
    zenoh_threads = {name: int(n) for name, n in rows if name.split("-")[0] in ("rx", "tx", "acc", "net")}
    assert any(name.startswith("rx-") for name in zenoh_threads) and set(zenoh_threads.values()) == {10}, rows
    assert {int(n) for name, n in rows if name == "python"} == {0}  # the process's own threads keep theirs


def test_on_tick_never_waits_for_the_links_lock(closing) -> None:
    robot = _robot(closing, free_endpoint())
    robot._pending.append("gone")
    loop = _loop()
    with robot._lock:  # as a reader thread holding it would
        worker = threading.Thread(target=robot.on_tick, args=(loop,), daemon=True)
        worker.start()
        worker.join(timeout=5.0)
        done = not worker.is_alive()
    worker.join(timeout=5.0)
    assert done and loop.sup.counts["operator_left"] == 1


# ---- TLS ----------------------------------------------------------------------------------------------
def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def _ca(d: Path, name: str) -> None:
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN={name}", cwd=d)


def _signed(d: Path, ca: str, name: str, san: str) -> None:
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=d)
    (d / f"{name}.ext").write_text(
        f"subjectAltName={san}\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\n"
        "extendedKeyUsage=serverAuth,clientAuth\n"
    )
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
             "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=d)
    (d / f"{name}.key").chmod(0o600)


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A CA; the robot's certificate (127.0.0.1) and two operators' (common names alice, bob) it signed; and a
    second CA with a robot certificate of its own."""
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command line")
    d = tmp_path_factory.mktemp("certs")
    _ca(d, "ca")
    _signed(d, "ca", "robot", "IP:127.0.0.1,DNS:localhost")
    _signed(d, "ca", "alice", "DNS:alice")
    _signed(d, "ca", "bob", "DNS:bob")
    _ca(d, "other-ca")
    _signed(d, "other-ca", "impostor", "IP:127.0.0.1")
    return d


def _tls(d: Path, *, ca: str | None = "ca", who: str | None = None) -> TlsFiles:
    return TlsFiles(
        ca=d / f"{ca}.pem" if ca else None,
        cert=d / f"{who}.pem" if who else None,
        key=d / f"{who}.key" if who else None,
    )


def test_a_tls_link_works_with_the_robots_ca_and_refuses_without(closing, certs: Path) -> None:
    ep = free_endpoint("tls")
    robot = _robot(closing, ep, tls=_tls(certs, ca=None, who="robot"))
    pilot = _operator(closing, ep, name="pilot", tls=_tls(certs))
    assert pilot.wait_for_robot(5.0)
    pilot.send_twist(0.25, 0.0, 0.0)
    assert wait_until(lambda: robot.operator.snapshot().vx == 0.25, 5.0), robot.stats()
    # A CA that did not sign the robot's certificate: the handshake fails.
    with pytest.raises(RemoteLinkError, match="TLS handshake failed"):
        _operator(closing, ep, name="lost", tls=_tls(certs, ca="other-ca"))
    # Without a CA the operator does not even try.
    with pytest.raises(ConfigError, match="needs the CA that signed"):
        LinkConfig.for_operator(ep)
    # A plain tcp client cannot speak to a tls listener either.
    with pytest.raises(RemoteLinkError):
        _operator(closing, ep.replace("tls/", "tcp/"), name="plain")
    assert robot.operators == {"pilot"}


def test_mutual_tls_asks_operators_for_a_certificate_the_ca_signed(closing, certs: Path) -> None:
    ep = free_endpoint("tls")
    robot = _robot(closing, ep, tls=_tls(certs, who="robot"))
    with pytest.raises(RemoteLinkError):
        _operator(closing, ep, name="anon", tls=_tls(certs))
    with pytest.raises(RemoteLinkError):
        _operator(closing, ep, name="impostor", tls=_tls(certs, who="impostor"))
    alice = _operator(closing, ep, name="alice", tls=_tls(certs, who="alice"))
    alice.send_twist(0.2, 0.0, 0.0)
    assert wait_until(lambda: robot.operator.snapshot().vx == 0.2, 5.0)
    assert robot.operators == {"alice"}
    # Exposed beyond loopback, mutual TLS authenticates; TLS without it does not.
    LinkConfig.for_robot(listen=["tls/0.0.0.0:7447"], tls=_tls(certs, who="robot"))
    with pytest.raises(ConfigError, match="needs authentication.*--zenoh-tls-ca"):
        LinkConfig.for_robot(listen=["tls/0.0.0.0:7447"], tls=_tls(certs, ca=None, who="robot"))


def test_bad_tls_files_fail_in_one_line_naming_the_file(certs: Path, tmp_path: Path, capsys) -> None:
    ep = free_endpoint("tls")
    with pytest.raises(ConfigError, match="needs this side's certificate: pass --zenoh-tls-cert"):
        LinkConfig.for_robot(listen=[ep])
    missing = tmp_path / "nope.pem"
    with pytest.raises(ConfigError, match=f"{missing}: cannot read the TLS CA certificate given by --zenoh-tls-ca"):
        TlsFiles(ca=missing)
    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate\n")
    with pytest.raises(ConfigError, match=f"{junk}: expected a PEM certificate"):
        TlsFiles(cert=junk, key=certs / "robot.key")
    with pytest.raises(ConfigError, match=f"{junk}: expected a PEM private key"):
        TlsFiles(cert=certs / "robot.pem", key=junk)
    with pytest.raises(ConfigError, match="go together"):
        TlsFiles(cert=certs / "robot.pem")
    with pytest.raises(ConfigError, match="no tls/ endpoint"):
        LinkConfig.for_robot(listen=[free_endpoint()], tls=_tls(certs, who="robot"))
    for argv in (["run", "--zenoh-listen", ep, "--no-rt"],
                 ["run", "--zenoh-listen", ep, "--zenoh-tls-cert", str(missing), "--zenoh-tls-key", str(missing),
                  "--no-rt"],
                 ["teleop", "--remote", ep]):
        code = main(argv)
        err = capsys.readouterr().err.strip()
        assert code == 1 and len(err.splitlines()) == 1, err
        assert "--zenoh-tls" in err or str(missing) in err


# ---- access control per robot id ----------------------------------------------------------------------
def _file(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    path.chmod(0o600)
    return path


def test_grants_let_each_user_command_only_its_robots(closing, tmp_path: Path) -> None:
    users = _file(tmp_path / "users", "alice:alice-pw\nbob:bob-pw\n")
    alice_creds = _file(tmp_path / "alice", "alice:alice-pw\n")
    bob_creds = _file(tmp_path / "bob", "bob:bob-pw\n")
    grants = _file(tmp_path / "grants.toml", '[grants]\nalice = ["rex"]\nbob = ["max"]\n')
    rex_ep, max_ep = free_endpoint(), free_endpoint()
    rex = _robot(closing, rex_ep, robot_id="rex", credentials=users, grants=grants)
    mx = _robot(closing, max_ep, robot_id="max", credentials=users, grants=grants)
    alice = _operator(closing, rex_ep, robot_id="rex", name="alice", credentials=alice_creds)
    assert alice.wait_for_robot(5.0)
    alice.send_twist(0.3, 0.0, 0.0)
    alice.send_mode("stand")
    assert wait_until(lambda: rex.operator.snapshot().vx == 0.3 and rex.received["cmd/mode"] == 1, 5.0), rex.stats()
    assert rex.operators == {"alice"}
    # Alice is a user of max's too, but not granted max: her session opens and nothing of it reaches the robot.
    stray = _operator(closing, max_ep, robot_id="max", name="alice", credentials=alice_creds)
    bob = _operator(closing, max_ep, robot_id="max", name="bob", credentials=bob_creds)
    assert bob.wait_for_robot(5.0) and not stray.wait_for_robot(0.5)
    for _ in range(5):
        stray.send_twist(0.9, 0.0, 0.0)
        stray.send_estop("not hers to stop")
    bob.send_twist(0.1, 0.0, 0.0)
    assert wait_until(lambda: mx.operator.snapshot().vx == 0.1, 5.0), mx.stats()
    time.sleep(0.3)  # what alice sent before bob's twist would have arrived by now
    assert mx.operators == {"bob"} and mx.received == {"cmd/twist": 1} and mx.dropped == {}
    assert mx.operator.pop_estops() == []


def test_grants_match_client_certificate_names_under_mutual_tls(closing, certs: Path, tmp_path: Path) -> None:
    grants = _file(tmp_path / "grants.toml", '[grants]\nalice = ["rex"]\nbob = ["other"]\n')
    ep = free_endpoint("tls")
    rex = _robot(closing, ep, robot_id="rex", tls=_tls(certs, who="robot"), grants=grants)
    alice = _operator(closing, ep, robot_id="rex", name="alice", tls=_tls(certs, who="alice"))
    bob = _operator(closing, ep, robot_id="rex", name="bob", tls=_tls(certs, who="bob"))
    alice.send_twist(0.2, 0.0, 0.0)
    assert wait_until(lambda: rex.operator.snapshot().vx == 0.2, 5.0), rex.stats()
    bob.send_estop("bob is not granted rex")
    alice.send_twist(0.4, 0.0, 0.0)
    assert wait_until(lambda: rex.operator.snapshot().vx == 0.4, 5.0)
    time.sleep(0.3)
    assert rex.operators == {"alice"} and rex.received == {"cmd/twist": 2} and rex.operator.pop_estops() == []


def test_a_bad_grants_file_fails_in_one_line(tmp_path: Path, capsys) -> None:
    users = _file(tmp_path / "users", "alice:pw\n")
    cases = {
        "[grants]\nalice = \"rex\"\n": "grants.alice: expected a non-empty list of robot ids",
        "[grants]\nalice = []\n": "grants.alice: expected a non-empty list of robot ids",
        "[grants]\nalice = [\"a/b\"]\n": r"grants.alice\[0\]: robot id 'a/b'",
        "[grant]\nalice = [\"rex\"]\n": "unknown key 'grant'",
        "alice = [\"rex\"]\n": "unknown key 'alice'",
        "[grants]\n": "expected a \\[grants\\] table",
        "[grants\n": "not valid TOML",
    }
    for text, err in cases.items():
        path = _file(tmp_path / "g.toml", text)
        with pytest.raises(ConfigError, match=err):
            read_grants(path)
    good = _file(tmp_path / "ok.toml", '[grants]\nalice = ["rex", "rex", "max"]\n')
    assert read_grants(good) == {"alice": ("rex", "max")}
    with pytest.raises(ConfigError, match="operators must prove who they are"):
        LinkConfig.for_robot(listen=[free_endpoint()], grants=good)
    with pytest.raises(ConfigError, match="the router must enforce it"):
        LinkConfig.for_robot(connect=[free_endpoint()], credentials=users, grants=good)
    code = main(["run", "--zenoh-listen", free_endpoint(), "--zenoh-grants", str(tmp_path / "none.toml"), "--no-rt"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and len(err.splitlines()) == 1 and "none.toml: the grants file given by --zenoh-grants" in err
