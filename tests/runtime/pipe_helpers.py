"""Pipes that are full: the next write blocks, as on a terminal paused with Ctrl-S or a pipe nobody reads."""

from __future__ import annotations

import fcntl
import os
import struct
import termios
import threading


def fill(fd: int, byte: bytes = b"x") -> int:
    """Write ``byte`` into the pipe ``fd`` until it takes no more; return how many bytes it holds. The descriptor's
    blocking flag is left as it was."""
    was_blocking = os.get_blocking(fd)
    os.set_blocking(fd, False)
    filled = 0
    for chunk in (byte * 4096, byte):
        while True:
            try:
                filled += os.write(fd, chunk)
            except BlockingIOError:
                break
    os.set_blocking(fd, was_blocking)
    return filled


def unread(fd: int) -> int:
    """Bytes waiting in the pipe ``fd`` (its read end)."""
    return struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0]


def drain(fd: int, into: bytearray) -> threading.Thread:
    """Read ``fd`` to its end (every writer closed) into ``into``, on a thread."""
    os.set_blocking(fd, True)

    def run() -> None:
        while chunk := os.read(fd, 65536):
            into.extend(chunk)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t
