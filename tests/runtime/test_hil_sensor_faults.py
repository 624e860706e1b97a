"""Broken sensors over DDS: the fake robot's LowState carries NaN joints, NaN IMU readings or an all-zero quaternion
(valid CRC), and the run ends damped: DAMPING on the tick the state arrives, and damping frames on the wire that
the fake robot's motors act on, the driver's own last. Both sides run on the fake robot's simulated clock."""

from __future__ import annotations

import numpy as np
import pytest
from dds_helpers import FakeRobotProcess, free_domain, loopback_dds

from masq_deploy.config import load_robot_config
from masq_deploy.runtime.session import RunOptions, run_session

pytestmark = pytest.mark.slow

TICK_S = 1.0 / load_robot_config("go2").rates.command_hz


@pytest.mark.parametrize(
    ("fault", "why"),
    [
        ("3.0:nan_joint:4", "q holds NaN"),
        ("3.0:nan_imu:1.0", "gyro holds NaN"),
        ("3.0:zero_quat", "IMU quaternion norm 0.000"),
    ],
)
def test_a_broken_sensor_damps_on_its_first_state_and_the_damping_reaches_the_motors(tmp_path, fault, why) -> None:
    sent: list[tuple[int, float, bool]] = []  # per tick from the fault on: CRC on the wire, its max kp, finite
    drivers = []

    def on_tick(loop) -> None:
        drivers[:] = [loop.driver]
        if loop.sup.mode.value == "DAMPING":
            sent.append((loop.driver.last_crc, float(loop.driver._sent.kp.max()), loop.driver._sent.is_finite()))

    loopback_dds()
    domain = free_domain()
    commands = tmp_path / "commands.npz"
    with FakeRobotProcess(domain, duration=120, extra=[f"--command-log={commands}", f"--fault={fault}"]) as robot:
        opts = RunOptions(interface="lo", domain=domain, auto=True, duration=6.0, command=(0.5, 0.0, 0.0),
                          gait="trot", run_root=tmp_path, keyboard=False, use_remote=False, realtime=False,
                          clock="sim")
        result = run_session(opts, install_signals=False, on_tick=on_tick)
        stats = robot.stop()
    assert result.final_mode == "DAMPING" and result.fault.kind == "bad_state", result.fault
    assert why in result.fault.reason
    fired = next(sim_t for kind, _, sim_t in stats.faults_fired if fault.split(":")[1] == kind)
    # The state of the fault's instant is the one the loop reads on that instant's tick.
    assert result.fault.t == pytest.approx(fired, abs=TICK_S + 1e-6), (result.fault.t, fired)
    # Every frame from the fault on holds no stiffness and carries nothing measured, so the driver sent each one.
    assert sent and all(kp == 0.0 and finite for _, kp, finite in sent)
    applied = np.load(commands)["crc"].tolist()
    assert {crc for crc, _, _ in sent} <= set(applied)
    (driver,) = drivers
    assert applied[-1] == driver.last_crc
    # The timing and the summary were written: no cleanup step was skipped.
    for name in ("timing.json", "summary.json"):
        assert (result.run_dir / name).exists(), name
