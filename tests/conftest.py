"""Shared test set-up: keep every test's files out of $HOME, the --hardware opt-in, and the fixtures that run a test
once on each form of a compiled part."""

from __future__ import annotations

import importlib

import pytest

REPO_ROOT = __import__("pathlib").Path(__file__).resolve().parent.parent


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--hardware", action="store_true", help="run tests that need a real Go2 on the network")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--hardware"):
        return
    skip = pytest.mark.skip(reason="needs a real Go2: pass --hardware")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _isolated_home(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    """Point XDG and HOME-relative caches at a temporary directory so nothing writes to $HOME."""
    base = tmp_path_factory.mktemp("xdg")
    for var in ("XDG_CONFIG_HOME", "XDG_CACHE_HOME", "XDG_DATA_HOME", "XDG_STATE_HOME", "XDG_RUNTIME_DIR"):
        monkeypatch.setenv(var, str(base / var.lower()))


@pytest.fixture(scope="session")
def example_policy_path(tmp_path_factory: pytest.TempPathFactory):
    """The example MAPPO checkpoint exported to ONNX once per test session."""
    pytest.importorskip("torch")
    from masq_deploy.export.onnx_export import export_policy

    out = tmp_path_factory.mktemp("policy") / "example.onnx"
    ex = REPO_ROOT / "examples" / "masq_example"
    export_policy(ex / "actor.pt", ex / "spec.toml", out)
    return out


def _both_forms(name: str, module: str, attr: str, describe: str, what: str):
    """A fixture ``name`` that runs its tests once with the compiled ``module.attr`` and once with it None (the Python
    form); every object a test makes picks its form when it is made. Fails where the compiled part was not built."""

    @pytest.fixture(params=["compiled", "python"], name=name)
    def form(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
        mod = importlib.import_module(module)
        if request.param == "python":
            monkeypatch.setattr(mod, attr, None)
        elif getattr(mod, attr) is None:
            pytest.fail(f"the compiled {what} is not loaded: {getattr(mod, describe)()}")
        return request.param

    return form


codec = _both_forms("codec", "masq_deploy.drivers.go2.compiled", "WIRE", "describe", "wire codec")
estimator_update = _both_forms("estimator_update", "masq_deploy.runtime.estimator", "_ESTIMATE", "describe_update",
                               "estimator update")
limits_code = _both_forms("limits_code", "masq_deploy.safety.limits", "_LIMITS", "describe_limits", "limits")
