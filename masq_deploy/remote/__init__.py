"""The zenoh link between the robot computer and an operator's laptop: telemetry out, commands in.

:mod:`~masq_deploy.remote.config` builds every session's configuration (loopback-only unless
authenticated), :mod:`~masq_deploy.remote.messages` holds the key expressions and the versioned message
schemas, :mod:`~masq_deploy.remote.robot` the robot's end, :mod:`~masq_deploy.remote.operator` the
operator's and :mod:`~masq_deploy.remote.viewer` the remote rerun view.
"""
