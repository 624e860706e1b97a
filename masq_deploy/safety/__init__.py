"""Safety: limits, watchdogs and the supervisor state machine that always leaves the robot safe."""

from masq_deploy.safety.supervisor import Mode, SafetyEvent, Supervisor

__all__ = ["Mode", "SafetyEvent", "Supervisor"]
