"""Every driver honours the same lifecycle and I/O contract: configure, activate, read, write, passive exit."""

from __future__ import annotations

import numpy as np
import pytest
from fakes import FakeTransport, lowstate

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.base import JointCommand, LifecycleState, RobotState
from masq_deploy.drivers.go2.go2 import Go2Driver
from masq_deploy.drivers.mujoco_sim.driver import SimDriver

ROBOT = load_robot_config("go2")


def _go2() -> Go2Driver:
    t = FakeTransport()
    t.inbox.append(lowstate())
    return Go2Driver(ROBOT, transport=t)


@pytest.mark.parametrize("make", [_go2, lambda: SimDriver(ROBOT)], ids=["go2", "sim"])
def test_driver_lifecycle_and_io(make) -> None:
    drv = make()
    assert drv.joint_names == tuple(ROBOT.robot.joint_names)  # readable before configure
    with drv:
        assert drv.lifecycle is LifecycleState.INACTIVE
        st = drv.read()
        assert isinstance(st, RobotState) and np.isfinite(st.q).all() and np.isfinite(st.quat).all()
        drv.activate()
        sent = drv.write(JointCommand(q=st.q.copy(), kp=np.full(12, 10.0), kd=np.full(12, 0.5), tau=np.full(12, 1e6)))
        assert np.all(np.abs(sent.tau) <= np.array(ROBOT.joints.tau_max))  # returns what it sent, clipped
        assert np.isfinite(drv.read().q).all()
    assert drv.lifecycle is LifecycleState.FINALIZED
