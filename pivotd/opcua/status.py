"""The OPC UA status codes pivotd answers, and a call's answer, without asyncua.

The daemon's side of the OPC UA door (pivotd.opcua.door, .process) answers with these numbers;
only the server process imports asyncua (~28 MB of the daemon's memory otherwise). The values
are those of OPC 10000-6 (StatusCode.csv); tests/opcua/test_opcua_process.py checks each
against asyncua's table.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

#: name -> StatusCode value (OPC 10000-6)
CODES: dict[str, int] = {
    "Good": 0x00000000,
    "BadInternalError": 0x80020000,
    "BadTimeout": 0x800A0000,
    "BadUserAccessDenied": 0x801F0000,
    "BadNotWritable": 0x803B0000,
    "BadOutOfRange": 0x803C0000,
    "BadNotSupported": 0x803D0000,
    "BadTypeMismatch": 0x80740000,
    "BadArgumentsMissing": 0x80760000,
    "BadInvalidArgument": 0x80AB0000,
    "BadInvalidState": 0x80AF0000,
}

GOOD = CODES["Good"]
BAD_INTERNAL_ERROR = CODES["BadInternalError"]
BAD_TIMEOUT = CODES["BadTimeout"]
BAD_OUT_OF_RANGE = CODES["BadOutOfRange"]
BAD_NOT_SUPPORTED = CODES["BadNotSupported"]
BAD_INVALID_ARGUMENT = CODES["BadInvalidArgument"]
BAD_INVALID_STATE = CODES["BadInvalidState"]


@dataclass(frozen=True)
class Answer:
    """What a call does: the OPC UA status code, the output arguments (value, VariantType
    name) and, for a bad argument, one status per input argument."""

    status: int
    outputs: tuple[tuple[Any, str], ...] = ()
    input_results: tuple[int, ...] = ()
