"""Loopback endpoints for the zenoh link's tests and benchmarks."""

from __future__ import annotations

import socket


def free_endpoint(proto: str = "tcp") -> str:
    """A loopback endpoint nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"{proto}/127.0.0.1:{s.getsockname()[1]}"
