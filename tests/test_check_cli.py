"""``masq-deploy check``: every observation term has a deployable source, and the verb reports them."""

from __future__ import annotations

import pytest

from masq_deploy.cli import main
from masq_deploy.cli.check_cmd import SOURCES
from masq_deploy.contract import OBS_TERMS


def test_every_observation_term_has_a_source_on_the_robot() -> None:
    assert set(SOURCES) == set(OBS_TERMS)


def test_check_prints_the_joint_map_and_sources(example_policy_path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", "--policy", str(example_policy_path)]) == 0
    out = capsys.readouterr().out
    assert "fits robot go2" in out and "FL_hip->3" in out and "base_lin_vel       the state estimator" in out


def test_check_refuses_a_file_that_is_not_a_policy(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "policy.onnx"
    bad.write_text("not a model")
    assert main(["check", "--policy", str(bad)]) == 1
    assert "not an ONNX model" in capsys.readouterr().err
