"""Shared test set-up: keep every test's files out of $HOME, and the --hardware opt-in."""

from __future__ import annotations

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
