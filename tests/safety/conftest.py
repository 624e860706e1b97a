"""The supervisor's tests run once on each form of its per-tick limits: the compiled one and the Python one."""

import pytest

from masq_deploy.safety import limits


@pytest.fixture(params=["compiled", "python"])
def limits_code(request, monkeypatch):
    """Which limits the supervisors and limiters made in the test run (each picks when it is made)."""
    if request.param == "python":
        monkeypatch.setattr(limits, "_LIMITS", None)
    elif limits._LIMITS is None:
        pytest.fail(f"the compiled limits are not loaded: {limits.describe_limits()}")
    return request.param
