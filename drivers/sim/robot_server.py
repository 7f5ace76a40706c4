"""Serve a :class:`SimRobotController` as a Modbus device with pymodbus 3.16.1 (TCP and RTU).

The register image is a pymodbus ``SimDevice`` built from the register map
(drivers/robot/register_map.py, docs/robot-register-map.md); its ``action`` hook is called on
every access and keeps the image and the controller in step:

* reads: the whole image is refreshed from ``controller.snapshot()`` first, so every read sees
  the controller's current (simulated-time) state;
* writes: the written registers are merged into the image, decoded and handed to
  ``controller.write`` in one call. A value the controller refuses (target outside the limits,
  speed not in (0, 1], unknown command, non-finite float) answers exception 03 and nothing is
  stored; a write touching a status (read-only) register answers exception 02 before the hook
  runs (pymodbus' ``readonly`` flag). Undefined addresses answer 02.

Faults on demand (``controller.faults``, a :class:`RobotFaults`) act per request in the
connection handler: drop the connection, answer an exception, answer slowly.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

from pymodbus.constants import ExcCodes
from pymodbus.pdu import ExceptionResponse
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.server.requesthandler import ServerRequestHandler
from pymodbus.simulator import DataType, SimData, SimDevice

from pivotd.drivers.robot.register_map import (
    COMMAND_REGISTERS,
    DEFAULT_REGISTER_MAP,
    MAP_VERSION,
    STATUS_REGISTERS,
    TEST_FLOAT,
    RegisterMap,
    joints_from_values,
)
from pivotd.drivers.sim.controller import ControllerRefusal, ControllerSnapshot, SimRobotController
from pivotd.joints import AXIS_NAMES

log = logging.getLogger(__name__)

WRITE_FUNCTIONS = frozenset({5, 6, 15, 16, 22, 23})


class _RequestFaults:
    """Per-request fault decisions, shared by every connection of one server."""

    def __init__(self, controller: SimRobotController) -> None:
        self.controller = controller
        self.requests = 0
        self.exceptions_sent = 0
        self.slowed = 0
        self.dropped = 0
        self.silent_until = 0.0
        self._armed = controller.faults

    def decide(self, function_code: int) -> tuple[str, float, int]:
        """('drop' | 'silent' | 'exception' | 'serve', delay_s, exception_code) for a request."""
        f = self.controller.faults
        if f is not self._armed:
            # Newly armed faults (controller.set_faults): their counts start now.
            self._armed = f
            self.exceptions_sent = 0
            self.slowed = 0
        self.requests += 1
        n = self.requests
        if time.monotonic() < self.silent_until:
            return "silent", 0.0, 0
        if f.drop_connection_after_requests and n == f.drop_connection_after_requests + 1:
            self.dropped += 1
            return "drop", 0.0, 0
        delay = 0.0
        if f.slow_response_s > 0.0 and n > f.slow_after_requests and (
            f.slow_count == 0 or self.slowed < f.slow_count
        ):
            self.slowed += 1
            delay = f.slow_response_s
        if (
            f.exception_code
            and (f.exception_function == 0 or f.exception_function == function_code)
            and n > f.exception_after_requests
            and (f.exception_count == 0 or self.exceptions_sent < f.exception_count)
        ):
            self.exceptions_sent += 1
            return "exception", delay, f.exception_code
        return "serve", delay, 0


class _FaultyRequestHandler(ServerRequestHandler):
    """pymodbus' connection handler with the faults on demand applied before each request."""

    async def handle_request(self) -> None:
        pdu = self.last_pdu
        addr = self.last_addr
        self._answer_delay = 0.0
        if not pdu:
            return
        faults: _RequestFaults = self.server.request_faults
        action, delay, code = faults.decide(pdu.function_code)
        if action == "drop":
            if self.server.is_serial:
                faults.silent_until = time.monotonic() + faults.controller.faults.drop_silence_s
            elif self.transport:
                # Close this client's socket without answering: the client sees the link drop.
                self.transport.close()
            return
        if action == "silent":
            return
        if action == "exception":
            response = ExceptionResponse(pdu.function_code, code)
            response.transaction_id = pdu.transaction_id
            response.dev_id = pdu.dev_id
            self._send_after(delay, response, addr)
            return
        # A slow controller: the request is served now, only the answer comes late (so a
        # client that timed out cannot know whether its write was applied).
        self._answer_delay = delay
        await super().handle_request()

    _answer_delay = 0.0

    def server_send(self, pdu: Any, addr: Any) -> None:
        delay, self._answer_delay = self._answer_delay, 0.0
        self._send_after(delay, pdu, addr)

    def _send_after(self, delay: float, pdu: Any, addr: Any) -> None:
        if delay <= 0.0:
            super().server_send(pdu, addr)
            return

        def late() -> None:
            if self.transport:  # the client may have closed the link meanwhile
                ServerRequestHandler.server_send(self, pdu, addr)

        self.loop.call_later(delay, late)


class _TcpServer(ModbusTcpServer):
    is_serial = False
    request_faults: _RequestFaults

    def callback_new_connection(self) -> ServerRequestHandler:
        return _FaultyRequestHandler(self, self.trace_packet, self.trace_pdu, self.trace_connect)


class _SerialServer(ModbusSerialServer):
    is_serial = True
    request_faults: _RequestFaults

    def callback_new_connection(self) -> ServerRequestHandler:
        return _FaultyRequestHandler(self, self.trace_packet, self.trace_pdu, self.trace_connect)


@dataclass
class ServingEndpoint:
    """A running server: where it listens and how to stop it."""

    kind: str  # "tcp" or "rtu"
    host: str = ""
    port: int = 0
    serial_port: str = ""
    device_id: int = 1
    server: object = field(default=None, repr=False)
    faults: _RequestFaults | None = field(default=None, repr=False)

    @property
    def requests_received(self) -> int:
        """Modbus requests received by this server (all connections)."""
        return self.faults.requests if self.faults else 0

    def describe(self) -> str:
        """One line: what is served where."""
        if self.kind == "tcp":
            return f"robot controller: Modbus TCP on {self.host}:{self.port}, unit {self.device_id}"
        return f"robot controller: Modbus RTU on {self.serial_port}, unit {self.device_id}"

    async def stop(self) -> None:
        """Stop serving and close every connection; safe to call twice."""
        server = self.server
        if server is None:
            return
        self.server = None
        await server.shutdown()  # type: ignore[attr-defined]


class RobotModbusServer:
    """The Modbus face of one simulated controller (one device id, one register map)."""

    def __init__(
        self,
        controller: SimRobotController,
        register_map: RegisterMap = DEFAULT_REGISTER_MAP,
        device_id: int = 1,
    ) -> None:
        self.controller = controller
        self.map = register_map
        self.device_id = device_id
        self._status_names = STATUS_REGISTERS
        self._command_names = COMMAND_REGISTERS

    # --- the register image -----------------------------------------------------------------
    def build_device(self) -> SimDevice:
        """A SimDevice holding every register of the map (status read-only), with the hook."""
        image = self._image(self.controller.snapshot())
        simdata: list[SimData] = []
        for names, readonly in ((self._status_names, True), (self._command_names, False)):
            for name in names:
                spec = self.map.spec(name)
                for i in range(spec.count):
                    simdata.append(SimData(
                        spec.address + i, values=image[spec.address + i],
                        datatype=DataType.REGISTERS, readonly=readonly,
                    ))
        return SimDevice(id=self.device_id, simdata=simdata, action=self._action)

    def _image(self, snap: ControllerSnapshot) -> dict[int, int]:
        """address -> raw register for every register of the map, from a snapshot."""
        values: dict[str, float] = {
            "map_version": MAP_VERSION,
            "heartbeat": snap.heartbeat,
            "status": self._status_word(snap),
            "ack_seq": snap.ack_seq,
            "done_seq": snap.done_seq,
            "fault_code": snap.fault_code,
            "reject_reason": snap.reject_reason,
            "moves_accepted": self.controller.moves_accepted & 0xFFFF,
            "test_float": TEST_FLOAT,
            "speed": snap.speed,
            "command": snap.command,
            "seq": snap.cmd_seq,
            "heartbeat_in": snap.heartbeat_in,
            "lease_owner": snap.lease_owner,
            "lease_age_s": snap.lease_age_s,
            "lease_left_s": snap.lease_left_s,
            # what a master wrote last; never the owner's token (a read gives nobody a lease)
            "lease_token": 0,
            "lease_s": 0.0,
        }
        settings = self.controller.settings
        values["max_speed_mm_s"] = settings.max_speed_mm_s
        values["max_speed_deg_s"] = settings.max_speed_deg_s
        values["comm_timeout_s"] = settings.comm_timeout_s
        for axis in AXIS_NAMES:
            values[f"actual_{axis}"] = getattr(snap.reported, axis)
            values[f"target_{axis}"] = getattr(snap.target, axis)
            values[f"limit_lower_{axis}"] = getattr(settings.limits.lower, axis)
            values[f"limit_upper_{axis}"] = getattr(settings.limits.upper, axis)
        image: dict[int, int] = {}
        for name, value in values.items():
            spec = self.map.spec(name)
            try:
                regs = self.map.encode(name, value)
            except ValueError:
                regs = [0] * spec.count  # a value the configured type cannot hold
                if spec.datatype == "float32" and value != value:
                    # a NaN reading (fault nan_joints_move) goes out as a NaN, not as 0.0
                    regs = [0x7FC0, 0x0000] if self.map.word_order_of(name) == "big" \
                        else [0x0000, 0x7FC0]
            for i, r in enumerate(regs):
                image[spec.address + i] = r
        return image

    def _status_word(self, snap: ControllerSnapshot) -> int:
        m = self.map
        word = 0
        for flag, bit in (
            (snap.ready, m.bit_ready), (snap.moving, m.bit_moving),
            (snap.in_position, m.bit_in_position), (snap.fault, m.bit_fault),
            (snap.estop, m.bit_estop), (snap.rejected, m.bit_rejected),
        ):
            if flag:
                word |= 1 << bit
        return word

    async def _action(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        current_registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        """pymodbus hook: refresh the image; on a write, validate and apply it to the controller."""
        image = self._image(self.controller.snapshot())
        for a, r in image.items():
            offset = a - start_address
            if 0 <= offset < len(current_registers):
                current_registers[offset] = r
        if set_values is None or function_code not in WRITE_FUNCTIONS:
            return None
        written = {address + i: int(v) for i, v in enumerate(set_values)}
        merged = {**image, **written}
        touched = [
            name for name in self._command_names
            if any(a in written for a in range(self.map.spec(name).address,
                                               self.map.spec(name).address
                                               + self.map.spec(name).count))
        ]
        decoded = {}
        for name in self._command_names:
            spec = self.map.spec(name)
            decoded[name] = self.map.decode(
                name, [merged[a] for a in range(spec.address, spec.address + spec.count)]
            )
        kwargs: dict[str, object] = {}
        if any(n.startswith("target_") for n in touched):
            kwargs["target"] = joints_from_values(decoded, "target")
        if "speed" in touched:
            kwargs["speed"] = float(decoded["speed"])
        if "command" in touched:
            kwargs["command"] = self._command_from_register(int(decoded["command"]))
        if "seq" in touched:
            kwargs["seq"] = int(decoded["seq"])
        if "heartbeat_in" in touched:
            kwargs["heartbeat_in"] = int(decoded["heartbeat_in"])
        if "lease_token" in touched:
            kwargs["lease_token"] = int(decoded["lease_token"])
        if "lease_s" in touched:
            kwargs["lease_s"] = float(decoded["lease_s"])
        try:
            self.controller.write(**kwargs)  # type: ignore[arg-type]
        except ControllerRefusal as exc:
            log.info("refused write at %d (%d registers): %s", address, count, exc)
            return ExcCodes(exc.code)
        return None

    def _command_from_register(self, raw: int) -> int:
        """Map the configured command codes onto the controller's Command values."""
        m = self.map
        table = {0: 0, m.cmd_move: 1, m.cmd_stop: 2, m.cmd_reset_fault: 3}
        return table.get(raw, -1)  # -1: unknown code, refused by the controller (03)

    # --- serving ----------------------------------------------------------------------------
    async def start_tcp(self, host: str = "127.0.0.1", port: int = 0) -> ServingEndpoint:
        """Serve Modbus TCP on host:port (port 0: a free port, reported in the endpoint)."""
        server = _TcpServer(context=self.build_device(), address=(host, port))
        faults = _RequestFaults(self.controller)
        server.request_faults = faults
        await server.serve_forever(background=True)
        sockets = getattr(server.transport, "sockets", None) or []
        bound = sockets[0].getsockname() if sockets else (host, port)
        return ServingEndpoint("tcp", host=str(bound[0]), port=int(bound[1]),
                               device_id=self.device_id, server=server, faults=faults)

    async def start_rtu(
        self,
        port: str,
        baudrate: int = 19200,
        parity: str = "N",
        stopbits: int = 1,
        bytesize: int = 8,
    ) -> ServingEndpoint:
        """Serve Modbus RTU on the serial device ``port`` (e.g. one end of a socat pty pair)."""
        server = _SerialServer(
            context=self.build_device(), port=port, baudrate=baudrate, parity=parity,
            stopbits=stopbits, bytesize=bytesize,
        )
        faults = _RequestFaults(self.controller)
        server.request_faults = faults
        await server.serve_forever(background=True)
        return ServingEndpoint("rtu", serial_port=port, device_id=self.device_id,
                               server=server, faults=faults)


async def start_tcp(
    controller: SimRobotController,
    host: str = "127.0.0.1",
    port: int = 0,
    register_map: RegisterMap = DEFAULT_REGISTER_MAP,
    device_id: int = 1,
) -> ServingEndpoint:
    """Serve ``controller`` over Modbus TCP; see :meth:`RobotModbusServer.start_tcp`."""
    return await RobotModbusServer(controller, register_map, device_id).start_tcp(host, port)


async def start_rtu(
    controller: SimRobotController,
    port: str,
    baudrate: int = 19200,
    parity: str = "N",
    stopbits: int = 1,
    bytesize: int = 8,
    register_map: RegisterMap = DEFAULT_REGISTER_MAP,
    device_id: int = 1,
) -> ServingEndpoint:
    """Serve ``controller`` over Modbus RTU; see :meth:`RobotModbusServer.start_rtu`."""
    return await RobotModbusServer(controller, register_map, device_id).start_rtu(
        port, baudrate, parity, stopbits, bytesize
    )
