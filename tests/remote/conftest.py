"""Fixtures of the zenoh link's tests."""

from __future__ import annotations

import pytest


@pytest.fixture
def closing():
    """Collects links and sessions and closes them, last opened first, whatever the test did."""
    opened: list = []
    yield opened.append
    for obj in reversed(opened):
        for name in ("shutdown", "stop", "close"):
            if hasattr(obj, name):
                getattr(obj, name)()
                break
