"""The ``opcua`` config section (docs/opcua.md): listener, security, users, limits.

Security as OPC UA defines it: ``security`` lists the endpoints' SecurityPolicies, each with
MessageSecurityMode SignAndEncrypt (``None`` is the unsecured endpoint, allowed only on a
loopback ``host``, as plain Modbus TCP needs an allow list elsewhere). A secure policy needs
the server's application ``certificate`` and ``private_key`` and a ``trust_dir`` holding the
client application certificates that may connect. ``users`` map a user name to a role
(``monitor`` reads, ``operator`` also commands) and to a ``password_hash`` (made by
``pivotd opcua hash-password``, never the password itself) and/or a user ``certificate``
(an X.509 user identity token). ``anonymous``: ``read`` (browse, read, subscribe) or ``off``.
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from pivotd.errors import ConfigError

SecurityPolicyName = Literal["None", "Basic256Sha256", "Aes256_Sha256_RsaPss"]
Role = Literal["monitor", "operator"]

#: password_hash format: scrypt$<log2 N>$<r>$<p>$<salt hex>$<hash hex> (pivotd.opcua.users)
PASSWORD_HASH_RE = re.compile(r"scrypt\$\d{1,2}\$\d{1,2}\$\d{1,2}\$[0-9a-f]{32,}\$[0-9a-f]{64}")


def endpoint_url(host: str, port: int) -> str:
    """The server's endpoint URL (the path every pivotd OPC UA endpoint has)."""
    return f"opc.tcp://{host}:{port}/pivotd"


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class OpcuaUser:
    """One user: its role and how it proves who it is (a password hash, a user certificate,
    or both). Relative certificate paths: to the config file."""

    role: Role
    password_hash: str | None = None
    certificate: Path | None = None

    def validate(self) -> None:
        if self.password_hash is None and self.certificate is None:
            raise ConfigError("password_hash: a user needs a password_hash or a certificate")
        if self.password_hash is not None and not PASSWORD_HASH_RE.fullmatch(
                self.password_hash):
            raise ConfigError("password_hash: not a hash made by `pivotd opcua hash-password` "
                              "(scrypt$...); never put the password itself in the config")


@dataclass(frozen=True)
class OpcuaConfig:
    """The OPC UA server (pivotd.opcua.server). ``port`` 0 binds a free port (tests).

    Limits: ``max_sessions`` sessions at once (and as many connections), per session
    ``max_subscriptions_per_session`` subscriptions and ``max_monitored_items_per_session``
    monitored items; ``session_timeout_s`` caps the timeout a client may ask for (a client
    that vanishes is dropped after it).
    """

    host: str = "127.0.0.1"
    port: int = field(default=4840, metadata={"min": 0, "max": 65535})
    security: tuple[SecurityPolicyName, ...] = ("None",)
    certificate: Path | None = None
    private_key: Path | None = None
    trust_dir: Path | None = None
    anonymous: Literal["read", "off"] = "read"
    users: dict[str, OpcuaUser] = field(default_factory=dict)
    max_sessions: int = field(default=16, metadata={"min": 1, "max": 1000})
    max_subscriptions_per_session: int = field(default=8, metadata={"min": 1, "max": 1000})
    max_monitored_items_per_session: int = field(default=1000,
                                                 metadata={"min": 1, "max": 100000})
    session_timeout_s: float = field(default=60.0, metadata={"min": 1.0, "max": 3600.0})
    #: true: the daemon does not start when the server cannot listen (error 605); the
    #: default server of a config without an ``opcua`` section is best effort (logged)
    required: bool = True

    @property
    def secure(self) -> tuple[str, ...]:
        """The secure policies (every one but None)."""
        return tuple(p for p in self.security if p != "None")

    def validate(self) -> None:
        try:
            ipaddress.ip_address(self.host)
        except ValueError:
            if not re.fullmatch(r"[A-Za-z0-9.-]+", self.host):
                raise ConfigError(f"host: {self.host!r} is not an IP address or host "
                                  "name") from None
        if not self.security:
            raise ConfigError("security: lists no SecurityPolicy (nothing would listen)")
        if len(set(self.security)) != len(self.security):
            raise ConfigError("security: a SecurityPolicy is listed twice")
        if "None" in self.security and not _is_loopback(self.host):
            raise ConfigError(
                f"security: SecurityPolicy None on {self.host} (not loopback) would let any "
                "machine that reaches the port read and, with a password sent in clear, "
                "command the cell; list only Basic256Sha256 / Aes256_Sha256_RsaPss there "
                "(SignAndEncrypt), or bind opcua.host to 127.0.0.1")
        if self.secure:
            for key in ("certificate", "private_key", "trust_dir"):
                if getattr(self, key) is None:
                    raise ConfigError(f"{key}: required with SecurityPolicy "
                                      f"{self.secure[0]} (`pivotd opcua make-certs DIR` "
                                      "makes a commissioning set)")
        for name in self.users:
            if not re.fullmatch(r"[A-Za-z0-9_.@-]{1,64}", name):
                raise ConfigError(f"users.{name}: a user name is 1-64 letters, digits, "
                                  "_ . @ -")
