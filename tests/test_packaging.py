"""The wheel: what a robot computer installs (``pip install masq-deploy``, not an editable checkout) carries what
the run path reads, and the CLI runs from it outside the repository."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", str(REPO), "--no-deps", "-q", "-w", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (found,) = out.glob("masq_deploy-*.whl")
    return found


def test_the_wheel_carries_the_robot_configs_the_models_and_the_default_policy(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        for config in sorted((REPO / "firmware_configs").glob("*.toml")):
            name = f"masq_deploy/firmware_configs/{config.name}"
            assert name in names, sorted(n for n in names if "firmware" in n)
            assert z.read(name) == config.read_bytes()
    expected = {"masq_deploy/assets/go2.xml", "masq_deploy/assets/policies/default.onnx"}
    expected |= {f"masq_deploy/drivers/go2/idl/{p.name}" for p in (REPO / "masq_deploy/drivers/go2/idl").glob("*.idl")}
    assert expected <= names, sorted(expected - names)


def test_the_cli_installed_from_the_wheel_resolves_the_go2_by_name(wheel: Path, tmp_path: Path) -> None:
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)
    # Run from elsewhere, with the unpacked wheel first on the path: the checkout is not where the configs come from.
    env = {**os.environ, "PYTHONPATH": str(site)}
    env.pop("MASQ_DEPLOY_CONFIG_DIR", None)
    where = subprocess.run([sys.executable, "-c", "import masq_deploy.config as c; print(c.__file__, c.CONFIG_DIR)"],
                           capture_output=True, text=True, timeout=60, cwd=tmp_path, env=env)
    module, config_dir = where.stdout.split()
    assert Path(module).is_relative_to(site) and Path(config_dir).is_relative_to(site), where.stdout + where.stderr
    shown = subprocess.run([sys.executable, "-m", "masq_deploy.cli", "config", "show", "--robot", "go2", "--json"],
                           capture_output=True, text=True, timeout=60, cwd=tmp_path, env=env)
    assert shown.returncode == 0, shown.stdout + shown.stderr
    config = json.loads(shown.stdout)
    assert config["safety"]["state_timeout_s"] == 0.02 and len(config["joints"]["default_pos"]) == 12, config.keys()
    # The bundled policy against the packaged config: the check a user runs before a dry run.
    check = subprocess.run([sys.executable, "-m", "masq_deploy.cli", "check", "--robot", "go2"],
                           capture_output=True, text=True, timeout=60, cwd=tmp_path, env=env)
    assert check.returncode == 0, check.stdout + check.stderr


def test_the_wheel_carries_the_compiled_parts_and_they_load_from_there(wheel: Path, tmp_path: Path) -> None:
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        for part in ("masq_deploy/drivers/go2/_wire", "masq_deploy/runtime/_estimate", "masq_deploy/safety/_limits"):
            built = [n for n in names if n.startswith(part) and n.endswith((".so", ".pyd"))]
            assert len(built) == 1, sorted(n for n in names if n.endswith((".so", ".pyd", ".c")))
        z.extractall(tmp_path / "site")
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "site")}
    env.pop("MASQ_DEPLOY_PURE_PYTHON", None)
    code = ("from masq_deploy.drivers.go2 import compiled; from masq_deploy.runtime import estimator; "
            "from masq_deploy.safety import limits; "
            "print(compiled.WIRE.__file__); print(estimator._ESTIMATE.__file__); print(limits._LIMITS.__file__)")
    where = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=tmp_path,
                           env=env)
    assert where.returncode == 0, where.stderr
    files = where.stdout.split()
    assert len(files) == 3 and all(Path(f).is_relative_to(tmp_path / "site") for f in files), files
