"""Operator inputs: the Go2 remote's bytes, key edges, the keyboard map, command profiles."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from masq_deploy.errors import ConfigError
from masq_deploy.runtime.autopilot import load_profile
from masq_deploy.runtime.keyboard import handle_key
from masq_deploy.runtime.operator import OperatorInput, RemoteMapper, decode_remote, encode_remote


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
    RemoteMapper(op).update(bytes(40), now=1.0)
    assert op.snapshot().last_heard is None and not op.pop_requests()


def test_keyboard_keys() -> None:
    op = OperatorInput()
    for key in ["1", "2", "w", "w", "d", "q", "b", " "]:
        handle_key(op, key, now=1.0)
    assert [a for a, _ in op.pop_requests()] == ["stand", "policy"]
    assert op.pop_estops() == ["keyboard space (e-stop)"]
    snap = op.snapshot()
    assert (round(snap.vx, 3), round(snap.vy, 3), round(snap.wz, 3), snap.gait) == (0.2, -0.05, 0.1, "bound")
    assert not handle_key(op, "z", now=1.0)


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
