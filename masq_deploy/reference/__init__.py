"""Reference controllers for the Go2 and their lockstep evaluation on the MuJoCo fake robot."""

from masq_deploy.reference.gait_controller import GaitController, GaitControllerConfig

__all__ = ["GaitController", "GaitControllerConfig"]
