"""How a zenoh session of the operator link is configured: one helper for the robot and the operator side.

The link is loopback-only unless told otherwise. A session never scouts by multicast (the zenoh default
scouts on every interface and would find, and be found by, anything on the network), and listens only on
the endpoints it is given: a peer without listen endpoints would otherwise bind ``tcp/[::]:0``, every
interface. Listening anywhere but loopback needs user/password authentication.

Credentials live in a file of ``user:password`` lines, never on the command line (where ``ps`` shows
them). On an accepting side every line is a user that may connect; a connecting side authenticates as
the first line.

Off loopback the link uses ``tls/HOST:PORT`` endpoints (:mod:`~masq_deploy.remote.tls`), and a grants file
(:mod:`~masq_deploy.remote.grants`) turns on zenoh's access control on the robot's listener.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import logging
import os
import re
import stat
import sys
import threading
from pathlib import Path
from typing import Any

import zenoh

from masq_deploy.errors import ConfigError, MasqDeployError
from masq_deploy.remote.grants import access_control, read_grants
from masq_deploy.remote.tls import TlsFiles

log = logging.getLogger(__name__)

#: Where the robot listens when given no endpoint: loopback, zenoh's usual port.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

#: Zenoh session modes the link uses.
MODES = ("peer", "client", "router")

#: Link protocols whose address is host:port.
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic")

_ENDPOINT = re.compile(r"^(?P<proto>[a-z0-9-]+)/(?P<addr>[^?#]+)(?P<rest>[?#].*)?$")

#: Zenoh's reassembly cap on the robot's session (bytes): bounds what one fragmented message may take there. The
#: robot's own check before decoding (:data:`messages.MAX_PAYLOAD`) is what refuses an oversized command.
ROBOT_RX_MAX_BYTES = 1 << 20


class RemoteLinkError(MasqDeployError, ConnectionError):
    """The zenoh link could not be opened, or another robot already uses this robot id."""


def parse_endpoint(endpoint: str) -> tuple[str, str, int]:
    """Split a zenoh endpoint ``proto/host:port`` into its protocol, host and port.

    Args:
        endpoint: E.g. ``tcp/127.0.0.1:7447``, ``tcp/[::1]:7447``, ``udp/robot.local:7447``.

    Returns:
        ``(protocol, host, port)``; an IPv6 host comes without its brackets.

    Raises:
        ConfigError: The text is not an endpoint of a supported protocol.
    """
    m = _ENDPOINT.match(endpoint.strip())
    if not m or m["proto"] not in _IP_PROTOCOLS:
        raise ConfigError(
            f"zenoh endpoint {endpoint!r}: expected PROTOCOL/HOST:PORT with PROTOCOL one of "
            f"{', '.join(_IP_PROTOCOLS)}, e.g. {DEFAULT_ENDPOINT}"
        )
    host, sep, port = m["addr"].rpartition(":")
    if not sep or not port.isdigit() or not host or int(port) > 65535:
        raise ConfigError(f"zenoh endpoint {endpoint!r}: expected HOST:PORT after {m['proto']}/")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    return m["proto"], host, int(port)


def is_loopback(endpoint: str) -> bool:
    """True when the endpoint's host is a loopback address (127.0.0.0/8, ::1) or ``localhost``."""
    _proto, host, _port = parse_endpoint(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve anywhere


def read_credentials(path: Path, *, warn: bool = True) -> tuple[str, str]:
    """Check a credentials file and return its first ``(user, password)``.

    Args:
        path: The file.
        warn: Log a warning when other users may read it.

    Raises:
        ConfigError: The file is missing, empty, or has a line that is not ``user:password``.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the zenoh credentials file ({exc.strerror})") from None
    pairs = []
    for n, line in enumerate(text.splitlines(), 1):
        user, sep, password = line.partition(":")
        # zenoh reads the same file as its user dictionary, so anything it would misread is refused here.
        if not sep or not user or not password or user != user.strip() or "\r" in line:
            raise ConfigError(f"{path}, line {n}: expected user:password (no blank lines, no spaces around the user)")
        pairs.append((user, password))
    if not pairs:
        raise ConfigError(f"{path}: no user:password line")
    if warn and path.stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("%s: the zenoh credentials file is readable by other users (chmod 600 it)", path)
    return pairs[0]


def _proto(endpoint: str) -> str:
    return parse_endpoint(endpoint)[0]


@dataclasses.dataclass(kw_only=True, frozen=True)
class LinkConfig:
    """One zenoh session of the operator link.

    Attributes:
        mode: ``peer`` on a robot that operators connect to, ``client`` on an operator's laptop and on a
            robot that joins a router, ``router`` for a router that several robots and operators share.
        listen: Endpoints to accept connections on. Anything but loopback needs ``credentials``.
        connect: Endpoints to connect to: a robot, or a router.
        credentials: A file of ``user:password`` lines; enables zenoh's user/password authentication.
        lease_s: Seconds of silence before zenoh declares a link dead and drops its liveliness tokens
            (zenoh's default is 10 s; the operator-left reaction should not wait that long).
        tls: PEM files for ``tls/`` endpoints (required when there is one).
        grants: A grants file (:func:`read_grants`): zenoh's access control on this session's listener.
        rx_max_bytes: Zenoh's cap on one reassembled message (bytes); zenoh's default (1 GiB) when None.
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    credentials: Path | None = None
    lease_s: float = 3.0
    tls: TlsFiles | None = None
    grants: Path | None = None
    rx_max_bytes: int | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"zenoh mode {self.mode!r}: expected one of {', '.join(MODES)}")
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "connect", tuple(self.connect))
        for ep in self.listen + self.connect:
            parse_endpoint(ep)
        if self.mode == "client" and (self.listen or not self.connect):
            raise ConfigError("a zenoh client connects to an endpoint and listens on none")
        if not 0.5 <= self.lease_s <= 60.0:
            raise ConfigError(f"zenoh lease_s: expected 0.5 to 60 s, got {self.lease_s}")
        if self.credentials is not None:
            read_credentials(Path(self.credentials))
        self._check_tls()
        exposed = [ep for ep in self.listen if not is_loopback(ep)]
        unauthenticated = [ep for ep in exposed if self.credentials is None and not self._mutual(ep)]
        if unauthenticated:
            tls = any(_proto(ep) == "tls" for ep in unauthenticated)
            raise ConfigError(
                f"zenoh: listening on {', '.join(unauthenticated)} exposes the robot beyond this computer; "
                "that needs authentication: pass --zenoh-credentials FILE (lines user:password)"
                + (" or --zenoh-tls-ca FILE (operators then need certificates it signed)" if tls else "")
            )
        plain = [ep for ep in exposed if _proto(ep) != "tls"]
        if plain:
            log.warning(
                "zenoh: %s is not encrypted: commands and telemetry travel in clear (use a tls/ endpoint)",
                ", ".join(plain),
            )
        if self.grants is not None:
            self._check_grants()

    def _mutual(self, endpoint: str) -> bool:
        """Whether clients of this listening endpoint must present a certificate (mutual TLS)."""
        return _proto(endpoint) == "tls" and self.tls is not None and self.tls.ca is not None

    def _check_tls(self) -> None:
        tls_listen = [ep for ep in self.listen if _proto(ep) == "tls"]
        tls_connect = [ep for ep in self.connect if _proto(ep) == "tls"]
        files = self.tls if self.tls is not None else TlsFiles()
        if files.given and not (tls_listen or tls_connect):
            raise ConfigError("zenoh: TLS files given but no tls/ endpoint to use them (e.g. tls/192.168.123.20:7447)")
        if tls_listen and files.cert is None:
            raise ConfigError(
                f"zenoh: listening on {', '.join(tls_listen)} needs this side's certificate: "
                "pass --zenoh-tls-cert FILE and --zenoh-tls-key FILE (PEM)"
            )
        if tls_connect and files.ca is None:
            raise ConfigError(
                f"zenoh: connecting to {', '.join(tls_connect)} needs the CA that signed the other side's "
                "certificate: pass --zenoh-tls-ca FILE (PEM)"
            )

    def _check_grants(self) -> None:
        read_grants(Path(self.grants))
        if not self.listen:
            raise ConfigError(
                "zenoh: a grants file is enforced where operators connect: this session listens on no endpoint "
                "(with --zenoh-connect only, the router must enforce it)"
            )
        if self.credentials is None and not any(self._mutual(ep) for ep in self.listen):
            raise ConfigError(
                "zenoh: a grants file names users, so operators must prove who they are: pass "
                "--zenoh-credentials FILE, or listen on tls/ with --zenoh-tls-ca FILE (client certificates)"
            )

    @classmethod
    def for_robot(
        cls,
        *,
        listen: list[str] | None = None,
        connect: list[str] | None = None,
        credentials: Path | None = None,
        tls: TlsFiles | None = None,
        grants: Path | None = None,
    ) -> LinkConfig:
        """The robot's session: a peer listening on loopback port 7447 unless endpoints are given.

        A robot that only connects (to a router) is the router's client: zenoh routers do not relay
        between peers that are not linked to each other, so peer robots behind one router would not see
        each other's liveliness tokens.

        Raises:
            ConfigError: An endpoint is malformed, or one off loopback has no credentials. A robot that
                connects to a router elsewhere takes commands from whoever reaches that router, so
                connecting off loopback needs credentials (or a client certificate) too. A TLS file is
                missing or unreadable, or the grants file is wrong.
        """
        listen, connect = list(listen or []), list(connect or [])
        if not listen and not connect:
            listen = [DEFAULT_ENDPOINT]
        mode = "client" if connect and not listen else "peer"
        cfg = cls(
            mode=mode,
            listen=tuple(listen),
            connect=tuple(connect),
            credentials=credentials,
            tls=tls,
            grants=grants,
            rx_max_bytes=ROBOT_RX_MAX_BYTES,
        )
        certified = tls is not None and tls.cert is not None
        remote = [ep for ep in connect if not is_loopback(ep) and not (certified and _proto(ep) == "tls")]
        if remote and credentials is None:
            raise ConfigError(
                f"zenoh: connecting to {', '.join(remote)} lets whoever reaches it command the robot; "
                "that needs authentication: pass --zenoh-credentials FILE (lines user:password)"
            )
        return cfg

    @classmethod
    def for_operator(cls, remote: str, *, credentials: Path | None = None, tls: TlsFiles | None = None) -> LinkConfig:
        """An operator's session: a client of the robot (or router) at ``remote``."""
        return cls(mode="client", connect=(remote,), credentials=credentials, tls=tls)

    def to_json(self) -> dict:
        """The zenoh configuration as a dict (what :func:`zenoh_config` hands to zenoh)."""
        conf: dict = {
            "mode": self.mode,
            "listen": {"endpoints": list(self.listen)},
            "connect": {"endpoints": list(self.connect)},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tx": {"lease": int(self.lease_s * 1000), "keep_alive": 4}}},
        }
        if self.credentials is not None:
            user, password = read_credentials(Path(self.credentials), warn=False)
            conf["transport"]["auth"] = {
                "usrpwd": {"user": user, "password": password, "dictionary_file": str(Path(self.credentials).resolve())}
            }
        if self.rx_max_bytes is not None:
            conf["transport"]["link"]["rx"] = {"max_message_size": int(self.rx_max_bytes)}
        if self.tls is not None and self.tls.given:
            conf["transport"]["link"]["tls"] = self._tls_json()
        if self.grants is not None:
            conf["access_control"] = access_control(read_grants(Path(self.grants)))
        return conf

    def _tls_json(self) -> dict:
        files = self.tls
        tls: dict = {}
        if files.ca is not None:
            tls["root_ca_certificate"] = str(files.ca.resolve())
        mutual = False
        if files.cert is not None:
            cert, key = str(files.cert.resolve()), str(files.key.resolve())
            if any(_proto(ep) == "tls" for ep in self.listen):
                tls["listen_certificate"], tls["listen_private_key"] = cert, key
                mutual = mutual or files.ca is not None
            if any(_proto(ep) == "tls" for ep in self.connect):
                tls["connect_certificate"], tls["connect_private_key"] = cert, key
                mutual = True
        tls["enable_mtls"] = mutual
        return tls


def zenoh_config(cfg: LinkConfig) -> zenoh.Config:
    """Build the zenoh configuration of a link session (robot, operator or router)."""
    return zenoh.Config.from_json5(json.dumps(cfg.to_json()))


def zenoh_error_text(exc: BaseException) -> str:
    """A zenoh error's message without the Rust source location zenoh appends."""
    return str(exc).split(" at /", 1)[0].strip()


def _open_niced(conf: zenoh.Config, nice: int) -> zenoh.Session:
    """``zenoh.open`` from a thread of its own at niceness ``nice``: the threads zenoh starts for the session
    (Linux: niceness is per thread, and a new thread takes its creator's) inherit it, the caller keeps its own."""
    out: dict[str, Any] = {}

    def opener() -> None:
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
        except OSError as exc:
            log.warning("zenoh: cannot lower the priority of its threads (%s)", exc.strerror)
        try:
            out["session"] = zenoh.open(conf)
        except BaseException as exc:  # handed to the caller's thread
            out["error"] = exc

    thread = threading.Thread(target=opener, name="zenoh-open")
    thread.start()
    thread.join()
    if "error" in out:
        raise out["error"]
    return out["session"]


def open_session(cfg: LinkConfig, *, nice: int = 0) -> zenoh.Session:
    """Open a zenoh session for ``cfg``.

    Args:
        cfg: The session's configuration.
        nice: On Linux, when above 0 and this is the process's first session, the niceness of the threads zenoh
            starts (its network I/O): they then yield the CPU to the rest of the process.

    Raises:
        RemoteLinkError: zenoh refused, e.g. a client whose robot is not there or whose credentials were
            refused (zenoh does not tell the two apart).
    """
    try:
        conf = zenoh_config(cfg)
        if nice > 0 and sys.platform.startswith("linux"):
            return _open_niced(conf, nice)
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        where = ", ".join(cfg.connect or cfg.listen)
        hint = (
            "nothing answers there, or it refused the credentials"
            if cfg.mode == "client"
            else "is the port already in use?"
        )
        if cfg.mode == "client" and any(_proto(ep) == "tls" for ep in cfg.connect):
            hint += (
                ", or the TLS handshake failed (a certificate not signed by --zenoh-tls-ca, a host that is not "
                "the certificate's, or no client certificate where the robot asks for one)"
            )
        raise RemoteLinkError(
            f"zenoh could not open a {cfg.mode} session on {where} ({hint}): {zenoh_error_text(exc)}"
        ) from None
