"""``masq-deploy check``: every observation term has a deployable source, and the verb reports them."""

from __future__ import annotations

import os

import pytest

from masq_deploy.cli import main
from masq_deploy.cli.check_cmd import SOURCES
from masq_deploy.contract import OBS_TERMS
from masq_deploy.runtime import latency


def test_every_observation_term_has_a_source_on_the_robot() -> None:
    assert set(SOURCES) == set(OBS_TERMS)


def test_check_prints_the_joint_map_and_sources(example_policy_path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", "--policy", str(example_policy_path)]) == 0
    out = capsys.readouterr().out
    assert "fits robot go2" in out and "FL_hip->3" in out and "base_lin_vel       the state estimator" in out
    assert "heading hold: on" in out
    # The example policy's spec keeps the layout's ranges; the bundled one carries those it was trained on.
    assert "velocity commands: lin_vel_x -1..1 m/s, lin_vel_y -0.6..0.6 m/s, ang_vel_yaw -1..1 rad/s" in out
    assert main(["check"]) == 0
    assert "lin_vel_x -0.5..1 m/s, lin_vel_y -0.3..0.3 m/s" in capsys.readouterr().out


def test_check_reports_a_heading_hold_switched_off(example_policy_path, tmp_path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from masq_deploy.config import CONFIG_DIR

    cfg = tmp_path / "go2_nohold.toml"
    cfg.write_text((CONFIG_DIR / "go2.toml").read_text().replace("hold = true", "hold = false"))
    assert main(["check", "--policy", str(example_policy_path), "--robot", str(cfg)]) == 0
    assert "heading hold: off" in capsys.readouterr().out


def test_check_warns_of_a_hold_gait_the_policy_lacks(example_policy_path, tmp_path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    from masq_deploy.config import CONFIG_DIR

    cfg = tmp_path / "go2_typo.toml"
    cfg.write_text((CONFIG_DIR / "go2.toml").read_text().replace('gaits = ["trot"]', 'gaits = ["trott"]'))
    assert main(["check", "--policy", str(example_policy_path), "--robot", str(cfg)]) == 0
    out = capsys.readouterr().out
    assert "heading hold: on in trott" in out
    assert "warning: heading hold: [heading] gaits 'trott' not in the policy's gait table" in out
    assert main(["check", "--policy", str(example_policy_path)]) == 0
    assert "warning" not in capsys.readouterr().out


def test_check_refuses_a_file_that_is_not_a_policy(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "policy.onnx"
    bad.write_text("not a model")
    assert main(["check", "--policy", str(bad)]) == 1
    assert "not an ONNX model" in capsys.readouterr().err


def test_check_latency_measures_every_cpu_and_gives_a_verdict(
    example_policy_path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["check", "--policy", str(example_policy_path), "--latency", "0.5"])
    out = capsys.readouterr().out
    lines = out.splitlines()
    i = next(n for n, line in enumerate(lines) if line.strip().startswith("cpu  samples"))
    rows = [line.split() for line in lines[i + 1 : i + 1 + len(os.sched_getaffinity(0))]]
    assert sorted(int(r[0]) for r in rows) == sorted(os.sched_getaffinity(0))
    for r in rows:
        samples, p50, p99, p999, max_ms = int(r[1]), float(r[2]), float(r[3]), float(r[4]), float(r[5])
        assert 300 <= samples <= 500, r  # 0.5 s of 1 ms sleeps
        # The percentiles are printed to 1 us, the maximum to 10 us: rounded, p99.9 may read up to 5.5 us above it.
        assert 0 <= p50 <= p99 <= p999 <= max_ms * 1e3 + 5.5, r
    verdict = lines[-1]
    assert verdict.startswith("ok: " if code == 0 else "FAIL: "), verdict
    assert code in (0, 1)
    # The figures come with the codec a run on this install would use.
    assert "  Go2 wire codec: compiled (masq_deploy.drivers.go2._wire)" in lines, out
    assert "  estimator update: compiled (masq_deploy.runtime._estimate)" in lines, out
    assert "  supervisor limits: compiled (masq_deploy.safety._limits)" in lines, out


@pytest.mark.parametrize("seconds", ["0", "-1", "nan", "inf", "ten"])
def test_check_latency_refuses_a_non_positive_length(example_policy_path, seconds: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["check", "--policy", str(example_policy_path), "--latency", seconds])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"argument --latency: expected a number of seconds > 0, got '{seconds}'" in err


def test_check_says_the_packaged_config_is_unchanged(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check"]) == 0
    out = capsys.readouterr().out
    assert "robot config: the packaged go2.toml, unchanged" in out and "departs" not in out


def test_check_prints_every_value_that_departs_from_the_packaged_config(tmp_path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    from masq_deploy.config import CONFIG_DIR

    text = (CONFIG_DIR / "go2.toml").read_text()
    text = text.replace("tilt_limit = 0.8", "tilt_limit = 0.6").replace("damping_kd = 3.0", "damping_kd = 4.0")
    text = text.replace('interface = "eth0"', 'interface = "enp3s0"')
    cfg = tmp_path / "go2_site.toml"
    cfg.write_text(text)
    assert main(["check", "--robot", str(cfg)]) == 0
    out = capsys.readouterr().out
    assert "robot config departs from the packaged go2.toml in 3 value(s):" in out
    assert "    gains.damping_kd = 4.0 (packaged 3.0)" in out
    assert '    dds.interface = "enp3s0" (packaged "eth0")' in out
    assert "    safety.tilt_limit = 0.6 (packaged 0.8)" in out


def _cpu(cpu: int, max_ms: float, over1: int = 0, steal: float | None = None) -> latency.CpuLatency:
    return latency.CpuLatency(
        cpu=cpu,
        samples=1000,
        p50_us=50.0,
        p99_us=250.0,
        p999_us=500.0,
        max_us=max_ms * 1e3,
        over={"1": over1, "5": 0, "20": 0},
        worst=[],
        steal_ms=steal,
        realtime=True,
    )


def test_latency_verdict_compares_the_worst_wakeup_with_the_period_and_the_watchdog() -> None:
    ok, why = latency.verdict([_cpu(0, 0.4), _cpu(1, 0.6)], period_s=0.002, state_timeout_s=0.02)
    assert ok and "600 us late" in why
    ok, why = latency.verdict([_cpu(0, 3.0, over1=4), _cpu(1, 0.6, over1=1)], period_s=0.002, state_timeout_s=0.02)
    assert ok and "3.0 ms late on cpu0" in why and "5 wake-ups over 1 ms" in why
    ok, why = latency.verdict([_cpu(0, 0.6), _cpu(1, 23.0, steal=30.0)], period_s=0.002, state_timeout_s=0.02)
    assert not ok and "23.0 ms late on cpu1, beyond the 20 ms state watchdog" in why and "30 ms" in why
