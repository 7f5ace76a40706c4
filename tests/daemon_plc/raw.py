"""Raw-socket Modbus TCP helpers: frames built by hand (independent of pivotd's codec)."""

from __future__ import annotations

import asyncio
import struct


def adu(tid: int, pdu: bytes, unit: int = 1, protocol: int = 0,
        length: int | None = None) -> bytes:
    """An MBAP frame; ``length`` overrides the length field (malformed frames)."""
    return struct.pack(">HHHB", tid, protocol, len(pdu) + 1 if length is None else length,
                       unit) + pdu


def fc3(address: int, count: int) -> bytes:
    return struct.pack(">BHH", 3, address, count)


def fc4(address: int, count: int) -> bytes:
    return struct.pack(">BHH", 4, address, count)


def fc6(address: int, value: int) -> bytes:
    return struct.pack(">BHH", 6, address, value)


def fc16(address: int, values: list[int]) -> bytes:
    return struct.pack(f">BHHB{len(values)}H", 16, address, len(values), 2 * len(values),
                       *values)


def fc23(read_address: int, read_count: int, write_address: int, values: list[int]) -> bytes:
    return struct.pack(f">BHHHHB{len(values)}H", 23, read_address, read_count, write_address,
                       len(values), 2 * len(values), *values)


class RawClient:
    """One TCP connection; answers parsed by their MBAP length."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader = reader
        self.writer = writer

    @classmethod
    async def connect(cls, port: int, host: str = "127.0.0.1",
                      source: str | None = None) -> RawClient:
        local = (source, 0) if source else None
        reader, writer = await asyncio.open_connection(host, port, local_addr=local)
        return cls(reader, writer)

    async def send(self, data: bytes) -> None:
        self.writer.write(data)
        await self.writer.drain()

    async def answer(self, timeout: float = 3.0) -> tuple[int, int, bytes]:
        """(transaction id, unit id, PDU) of the next answer."""
        header = await asyncio.wait_for(self.reader.readexactly(7), timeout)
        tid, protocol, length, unit = struct.unpack(">HHHB", header)
        assert protocol == 0, header.hex()
        pdu = await asyncio.wait_for(self.reader.readexactly(length - 1), timeout)
        return tid, unit, pdu

    async def closed(self, timeout: float = 3.0) -> bool:
        """True if the server closes the connection (EOF) within ``timeout``."""
        try:
            data = await asyncio.wait_for(self.reader.read(1024), timeout)
        except (ConnectionResetError, BrokenPipeError):
            return True
        except TimeoutError:
            return False
        return data == b""

    def close(self) -> None:
        self.writer.close()


def read_words(pdu: bytes) -> list[int]:
    """The registers of an FC3/4/23 answer."""
    assert pdu[0] in (3, 4, 23) and pdu[1] == len(pdu) - 2, pdu.hex()
    return list(struct.unpack(f">{pdu[1] // 2}H", pdu[2:]))
