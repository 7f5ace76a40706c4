"""What the status hub knows about the PLC server: client count and request counters.

The PLC server (pivotd.plc.server.PlcServer) is given
:class:`CountingRegisters` instead of the core; it counts every request that reaches the core.
A server that knows more may call :meth:`PlcHooks.note_exception` (its own exception answers)
and :meth:`PlcHooks.note_connection` (each accepted connection), and offer ``client_count()``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass
class PlcHooks:
    """What the hub reads about the PLC server, and the request counters it keeps.

    ``client_count``: the number of connected Modbus clients (None: unknown). The PLC
    server's requests reach the core through :class:`CountingRegisters`, which counts them
    here; a PLC server that knows more (its own exception answers, accepted connections)
    may call :meth:`note_exception` / :meth:`note_connection` itself.
    """

    client_count: Callable[[], int | None] = lambda: None
    requests: dict[str, int] = field(default_factory=lambda: {"read": 0, "write": 0})
    exceptions: dict[int, int] = field(default_factory=dict)
    connections: int = 0
    #: the PLC server's own counters (pivotd.plc.server.PlcServer.stats: accepted, refused,
    #: framing_errors, requests, timeouts), when it keeps them
    server_stats: dict[str, int] | None = None

    @property
    def connections_total(self) -> int:
        """Connections the PLC server accepted since start (its own count when it has one)."""
        if self.server_stats is not None:
            return int(self.server_stats.get("accepted", 0))
        return self.connections

    def note_exception(self, code: int) -> None:
        self.exceptions[int(code)] = self.exceptions.get(int(code), 0) + 1

    def note_connection(self) -> None:
        self.connections += 1


class CountingRegisters:
    """The core's register access as the PLC server sees it, counting every request.

    A read or write that reaches the core is one request; a write the core answers with a
    Modbus exception code (02, 03) is counted under that code. Requests the PLC server
    refuses before the core (an unsupported function code) are not seen here.
    """

    def __init__(self, core: Any, hooks: PlcHooks) -> None:
        self._core = core
        self._hooks = hooks

    def read_registers(self, address: int, count: int) -> list[int]:
        self._hooks.requests["read"] += 1
        return self._core.read_registers(address, count)

    async def write_registers(self, address: int, values: list[int]) -> int:
        self._hooks.requests["write"] += 1
        code = await self._core.write_registers(address, values)
        if code:
            self._hooks.note_exception(code)
        return code

    def __getattr__(self, item: str) -> Any:
        return getattr(self._core, item)


def default_client_count(plc: Any) -> Callable[[], int | None]:
    """The connected-client count of a PLC server: its ``client_count()`` if it has one,
    else its ``connection_count`` (pivotd.plc.server.PlcServer)."""

    def count() -> int | None:
        if plc is None:
            return None
        own = getattr(plc, "client_count", None)
        if callable(own):
            return int(own())
        connections = getattr(plc, "connection_count", None)
        return connections if isinstance(connections, int) else None

    return count
