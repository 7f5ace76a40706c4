"""The optional Modbus RTU slave: RTU framing of our own, the PDU handling of :mod:`.pdu`.

A frame is unit id, PDU, CRC-16 (low byte first). The end of a request is found from its
function code where the length follows from it (FC1-6: 8 bytes, FC15/16: 9 + byte count,
FC23: 13 + byte count), else, and after a CRC error, from the line going silent for 3.5
characters (at least 20 ms: USB adapters deliver bytes in bursts); what lies before a silence
and fails the CRC is dropped, which re-synchronises the stream.

The slave answers only requests to its own ``device_id`` (on a shared RS-485 line another
slave's request must stay unanswered); broadcasts (unit 0) are not supported and ignored.
Function codes and exceptions are those of the TCP server (pivotd.plc.pdu), one table.

``port``: a serial device (``/dev/ttyUSB0``) opened with pyserial, or ``socket://host:port``,
where, as with pymodbus' serial server, the slave *listens* on that TCP address and treats each
connection as the line (for tests and RTU-over-TCP converters).
"""

from __future__ import annotations

import asyncio
import logging
import os
from dataclasses import dataclass
from typing import Any

from pivotd.errors import PlcServerError
from pivotd.plc.pdu import Refusal, RegisterAccess, handle_pdu

log = logging.getLogger("pivotd.plc.rtu")


@dataclass(frozen=True)
class SerialSettings:
    """An optional Modbus RTU slave on a serial port (``port`` may be ``socket://host:port``)."""

    port: str
    baudrate: int = 19200
    parity: str = "N"
    stopbits: int = 1
    bytesize: int = 8
    device_id: int = 1


def crc16(data: bytes) -> int:
    """Modbus CRC-16 (polynomial 0xA001 reflected, initial 0xFFFF)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def with_crc(frame: bytes) -> bytes:
    crc = crc16(frame)
    return frame + bytes((crc & 0xFF, crc >> 8))


def crc_ok(frame: bytes) -> bool:
    return len(frame) >= 4 and crc16(frame) == 0  # the CRC over data + CRC is 0


def expected_length(buffer: bytes | bytearray) -> int | None:
    """The request's length from its header, or None if the function code does not say it
    (or its byte-count byte has not arrived yet)."""
    if len(buffer) < 2:
        return None
    function = buffer[1]
    if function in (1, 2, 3, 4, 5, 6):
        return 8
    if function in (15, 16):
        return 9 + buffer[6] if len(buffer) > 6 else None
    if function == 23:
        return 13 + buffer[10] if len(buffer) > 10 else None
    return None


class _Line:
    """The byte stream of one RTU line (an asyncio reader/writer pair)."""

    def __init__(self, reader: asyncio.StreamReader, writer: Any) -> None:
        self.reader = reader
        self.writer = writer


class RtuSlave:
    """Serves a RegisterAccess as Modbus RTU slave ``settings.device_id``."""

    def __init__(self, settings: SerialSettings, registers: RegisterAccess) -> None:
        self.settings = settings
        self.registers = registers
        char_s = (1 + settings.bytesize + (settings.parity != "N") + settings.stopbits) \
            / settings.baudrate
        self.silence_s = max(3.5 * char_s, 0.02)
        self._server: asyncio.AbstractServer | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._serial: Any = None
        self._fd: int | None = None

    async def start(self) -> None:
        port = self.settings.port
        try:
            if port.startswith("socket://"):
                host, _, tcp_port = port[len("socket://"):].rpartition(":")
                self.silence_s = max(self.silence_s, 0.05)
                self._server = await asyncio.start_server(self._client, host or "127.0.0.1",
                                                          int(tcp_port))
            else:
                await self._open_serial()
        except (OSError, ValueError) as exc:
            await self.stop()
            raise PlcServerError(f"plc.rtu.port: cannot open {port} ({exc})") from exc

    async def _open_serial(self) -> None:
        import serial

        s = self.settings
        try:
            self._serial = serial.Serial(s.port, baudrate=s.baudrate, parity=s.parity,
                                         stopbits=s.stopbits, bytesize=s.bytesize, timeout=0)
        except serial.SerialException as exc:
            raise OSError(str(exc)) from exc
        loop = asyncio.get_running_loop()
        self._fd = self._serial.fileno()
        os.set_blocking(self._fd, False)
        reader = asyncio.StreamReader()

        def readable() -> None:
            try:
                data = os.read(self._fd, 512)  # type: ignore[arg-type]
            except BlockingIOError:
                return
            except OSError as exc:
                log.error("PLC RTU slave: reading %s failed: %s", s.port, exc)
                loop.remove_reader(self._fd)  # type: ignore[arg-type]
                reader.feed_eof()
                return
            if data:
                reader.feed_data(data)

        loop.add_reader(self._fd, readable)
        self._spawn(self._serve(_Line(reader, _SerialWriter(self._fd))))

    def _spawn(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._tasks.add(task)
        try:
            await self._serve(_Line(reader, writer))
        finally:
            writer.close()
            if task is not None:
                self._tasks.discard(task)

    async def stop(self) -> None:
        if self._fd is not None:
            asyncio.get_running_loop().remove_reader(self._fd)
            self._fd = None
        if self._serial is not None:
            self._serial.close()
            self._serial = None
        if self._server is not None:
            self._server.close()
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None

    async def _serve(self, line: _Line) -> None:
        buffer = bytearray()
        while True:
            try:
                if buffer:
                    data = await asyncio.wait_for(line.reader.read(512), self.silence_s)
                else:
                    data = await line.reader.read(512)
            except TimeoutError:
                # silence: a frame of unknown length ends here; anything else is noise
                if crc_ok(bytes(buffer)):
                    await self._frame(bytes(buffer), line)
                else:
                    log.debug("PLC RTU slave: dropped %d bytes (no valid frame)", len(buffer))
                buffer.clear()
                continue
            except (ConnectionError, OSError):
                return
            if not data:
                return
            buffer += data
            while True:
                need = expected_length(buffer)
                if need is None or len(buffer) < need:
                    break
                frame = bytes(buffer[:need])
                if not crc_ok(frame):
                    break  # wait for the silence, then drop (re-synchronise)
                del buffer[:need]
                await self._frame(frame, line)

    async def _frame(self, frame: bytes, line: _Line) -> None:
        unit, pdu = frame[0], frame[1:-2]
        if unit != self.settings.device_id or not pdu:
            return  # another slave's request, or a broadcast: no answer on a shared line

        def refused(refusal: Refusal) -> None:
            log.info("PLC RTU request refused: %s", refusal.describe())

        answer = await handle_pdu(pdu, self.registers, on_refused=refused)
        line.writer.write(with_crc(bytes((unit,)) + answer))
        drain = getattr(line.writer, "drain", None)
        if drain is not None:
            await drain()


class _SerialWriter:
    def __init__(self, fd: int) -> None:
        self.fd = fd

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.fd, view)
            except BlockingIOError:
                continue  # a frame is at most 256 bytes: the tty buffer frees at once
            view = view[n:]
