"""The estimator's tests run once on each update: the compiled one and the Python one it is checked against."""

import pytest

from masq_deploy.runtime import estimator


@pytest.fixture(params=["compiled", "python"])
def estimator_update(request, monkeypatch):
    """Which update the estimators made in the test run (each picks when it is made)."""
    if request.param == "python":
        monkeypatch.setattr(estimator, "_ESTIMATE", None)
    elif estimator._ESTIMATE is None:
        pytest.fail(f"the compiled estimator update is not loaded: {estimator.describe_update()}")
    return request.param
