"""TLS for the operator link: the PEM files of a ``tls/`` endpoint and the flags that name them.

User/password authenticates but encrypts nothing: off loopback, the link uses ``tls/HOST:PORT`` endpoints. A
robot's listener with a CA asks every operator for a certificate that CA signed (mutual TLS).
"""

from __future__ import annotations

import dataclasses
import logging
import re
import stat
from pathlib import Path
from typing import Any

from masq_deploy.errors import ConfigError

log = logging.getLogger(__name__)

_PEM_CERT = re.compile(r"-----BEGIN CERTIFICATE-----")
_PEM_KEY = re.compile(r"-----BEGIN (?:[A-Z]+ )?PRIVATE KEY-----")


def _read_pem(path: Path, what: str, pattern: re.Pattern, flag: str) -> None:
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the TLS {what} given by {flag} ({exc.strerror})") from None
    if not pattern.search(text):
        raise ConfigError(f"{path}: expected a PEM {what} ({pattern.pattern.replace('(?:[A-Z]+ )?', '')}) for {flag}")


@dataclasses.dataclass(kw_only=True, frozen=True)
class TlsFiles:
    """PEM files for ``tls/`` endpoints.

    Attributes:
        ca: The CA that signed the other side's certificate. Connecting, it is required (the robot's, or the
            router's, certificate is checked against it and against the endpoint's host). Listening, it asks
            every client for a certificate it signed: mutual TLS.
        cert: This side's certificate: the robot's on a listener; an operator's for mutual TLS.
        key: The private key of ``cert``.
    """

    ca: Path | None = None
    cert: Path | None = None
    key: Path | None = None

    def __post_init__(self) -> None:
        if (self.cert is None) != (self.key is None):
            raise ConfigError("zenoh TLS: --zenoh-tls-cert and --zenoh-tls-key go together (a certificate and its key)")
        for name in ("ca", "cert", "key"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, Path(getattr(self, name)))
        if self.ca is not None:
            _read_pem(self.ca, "CA certificate", _PEM_CERT, "--zenoh-tls-ca")
        if self.cert is not None:
            _read_pem(self.cert, "certificate", _PEM_CERT, "--zenoh-tls-cert")
            _read_pem(self.key, "private key", _PEM_KEY, "--zenoh-tls-key")
            if self.key.stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO):
                log.warning("%s: the TLS private key is readable by other users (chmod 600 it)", self.key)

    @property
    def given(self) -> bool:
        """Whether any file is given."""
        return any(x is not None for x in (self.ca, self.cert, self.key))


def add_tls_arguments(p: Any) -> None:
    """The TLS flags of every zenoh session (robot, teleop, remote view), for ``tls/HOST:PORT`` endpoints."""
    p.add_argument(
        "--zenoh-tls-ca",
        type=Path,
        default=None,
        metavar="FILE",
        help="PEM CA that signed the other side's certificate: required to connect over tls/; on a tls/ listener "
        "it makes every operator present a certificate it signed (mutual TLS)",
    )
    p.add_argument(
        "--zenoh-tls-cert",
        type=Path,
        default=None,
        metavar="FILE",
        help="PEM certificate of this side: the robot's on a tls/ listener, an operator's for mutual TLS",
    )
    p.add_argument(
        "--zenoh-tls-key", type=Path, default=None, metavar="FILE", help="PEM private key of --zenoh-tls-cert"
    )


def tls_from_args(args: Any) -> TlsFiles | None:
    """The :class:`TlsFiles` the TLS flags give, or None without any.

    Raises:
        ConfigError: A file is missing, unreadable or not PEM, or a certificate comes without its key.
    """
    ca, cert, key = (getattr(args, f"zenoh_tls_{n}", None) for n in ("ca", "cert", "key"))
    if ca is None and cert is None and key is None:
        return None
    return TlsFiles(ca=ca, cert=cert, key=key)
