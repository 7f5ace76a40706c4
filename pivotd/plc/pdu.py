"""Modbus PDU handling shared by the TCP, TLS and RTU front ends: request bytes -> answer bytes.

Function codes served: 3 read holding registers, 4 read input registers (the same image),
6 write single register, 16 write multiple registers, 23 read/write multiple registers (the
write is applied first, as the Modbus spec says). **Every other function code answers
exception 01 (illegal function) with function byte FC | 0x80**, FC22 (mask write) included.

Validation follows the Modbus Application Protocol spec v1.1b3 section 6: a quantity outside
its range (FC3/4 1-125, FC16 1-123, FC23 read 1-125 / write 1-121), a byte count that does not
match the quantity or a PDU of the wrong length -> exception 03; a range outside the served
words (reads) or outside 16-20 (writes) -> 02; the daemon core's own checks -> its code (03).

Written here rather than taken from pymodbus 3.16.1's PDU classes: their request ``decode``
does not check the byte count against the quantity or the PDU length (FC16 reads as many
registers as happen to be there), the checks live in ``datastore_update`` tied to pymodbus'
datastore, and truncated PDUs raise ``struct.error``. Five function codes are ~100 lines and
each refusal below is exact.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from pivotd.plc import registers as reg

ILLEGAL_FUNCTION = 1
ILLEGAL_ADDRESS = 2
ILLEGAL_VALUE = 3
DEVICE_FAILURE = 4
GATEWAY_TARGET_FAILED = 0x0B

EXCEPTION_NAMES = {
    ILLEGAL_FUNCTION: "illegal function",
    ILLEGAL_ADDRESS: "illegal data address",
    ILLEGAL_VALUE: "illegal data value",
    DEVICE_FAILURE: "server device failure",
    GATEWAY_TARGET_FAILED: "gateway target device failed to respond",
}

READ_FUNCTIONS = frozenset({3, 4})
WRITE_FUNCTIONS = frozenset({6, 16, 23})
SUPPORTED_FUNCTIONS = READ_FUNCTIONS | WRITE_FUNCTIONS


class RegisterAccess(Protocol):
    """What the PDU handler needs from the daemon core."""

    def read_registers(self, address: int, count: int) -> list[int]:
        """The words at address..address+count-1 (the handler checked the range)."""

    async def write_registers(self, address: int, values: list[int]) -> int:
        """Apply a PLC write; return 0, or the Modbus exception code (2, 3) and change nothing."""


@dataclass(frozen=True)
class Rights:
    """What a client may do: ``read`` FC3/4, ``write`` FC6/16/23 (to 16-20)."""

    read: bool = True
    write: bool = True


ALL_RIGHTS = Rights(True, True)


@dataclass(frozen=True)
class Refusal:
    """A request answered with an exception (for the server's log)."""

    function: int
    address: int | None
    count: int | None
    exception: int
    reason: str

    def describe(self) -> str:
        where = ""
        if self.address is not None:
            last = self.address + max(1, self.count or 1) - 1
            where = f" to {self.address}" if last == self.address else \
                f" to {self.address}-{last}"
        return (f"FC{self.function}{where}: exception {self.exception:02d} "
                f"({EXCEPTION_NAMES.get(self.exception, '?')}): {self.reason}")


RefusalHook = Callable[[Refusal], None]


def exception_pdu(function: int, code: int) -> bytes:
    return bytes(((function | 0x80) & 0xFF, code))


def _read_answer(function: int, words: list[int]) -> bytes:
    return struct.pack(f">BB{len(words)}H", function, 2 * len(words), *words)


class _Refused(Exception):
    def __init__(self, code: int, reason: str, address: int | None = None,
                 count: int | None = None) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason
        self.address = address
        self.count = count


def _check_read(address: int, count: int, limit: int) -> None:
    if not 1 <= count <= limit:
        raise _Refused(ILLEGAL_VALUE, f"quantity {count} outside 1-{limit}", address, count)
    if address + count > reg.REGISTER_COUNT:
        raise _Refused(ILLEGAL_ADDRESS,
                       f"past the last register {reg.REGISTER_COUNT - 1}", address, count)


async def _write(registers: RegisterAccess, address: int, values: list[int]) -> None:
    count = len(values)
    if address < reg.WRITABLE.start or address + count > reg.WRITABLE.stop:
        raise _Refused(ILLEGAL_ADDRESS, f"only {reg.WRITABLE.start}-{reg.WRITABLE.stop - 1} "
                       "are writable", address, count)
    code = await registers.write_registers(address, values)
    if code:
        raise _Refused(code, f"values {values} not accepted", address, count)


async def handle_pdu(pdu: bytes, registers: RegisterAccess, rights: Rights = ALL_RIGHTS,
                     on_refused: RefusalHook | None = None) -> bytes:
    """Execute one request PDU (function byte first) and return the answer PDU."""
    if not pdu:
        raise ValueError("empty PDU")  # framing guarantees at least the function byte
    function = pdu[0]
    try:
        if function not in SUPPORTED_FUNCTIONS:
            raise _Refused(ILLEGAL_FUNCTION, "function code not served")
        if function in READ_FUNCTIONS and not rights.read or \
                function in WRITE_FUNCTIONS and not rights.write:
            raise _Refused(ILLEGAL_FUNCTION, "the client's role has no right to it",
                           *_target(function, pdu))
        return await _dispatch(function, pdu, registers)
    except _Refused as refused:
        if on_refused is not None:
            on_refused(Refusal(function, refused.address, refused.count, refused.code,
                               refused.reason))
        return exception_pdu(function, refused.code)


def _target(function: int, pdu: bytes) -> tuple[int | None, int | None]:
    """(address, quantity) a request is about, for the log (the write's for FC23)."""
    try:
        if function in (3, 4, 16):
            return struct.unpack(">HH", pdu[1:5])
        if function == 6:
            return struct.unpack(">H", pdu[1:3])[0], 1
        if function == 23:
            return struct.unpack(">HH", pdu[5:9])
    except struct.error:
        pass
    return None, None


async def _dispatch(function: int, pdu: bytes, registers: RegisterAccess) -> bytes:
    body = pdu[1:]
    if function in READ_FUNCTIONS:
        if len(body) != 4:
            raise _Refused(ILLEGAL_VALUE, f"request of {len(pdu)} bytes, expected 5")
        address, count = struct.unpack(">HH", body)
        _check_read(address, count, 125)
        return _read_answer(function, registers.read_registers(address, count))
    if function == 6:
        if len(body) != 4:
            raise _Refused(ILLEGAL_VALUE, f"request of {len(pdu)} bytes, expected 5")
        address, value = struct.unpack(">HH", body)
        await _write(registers, address, [value])
        return pdu
    if function == 16:
        if len(body) < 5:
            raise _Refused(ILLEGAL_VALUE, f"request of {len(pdu)} bytes, too short")
        address, count, byte_count = struct.unpack(">HHB", body[:5])
        if not 1 <= count <= 123 or byte_count != 2 * count or len(body) != 5 + byte_count:
            raise _Refused(ILLEGAL_VALUE, f"quantity {count}, byte count {byte_count}, "
                           f"{len(body) - 5} data bytes", address, count)
        values = list(struct.unpack(f">{count}H", body[5:]))
        await _write(registers, address, values)
        return struct.pack(">BHH", 16, address, count)
    # function 23: read/write multiple registers, the write first
    if len(body) < 9:
        raise _Refused(ILLEGAL_VALUE, f"request of {len(pdu)} bytes, too short")
    r_address, r_count, w_address, w_count, byte_count = struct.unpack(">HHHHB", body[:9])
    if not 1 <= w_count <= 121 or byte_count != 2 * w_count or len(body) != 9 + byte_count:
        raise _Refused(ILLEGAL_VALUE, f"write quantity {w_count}, byte count {byte_count}, "
                       f"{len(body) - 9} data bytes", w_address, w_count)
    _check_read(r_address, r_count, 125)
    values = list(struct.unpack(f">{w_count}H", body[9:]))
    await _write(registers, w_address, values)
    return _read_answer(23, registers.read_registers(r_address, r_count))
