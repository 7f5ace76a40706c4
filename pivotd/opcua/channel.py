"""The link between the daemon and its OPC UA server process: messages (dicts) over a local
socket pair, each framed as a 4-byte big-endian length and a pickle.

Pickle is safe here: both ends are pivotd's own processes, the socket pair is made by the
daemon and handed to the child it starts (no address anyone else can reach).
"""

from __future__ import annotations

import asyncio
import pickle
import struct
from typing import Any

#: the largest message either way (bytes): a snapshot of the core is a few kB
MAX_MESSAGE_BYTES = 16 << 20

_LENGTH = struct.Struct(">I")


class ChannelClosed(ConnectionError):
    """The other end is gone (the process ended or closed its socket)."""


class Channel:
    """One end of the link: :meth:`send` (never waits), :meth:`receive`."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader = reader
        self.writer = writer

    @classmethod
    async def over(cls, sock: Any) -> Channel:
        reader, writer = await asyncio.open_connection(sock=sock, limit=MAX_MESSAGE_BYTES)
        return cls(reader, writer)

    @property
    def backlog(self) -> int:
        """Bytes sent but not yet taken by the other end's socket."""
        transport = self.writer.transport
        return 0 if transport.is_closing() else transport.get_write_buffer_size()

    def send(self, message: dict[str, Any]) -> None:
        if self.writer.transport.is_closing():
            raise ChannelClosed("the OPC UA channel is closed")
        data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        self.writer.write(_LENGTH.pack(len(data)) + data)

    async def receive(self) -> dict[str, Any]:
        try:
            head = await self.reader.readexactly(_LENGTH.size)
            (size,) = _LENGTH.unpack(head)
            if size > MAX_MESSAGE_BYTES:
                raise ChannelClosed(f"an OPC UA channel message of {size} bytes")
            message = pickle.loads(await self.reader.readexactly(size))
        except (asyncio.IncompleteReadError, ConnectionError) as exc:
            raise ChannelClosed(str(exc) or "the OPC UA channel closed") from exc
        if not isinstance(message, dict):
            raise ChannelClosed(f"an OPC UA channel message of type {type(message).__name__}")
        return message

    def close(self) -> None:
        if not self.writer.transport.is_closing():
            self.writer.close()
