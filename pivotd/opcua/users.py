"""Who an OPC UA session is and what it may do: users, password hashes, roles.

Roles are those of Modbus/TCP Security (docs/security.md): ``monitor`` browses, reads and
subscribes; ``operator`` also calls the state methods and StartJob and writes the writable
variables. Anonymous sessions (when ``opcua.anonymous: read``) are monitors.

Password hashes are scrypt (RFC 7914) with a random salt, stored as
``scrypt$<log2 N>$<r>$<p>$<salt hex>$<hash hex>``; the config never holds a password. A
verification costs ~30 ms of CPU on the event loop, so a name whose password was wrong is
not verified again for :data:`FAILED_LOGIN_PAUSE_S` (a client guessing in a loop costs at
most that), and a password verified once is remembered by its SHA-256 (re-activation is free).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

log = logging.getLogger("pivotd.opcua")

SCRYPT_LOG2_N = 14
SCRYPT_R = 8
SCRYPT_P = 1
FAILED_LOGIN_PAUSE_S = 1.0
ROLES = ("monitor", "operator")


def hash_password(password: str, *, log2_n: int = SCRYPT_LOG2_N) -> str:
    """A password hash for ``opcua.users.<name>.password_hash``."""
    salt = secrets.token_bytes(16)
    digest = hashlib.scrypt(password.encode(), salt=salt, n=1 << log2_n, r=SCRYPT_R,
                            p=SCRYPT_P, maxmem=256 << 20, dklen=32)
    return f"scrypt${log2_n}${SCRYPT_R}${SCRYPT_P}${salt.hex()}${digest.hex()}"


def verify_password(password: str, stored: str) -> bool:
    """True if ``password`` matches ``stored`` (constant-time compare)."""
    try:
        scheme, log2_n, r, p, salt, digest = stored.split("$")
        if scheme != "scrypt":
            return False
        computed = hashlib.scrypt(password.encode(), salt=bytes.fromhex(salt),
                                  n=1 << int(log2_n), r=int(r), p=int(p), maxmem=256 << 20,
                                  dklen=len(digest) // 2)
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(computed.hex(), digest)


def certificate_der(path: Path) -> bytes:
    """A user certificate file (PEM or DER) as DER bytes."""
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding

    data = path.read_bytes()
    if b"-----BEGIN" in data:
        return x509.load_pem_x509_certificate(data).public_bytes(Encoding.DER)
    return x509.load_der_x509_certificate(data).public_bytes(Encoding.DER)


class PivotdUserManager:
    """asyncua's user manager: a user name + password, a user certificate, or anonymous."""

    def __init__(self, users: Mapping[str, Any], anonymous: str, base: Path) -> None:
        """``users``: {name: OpcuaUser}; ``base``: the folder relative paths resolve to."""
        self.users = dict(users)
        self.anonymous = anonymous
        self._certificates: dict[bytes, str] = {}
        for name, user in self.users.items():
            if user.certificate is not None:
                path = user.certificate if user.certificate.is_absolute() \
                    else base / user.certificate
                self._certificates[certificate_der(path)] = name
        self._verified: dict[str, bytes] = {}
        self._failed: dict[str, float] = {}
        self.refused = 0

    def role_of(self, name: str | None) -> str:
        if name is None:
            return "monitor"
        user = self.users.get(name)
        return user.role if user is not None else "monitor"

    def get_user(self, iserver: Any, username: str | None = None,
                 password: str | None = None, certificate: Any = None) -> Any:
        from asyncua.crypto.permission_rules import User, UserRole

        if username is not None:
            if self._password_ok(username, password or ""):
                return User(role=UserRole.User, name=username)
            self.refused += 1
            return None
        from pivotd.opcua.session import TOKEN_KIND

        if certificate is not None and TOKEN_KIND.get() == "X509IdentityToken":
            der = certificate if isinstance(certificate, bytes) else bytes(certificate)
            name = self._certificates.get(der)
            if name is not None:
                return User(role=UserRole.User, name=name)
            self.refused += 1
            log.warning("OPC UA session refused: a user certificate not in opcua.users")
            return None
        if self.anonymous == "read":
            return User(role=UserRole.Anonymous, name=None)
        self.refused += 1
        return None

    def _password_ok(self, name: str, password: str) -> bool:
        user = self.users.get(name)
        fingerprint = hashlib.sha256(password.encode()).digest()
        if user is None or user.password_hash is None:
            log.warning("OPC UA session refused: unknown user %r", name[:64])
            return False
        if self._verified.get(name) == fingerprint:
            return True
        now = time.monotonic()
        if now - self._failed.get(name, -FAILED_LOGIN_PAUSE_S) < FAILED_LOGIN_PAUSE_S:
            return False
        if verify_password(password, user.password_hash):
            self._verified[name] = fingerprint
            return True
        self._failed[name] = now
        log.warning("OPC UA session refused: wrong password for user %r", name)
        return False
