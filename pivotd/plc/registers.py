"""The PLC register map as data: ONE table from which everything else is derived.

pivotd is the Modbus server; the PLC is the client. All registers are holding registers (4x)
at 0-based PDU addresses; input-register reads (FC4) see the same image. 32-bit values are
big-endian words (ABCD): the high word at the lower address, as ``mbpoll -B`` and pymodbus
``convert_from_registers(..., word_order="big")`` read them.

Derived from :data:`TABLE`: the module constants (``STATE``, ``TCP_MM``, ...: the first address
of each row), the served range, the writable range, the blocks the client reads in one request
(:data:`STATUS_BLOCK`, :data:`RESULT_BLOCK`, :data:`LAST_GOOD_BLOCK`), the packing of a history
record into the result and last-good blocks (:meth:`RegisterImage.show_record`), the client's
decoding (:func:`decode_block`) and the table in docs/plc-register-map.md (:func:`markdown_table`;
tests/daemon_plc/test_register_table.py checks the two are the same). Adding a register is one
row here (plus its meaning in the docs table, which the test then asks for).

Records may lack keys another branch adds (``tcp_sigma_mm``, ``tcp_u95_mm``): a missing or null
value is served as NaN (floats) or 0 (integers).

``python -m pivotd.plc.registers`` prints the markdown table for the docs.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

RegisterType = Literal["u16", "i16", "u32", "float32"]
Access = Literal["ro", "rw"]

#: words per value of each type
WIDTH: dict[str, int] = {"u16": 1, "i16": 1, "u32": 2, "float32": 2}

MAP_VERSION_VALUE = 3
TEST_FLOAT_VALUE = 123456.0


@dataclass(frozen=True)
class Register:
    """One row of the map.

    ``count``: values of ``type`` in a row (3 for x, y, z); ``block``: which record block the
    row belongs to (``result`` / ``last_good``) and ``key`` the history-record key it shows;
    ``unit``: mm, s, %, bits, or "" for plain numbers. ``key`` may be a dotted path into the
    record (``health.verdict.code``); ``scale``: the served value is the record's times this
    (the health record's um as mm: 0.001).
    """

    name: str
    address: int
    type: RegisterType
    access: Access
    meaning: str
    unit: str = ""
    count: int = 1
    block: str = ""
    key: str = ""
    scale: float = 1.0

    @property
    def words(self) -> int:
        return WIDTH[self.type] * self.count

    @property
    def end(self) -> int:
        """One past the last address."""
        return self.address + self.words

    @property
    def type_text(self) -> str:
        return self.type if self.count == 1 else f"{self.count} x {self.type}"


R = Register
#: The register map (MAP_VERSION 3: 2 plus the tool-health block 80-99 and STATUS_BITS b10
#: tool out of spec, b11 disk low). Addresses not listed are reserved and read 0.
TABLE: tuple[Register, ...] = (
    # --- status block 0-15 (read in one request) ---
    R("MAP_VERSION", 0, "u16", "ro", f"{MAP_VERSION_VALUE}; changes with any layout change"),
    R("HEARTBEAT_OUT", 1, "u16", "ro",
      "+1 every 100 ms, wraps 65535 -> 0. Not changing = pivotd is not running"),
    R("STATE", 2, "u16", "ro", "PackML state number (below)"),
    R("STATUS_BITS", 3, "u16", "ro", "see STATUS_BITS below", unit="bits"),
    R("ACK_SEQ", 4, "u16", "ro", "CMD_SEQ of the last accepted **or rejected** command"),
    R("DONE_SEQ", 5, "u16", "ro",
      "CMD_SEQ of the Start whose job ended last (successfully or with a failure); 0 after "
      "start-up"),
    R("ERROR_CODE", 6, "u16", "ro",
      "0 none, else a code of [error-codes.md](error-codes.md): 1xx config, 2xx robot, "
      "3xx camera, 4xx calibration, 5xx safety, 6xx protocol"),
    R("PROGRESS", 7, "u16", "ro", "0-100 of the running job", unit="%"),
    R("POSE_INDEX", 8, "u16", "ro", "current pose (1-based; 0 before the first)"),
    R("ACTIVE_JOB", 9, "u16", "ro", "JOB of the running (or last) Start"),
    R("ACTIVE_TOOL", 10, "u16", "ro", "TOOL_ID of the running (or last) Start"),
    R("TEST_FLOAT", 14, "float32", "ro", "123456.0 = 0x47F1 0x2000: check the word order"),
    # --- command block 16-20 (the only writable words) ---
    R("HEARTBEAT_IN", 16, "u16", "rw",
      "the PLC's counter; watched only when `plc.watchdog_s` is set"),
    R("CMD_CODE", 17, "u16", "rw",
      "PackML command: 1 Reset, 2 Start, 3 Stop, 4 Hold, 5 Unhold, 8 Abort, 9 Clear"),
    R("CMD_SEQ", 18, "u16", "rw",
      "a value different from the one held here is a new command; the same value again is a "
      "no-op"),
    R("JOB", 19, "u16", "rw",
      "1 pivot calibration, 2 verify, 3 camera-to-robot calibration, 4 repeatability, "
      "5 verify health (0 = none)"),
    R("TOOL_ID", 20, "u16", "rw",
      "a tool of the config's tool table (0 = none); a non-zero write selects the tool the "
      "result and last-good blocks show"),
    # --- result block 32-62 (read in one request) ---
    R("RESULT_SEQ", 32, "u16", "ro", "CMD_SEQ of the Start that produced the result below",
      block="result", key="seq"),
    R("RESULT_CODE", 33, "u16", "ro", "0 ok, else the error code the job failed with",
      block="result", key="code"),
    R("RESULT_TOOL", 34, "u16", "ro", "tool of the result", block="result", key="tool_id"),
    R("RESULT_JOB", 35, "u16", "ro", "job of the result", block="result", key="job_id"),
    R("TCP_MM", 36, "float32", "ro", "x, y, z: flange -> pivot (flange frame)", unit="mm",
      count=3, block="result", key="tcp_mm"),
    R("PIVOT_MM", 42, "float32", "ro", "x, y, z: pivot in robot base", unit="mm", count=3,
      block="result", key="pivot_mm"),
    R("RMS_MM", 48, "float32", "ro", "RMS of the per-pose 3-D distances", unit="mm",
      block="result", key="rms_mm"),
    R("MAX_MM", 50, "float32", "ro", "largest per-pose 3-D distance", unit="mm",
      block="result", key="max_mm"),
    R("POSES_USED", 52, "u16", "ro", "poses the result is computed from", block="result",
      key="poses_used"),
    R("RESULT_TIME", 53, "u32", "ro", "unix time when the job ended", unit="s",
      block="result", key="time"),
    R("TCP_SIGMA_MM", 55, "float32", "ro",
      "x, y, z: 1-sigma uncertainty of TCP_MM per axis (flange frame); NaN when unknown",
      unit="mm", count=3, block="result", key="tcp_sigma_mm"),
    R("TCP_U95_MM", 61, "float32", "ro",
      "95 % bound on the 3-D TCP error; NaN when unknown", unit="mm", block="result",
      key="tcp_u95_mm"),
    # --- last-good block 64-76: the newest code-0 result of the shown tool ---
    R("LAST_GOOD_SEQ", 64, "u16", "ro",
      "CMD_SEQ of the newest successful (code 0) result of LAST_GOOD_TOOL; 0: none",
      block="last_good", key="seq"),
    R("LAST_GOOD_TOOL", 65, "u16", "ro",
      "tool of the last-good block: RESULT_TOOL, or the selected TOOL_ID while it has no "
      "result; 0: none",
      block="last_good", key="tool_id"),
    R("LAST_GOOD_JOB", 66, "u16", "ro", "job of the last good result", block="last_good",
      key="job_id"),
    R("LAST_GOOD_TCP_MM", 67, "float32", "ro", "x, y, z: its flange -> pivot", unit="mm",
      count=3, block="last_good", key="tcp_mm"),
    R("LAST_GOOD_U95_MM", 73, "float32", "ro", "its 95 % bound; NaN when unknown",
      unit="mm", block="last_good", key="tcp_u95_mm"),
    R("LAST_GOOD_TIME", 75, "u32", "ro", "unix time of the last good result", unit="s",
      block="last_good", key="time"),
    # --- tool-health block 80-99: the tool-health figures of the result block's result ---
    R("HEALTH_CODE", 80, "u16", "ro",
      "0: the tool is within its limits (or the tool table gives none, or the result has no "
      "figures); 420: tool out of specification (HEALTH_OUT says which figure)",
      block="health", key="health.verdict.code"),
    R("HEALTH_OUT", 81, "u16", "ro",
      "figures beyond their limit: 1 tip radius, 2 out-of-roundness, 4 stem angle, 8 ball "
      "offset", unit="bits", block="health", key="health.verdict.out_bits"),
    R("TIP_RADIUS_MM", 82, "float32", "ro", "measured tip radius; NaN: no figures", unit="mm",
      block="health", key="health.tip_radius_um", scale=0.001),
    R("TIP_RADIUS_U95_MM", 84, "float32", "ro", "its 95 % bound", unit="mm", block="health",
      key="health.tip_radius_u95_um", scale=0.001),
    R("ROUNDNESS_MM", 86, "float32", "ro",
      "out-of-roundness: spread of the radius over views and orientations, or a flat's depth",
      unit="mm", block="health", key="health.out_of_roundness_um", scale=0.001),
    R("ROUNDNESS_U95_MM", 88, "float32", "ro", "its 95 % bound", unit="mm", block="health",
      key="health.out_of_roundness_u95_um", scale=0.001),
    R("BALL_OFFSET_MM", 90, "float32", "ro", "ball centre's offset from the stem axis",
      unit="mm", block="health", key="health.ball_offset_um", scale=0.001),
    R("BALL_OFFSET_U95_MM", 92, "float32", "ro", "its 95 % bound", unit="mm", block="health",
      key="health.ball_offset_u95_um", scale=0.001),
    R("STEM_ANGLE_DEG", 94, "float32", "ro", "stem axis' angle to the flange axis",
      unit="deg", block="health", key="health.stem_angle_deg"),
    R("STEM_ANGLE_U95_DEG", 96, "float32", "ro", "its 95 % bound", unit="deg",
      block="health", key="health.stem_angle_u95_deg"),
    R("TIP_RADIUS_CHANGE_MM", 98, "float32", "ro",
      "tip radius now less at the tool's first calibration with figures; NaN for that one",
      unit="mm", block="health", key="health.change_since_first.tip_radius_um.change",
      scale=0.001),
)
del R

BY_NAME: dict[str, Register] = {r.name: r for r in TABLE}
ADDRESS: dict[str, int] = {r.name: r.address for r in TABLE}

#: Number of registers served: addresses 0 .. REGISTER_COUNT-1; unlisted words read 0.
REGISTER_COUNT = max(r.end for r in TABLE)
#: The only addresses the PLC may write.
WRITABLE = range(min(r.address for r in TABLE if r.access == "rw"),
                 max(r.end for r in TABLE if r.access == "rw"))


def _span(block: str) -> tuple[int, int]:
    rows = [r for r in TABLE if r.block == block]
    start = min(r.address for r in rows)
    return start, max(r.end for r in rows) - start


#: (address, count) of the blocks a PLC reads in one request each.
STATUS_BLOCK = (0, WRITABLE.start)
RESULT_BLOCK = _span("result")
LAST_GOOD_BLOCK = _span("last_good")
HEALTH_BLOCK = _span("health")

# Module constants: every row's name is its first address (reg.STATE == 2, ...). Listed here
# explicitly so that linters and readers see them; _check_table() proves they match TABLE.
MAP_VERSION = ADDRESS["MAP_VERSION"]
HEARTBEAT_OUT = ADDRESS["HEARTBEAT_OUT"]
STATE = ADDRESS["STATE"]
STATUS_BITS = ADDRESS["STATUS_BITS"]
ACK_SEQ = ADDRESS["ACK_SEQ"]
DONE_SEQ = ADDRESS["DONE_SEQ"]
ERROR_CODE = ADDRESS["ERROR_CODE"]
PROGRESS = ADDRESS["PROGRESS"]
POSE_INDEX = ADDRESS["POSE_INDEX"]
ACTIVE_JOB = ADDRESS["ACTIVE_JOB"]
ACTIVE_TOOL = ADDRESS["ACTIVE_TOOL"]
TEST_FLOAT = ADDRESS["TEST_FLOAT"]
HEARTBEAT_IN = ADDRESS["HEARTBEAT_IN"]
CMD_CODE = ADDRESS["CMD_CODE"]
CMD_SEQ = ADDRESS["CMD_SEQ"]
JOB = ADDRESS["JOB"]
TOOL_ID = ADDRESS["TOOL_ID"]
RESULT_SEQ = ADDRESS["RESULT_SEQ"]
RESULT_CODE = ADDRESS["RESULT_CODE"]
RESULT_TOOL = ADDRESS["RESULT_TOOL"]
RESULT_JOB = ADDRESS["RESULT_JOB"]
TCP_MM = ADDRESS["TCP_MM"]
PIVOT_MM = ADDRESS["PIVOT_MM"]
RMS_MM = ADDRESS["RMS_MM"]
MAX_MM = ADDRESS["MAX_MM"]
POSES_USED = ADDRESS["POSES_USED"]
RESULT_TIME = ADDRESS["RESULT_TIME"]
TCP_SIGMA_MM = ADDRESS["TCP_SIGMA_MM"]
TCP_U95_MM = ADDRESS["TCP_U95_MM"]
LAST_GOOD_SEQ = ADDRESS["LAST_GOOD_SEQ"]
LAST_GOOD_TOOL = ADDRESS["LAST_GOOD_TOOL"]
LAST_GOOD_JOB = ADDRESS["LAST_GOOD_JOB"]
LAST_GOOD_TCP_MM = ADDRESS["LAST_GOOD_TCP_MM"]
LAST_GOOD_U95_MM = ADDRESS["LAST_GOOD_U95_MM"]
LAST_GOOD_TIME = ADDRESS["LAST_GOOD_TIME"]
HEALTH_CODE = ADDRESS["HEALTH_CODE"]
HEALTH_OUT = ADDRESS["HEALTH_OUT"]
TIP_RADIUS_MM = ADDRESS["TIP_RADIUS_MM"]
TIP_RADIUS_U95_MM = ADDRESS["TIP_RADIUS_U95_MM"]
ROUNDNESS_MM = ADDRESS["ROUNDNESS_MM"]
ROUNDNESS_U95_MM = ADDRESS["ROUNDNESS_U95_MM"]
BALL_OFFSET_MM = ADDRESS["BALL_OFFSET_MM"]
BALL_OFFSET_U95_MM = ADDRESS["BALL_OFFSET_U95_MM"]
STEM_ANGLE_DEG = ADDRESS["STEM_ANGLE_DEG"]
STEM_ANGLE_U95_DEG = ADDRESS["STEM_ANGLE_U95_DEG"]
TIP_RADIUS_CHANGE_MM = ADDRESS["TIP_RADIUS_CHANGE_MM"]


class Bit:
    """STATUS_BITS bit numbers."""

    READY = 0
    BUSY = 1
    DONE = 2
    ERROR = 3
    CMD_REJECTED = 4
    SIMULATED = 5
    ROBOT_OK = 6
    CAMERA_X_OK = 7
    CAMERA_Y_OK = 8
    RESULT_VALID = 9
    TOOL_OUT_OF_SPEC = 10
    DISK_LOW = 11


#: (bit, name, set while) of STATUS_BITS, for the docs and `pivotd status`.
STATUS_BIT_TABLE: tuple[tuple[int, str, str], ...] = (
    (Bit.READY, "ready", "STATE is Idle (4), not shutting down, PLC watchdog not tripped: a "
     "Start will be accepted"),
    (Bit.BUSY, "busy", "STATE is an acting state (Execute, Starting, Completing, Resetting, "
     "Stopping, Aborting, Clearing, Holding, Unholding)"),
    (Bit.DONE, "done", "STATE is Complete (17)"),
    (Bit.ERROR, "error", "ERROR_CODE != 0"),
    (Bit.CMD_REJECTED, "cmd rejected", "the command with CMD_SEQ == ACK_SEQ was rejected; "
     "cleared by the next accepted command"),
    (Bit.SIMULATED, "simulated", "the daemon runs the simulated cell"),
    (Bit.ROBOT_OK, "robot ok", "robot driver healthy (polled every 100 ms)"),
    (Bit.CAMERA_X_OK, "camera x ok", ""),
    (Bit.CAMERA_Y_OK, "camera y ok", ""),
    (Bit.RESULT_VALID, "result valid", "the result block holds a successful result "
     "(RESULT_CODE 0)"),
    (Bit.TOOL_OUT_OF_SPEC, "tool out of spec", "the shown result's tool-health figures are "
     "beyond the tool table's limits (HEALTH_CODE 420; the result itself may be good)"),
    (Bit.DISK_LOW, "disk low", "free space on the report/state volume below "
     "`reports.min_free_mb` even after pruning old reports: reports are written without "
     "pictures, results are still stored (jobs run on)"),
)


def _check_table() -> None:
    """Rows must not overlap, names must be unique and constants must match (import time)."""
    taken: dict[int, str] = {}
    for r in TABLE:
        if r.name in taken.values():
            raise AssertionError(f"register {r.name} listed twice")
        for a in range(r.address, r.end):
            if a in taken:
                raise AssertionError(f"register {r.name} overlaps {taken[a]} at {a}")
            taken[a] = r.name
    for r in TABLE:
        if globals().get(r.name) != r.address:
            raise AssertionError(f"constant {r.name} does not match the table")


_check_table()


# --- word conversions (ABCD) --------------------------------------------------------------------
def float32_to_words(value: float) -> list[int]:
    """A float as two registers, high word first (ABCD); NaN stays NaN (0x7FC0 0x0000)."""
    high, low = struct.unpack(">HH", struct.pack(">f", value))
    return [high, low]


def words_to_float32(words: Sequence[int]) -> float:
    """Two registers, high word first (ABCD), as a float."""
    return struct.unpack(">f", struct.pack(">HH", words[0] & 0xFFFF, words[1] & 0xFFFF))[0]


def u32_to_words(value: int) -> list[int]:
    """An unsigned 32-bit value as two registers, high word first."""
    value &= 0xFFFFFFFF
    return [value >> 16, value & 0xFFFF]


def words_to_u32(words: Sequence[int]) -> int:
    return ((words[0] & 0xFFFF) << 16) | (words[1] & 0xFFFF)


def encode_value(reg_type: str, value: Any) -> list[int]:
    """One value of ``reg_type`` as words. None / missing / not a number: NaN for float32,
    0 for integers (so a record without a key still fills its registers)."""
    if reg_type == "float32":
        number = _number(value)
        return float32_to_words(math.nan if number is None else number)
    number = _number(value)
    integer = 0 if number is None or not math.isfinite(number) else int(number)
    if reg_type == "u32":
        return u32_to_words(integer)
    if reg_type == "i16":
        return [integer & 0xFFFF]
    return [integer & 0xFFFF]


def decode_value(reg_type: str, words: Sequence[int]) -> int | float:
    if reg_type == "float32":
        return words_to_float32(words)
    if reg_type == "u32":
        return words_to_u32(words)
    if reg_type == "i16":
        w = words[0] & 0xFFFF
        return w - 0x10000 if w & 0x8000 else w
    return words[0] & 0xFFFF


def encode_row(row: Register, value: Any) -> list[int]:
    """A row's words from a record value (a sequence of ``count`` values when count > 1)."""
    if row.count == 1:
        return encode_value(row.type, value)
    items: Sequence[Any] = value if isinstance(value, (list, tuple)) and len(value) == row.count \
        else (None,) * row.count
    words: list[int] = []
    for item in items:
        words += encode_value(row.type, item)
    return words


def decode_row(row: Register, words: Sequence[int]) -> Any:
    """A row's value(s) from its words (a tuple when count > 1)."""
    width = WIDTH[row.type]
    values = [decode_value(row.type, words[i * width:(i + 1) * width]) for i in range(row.count)]
    return values[0] if row.count == 1 else tuple(values)


def decode_block(block: str, words: Sequence[int], start: int) -> dict[str, Any]:
    """The rows of ``block`` (``result``/``last_good``/``health``) decoded from words read at
    ``start``, keyed by record key (``tcp_mm`` -> (x, y, z), ...) in the record's units (a
    scaled row divided back)."""
    out: dict[str, Any] = {}
    for row in TABLE:
        if row.block == block:
            i = row.address - start
            value = decode_row(row, words[i:i + row.words])
            if row.scale != 1.0 and isinstance(value, float):
                value = value / row.scale
            out[row.key] = value
    return out


def record_value(record: Mapping[str, Any], key: str) -> Any:
    """The record's value at ``key``, a dotted path (None when any step is missing)."""
    value: Any = record
    for part in key.split("."):
        if not isinstance(value, Mapping):
            return None
        value = value.get(part)
    return value


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value)


class RegisterImage:
    """The served register words (u16), the single source of truth for every PLC read.

    Only the event loop thread touches it; a Modbus read copies a slice in one go, so a PLC
    never sees half of an update made between two awaits.
    """

    def __init__(self) -> None:
        self.words: list[int] = [0] * REGISTER_COUNT
        self.words[MAP_VERSION] = MAP_VERSION_VALUE
        self.set_f32(TEST_FLOAT, TEST_FLOAT_VALUE)

    def __getitem__(self, address: int) -> int:
        return self.words[address]

    def set_u16(self, address: int, value: int) -> None:
        self.words[address] = int(value) & 0xFFFF

    def set_f32(self, address: int, value: float | None) -> None:
        """float32 ABCD at address, address+1; None is served as NaN."""
        value = math.nan if value is None else float(value)
        self.words[address: address + 2] = float32_to_words(value)

    def set_u32(self, address: int, value: int) -> None:
        self.words[address: address + 2] = u32_to_words(value)

    def get_f32(self, address: int) -> float:
        return words_to_float32(self.words[address: address + 2])

    def get_u32(self, address: int) -> int:
        return words_to_u32(self.words[address: address + 2])

    def read(self, address: int, count: int) -> list[int]:
        return self.words[address: address + count]

    def show_record(self, block: str, record: Mapping[str, Any] | None,
                    last: str | None = None) -> None:
        """Write every row of ``block`` from ``record`` (None: all 0 / NaN); the row keyed
        ``last`` (the block's sequence number) is written after all the others."""
        r = record or {}
        rows = [row for row in TABLE if row.block == block]
        rows.sort(key=lambda row: row.key == last)
        for row in rows:
            value = record_value(r, row.key)
            if row.scale != 1.0 and isinstance(value, (int, float)) and not isinstance(
                    value, bool):
                value = value * row.scale
            self.words[row.address:row.end] = encode_row(row, value)


def markdown_table() -> str:
    """The register table of docs/plc-register-map.md, from :data:`TABLE` (reserved gaps as
    their own rows)."""
    lines = ["| addr | name | PLC | type | unit | meaning |", "|---|---|---|---|---|---|"]
    at = 0
    for r in sorted(TABLE, key=lambda r: r.address):
        if r.address > at:
            span = f"{at}" if r.address - at == 1 else f"{at}-{r.address - 1}"
            lines.append(f"| {span} | - | read | | | reserved, 0 |")
        span = f"{r.address}" if r.words == 1 else f"{r.address}-{r.end - 1}"
        access = "read" if r.access == "ro" else "write"
        lines.append(f"| {span} | {r.name} | {access} | {r.type_text} | {r.unit} | {r.meaning} |")
        at = r.end
    return "\n".join(lines)


if __name__ == "__main__":
    print(markdown_table())
