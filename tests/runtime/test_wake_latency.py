"""The idle-state hold of the real-time block: the PM QoS request written, kept open, released, refused in a line."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import pytest

from masq_deploy.runtime import clock
from masq_deploy.runtime.clock import CPU_LATENCY_DEVICE, realtime, wake_latency


def _open_fds_on(path: Path) -> int:
    """How many of this process's open descriptors point at ``path``."""
    fd_dir = Path("/proc/self/fd")
    count = 0
    for entry in fd_dir.iterdir():
        try:
            if Path(os.readlink(entry)) == path:
                count += 1
        except OSError:  # the directory's own descriptor, gone by now
            continue
    return count


def test_the_request_is_written_as_the_kernel_reads_it_and_held_open_for_the_block(tmp_path: Path) -> None:
    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    with wake_latency(7, device=str(device)) as refused:
        assert refused == []
        assert device.read_bytes() == struct.pack("i", 7)
        # The kernel drops the request when the descriptor closes: it must stay open while the block runs.
        assert _open_fds_on(device) == 1
    assert _open_fds_on(device) == 0


def test_a_refused_request_is_one_line_naming_the_device_and_the_block_still_runs(tmp_path: Path) -> None:
    missing = tmp_path / "no-such-device"
    ran = False
    with wake_latency(device=str(missing)) as refused:
        ran = True
    assert ran
    assert len(refused) == 1 and "\n" not in refused[0]
    assert str(missing) in refused[0] and "CPU idle states not held" in refused[0]


def test_the_real_time_block_holds_it_and_none_leaves_it_alone(monkeypatch: pytest.MonkeyPatch,
                                                              tmp_path: Path) -> None:
    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    held: list[int] = []
    real = clock.wake_latency

    def spy(us: int = 0, device_path: str = str(device)):  # the module's own function, on the test's file
        held.append(us)
        return real(us, device=device_path)

    monkeypatch.setattr(clock, "wake_latency", spy)
    with realtime(priority=None, cpu=None):
        assert device.read_bytes() == struct.pack("i", 0)
        assert _open_fds_on(device) == 1
    assert _open_fds_on(device) == 0
    with realtime(priority=None, cpu=None, wake_latency_us=None):
        pass
    assert held == [0]


@pytest.mark.skipif(not os.access(CPU_LATENCY_DEVICE, os.W_OK), reason="needs write access to the PM QoS device")
def test_on_this_kernel_the_system_wide_request_is_zero_while_held() -> None:
    def current() -> int:
        fd = os.open(CPU_LATENCY_DEVICE, os.O_RDONLY)
        try:
            return struct.unpack("i", os.read(fd, 4))[0]
        finally:
            os.close(fd)

    with wake_latency() as refused:
        assert refused == []
        assert current() == 0
