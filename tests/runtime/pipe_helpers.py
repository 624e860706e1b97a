"""Pipes that are full: the next write blocks, as on a terminal paused with Ctrl-S or a pipe nobody reads."""

from __future__ import annotations

import os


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
