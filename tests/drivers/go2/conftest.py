"""The wire codec's tests run once on each codec: the compiled one and the pure-Python one it is checked against."""

import pytest

from masq_deploy.drivers.go2 import compiled


@pytest.fixture(params=["compiled", "python"])
def codec(request, monkeypatch):
    """Which codec the buffers and CRC objects made in the test use (each picks when it is made)."""
    if request.param == "python":
        monkeypatch.setattr(compiled, "WIRE", None)
    elif compiled.WIRE is None:
        pytest.fail(f"the compiled wire codec is not loaded: {compiled.describe()}")
    return request.param
