"""The PLC side of pivotd's register interface: a Modbus TCP client doing what a PLC does.

The addresses and the decoding come from the one register table (pivotd.plc.registers), as
the server's do; what keeps both honest is tests/daemon_plc/test_register_table.py (the table
equals docs/plc-register-map.md) and the tests asserting raw addresses and words from the
documented map. Holding registers, 0-based addresses, 32-bit values in ABCD word order (high
word at the lower address). Over Modbus/TCP Security pass ``tls=`` (an ssl.SSLContext with the
client certificate, see pivotd.plc.tls.client_context).

The handshake, as a PLC program runs it:

1. read the status block (0-15) in one request (one request is one consistent snapshot);
2. write CMD_CODE, CMD_SEQ, JOB, TOOL_ID (17-20) in ONE FC16 with a CMD_SEQ that differs from
   the one held (register 18); the same CMD_SEQ again would be a no-op;
3. wait until ACK_SEQ == CMD_SEQ; if STATUS b4 (cmd rejected) is set the command was refused
   in this state and ERROR_CODE says why (602 not allowed, 601 watchdog, 603 shutting down);
4. for Start: watch STATE / PROGRESS / POSE_INDEX until DONE_SEQ == CMD_SEQ;
5. read the result block (32-62) in one request and check RESULT_SEQ == CMD_SEQ; RESULT_CODE 0
   is a good result, anything else is the error code of the failed job. The last-good block
   (64-76) keeps the shown tool's newest successful result.

Errors: a Modbus exception answer raises :class:`ModbusExceptionError` (``code`` 2 illegal
address, 3 illegal value, ...); a lost link :class:`PlcConnectionError`; a refused command
:class:`CommandRejected`; a job that fails :class:`JobFailed` (with the result block); a wait
that runs out :class:`PlcTimeout`. All are :class:`pivotd.errors.ProtocolError` subclasses.

Example::

    async with PlcClient("127.0.0.1", 5020) as plc:
        await plc.reset()                      # Stopped/Complete -> Idle
        seq = await plc.start(job=1, tool=1)   # pivot calibration of tool 1
        result = await plc.wait_done(seq, on_progress=print)
        print(result.tcp_mm, result.rms_mm)
"""

from __future__ import annotations

import asyncio
import math
import ssl
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

from pivotd.errors import ProtocolError
from pivotd.plc import registers as reg

# --- the register map: derived from the one table (pivotd.plc.registers) ----------------------
MAP_VERSION = reg.MAP_VERSION
HEARTBEAT_OUT = reg.HEARTBEAT_OUT
STATE = reg.STATE
STATUS_BITS = reg.STATUS_BITS
ACK_SEQ = reg.ACK_SEQ
DONE_SEQ = reg.DONE_SEQ
ERROR_CODE = reg.ERROR_CODE
PROGRESS = reg.PROGRESS
POSE_INDEX = reg.POSE_INDEX
ACTIVE_JOB = reg.ACTIVE_JOB
ACTIVE_TOOL = reg.ACTIVE_TOOL
TEST_FLOAT = reg.TEST_FLOAT
HEARTBEAT_IN = reg.HEARTBEAT_IN
CMD_CODE = reg.CMD_CODE
CMD_SEQ = reg.CMD_SEQ
JOB = reg.JOB
TOOL_ID = reg.TOOL_ID
RESULT_SEQ = reg.RESULT_SEQ
TCP_MM = reg.TCP_MM
PIVOT_MM = reg.PIVOT_MM

#: (address, count) of the status, result and last-good blocks (one request each).
STATUS_BLOCK = reg.STATUS_BLOCK
RESULT_BLOCK = reg.RESULT_BLOCK
LAST_GOOD_BLOCK = reg.LAST_GOOD_BLOCK
HEALTH_BLOCK = reg.HEALTH_BLOCK

MAP_VERSION_VALUE = reg.MAP_VERSION_VALUE
TEST_FLOAT_VALUE = reg.TEST_FLOAT_VALUE

# STATUS_BITS
BIT_READY = reg.Bit.READY
BIT_BUSY = reg.Bit.BUSY
BIT_DONE = reg.Bit.DONE
BIT_ERROR = reg.Bit.ERROR
BIT_CMD_REJECTED = reg.Bit.CMD_REJECTED
BIT_SIMULATED = reg.Bit.SIMULATED
BIT_ROBOT_OK = reg.Bit.ROBOT_OK
BIT_CAMERA_X_OK = reg.Bit.CAMERA_X_OK
BIT_CAMERA_Y_OK = reg.Bit.CAMERA_Y_OK
BIT_RESULT_VALID = reg.Bit.RESULT_VALID
BIT_DISK_LOW = reg.Bit.DISK_LOW

# PackML (PackTags) states and commands
STATE_NAMES: dict[int, str] = {
    0: "Undefined", 1: "Clearing", 2: "Stopped", 3: "Starting", 4: "Idle", 5: "Suspended",
    6: "Execute", 7: "Stopping", 8: "Aborting", 9: "Aborted", 10: "Holding", 11: "Held",
    12: "Unholding", 13: "Suspending", 14: "Unsuspending", 15: "Resetting", 16: "Completing",
    17: "Complete",
}
CLEARING, STOPPED, STARTING, IDLE, EXECUTE = 1, 2, 3, 4, 6
STOPPING, ABORTING, ABORTED, HOLDING, HELD = 7, 8, 9, 10, 11
RESETTING, COMPLETING, COMPLETE = 15, 16, 17

CMD_RESET, CMD_START, CMD_STOP, CMD_HOLD, CMD_UNHOLD, CMD_ABORT, CMD_CLEAR = 1, 2, 3, 4, 5, 8, 9


# JOB register values: read from the job classes (pivotd.procedure.jobs), the one table;
# resolved on first use so that importing the client stays light
_JOB_CONSTANTS = {"JOB_PIVOT": "PivotCalibrationJob", "JOB_VERIFY": "VerifyJob",
                  "JOB_CAMERA_TO_ROBOT": "CameraToRobotJob",
                  "JOB_REPEATABILITY": "RepeatabilityJob",
                  "JOB_VERIFY_HEALTH": "VerifyHealthJob"}


def __getattr__(name: str) -> int:
    if name in _JOB_CONSTANTS:
        from pivotd.procedure import jobs

        value = int(getattr(jobs, _JOB_CONSTANTS[name]).number)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# --- word conversions (ABCD) --------------------------------------------------------------------
words_to_f32 = reg.words_to_float32
f32_to_words = reg.float32_to_words
words_to_u32 = reg.words_to_u32


def next_seq(held: int) -> int:
    """The CMD_SEQ to write after ``held``: +1, wrapping 65535 -> 1 (0 is never used, so a
    freshly started daemon, which holds 0, always sees the first command as new)."""
    return held % 0xFFFF + 1


# --- errors -------------------------------------------------------------------------------------
class PlcClientError(ProtocolError):
    """Something went wrong on the PLC side of the link."""


class PlcConnectionError(PlcClientError):
    """No connection to the daemon's PLC server, or it was lost during a request."""


class PlcTimeout(PlcClientError):
    """A wait (ACK, state, DONE_SEQ) ran out."""


class ModbusExceptionError(PlcClientError):
    """The server answered a request with a Modbus exception (``exception_code``: 2, 3, ...)."""

    def __init__(self, message: str, exception_code: int) -> None:
        super().__init__(message)
        self.exception_code = exception_code


class CommandRejected(PlcClientError):
    """The command was acknowledged with STATUS b4 (not allowed in this state);
    ``error_code`` is the ERROR_CODE register (602, 601, 603)."""

    def __init__(self, message: str, error_code: int, status: Status) -> None:
        super().__init__(message)
        self.error_code = error_code
        self.status = status


class JobEnded(PlcClientError):
    """The job ended without a DONE_SEQ (stopped, aborted or held by a command or a watchdog)."""

    def __init__(self, message: str, status: Status) -> None:
        super().__init__(message)
        self.status = status


class JobFailed(PlcClientError):
    """The job finished with RESULT_CODE != 0; ``result`` is the result block (floats NaN)."""

    def __init__(self, message: str, result: PlcResult, status: Status) -> None:
        super().__init__(message)
        self.result = result
        self.status = status
        self.error_code = result.code


# --- decoded blocks -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Status:
    """The status block (0-15) from one read. ``test_float`` must read 123456.0."""

    words: tuple[int, ...]

    @classmethod
    def from_words(cls, words: Sequence[int]) -> Status:
        if len(words) < STATUS_BLOCK[1]:
            raise PlcClientError(f"status block: expected 16 words, got {len(words)}")
        return cls(tuple(int(w) for w in words[: STATUS_BLOCK[1]]))

    @property
    def map_version(self) -> int:
        return self.words[MAP_VERSION]

    @property
    def heartbeat(self) -> int:
        return self.words[HEARTBEAT_OUT]

    @property
    def state(self) -> int:
        return self.words[STATE]

    @property
    def bits(self) -> int:
        return self.words[STATUS_BITS]

    @property
    def ack_seq(self) -> int:
        return self.words[ACK_SEQ]

    @property
    def done_seq(self) -> int:
        return self.words[DONE_SEQ]

    @property
    def error_code(self) -> int:
        return self.words[ERROR_CODE]

    @property
    def progress(self) -> int:
        return self.words[PROGRESS]

    @property
    def pose_index(self) -> int:
        return self.words[POSE_INDEX]

    @property
    def active_job(self) -> int:
        return self.words[ACTIVE_JOB]

    @property
    def active_tool(self) -> int:
        return self.words[ACTIVE_TOOL]

    @property
    def test_float(self) -> float:
        return words_to_f32(self.words[TEST_FLOAT : TEST_FLOAT + 2])

    def bit(self, number: int) -> bool:
        return bool(self.bits >> number & 1)

    @property
    def ready(self) -> bool:
        return self.bit(BIT_READY)

    @property
    def busy(self) -> bool:
        return self.bit(BIT_BUSY)

    @property
    def done(self) -> bool:
        return self.bit(BIT_DONE)

    @property
    def error(self) -> bool:
        return self.bit(BIT_ERROR)

    @property
    def cmd_rejected(self) -> bool:
        return self.bit(BIT_CMD_REJECTED)

    @property
    def simulated(self) -> bool:
        return self.bit(BIT_SIMULATED)

    @property
    def robot_ok(self) -> bool:
        return self.bit(BIT_ROBOT_OK)

    @property
    def camera_x_ok(self) -> bool:
        return self.bit(BIT_CAMERA_X_OK)

    @property
    def camera_y_ok(self) -> bool:
        return self.bit(BIT_CAMERA_Y_OK)

    @property
    def result_valid(self) -> bool:
        return self.bit(BIT_RESULT_VALID)

    @property
    def disk_low(self) -> bool:
        """The daemon's free space is below its floor: reports without pictures."""
        return self.bit(BIT_DISK_LOW)

    @property
    def state_name(self) -> str:
        return STATE_NAMES.get(self.state, f"state {self.state}")

    def __str__(self) -> str:
        return (f"{self.state_name} ({self.state}) bits 0x{self.bits:04x} ack {self.ack_seq} "
                f"done {self.done_seq} error {self.error_code} progress {self.progress} % "
                f"pose {self.pose_index}")


def _clean(v: float) -> float | None:
    return None if math.isnan(v) else v


@dataclass(frozen=True)
class PlcResult:
    """The result block (32-62) from one read. Lengths in mm; NaN where the job measured no
    value (or the uncertainty is unknown); ``time`` is unix seconds."""

    seq: int
    code: int
    tool_id: int
    job_id: int
    tcp_mm: tuple[float, float, float]
    pivot_mm: tuple[float, float, float]
    rms_mm: float
    max_mm: float
    poses_used: int
    time: int
    tcp_sigma_mm: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    tcp_u95_mm: float = math.nan

    @classmethod
    def from_words(cls, words: Sequence[int]) -> PlcResult:
        """Decode the words read from RESULT_BLOCK's address."""
        if len(words) < RESULT_BLOCK[1]:
            raise PlcClientError(
                f"result block: expected {RESULT_BLOCK[1]} words, got {len(words)}")
        return cls(**reg.decode_block("result", words, RESULT_BLOCK[0]))

    @property
    def ok(self) -> bool:
        return self.code == 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "seq": self.seq, "code": self.code, "tool_id": self.tool_id, "job_id": self.job_id,
            "tcp_mm": [_clean(v) for v in self.tcp_mm],
            "pivot_mm": [_clean(v) for v in self.pivot_mm],
            "rms_mm": _clean(self.rms_mm), "max_mm": _clean(self.max_mm),
            "poses_used": self.poses_used, "time": self.time,
            "tcp_sigma_mm": [_clean(v) for v in self.tcp_sigma_mm],
            "tcp_u95_mm": _clean(self.tcp_u95_mm),
        }


@dataclass(frozen=True)
class HealthBlock:
    """The tool-health block (80-99) of the shown result: ``code`` 0 / 420, ``out_bits``
    (1 radius, 2 roundness, 4 stem angle, 8 ball offset), the figures in mm and deg with
    their 95 % bounds (NaN: no figures) and the radius change since the first calibration."""

    code: int
    out_bits: int
    tip_radius_mm: float
    tip_radius_u95_mm: float
    roundness_mm: float
    roundness_u95_mm: float
    ball_offset_mm: float
    ball_offset_u95_mm: float
    stem_angle_deg: float
    stem_angle_u95_deg: float
    tip_radius_change_mm: float

    @classmethod
    def from_words(cls, words: Sequence[int]) -> HealthBlock:
        if len(words) < HEALTH_BLOCK[1]:
            raise PlcClientError(
                f"tool-health block: expected {HEALTH_BLOCK[1]} words, got {len(words)}")
        start = HEALTH_BLOCK[0]
        values = []
        for row in reg.TABLE:
            if row.block == "health":
                i = row.address - start
                values.append(reg.decode_row(row, words[i:i + row.words]))
        return cls(*values)

    @property
    def present(self) -> bool:
        return math.isfinite(self.tip_radius_mm)

    def as_dict(self) -> dict[str, Any]:
        return {k: (_clean(v) if isinstance(v, float) else v)
                for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class LastGood:
    """The last-good block (64-76): the newest code-0 result of ``tool_id`` (seq 0: none)."""

    seq: int
    tool_id: int
    job_id: int
    tcp_mm: tuple[float, float, float]
    tcp_u95_mm: float
    time: int

    @classmethod
    def from_words(cls, words: Sequence[int]) -> LastGood:
        if len(words) < LAST_GOOD_BLOCK[1]:
            raise PlcClientError(
                f"last-good block: expected {LAST_GOOD_BLOCK[1]} words, got {len(words)}")
        return cls(**reg.decode_block("last_good", words, LAST_GOOD_BLOCK[0]))

    @property
    def present(self) -> bool:
        return self.seq != 0 or self.time != 0

    def as_dict(self) -> dict[str, Any]:
        return {"seq": self.seq, "tool_id": self.tool_id, "job_id": self.job_id,
                "tcp_mm": [_clean(v) for v in self.tcp_mm],
                "tcp_u95_mm": _clean(self.tcp_u95_mm), "time": self.time}


@dataclass(frozen=True)
class Ack:
    """A command's acknowledgement: its CMD_SEQ and the status block that showed ACK_SEQ."""

    seq: int
    status: Status


ProgressHook = Callable[[Status], None]


# --- the client ---------------------------------------------------------------------------------
class PlcClient:
    """An asyncio Modbus TCP client that talks to pivotd like a PLC (see the module docstring).

    Args:
        host, port: the daemon's PLC server (127.0.0.1:5020 by default).
        device_id: the Modbus unit id sent (the TCP server answers any by default).
        tls: an ssl.SSLContext for Modbus/TCP Security (port 802), None for plain TCP.
        timeout_s: per-request timeout (s); requests are never re-sent (retries=0): a command
            is made idempotent by its CMD_SEQ, not by resending.
        poll_s: polling period of the waits (s); a PLC task cycle is typically 10-50 ms.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 5020, *, device_id: int = 1,
                 timeout_s: float = 3.0, poll_s: float = 0.02,
                 tls: ssl.SSLContext | None = None) -> None:
        from pymodbus.client import AsyncModbusTcpClient, AsyncModbusTlsClient

        self.host = host
        self.port = port
        self.device_id = device_id
        self.poll_s = poll_s
        self._client: Any
        if tls is None:
            self._client = AsyncModbusTcpClient(
                host, port=port, timeout=timeout_s, retries=0,
                reconnect_delay=0.1, reconnect_delay_max=2.0,
            )
        else:
            self._client = AsyncModbusTlsClient(
                host, port=port, sslctx=tls, timeout=timeout_s, retries=0,
                reconnect_delay=0.1, reconnect_delay_max=2.0,
            )
        self.last_seq: int | None = None

    # --- connection ---------------------------------------------------------------------
    async def connect(self) -> None:
        """Connect (PlcConnectionError if the server does not accept)."""
        if not await self._client.connect():
            raise PlcConnectionError(f"PLC client: cannot connect to {self.host}:{self.port}")

    def close(self) -> None:
        self._client.close()

    @property
    def connected(self) -> bool:
        return bool(self._client.connected)

    async def __aenter__(self) -> PlcClient:
        await self.connect()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None,
                        exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    # --- raw access ---------------------------------------------------------------------
    async def read_words(self, address: int, count: int) -> list[int]:
        """FC3 read of ``count`` holding registers at ``address`` (one request)."""
        from pymodbus.exceptions import ModbusException

        try:
            rr = await self._client.read_holding_registers(
                address, count=count, device_id=self.device_id)
        except ModbusException as exc:
            raise PlcConnectionError(f"read {address}+{count}: {exc}") from exc
        if rr.isError():
            code = int(getattr(rr, "exception_code", 0))
            raise ModbusExceptionError(
                f"read {address}+{count}: Modbus exception {code:02d}", code)
        return list(rr.registers)

    async def write_words(self, address: int, values: Sequence[int]) -> None:
        """FC16 write of ``values`` at ``address`` (one request); ModbusExceptionError on an
        exception answer (02 outside 16-20, 03 an unknown command, job or tool)."""
        from pymodbus.exceptions import ModbusException

        try:
            rr = await self._client.write_registers(
                address, [int(v) for v in values], device_id=self.device_id)
        except ModbusException as exc:
            raise PlcConnectionError(f"write {address}: {exc}") from exc
        if rr.isError():
            code = int(getattr(rr, "exception_code", 0))
            raise ModbusExceptionError(
                f"write {address}={list(values)}: Modbus exception {code:02d}", code)

    async def read_health(self) -> HealthBlock:
        """The tool-health block 80-99 in one read."""
        return HealthBlock.from_words(await self.read_words(*HEALTH_BLOCK))

    # --- blocks -------------------------------------------------------------------------
    async def read_status(self) -> Status:
        """The status block 0-15 in one read."""
        return Status.from_words(await self.read_words(*STATUS_BLOCK))

    async def read_result(self, seq: int | None = None) -> PlcResult:
        """The result block 32-62 in one read; with ``seq``, PlcClientError unless
        RESULT_SEQ == seq (the block belongs to that Start)."""
        result = PlcResult.from_words(await self.read_words(*RESULT_BLOCK))
        if seq is not None and result.seq != seq:
            raise PlcClientError(f"result block: RESULT_SEQ {result.seq}, expected {seq}")
        return result

    async def read_last_good(self) -> LastGood:
        """The last-good block 64-76 in one read."""
        return LastGood.from_words(await self.read_words(*LAST_GOOD_BLOCK))

    async def check_map(self) -> Status:
        """Read the status block and check MAP_VERSION and TEST_FLOAT 123456.0 (ABCD)."""
        status = await self.read_status()
        if status.map_version != MAP_VERSION_VALUE:
            raise PlcClientError(
                f"MAP_VERSION {status.map_version}, expected {MAP_VERSION_VALUE}")
        if status.test_float != TEST_FLOAT_VALUE:
            raise PlcClientError(
                f"TEST_FLOAT reads {status.test_float!r}, expected 123456.0: word order?")
        return status

    async def write_heartbeat(self, value: int) -> None:
        """Write HEARTBEAT_IN (16), the PLC's counter the daemon's watchdog watches."""
        await self.write_words(HEARTBEAT_IN, [value & 0xFFFF])

    # --- the handshake ------------------------------------------------------------------
    async def command(self, code: int, job: int = 0, tool: int = 0, *,
                      timeout_s: float = 5.0) -> Ack:
        """Send one command: 17-20 in one FC16 with a new CMD_SEQ, then wait for ACK_SEQ.

        Raises CommandRejected when the daemon acknowledged it with STATUS b4 set.
        """
        held = (await self.read_words(CMD_SEQ, 1))[0]
        seq = next_seq(held)
        await self.write_words(CMD_CODE, [code, seq, job, tool])
        self.last_seq = seq
        deadline = time.monotonic() + timeout_s
        while True:
            status = await self.read_status()
            if status.ack_seq == seq:
                break
            if time.monotonic() > deadline:
                raise PlcTimeout(f"command {code} (seq {seq}): no ACK_SEQ within {timeout_s:g} s"
                                 f" ({status})")
            await asyncio.sleep(self.poll_s)
        if status.cmd_rejected:
            raise CommandRejected(
                f"command {code} (seq {seq}) rejected in {status.state_name}: error "
                f"{status.error_code}", status.error_code, status)
        return Ack(seq, status)

    async def wait_state(self, *states: int, timeout_s: float = 10.0,
                         on_progress: ProgressHook | None = None) -> Status:
        """Poll until STATE is one of ``states``; the status block that showed it."""
        deadline = time.monotonic() + timeout_s
        while True:
            status = await self.read_status()
            if on_progress is not None:
                on_progress(status)
            if status.state in states:
                return status
            if time.monotonic() > deadline:
                wanted = ", ".join(STATE_NAMES.get(s, str(s)) for s in states)
                raise PlcTimeout(f"state {status.state_name} after {timeout_s:g} s, waiting "
                                 f"for {wanted}")
            await asyncio.sleep(self.poll_s)

    async def reset(self, *, timeout_s: float = 10.0) -> Status:
        """Reset -> Idle (from Stopped or Complete); nothing is sent when already Idle."""
        status = await self.read_status()
        if status.state == IDLE:
            return status
        await self.command(CMD_RESET, timeout_s=timeout_s)
        return await self.wait_state(IDLE, timeout_s=timeout_s)

    async def clear(self, *, timeout_s: float = 10.0) -> Status:
        """Clear (from Aborted) -> Clearing -> Stopped."""
        await self.command(CMD_CLEAR, timeout_s=timeout_s)
        return await self.wait_state(STOPPED, timeout_s=timeout_s)

    async def abort(self, *, timeout_s: float = 15.0) -> Status:
        """Abort -> Aborting -> Aborted (the daemon stops the robot)."""
        await self.command(CMD_ABORT, timeout_s=timeout_s)
        return await self.wait_state(ABORTED, timeout_s=timeout_s)

    async def stop(self, *, timeout_s: float = 15.0) -> Status:
        """Stop -> Stopping -> Stopped."""
        await self.command(CMD_STOP, timeout_s=timeout_s)
        return await self.wait_state(STOPPED, timeout_s=timeout_s)

    async def start(self, job: int, tool: int, *, timeout_s: float = 5.0) -> int:
        """Start ``job`` for ``tool`` (from Idle); returns the Start's CMD_SEQ once acked."""
        return (await self.command(CMD_START, job, tool, timeout_s=timeout_s)).seq

    async def wait_done(self, seq: int, *, timeout_s: float = 120.0,
                        on_progress: ProgressHook | None = None,
                        check: bool = True) -> PlcResult:
        """Watch the status block until DONE_SEQ == ``seq``, then read and check the result.

        ``on_progress`` gets every status block read (STATE, PROGRESS, POSE_INDEX). A job that
        ends in Stopped/Aborted/Held without DONE_SEQ raises JobEnded; with ``check`` a result
        with RESULT_CODE != 0 raises JobFailed (else it is returned).
        """
        deadline = time.monotonic() + timeout_s
        while True:
            status = await self.read_status()
            if on_progress is not None:
                on_progress(status)
            if status.done_seq == seq:
                break
            if status.state in (STOPPED, ABORTED, HELD, IDLE):
                raise JobEnded(f"job of seq {seq} ended in {status.state_name} without a "
                               f"result (error {status.error_code})", status)
            if time.monotonic() > deadline:
                raise PlcTimeout(f"job of seq {seq}: no DONE_SEQ within {timeout_s:g} s "
                                 f"({status})")
            await asyncio.sleep(self.poll_s)
        result = await self.read_result(seq)
        if check and not result.ok:
            raise JobFailed(f"job of seq {seq} failed with error {result.code}", result, status)
        return result

    async def run_job(self, job: int, tool: int, *, timeout_s: float = 120.0,
                      on_progress: ProgressHook | None = None, check: bool = True) -> PlcResult:
        """Reset to Idle if needed, Start, wait for DONE_SEQ, read the result block."""
        await self.reset()
        seq = await self.start(job, tool)
        return await self.wait_done(seq, timeout_s=timeout_s, on_progress=on_progress,
                                    check=check)

    async def calibrate(self, tool: int, **kwargs: Any) -> PlcResult:
        """A pivot calibration (JOB 1) of ``tool``; see :meth:`run_job`."""
        return await self.run_job(__getattr__("JOB_PIVOT"), tool, **kwargs)
