"""The zenoh link as the telemetry side knows it: the robot's sink and the remote viewer.

The link lives in :mod:`masq_deploy.remote`; this module is the stable import path for the telemetry
code and the ``view`` verb (``from masq_deploy.telemetry.zenoh_link import view_remote``).
"""

from __future__ import annotations

from masq_deploy.remote.config import DEFAULT_ENDPOINT, LinkConfig, RemoteLinkError, zenoh_config
from masq_deploy.remote.robot import RobotLink
from masq_deploy.remote.viewer import add_view_remote_arguments, view_remote

__all__ = [
    "DEFAULT_ENDPOINT",
    "LinkConfig",
    "RemoteLinkError",
    "RobotLink",
    "add_view_remote_arguments",
    "view_remote",
    "zenoh_config",
]
