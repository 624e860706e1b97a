"""Operator inputs: the Go2 remote's bytes, key edges, the keyboard map, command profiles, and the request queue's
bounds, coalescing, expiry and e-stop authority."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from masq_deploy.errors import ConfigError
from masq_deploy.runtime.autopilot import load_profile
from masq_deploy.runtime.keyboard import handle_key
from masq_deploy.runtime.operator import (
    MAX_ESTOPS,
    MAX_PENDING,
    MAX_PER_TICK,
    OperatorInput,
    RemoteMapper,
    decode_remote,
    encode_remote,
)


def test_remote_layout_matches_the_robot() -> None:
    raw = bytearray(40)
    struct.pack_into("<H", raw, 2, (1 << 8) | (1 << 5))  # A and L2
    struct.pack_into("<f", raw, 4, 0.5)  # lx
    struct.pack_into("<f", raw, 8, -0.25)  # rx
    struct.pack_into("<f", raw, 12, 0.75)  # ry
    struct.pack_into("<f", raw, 20, 1.0)  # ly
    rs = decode_remote(bytes(raw))
    assert rs.keys == {"A", "L2"} and (rs.lx, rs.rx, rs.ry, rs.ly) == (0.5, -0.25, 0.75, 1.0)
    assert encode_remote({"A", "L2"}, lx=0.5, rx=-0.25, ry=0.75, ly=1.0) == bytes(raw)


def test_remote_wrong_length_is_rejected() -> None:
    with pytest.raises(ValueError, match="expected 40 bytes, got 39"):
        decode_remote(bytes(39))


def test_remote_acts_on_presses_not_on_held_keys() -> None:
    op = OperatorInput()
    remote = RemoteMapper(op)
    held = encode_remote({"L2", "A"}, ly=0.5)
    for k in range(5):
        remote.update(held, now=float(k))
    assert op.pop_requests() == [("stand", "remote L2+A")]
    snap = op.snapshot()
    assert snap.vx == pytest.approx(0.5) and snap.last_heard == 4.0
    remote.update(encode_remote({"select"}), now=5.0)
    assert op.pop_estops() == ["remote select (e-stop)"]
    remote.update(encode_remote({"up"}), now=6.0)
    assert op.snapshot().gait == "trot"


def test_a_nan_stick_reads_as_centred_not_as_full_deflection() -> None:
    op = OperatorInput()
    raw = bytearray(encode_remote(set(), lx=0.5, rx=0.5, ly=0.5))
    struct.pack_into("<f", raw, 20, float("nan"))  # ly, the forward stick
    RemoteMapper(op).update(bytes(raw), now=1.0)
    snap = op.snapshot()
    assert snap.vx == 0.0 and snap.vy == pytest.approx(-0.15) and snap.wz == pytest.approx(-0.5)


def test_a_velocity_that_is_not_finite_commands_zero_with_one_warning(caplog: pytest.LogCaptureFixture) -> None:
    op = OperatorInput()
    op.set_velocity(0.4, 0.1, 0.2)
    with caplog.at_level("WARNING", logger="masq_deploy.runtime.operator"):
        for bad in [(float("nan"), 0.0, 0.0), (0.0, float("inf"), 0.0), (0.3, 0.0, float("-inf"))]:
            op.set_velocity(*bad, now=2.0)
            snap = op.snapshot()
            assert (snap.vx, snap.vy, snap.wz, snap.last_heard) == (0.0, 0.0, 0.0, 2.0)
        op.set_velocity(0.3, 0.0, 0.0)
        op.set_velocity(float("nan"), 0.0, 0.0)
    assert [r.getMessage() for r in caplog.records] == [
        "operator velocity (nan, 0.0, 0.0) is not finite: commanding zero"] * 2


def test_no_remote_paired_means_no_input() -> None:
    op = OperatorInput()
    op.set_velocity(0.2, 0.0, 0.0)  # another source's command: an unpaired remote leaves it alone
    RemoteMapper(op).update(bytes(40), now=1.0)
    assert op.snapshot().last_heard is None and not op.pop_requests() and op.snapshot().vx == 0.2


def test_remote_switched_off_means_zero_velocity_not_the_last_one() -> None:
    op = OperatorInput(streaming=True)
    remote = RemoteMapper(op)
    remote.update(encode_remote({"R1"}, ly=0.8, rx=-0.5), now=1.0)
    assert op.snapshot().vx == pytest.approx(0.8)
    remote.update(bytes(40), now=1.1)  # the remote's frame once it is switched off
    snap = op.snapshot()
    assert (snap.vx, snap.vy, snap.wz) == (0.0, 0.0, 0.0)
    assert snap.last_heard == 1.0  # an off remote is no heartbeat: a streaming input times out
    remote.update(encode_remote({"R1", "start"}), now=1.2)  # back on: keys held before do not count as held
    assert op.pop_requests() == [("policy", "remote start")]


def test_a_repeated_remote_frame_still_commands_and_a_frame_after_off_presses_again() -> None:
    op = OperatorInput()
    remote = RemoteMapper(op)
    frame = encode_remote({"L2", "A"}, ly=0.5)
    remote.update(frame, now=1.0)
    op.nudge(0.3)  # another source in between: the remote's next frame, the same bytes, sets its velocity again
    remote.update(frame, now=1.1)
    snap = op.snapshot()
    assert snap.vx == pytest.approx(0.5) and snap.last_heard == 1.1
    assert op.pop_requests() == [("stand", "remote L2+A")]
    remote.update(bytes(40), now=1.2)
    remote.update(frame, now=1.3)  # the same frame once the remote is back on: L2+A is a new press
    assert op.pop_requests() == [("stand", "remote L2+A")]
    remote.max = (2.0, 0.3, 1.0)  # new scales apply to the same frame
    remote.update(frame, now=1.4)
    assert op.snapshot().vx == pytest.approx(1.0)


def test_a_snapshot_follows_every_write() -> None:
    op = OperatorInput()
    first = op.snapshot()
    assert op.snapshot() is first  # nothing written: the same value
    op.set_velocity(0.1, 0.0, 0.0)
    op.heartbeat(2.0)
    op.set_gait("pace")
    snap = op.snapshot()
    assert (snap.vx, snap.gait, snap.last_heard) == (0.1, "pace", 2.0) and first.vx == 0.0
    op.set_velocity(0.0, 0.0, 0.0)
    op.set_velocity(float("nan"), 0.0, 0.0)  # zero again, as the same constant
    assert op.snapshot().vx == 0.0


def test_keyboard_keys() -> None:
    op = OperatorInput()
    for key in ["1", "2", "w", "w", "d", "q", "b"]:
        handle_key(op, key, now=1.0)
    assert [a for a, _ in op.pop_requests(now=1.0)] == ["stand", "policy"]
    handle_key(op, " ", now=1.0)
    assert op.pop_estops() == ["keyboard space (e-stop)"]
    snap = op.snapshot()
    assert (round(snap.vx, 3), round(snap.vy, 3), round(snap.wz, 3), snap.gait) == (0.2, -0.05, 0.1, "bound")
    assert not handle_key(op, "z", now=1.0)


# ---- the request queue --------------------------------------------------------------------------------
def test_an_estop_cancels_every_request_queued_before_it() -> None:
    op = OperatorInput()
    for key in "r1":
        handle_key(op, key, now=5.0)
    handle_key(op, " ", now=5.0)
    # What the loop does each tick: e-stops, then requests. Only the e-stop survives.
    assert op.pop_estops() == ["keyboard space (e-stop)"]
    assert op.pop_requests(now=5.0) == []
    assert op.dropped["estopped"] == 2
    # Even when the requests are taken before the e-stop is.
    op.request("stand", "k", now=6.0)
    op.estop("e")
    assert op.pop_requests(now=6.0) == [] and op.pop_estops() == ["e"]
    # A request after the e-stop (a local reset) is the operator's next wish: it stands.
    op.estop("e2")
    op.request("reset", "keyboard r", now=7.0)
    assert op.pop_estops() == ["e2"] and op.pop_requests(now=7.0) == [("reset", "keyboard r")]
    # A repeat after an e-stop is not folded into the cancelled one.
    op.request("stand", "a", now=8.0)
    op.estop("e3")
    op.request("stand", "b", now=8.0)
    assert op.pop_estops() == ["e3"] and op.pop_requests(now=8.0) == [("stand", "b")]


def test_requests_are_bounded_coalesced_and_capped_per_tick() -> None:
    op = OperatorInput()
    for _ in range(30_000):
        op.request("policy", "remote policy", now=1.0)
    assert op.stats()["pending"] == 1 and op.dropped["coalesced"] == 29_999
    assert op.pop_requests(now=1.0) == [("policy", "remote policy")]
    for i in range(3 * MAX_PENDING):
        op.request(("stand", "sit")[i % 2], f"r{i}", now=2.0)
    assert op.stats()["pending"] == MAX_PENDING and op.dropped["overflow"] == 2 * MAX_PENDING
    first = op.pop_requests(now=2.0)
    assert len(first) == MAX_PER_TICK and first[0] == ("stand", f"r{2 * MAX_PENDING}")  # the newest were kept
    assert len(op.pop_requests(now=2.0)) == MAX_PENDING - MAX_PER_TICK
    assert op.pop_requests(now=2.0) == []


def test_a_request_older_than_its_ttl_is_dropped_and_counted() -> None:
    op = OperatorInput(request_ttl_s=0.5)
    op.request("stand", "old", now=10.0)
    op.request("sit", "fresh", now=10.4)
    assert op.pop_requests(now=10.6) == [("sit", "fresh")]
    assert op.dropped["expired"] == 1
    # A repeat refreshes the pending one's time.
    op.request("stand", "a", now=11.0)
    op.request("stand", "b", now=11.4)
    assert op.pop_requests(now=11.8) == [("stand", "a")]


def test_the_inputs_clock_stamps_and_judges_requests_made_without_a_time() -> None:
    t = [100.0]
    op = OperatorInput(clock=lambda: t[0])
    op.request("stand", "auto")  # stamped 100.0 by the clock
    t[0] = 101.0
    assert op.pop_requests() == [] and op.dropped["expired"] == 1  # judged at 101.0 by the clock
    plain = OperatorInput()  # no clock, no time: such a request never expires
    plain.request("stand", "auto")
    assert plain.pop_requests(now=1e9) == [("stand", "auto")]


def test_an_estop_is_never_lost_however_many_come() -> None:
    op = OperatorInput()
    for i in range(1000):
        op.estop(f"e{i}")
    reasons = op.pop_estops()
    assert len(reasons) == MAX_ESTOPS and reasons[-1] == "e999"
    assert op.estops == 1000 and op.dropped["estop_reasons"] == 1000 - MAX_ESTOPS
    assert op.pop_estops() == []


def test_a_snapshot_is_a_value() -> None:
    op = OperatorInput()
    op.set_velocity(0.1, 0.0, 0.0, now=1.0)
    snap = op.snapshot()
    op.set_velocity(0.5, 0.0, 0.0, now=2.0)
    op.set_gait("pace")
    assert (snap.vx, snap.last_heard, snap.gait) == (0.1, 1.0, None)
    with pytest.raises(AttributeError):
        snap.vx = 3.0


def test_command_profile_loads_and_rejects_bad_files(tmp_path: Path) -> None:
    good = tmp_path / "p.toml"
    good.write_text(
        '[[segment]]\nduration = 2.0\ngait = "pace"\nvelocity = [0.3, 0.0, 0.0]\n[[segment]]\nduration = 1.0\n'
    )
    prof = load_profile(good)
    assert prof.duration == 3.0 and prof.at(2.5).velocity == [0.0, 0.0, 0.0] and prof.at(3.1) is None
    assert prof.gaits() == {"pace"}
    bad = tmp_path / "bad.toml"
    bad.write_text("[[segment]]\nduration = 1.0\nvelocity = [0.3, 0.0]\n")
    with pytest.raises(ConfigError, match=r"bad.toml: segment\[0\].velocity: expected a list of 3 values"):
        load_profile(bad)
    bad.write_text("[[segment]]\nduration = 1.0\nvelocity = [nan, 0.0, 0.0]\n")
    # TOML has nan and inf literals; no setting takes them.
    with pytest.raises(ConfigError, match=r"bad.toml: segment\[0\].velocity\[0\]: expected a finite number, got float"):
        load_profile(bad)
