"""Connection guards of the PLC server: the allow list, the limits, rate-limited logging,
socket options (TCP_NODELAY, keepalive) and readable TLS refusal reasons."""

from __future__ import annotations

import ipaddress
import math
import socket
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

#: TCP keepalive: first probe after this idle time (s), then every interval, dead after count.
KEEPALIVE_IDLE_S = 30
KEEPALIVE_INTERVAL_S = 10
KEEPALIVE_COUNT = 3
#: The TLS handshake must be done within this (s).
TLS_HANDSHAKE_TIMEOUT_S = 10.0


class LogLimiter:
    """At most ``per_interval`` lines per key and ``interval_s``; counts what it held back."""

    def __init__(self, interval_s: float = 60.0, per_interval: int = 1) -> None:
        self.interval_s = interval_s
        self.per_interval = per_interval
        self._windows: dict[Any, tuple[float, int, int]] = {}  # key -> (start, lines, held)

    def allow(self, key: Any) -> tuple[bool, int]:
        """(log this line?, lines held back since the last one logged for the key)."""
        now = time.monotonic()
        start, lines, held = self._windows.get(key, (-math.inf, 0, 0))
        if now - start >= self.interval_s:
            self._windows[key] = (now, 1, 0)
            if len(self._windows) > 4096:  # bounded memory under address floods
                self._windows = {k: v for k, v in self._windows.items()
                                 if now - v[0] < self.interval_s}
            return True, held
        if lines < self.per_interval:
            self._windows[key] = (start, lines + 1, 0)
            return True, held
        self._windows[key] = (start, lines, held + 1)
        return False, held + 1


def held_text(held: int) -> str:
    return f" ({held} more like it held back)" if held else ""


class AllowList:
    """Client addresses allowed to connect: single addresses or networks ("10.0.0.0/24")."""

    def __init__(self, entries: Iterable[str]) -> None:
        self.networks = [ipaddress.ip_network(str(e).strip(), strict=False) for e in entries]

    def permits(self, host: str | None) -> bool:
        if host is None:
            return False
        try:
            address = ipaddress.ip_address(host.split("%", 1)[0])
        except ValueError:
            return False
        # an IPv4 client on a dual-stack socket shows up as ::ffff:a.b.c.d
        if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
            address = address.ipv4_mapped
        return any(address in network for network in self.networks)

    def __repr__(self) -> str:
        return f"AllowList({[str(n) for n in self.networks]})"


@dataclass(frozen=True)
class ServerLimits:
    """Connection limits (see the module docstring); times in s."""

    max_connections: int = 16
    max_connections_per_address: int = 4
    idle_timeout_s: float = 60.0
    frame_timeout_s: float = 5.0


_TLS_REASONS = {
    "PEER_DID_NOT_RETURN_A_CERTIFICATE": "the client presented no certificate",
    "CERTIFICATE_VERIFY_FAILED": "client certificate not accepted",
    "UNSUPPORTED_PROTOCOL": "TLS version below 1.2",
    "WRONG_VERSION_NUMBER": "not TLS (plain Modbus TCP on the TLS port?)",
    "HTTP_REQUEST": "not TLS (an HTTP request)",
}


def tls_reason(exc: BaseException) -> str:
    """One readable reason for a failed handshake (the OpenSSL verify message when there
    is one: 'certificate has expired', 'unable to get local issuer certificate', ...)."""
    verify = getattr(exc, "verify_message", None)
    reason = str(getattr(exc, "reason", "") or "")
    text = _TLS_REASONS.get(reason, reason)
    if verify:
        return f"client certificate not accepted: {verify}"
    if isinstance(exc, TimeoutError):
        return f"handshake not done within {TLS_HANDSHAKE_TIMEOUT_S:g} s"
    return text or str(exc) or type(exc).__name__


def tune(conn: socket.socket) -> None:
    """TCP_NODELAY (answers leave at once) and keepalive (dead peers found in ~1 min)."""
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    conn.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
    for name, value in (("TCP_KEEPIDLE", KEEPALIVE_IDLE_S),
                        ("TCP_KEEPINTVL", KEEPALIVE_INTERVAL_S),
                        ("TCP_KEEPCNT", KEEPALIVE_COUNT)):
        option = getattr(socket, name, None)
        if option is not None:
            conn.setsockopt(socket.IPPROTO_TCP, option, value)
