"""The zenoh link between the robot computer and an operator's laptop: telemetry out, commands in.

:mod:`~masq_deploy.remote.link_config` builds every session's configuration (loopback-only unless
authenticated; TLS in :mod:`~masq_deploy.remote.tls`, access control in :mod:`~masq_deploy.remote.grants`),
:mod:`~masq_deploy.remote.messages` holds the key expressions and the versioned message schemas,
:mod:`~masq_deploy.remote.robot` the robot's end (its command intake in :mod:`~masq_deploy.remote.command_intake`),
:mod:`~masq_deploy.remote.operator_link` the operator's and :mod:`~masq_deploy.remote.viewer` the remote rerun view.
"""
