"""The MuJoCo fake Go2: the bundled model, its physics with the motors' PD law, sensors and faults.

``Go2Sim`` runs in lockstep for tests and training; the DDS server wraps it to serve ``rt/lowstate``
and take ``rt/lowcmd`` like the robot does.
"""

from masq_deploy.drivers.mujoco_sim.model_map import BUNDLED_MODEL, ModelMap, load_go2_model
from masq_deploy.drivers.mujoco_sim.physics import (
    CONTACT_FORCE_N,
    NOISE_SCALE,
    Go2Sim,
    GroundTruth,
    SimFaults,
    SimState,
    quat_to_rpy,
)

__all__ = [
    "BUNDLED_MODEL",
    "CONTACT_FORCE_N",
    "NOISE_SCALE",
    "GroundTruth",
    "Go2Sim",
    "ModelMap",
    "SimFaults",
    "SimState",
    "load_go2_model",
    "quat_to_rpy",
]
