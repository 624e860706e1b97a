"""The compiled wire codec against the pure-Python one: the same bytes, the same records, the same refusals."""

import os
import subprocess
import sys

import numpy as np
import pytest

from masq_deploy.drivers.base import JointCommand, RobotState
from masq_deploy.drivers.go2 import compiled
from masq_deploy.drivers.go2.codec import FrameError, LowCmdBuffer, LowStateBuffer, SportModeStateBuffer
from masq_deploy.drivers.go2.fastpath import CommandScatter, StateGather

wire = compiled.WIRE
needs_wire = pytest.mark.skipif(wire is None and compiled.pure_python_asked(),
                                reason=f"{compiled.PURE_PYTHON_ENV} is set")


def _made_with(which, monkeypatch, factory):
    """``factory()`` with the compiled codec (``"compiled"``) or the pure-Python one."""
    with monkeypatch.context() as m:
        if which == "python":
            m.setattr(compiled, "WIRE", None)
        return factory()


def _pair(monkeypatch, factory):
    return _made_with("compiled", monkeypatch, factory), _made_with("python", monkeypatch, factory)


def _random_bytes(buf, rng):
    u8 = buf._record.view(np.uint8)
    u8[:] = rng.integers(0, 256, u8.size, dtype=np.uint8)


@needs_wire
def test_the_compiled_codec_is_built_and_loaded():
    # The install builds it (pyproject's ext-modules); without it the figures in docs/results are not this code's.
    assert wire is not None, compiled.describe()
    assert compiled.describe().startswith("compiled")


@needs_wire
@pytest.mark.parametrize("cls", [LowCmdBuffer, LowStateBuffer, SportModeStateBuffer])
@pytest.mark.parametrize("seed", range(4))
def test_encode_gives_the_same_frame_and_crc(cls, seed, monkeypatch):
    fast, slow = _pair(monkeypatch, cls)
    assert fast._wire is not None and slow._wire is None
    rng = np.random.default_rng(seed)
    _random_bytes(fast, rng)
    slow._record[...] = fast._record
    assert bytes(fast.encode()) == bytes(slow.encode())
    # Padding zeroed in the record itself, and the crc word filled, the same in both.
    assert fast.c_bytes() == slow.c_bytes()
    if cls is not SportModeStateBuffer:
        assert fast.crc_ok() and slow.crc_ok()
        before = fast.c_bytes()
        assert bytes(fast.encode(fill_crc=False)) == bytes(slow.encode(fill_crc=False))
        assert fast.c_bytes() == before


@needs_wire
@pytest.mark.parametrize("cls", [LowCmdBuffer, LowStateBuffer])
@pytest.mark.parametrize("seed", range(4))
def test_decode_gives_the_same_record_and_the_same_crc_verdict(cls, seed, monkeypatch):
    rng = np.random.default_rng(100 + seed)
    src = cls()
    _random_bytes(src, rng)
    good = bytes(src.encode())
    fast, slow = _pair(monkeypatch, cls)
    assert fast.update_checked(good) and slow.update_checked(good)
    assert fast.c_bytes() == slow.c_bytes() == src.c_bytes()
    # One flipped bit anywhere past the header: both see a bad CRC (or the padding, which the CRC never covers,
    # is zeroed in both records alike).
    for at in rng.integers(4, len(good), 20):
        bad = bytearray(good)
        bad[at] ^= 1 << int(rng.integers(0, 8))
        assert fast.update_checked(bytes(bad)) == slow.update_checked(bytes(bad))
        assert fast.c_bytes() == slow.c_bytes()
        fast.update(bytes(bad))
        slow.update(bytes(bad))
        assert fast.c_bytes() == slow.c_bytes()


@needs_wire
@pytest.mark.parametrize("frame", [b"", b"\x00\x01\x00\x00", b"\x00\x07" + bytes(1178), b"\x00\x01" + bytes(1300)])
def test_both_refuse_the_same_frames_with_the_same_message(frame, monkeypatch):
    fast, slow = _pair(monkeypatch, LowStateBuffer)
    with pytest.raises(FrameError) as got_fast:
        fast.update_checked(frame)
    with pytest.raises(FrameError) as got_slow:
        slow.update_checked(frame)
    assert str(got_fast.value) == str(got_slow.value)


@needs_wire
@pytest.mark.parametrize("seed", range(4))
def test_the_state_gather_fills_the_same_state(seed, monkeypatch):
    rng = np.random.default_rng(200 + seed)
    frame = LowStateBuffer()
    _random_bytes(frame, rng)
    for name in ("q", "dq", "tau_est", "quaternion", "gyroscope", "accelerometer", "rpy"):
        view = getattr(frame, name)
        view[...] = rng.normal(size=view.shape)
    fast, slow = _pair(monkeypatch, lambda: StateGather(frame))
    a, b = RobotState(), RobotState()
    a.f[:] = b.f[:] = rng.normal(size=a.f.size)  # what the gather does not write stays the same in both
    fast.fill(a)
    slow.fill(b)
    np.testing.assert_array_equal(a.f, b.f)
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(a.wireless_remote, b.wireless_remote)
    assert a.tick == b.tick


def _command(rng):
    return JointCommand(q=rng.normal(size=12), dq=rng.normal(size=12), kp=rng.uniform(0, 80, 12),
                        kd=rng.uniform(0, 3, 12), tau=rng.normal(scale=40.0, size=12))


@needs_wire
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # the Python path's sum of 1e308s
@pytest.mark.parametrize("poison", [None, np.nan, np.inf, -np.inf, 1e308])
def test_the_command_scatter_checks_clamps_and_writes_the_same(poison, monkeypatch):
    rng = np.random.default_rng(7)
    tau_max = rng.uniform(10.0, 30.0, 12)
    frames = _pair(monkeypatch, LowCmdBuffer)
    scatters = [_made_with(w, monkeypatch, lambda f=f: CommandScatter(f, tau_max))
                for w, f in zip(("compiled", "python"), frames, strict=True)]
    cmd = _command(rng)
    if poison is not None:
        cmd.buf[rng.integers(0, 5), rng.integers(0, 12)] = poison
        if poison == 1e308:
            cmd.buf[0, :2] = 1e308  # finite numbers whose sum is not
    results = []
    for scatter, frame in zip(scatters, frames, strict=True):
        sent = JointCommand()
        sent.buf[:] = -1.0
        before = frame.c_bytes()
        ok = scatter.send(cmd, sent)
        results.append((ok, sent.buf.copy(), frame.c_bytes()))
        if not ok:
            assert frame.c_bytes() == before and (sent.buf == -1.0).all()  # nothing written
    (ok_a, sent_a, rec_a), (ok_b, sent_b, rec_b) = results
    assert ok_a == ok_b == (poison is None)
    np.testing.assert_array_equal(sent_a, sent_b)
    assert rec_a == rec_b
    if poison is None:
        assert (np.abs(sent_a[4]) <= tau_max).all() and (np.abs(cmd.tau) > tau_max).any()


@needs_wire
def test_the_compiled_calls_refuse_plans_and_buffers_that_do_not_fit():
    buf = LowStateBuffer()
    frame = bytes(buf.encode())
    rec, mask = buf._c_u8, buf._mask_u8
    outside = np.array([[0, 0, rec.size + 1]], dtype=np.int64).tobytes()
    with pytest.raises(ValueError, match="outside"):
        wire.unpack(frame, rec, outside, mask, True)
    with pytest.raises(ValueError, match="int64 triples"):
        wire.unpack(frame, rec, b"\x00" * 5, mask, True)
    with pytest.raises(ValueError, match="mask"):
        wire.pack(rec, np.zeros(len(frame), np.uint8), buf._plan, mask[:-4], True)
    with pytest.raises(TypeError):
        wire.pack(rec, frame, buf._plan, mask, True)  # a frame that cannot be written
    with pytest.raises(ValueError, match="whole number"):
        wire.crc(b"\x00" * 5)
    with pytest.raises(ValueError, match="outside"):
        wire.gather_f64(rec, np.zeros(4), np.array([[4, 0, 0]], dtype=np.int64).tobytes())
    with pytest.raises(ValueError, match="kinds"):
        wire.gather_f64(rec, np.zeros(4), np.array([[0, 0, 9]], dtype=np.int64).tobytes())
    cmd = JointCommand()
    with pytest.raises(ValueError, match="outside"):
        wire.put_command(cmd.buf, JointCommand().buf, LowCmdBuffer()._c_u8, np.full(60, 10**6, dtype=np.int64),
                         np.ones(12), 4)
    with pytest.raises(ValueError, match="disagree"):
        wire.put_command(cmd.buf, JointCommand().buf, LowCmdBuffer()._c_u8, np.zeros(59, dtype=np.int64),
                         np.ones(12), 4)


def test_the_environment_variable_keeps_the_compiled_codec_out():
    code = ("from masq_deploy.drivers.go2 import compiled, codec; b = codec.LowCmdBuffer(); "
            "print(compiled.WIRE is None, b._wire is None, compiled.describe())")
    env = {**os.environ, compiled.PURE_PYTHON_ENV: "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.startswith("True True pure Python"), out
    assert compiled.PURE_PYTHON_ENV in out
