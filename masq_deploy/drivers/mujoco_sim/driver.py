"""The fake robot in lockstep, in-process and without DDS: the same physics and the same driver API.

Each :meth:`SimDriver.write` applies the command and advances the physics by one command tick, so a
control loop with a :class:`~masq_deploy.runtime.clock.FakeClock` runs as fast as the physics allows
(for tests and for training), through exactly the interfaces the DDS path uses.
"""

from __future__ import annotations

import numpy as np

from masq_deploy.config import RobotConfig
from masq_deploy.drivers.base import Driver, JointCommand, RobotState
from masq_deploy.drivers.mujoco_sim.physics import Go2Sim


class SimDriver(Driver):
    """A :class:`Driver` over an in-process :class:`Go2Sim`.

    Args:
        robot: Robot config.
        sim: The physics; a new bundled-model Go2Sim when None.
        clock: Called for state stamps (s); pass the loop's fake clock's ``now``.
        pose: Pose to reset to in configure(), or None to keep the sim as it is.
    """

    name = "sim"

    def __init__(
        self, robot: RobotConfig, sim: Go2Sim | None = None, *, clock=None, pose: str | None = "lying"
    ) -> None:
        super().__init__()
        self.robot = robot
        self.joint_names = tuple(robot.robot.joint_names)
        self.sim = sim if sim is not None else Go2Sim(robot)
        self.pose = pose
        self._clock = clock or (lambda: self.sim.time)
        self.substeps = max(1, round(1.0 / robot.rates.command_hz / self.sim.physics_dt))
        self._state = RobotState()
        self._sent = JointCommand()
        self._tau_max = np.array(robot.joints.tau_max)

    def _on_configure(self) -> None:
        if self.pose is not None:
            self.sim.reset(self.pose)
        self._refresh()

    def _on_activate(self) -> None:
        self._write(JointCommand.damping(self.robot.gains.passive_kd))

    def _on_deactivate(self) -> None:
        self._write(JointCommand.damping(self.robot.gains.damping_kd))

    def _on_shutdown(self) -> None:
        pass

    def _refresh(self) -> None:
        s, st = self.sim.state(), self._state
        st.stamp = self._clock()
        st.tick = s.tick_ms
        st.q[:] = s.q
        st.dq[:] = s.dq
        st.tau_est[:] = s.tau_est
        st.quat[:] = s.imu_quat
        st.gyro[:] = s.gyro
        st.acc[:] = s.acc
        st.rpy[:] = s.rpy
        st.foot_force[:] = s.foot_force
        st.seq += 1

    def _read(self) -> RobotState:
        return self._state

    def _write(self, cmd: JointCommand) -> JointCommand:
        sent = self._sent
        sent.copy_from(cmd)
        np.clip(sent.tau, -self._tau_max, self._tau_max, out=sent.tau)
        self.sim.set_command(sent.q, sent.dq, sent.kp, sent.kd, sent.tau)
        self.sim.step(self.substeps)
        self._refresh()
        return sent
