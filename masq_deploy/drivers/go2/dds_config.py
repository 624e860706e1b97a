"""CycloneDDS configuration XML for talking to the Go2 (or a simulated one on loopback).

The robot's network is 192.168.123.x; naming the interface explicitly avoids CycloneDDS picking the wrong
one on a multi-homed laptop. Loopback has no MULTICAST flag, so a loopback setup must use unicast discovery:
multicast off, an explicit peer list and automatic participant indices (which also let several processes on
one host find each other through the well-known unicast ports).

Use the result as the ``CYCLONEDDS_URI`` environment variable before the first DomainParticipant is created
in the process (CycloneDDS reads it once)::

    os.environ["CYCLONEDDS_URI"] = cyclonedds_xml("lo", ["127.0.0.1"])
"""

from __future__ import annotations

import socket
from xml.sax.saxutils import quoteattr

from masq_deploy.errors import ConfigError


class UnknownInterfaceError(ConfigError):
    """The requested network interface does not exist on this host; the message lists those that do."""


def available_interfaces() -> list[str]:
    """Names of this host's network interfaces, e.g. ``["lo", "eth0"]``."""
    return [name for _index, name in socket.if_nameindex()]


def cyclonedds_xml(interface: str, peers: list[str] | None = None) -> str:
    """A CycloneDDS configuration bound to one network interface.

    Args:
        interface: Interface name, e.g. ``"eth0"`` on the robot's network or ``"lo"`` for a local simulator.
        peers: Unicast peer addresses. If given (or if ``interface`` is a loopback interface, which then
            defaults to ``["127.0.0.1"]``), multicast is switched off and discovery goes to these peers only.
            If None on a real interface, discovery uses multicast, as the robot does.

    Returns:
        The XML document (one line), for ``CYCLONEDDS_URI``.

    Raises:
        UnknownInterfaceError: ``interface`` is not one of this host's interfaces.
        ValueError: a peer address is malformed.
    """
    names = available_interfaces()
    if interface not in names:
        raise UnknownInterfaceError(
            f"network interface {interface!r} does not exist on this host; available: {', '.join(names) or 'none'}"
        )
    if peers is None and _is_loopback(interface):
        peers = ["127.0.0.1"]
    for peer in peers or []:
        if not peer or any(ch.isspace() or ch in "<>&\"'" for ch in peer):
            raise ValueError(f"peer address {peer!r} is not a host name or IP address")

    general = f"<Interfaces><NetworkInterface name={quoteattr(interface)}/></Interfaces>"
    if peers:
        general += "<AllowMulticast>false</AllowMulticast>"
    discovery = ""
    if peers:
        # Unicast discovery reaches other processes on a host only through per-participant ports.
        peer_list = "".join(f"<Peer Address={quoteattr(p)}/>" for p in peers)
        discovery = f"<ParticipantIndex>auto</ParticipantIndex><Peers>{peer_list}</Peers>"
    return (
        '<CycloneDDS><Domain id="any">'
        f"<General>{general}</General>"
        f"<Discovery>{discovery}</Discovery>"
        "</Domain></CycloneDDS>"
    )


def _is_loopback(interface: str) -> bool:
    # The kernel's name for loopback is "lo" on Linux and "lo0" on macOS and the BSDs.
    return interface in ("lo", "lo0")
