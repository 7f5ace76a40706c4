"""Modbus TCP (MBAP) framing: split a received byte stream into request frames.

MBAP header (Modbus Messaging on TCP/IP Implementation Guide v1.0b, 3.1.3): transaction id
(2 bytes), protocol id (2, always 0), length (2: the unit id plus the PDU), unit id (1); then
the PDU. The largest ADU is 260 bytes: 7 header bytes + 253 PDU bytes, so a valid length is
2 (unit id + function code) to 254.

TCP is a byte stream: a segment may hold several frames, a frame may arrive byte by byte.
:func:`take_frames` takes every complete frame from the front of the buffer, in order, and
leaves a partial one for the next read. A protocol id other than 0 or an impossible length
means the stream cannot be re-synchronised (there is no frame delimiter in MBAP): it is
returned as the error after the good frames, which are still answered; then the server closes
the connection.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

HEADER_BYTES = 7
MAX_PDU_BYTES = 253
MAX_ADU_BYTES = HEADER_BYTES + MAX_PDU_BYTES  # 260
MIN_LENGTH = 2  # unit id + function code
MAX_LENGTH = 1 + MAX_PDU_BYTES  # 254


@dataclass(frozen=True)
class Frame:
    """One request: transaction id, unit id and the PDU (function code first)."""

    transaction_id: int
    unit_id: int
    pdu: bytes


def take_frames(buffer: bytearray) -> tuple[list[Frame], str | None]:
    """Remove and return every complete frame at the front of ``buffer``, and the framing
    error that stops the stream after them (None: the rest is a partial frame, if any).

    Header fields are checked as soon as their bytes are there (a bad protocol id is refused
    before the length arrives), so a stream of junk is refused without waiting for more.
    """
    frames: list[Frame] = []
    while True:
        available = len(buffer)
        if available >= 4:
            protocol = (buffer[2] << 8) | buffer[3]
            if protocol != 0:
                return frames, f"protocol id {protocol} (Modbus is 0)"
        if available < 6:
            return frames, None
        length = (buffer[4] << 8) | buffer[5]
        if not MIN_LENGTH <= length <= MAX_LENGTH:
            return frames, f"MBAP length {length} outside {MIN_LENGTH}-{MAX_LENGTH}"
        total = 6 + length
        if available < total:
            return frames, None
        tid = (buffer[0] << 8) | buffer[1]
        frames.append(Frame(tid, buffer[6], bytes(buffer[7:total])))
        del buffer[:total]


def encode(transaction_id: int, unit_id: int, pdu: bytes) -> bytes:
    """An ADU: the MBAP header for ``pdu`` followed by it."""
    return struct.pack(">HHHB", transaction_id, 0, len(pdu) + 1, unit_id) + pdu
