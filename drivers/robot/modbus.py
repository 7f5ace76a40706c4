"""The robot over Modbus: ``modbus-tcp`` and ``modbus-rtu`` drivers (pymodbus 3.16.1 async).

Both talk to a controller serving the register map of docs/robot-register-map.md (addresses,
types, scaling and word order configurable, see drivers/robot/register_map.py) with the
sequence-number handshake:

1. every target is checked against the configured joint limits first: a target outside raises
   RobotLimitError and nothing is sent;
2. target, speed, command and a new sequence number go out in one write (FC16 where the map
   makes them contiguous; the sequence number last otherwise). pymodbus runs with ``retries=0``:
   a write that timed out is never re-sent; the driver reads ACK_SEQ back to learn whether the
   controller got it;
3. the controller echoes the sequence number in ACK_SEQ (or flags it rejected), and reports it in
   DONE_SEQ once the axes have arrived and settled (in position).

Connection: one pymodbus client per driver, and one asyncio lock serialises every request, so a
single task owns the link at a time. pymodbus' own background reconnect is switched off; the
driver reconnects on the next call with a bounded exponential backoff (``reconnect_min_s`` ..
``reconnect_max_s`` seconds, never pymodbus' 300 s default), within that call's timeout. After
a timeout the link is closed and reopened, so a late answer can never be taken for the answer of
the next request.

Ownership (map 1.2, ``lease_s`` > 0): the driver takes the controller's ownership lease at
connect with a random token, renews it with every HEARTBEAT_IN write, sends the token with
every command and releases it at close (drivers/robot/lease.py); another master's lease is
RobotOwnedElsewhere (211).

Errors (pivotd.errors): RobotConnectionLost (link down, controller unreachable), RobotTimeout
(no answer within ``timeout_s``; a move not in position within its timeout), RobotRefused (a
Modbus exception answer, a rejected command), RobotFault (fault bit, with the fault code),
RobotEStop, RobotLimitError.
"""

from __future__ import annotations

import abc
import asyncio
import logging
import math
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

from pivotd.configtools import from_mapping
from pivotd.drivers.robot.heartbeat import HeartbeatWatch
from pivotd.drivers.robot.lease import LeaseHolder
from pivotd.errors import (
    ConfigError,
    RobotConnectionLost,
    RobotError,
    RobotEStop,
    RobotFault,
    RobotHeartbeatLost,
    RobotLimitError,
    RobotRefused,
    RobotTimeout,
)
from pivotd.joints import AXIS_NAMES, Joints
from pivotd.kinematics import RobotLimits
from pivotd.protocols import ControllerLimits, RobotStatus

from .register_map import (
    COMMAND_REGISTERS,
    LIMIT_REGISTERS,
    TEST_FLOAT,
    RegisterMap,
    joints_from_values,
    register_map_from_config,
)

log = logging.getLogger(__name__)

T = TypeVar("T")

# The status registers the driver polls (map_version and test_float are read once at connect).
POLLED_REGISTERS: tuple[str, ...] = (
    "heartbeat", "status", "ack_seq", "done_seq", "fault_code", "reject_reason",
    "actual_x", "actual_y", "actual_z", "actual_azimuth", "actual_tilt",
)
#: polled too when the lease is used (map 1.2): who owns the controller, since when
LEASE_REGISTERS: tuple[str, ...] = ("lease_owner", "lease_age_s")


@dataclass(frozen=True)
class _CommonSettings:
    """Keys shared by both Modbus drivers (seconds, mm, deg)."""

    device_id: int = field(default=1, metadata={"min": 0, "max": 247,
                                                "doc": "Modbus unit id of the controller"})
    timeout_s: float = field(default=1.0, metadata={"min": 0.01, "max": 60.0,
                                                    "doc": "timeout of each Modbus request"})
    reconnect_min_s: float = field(default=0.1, metadata={"min": 0.0, "max": 60.0,
                                                          "doc": "first reconnect backoff"})
    reconnect_max_s: float = field(default=2.0, metadata={"min": 0.0, "max": 300.0,
                                                          "doc": "longest reconnect backoff"})
    limits: RobotLimits = field(default_factory=RobotLimits, metadata={
        "doc": "joint limits: targets outside are refused before anything is sent"})
    move_timeout_s: float = field(default=60.0, metadata={"min": 0.01, "max": 3600.0,
                                                          "doc": "default in-position timeout"})
    ack_timeout_s: float = field(default=1.0, metadata={"min": 0.01, "max": 60.0,
                                                        "doc": "wait for ACK_SEQ after a write"})
    poll_interval_s: float = field(default=0.02, metadata={"min": 0.001, "max": 10.0,
                                                           "doc": "status poll period"})
    verify_map: bool = field(default=True, metadata={
        "doc": "at connect, read TEST_FLOAT (123456.0) to check the word order"})
    register_map: dict[str, Any] = field(default_factory=dict, metadata={
        "doc": "overrides of the default register map (drivers/robot/register_map.py)"})
    heartbeat_timeout_s: float = field(default=0.8, metadata={
        "min": 0.05, "max": 60.0, "doc": "the controller's HEARTBEAT unchanged this long "
        "(real s) is a frozen controller: error 207 (give its heartbeat period x 3 at least)"})
    heartbeat_interval_s: float = field(default=0.1, metadata={
        "min": 0.0, "max": 10.0, "doc": "HEARTBEAT_IN is written with the status poll, at most "
        "this often (real s; well below the controller's comm timeout, default 0.5 s)"})
    lease_s: float = field(default=2.0, metadata={
        "min": 0.0, "max": 60.0, "doc": "the ownership lease asked for at connect and renewed "
        "with every HEARTBEAT_IN write (real s; docs/robot-register-map.md); 0: a controller "
        "of map 1.1 without the lease"})
    read_controller_limits: bool = field(default=True, metadata={
        "doc": "at connect, read the limits group (joint limits, axis speeds, comm timeout); "
        "false for a controller without it (the guard then assumes the hard envelope's "
        "speeds and the configured limits only)"})

    def validate(self) -> None:
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ConfigError("reconnect_max_s: must be >= reconnect_min_s")


@dataclass(frozen=True)
class ModbusTcpSettings(_CommonSettings):
    """``modbus-tcp`` keys: host, port plus the common keys."""

    host: str = field(default="", metadata={"doc": "controller address"})
    port: int = field(default=502, metadata={"min": 1, "max": 65535, "doc": "TCP port"})

    def validate(self) -> None:
        super().validate()
        if not self.host:
            raise ConfigError("host: required (the controller's address)")


@dataclass(frozen=True)
class ModbusRtuSettings(_CommonSettings):
    """``modbus-rtu`` keys: serial port, baudrate, parity, stopbits, bytesize plus common keys."""

    port: str = field(default="", metadata={"doc": "serial device, e.g. /dev/ttyUSB0"})
    baudrate: int = field(default=19200, metadata={"min": 300, "max": 4_000_000})
    parity: Literal["N", "E", "O"] = field(default="N", metadata={"doc": "N, E or O"})
    stopbits: Literal[1, 2] = 1
    bytesize: Literal[7, 8] = 8
    handle_local_echo: bool = field(default=False, metadata={
        "doc": "discard the echo of RS-485 adapters that hear themselves"})

    def validate(self) -> None:
        super().validate()
        if not self.port:
            raise ConfigError("port: required (the serial device)")


def check_limits_mapping(settings: Mapping[str, Any], path: str) -> None:
    """A ``limits.lower`` / ``limits.upper`` mapping must name all five axes: a missing axis
    would otherwise silently become 0 (the Joints default), a limit nobody meant."""
    limits = settings.get("limits")
    if not isinstance(limits, Mapping):
        return
    for side in ("lower", "upper"):
        joints = limits.get(side)
        if isinstance(joints, Mapping):
            missing = [a for a in AXIS_NAMES if a not in joints]
            if missing and all(k in AXIS_NAMES for k in joints):
                raise ConfigError(f"{path}.limits.{side}: give all five axes (x, y, z, azimuth, "
                                  f"tilt); missing: {', '.join(missing)}")


def _settings(cls: type[T], name: str, settings: Mapping[str, Any], key_path: str) -> T:
    path = key_path or f"robot.{name}"
    check_limits_mapping(settings, path)
    return from_mapping(cls, dict(settings), path)


#: What a Modbus exception code from the controller means, and what to check (the hint names
#: the config key). Codes: Modbus Application Protocol V1.1b3, section 7.
MODBUS_EXCEPTIONS: dict[int, tuple[str, str]] = {
    1: ("illegal function", "does the controller support this function code? "
        "(robot.register_map.status_function)"),
    2: ("illegal data address", "check the addresses in robot.register_map "
        "(docs/robot-register-map.md)"),
    3: ("illegal data value", "check robot.register_map datatypes and scales"),
    4: ("server device failure", "is robot.device_id ({device_id}) the controller's unit id? "
        "A unit id nobody serves is often answered this way"),
    6: ("server device busy", "the controller is busy; try again"),
    10: ("gateway path unavailable", "is robot.device_id ({device_id}) right for the gateway?"),
    11: ("gateway target device failed to respond",
          "is robot.device_id ({device_id}) the controller's unit id behind the gateway?"),
}


def exception_text(code: int | None, device_id: int) -> str:
    """``Modbus exception 4 (server device failure): is robot.device_id (7) ...``."""
    meaning, hint = MODBUS_EXCEPTIONS.get(int(code or 0), ("", ""))
    text = f"Modbus exception {code}" + (f" ({meaning})" if meaning else "")
    return text + (f": {hint.format(device_id=device_id)}" if hint else "")


class _ModbusRobot(abc.ABC):
    """Shared implementation; see the module docstring. Use ModbusTcpRobot / ModbusRtuRobot."""

    kind = "modbus"
    settings_class: type[_CommonSettings] = _CommonSettings
    #: The config keys that say where the controller is (for "cannot connect" messages).
    address_keys = "robot.host and robot.port are right"

    @classmethod
    def from_config(cls, name: str, settings: Mapping[str, Any], context: Any = None) -> Any:
        """Build from the ``robot:`` mapping (without ``driver``); errors name the key path."""
        key_path = getattr(context, "key_path", "") or "robot"
        s = _settings(cls.settings_class, name, settings, key_path)
        return cls(name, s, register_map_from_config(s.register_map, f"{key_path}.register_map"))

    def __init__(self, name: str, settings: _CommonSettings,
                 register_map: RegisterMap | None = None) -> None:
        if register_map is None:
            register_map = register_map_from_config(settings.register_map, "register_map")
        self.name = name
        self.settings = settings
        self.map = register_map
        self.limits = settings.limits
        self._client: Any = None
        self._lock = asyncio.Lock()
        self._seq = 0
        self._backoff = settings.reconnect_min_s
        self._next_attempt = 0.0
        self._closed = True
        self._verified = False
        self.controller_limits: ControllerLimits | None = None
        self._stop_pending = False
        self._hb_written = -1e9  # loop time of the last HEARTBEAT_IN write
        self._hb_out = 0  # what the driver writes to HEARTBEAT_IN on every poll
        # the controller's HEARTBEAT through the polls (loop time): frozen? alive for a MOVE?
        self._hb = HeartbeatWatch()
        self.requests_sent = 0  # Modbus requests sent (tests and diagnostics)
        self.connections = 0  # successful connects; > 1 means the driver reconnected
        self.answers = 0  # good answers received; 0: the controller has never answered
        self._connect_error = ""  # why the last connect attempt failed (for the message)
        self.lease = LeaseHolder(name, settings.lease_s)
        self._polled = POLLED_REGISTERS + (LEASE_REGISTERS if self.lease.enabled else ())
        self._spans = register_map.read_spans(self._polled)

    # --- to be provided by the transport subclasses -----------------------------------------
    @abc.abstractmethod
    def _make_client(self) -> Any:
        """The pymodbus client of the transport (TCP or serial)."""

    @abc.abstractmethod
    def _where(self) -> str:
        """Where the controller is, for error messages (host:port or the serial device)."""

    # --- connection ---------------------------------------------------------------------------
    async def connect(self) -> None:
        """Open the link and read the controller's state (sequence number, map check)."""
        self._closed = False
        self._next_attempt = 0.0
        async with self._lock:
            await self._ensure_connected(self._deadline())
        # Continue the controller's sequence so that our first command is a new number.
        seq = await self._read_values(("seq", "heartbeat_in"),
                                      self.map.read_spans(("seq", "heartbeat_in")))
        self._seq = int(seq["seq"])
        # continue the controller's HEARTBEAT_IN too: writing the value the last client left
        # there would not count as a change for its watchdog
        self._hb_out = int(seq["heartbeat_in"])
        if self.settings.verify_map and not self._verified:
            spans = self.map.read_spans(("test_float",))
            value = (await self._read_values(("test_float",), spans))["test_float"]
            if not math.isclose(value, TEST_FLOAT, rel_tol=1e-6):
                raise RobotRefused(
                    f"robot {self.name!r}: TEST_FLOAT reads {value:g}, not {TEST_FLOAT:g}: "
                    "check robot.register_map.word_order (ABCD or CDAB) and "
                    "robot.register_map.test_float"
                )
            self._verified = True
        self._hb.reset()
        if self.settings.read_controller_limits:
            await self._read_controller_limits()
        if self.lease.enabled:
            await self._take_lease()

    async def _take_lease(self) -> None:
        """Ask for the ownership lease with a new token; RobotOwnedElsewhere if another
        master holds it. The controller starts the lease's sequence numbers at 0."""
        token = self.lease.start()
        self._hb_out = self._hb_out % 0xFFFF + 1
        await self._write_values({"heartbeat_in": self._hb_out, "lease_token": token,
                                  "lease_s": self.lease.lease_s})
        self._hb_written = asyncio.get_running_loop().time()
        v = await self._read_values(LEASE_REGISTERS, self.map.read_spans(LEASE_REGISTERS))
        self.lease.check(int(v["lease_owner"]), float(v["lease_age_s"]), self._where())
        # a new lease starts the sequence numbers at 0; a renewed one (reconnect) goes on
        self._seq = int((await self._read_values(("seq",), self.map.read_spans(("seq",))))
                        ["seq"])
        if self.lease.held:
            log.info("robot %s: ownership lease taken (token %#010x, %g s)", self.name, token,
                     self.lease.lease_s)
        else:
            log.warning("robot %s: %s", self.name,
                        self.lease.owned_elsewhere(int(v["lease_owner"]),
                                                   float(v["lease_age_s"]), self._where()))

    async def _read_controller_limits(self) -> None:
        """The limits group (register map LIMIT_REGISTERS) -> ``controller_limits``; a
        controller answering an exception (no such registers) leaves it None, logged."""
        try:
            v = await self._read_values(LIMIT_REGISTERS, self.map.read_spans(LIMIT_REGISTERS))
        except RobotRefused as exc:
            log.warning("robot %s: the controller does not report its limits (%s); using the "
                        "configured limits and the envelope's speeds", self.name, exc)
            self.controller_limits = None
            return
        lower = Joints.from_array(v[f"limit_lower_{a}"] for a in AXIS_NAMES)
        upper = Joints.from_array(v[f"limit_upper_{a}"] for a in AXIS_NAMES)
        self.controller_limits = ControllerLimits(
            lower, upper, float(v["max_speed_mm_s"]), float(v["max_speed_deg_s"]),
            float(v["comm_timeout_s"]))
        log.info("robot %s: controller limits lower %s upper %s, %.3g mm/s, %.3g deg/s, comm "
                 "timeout %.3g s", self.name, lower, upper, v["max_speed_mm_s"],
                 v["max_speed_deg_s"], v["comm_timeout_s"])

    async def close(self) -> None:
        """Release the ownership lease (best effort) and close the link; safe to call twice."""
        if self.lease.token and self._client is not None and not self._closed:
            try:
                await self._write_values({"lease_token": self.lease.token, "lease_s": 0.0})
                self.lease.token = 0
            except RobotError as exc:
                # kept: a reconnect of this driver renews its own lease instead of finding
                # itself "another master" until the old one runs out
                log.debug("robot %s: releasing the lease failed: %s", self.name, exc)
        self._closed = True
        async with self._lock:
            self._drop_client()

    def _drop_client(self) -> None:
        if self._client is not None:
            try:
                self._client.close()
            except Exception as exc:  # closing a broken transport must not raise
                log.debug("robot %s: close failed: %s", self.name, exc)
            self._client = None

    def _deadline(self, timeout_s: float | None = None) -> float:
        return asyncio.get_running_loop().time() + (timeout_s or self.settings.timeout_s)

    async def _ensure_connected(self, deadline: float) -> None:
        """Connect (lock held), retrying with bounded backoff until ``deadline``."""
        loop = asyncio.get_running_loop()
        if self._closed:
            raise RobotConnectionLost(f"robot {self.name!r}: not connected (call connect())")
        while self._client is None or not self._client.connected:
            wait = self._next_attempt - loop.time()
            if wait > 0:
                if loop.time() + wait >= deadline:
                    raise self._unreachable()
                await asyncio.sleep(wait)
            self._drop_client()
            client = self._make_client()
            remaining = max(0.01, deadline - loop.time())
            try:
                ok = await asyncio.wait_for(client.connect(), remaining)
            except (TimeoutError, OSError) as exc:
                log.debug("robot %s: connect failed: %s", self.name, exc)
                self._connect_error = (exc.strerror if isinstance(exc, OSError) and exc.strerror
                                       else "timed out" if isinstance(exc, TimeoutError)
                                       else str(exc))
                ok = False
            if ok and client.connected:
                if self.connections:
                    log.info("robot %s: reconnected to %s", self.name, self._where())
                self._client = client
                self.connections += 1
                self._backoff = self.settings.reconnect_min_s
                self._next_attempt = 0.0
                return
            client.close()
            self._next_attempt = loop.time() + self._backoff
            self._backoff = min(max(self._backoff * 2.0, 0.01), self.settings.reconnect_max_s)
            if loop.time() >= deadline:
                raise self._unreachable()

    def _unreachable(self) -> RobotConnectionLost:
        """The error when no link could be made before the deadline: a controller never
        reached since start is a setup problem (name the keys), a lost one a link problem."""
        why = f" ({self._connect_error})" if self._connect_error else ""
        if self.connections == 0:
            return RobotConnectionLost(
                f"robot {self.name!r}: cannot connect to {self._where()}{why}: check that the "
                f"controller is on and reachable and that {self.address_keys}")
        return RobotConnectionLost(
            f"robot {self.name!r}: connection to {self._where()} lost{why} and not back yet; "
            f"the driver reconnects by itself (every {self.settings.reconnect_max_s:g} s at "
            "most): check the cable and the controller")

    def _no_answer(self, what: str) -> str:
        """The message when a request got no answer: a controller that never answered is most
        likely the wrong unit id or serial settings."""
        if self.answers == 0:
            return (f"robot {self.name!r}: {what}: no answer from {self._where()} within "
                    f"{self.settings.timeout_s:g} s and none since the start: check "
                    f"robot.device_id ({self.settings.device_id}){self.answer_keys}")
        return (f"robot {self.name!r}: {what}: no answer within "
                f"{self.settings.timeout_s:g} s")

    #: Settings besides device_id that make a controller silent (RTU: baudrate, parity).
    answer_keys = ""

    async def _request(self, what: str, call: Callable[[Any], Awaitable[Any]]) -> Any:
        """Run one Modbus request on the owned link; map every failure to a typed error."""
        from pymodbus.exceptions import ConnectionException, ModbusException

        async with self._lock:
            deadline = self._deadline()
            await self._ensure_connected(deadline)
            client = self._client
            self.requests_sent += 1
            try:
                # pymodbus applies timeout_s itself; the outer bound is a safety net.
                response = await asyncio.wait_for(call(client), self.settings.timeout_s + 0.5)
            except (ConnectionException, ConnectionError, OSError) as exc:
                self._drop_client()
                raise RobotConnectionLost(f"robot {self.name!r}: {what}: link lost ({exc})") \
                    from exc
            except (ModbusException, TimeoutError) as exc:
                lost = not client.connected
                # Close either way: a late answer must not be matched to the next request.
                self._drop_client()
                if lost and self.answers:
                    raise RobotConnectionLost(
                        f"robot {self.name!r}: {what}: connection to {self._where()} lost"
                    ) from exc
                if lost:  # it never answered: not a lost link, a silent controller
                    raise RobotConnectionLost(self._no_answer(what)) from exc
                raise RobotTimeout(self._no_answer(what)) from exc
            if response is None or response.isError():
                code = getattr(response, "exception_code", None)
                err = RobotRefused(
                    f"robot {self.name!r}: {what}: controller answered "
                    f"{exception_text(code, self.settings.device_id)}"
                )
                err.exception_code = code  # type: ignore[attr-defined]
                raise err
            self.answers += 1
            return response

    async def _read_values(
        self, names: tuple[str, ...], spans: list[tuple[int, int]]
    ) -> dict[str, float]:
        data: list[list[int]] = []
        device_id = self.settings.device_id
        fc = self.map.status_function
        for address, count in spans:
            def call(client: Any, a: int = address, n: int = count) -> Awaitable[Any]:
                if fc == 4:
                    return client.read_input_registers(a, count=n, device_id=device_id)
                return client.read_holding_registers(a, count=n, device_id=device_id)

            what = f"read {count} registers at {address}"
            response = await self._request(what, call)
            regs = list(getattr(response, "registers", None) or [])
            if len(regs) != count:
                # A late answer to an earlier request (RTU has no transaction id): reads are
                # idempotent, so reopen the link and read once more.
                log.info("robot %s: %s: unexpected answer %s, reading again", self.name, what,
                         response)
                async with self._lock:
                    self._drop_client()
                response = await self._request(what, call)
                regs = list(getattr(response, "registers", None) or [])
                if len(regs) != count:
                    raise RobotTimeout(f"robot {self.name!r}: {what}: unexpected answer")
            data.append(regs)
        return self.map.values_from_spans(names, spans, data)

    async def _write_values(self, values: Mapping[str, float]) -> None:
        device_id = self.settings.device_id
        for address, regs in self.map.write_runs(values, last="seq"):
            def call(client: Any, a: int = address, r: list[int] = regs) -> Awaitable[Any]:
                if len(r) == 1:
                    return client.write_register(a, r[0], device_id=device_id)
                return client.write_registers(a, r, device_id=device_id)

            await self._request(f"write {len(regs)} registers at {address}", call)

    # --- the Robot protocol -------------------------------------------------------------------
    async def _poll(self, beat: bool = False) -> dict[str, float]:
        """One status poll: write HEARTBEAT_IN (at most every ``heartbeat_interval_s``: the
        controller halts a move when it stops changing), read the status group, check that
        the controller's HEARTBEAT advances
        (RobotHeartbeatLost 207 within ``heartbeat_timeout_s``, not at the move timeout)."""
        if self._stop_pending:
            self._stop_pending = False
            try:
                log.warning("robot %s: sending the stop that the lost link held back",
                            self.name)
                await self._command(self.map.cmd_stop)
            except RobotError:
                self._stop_pending = True
                raise
        loop = asyncio.get_running_loop()
        if beat or loop.time() - self._hb_written >= self.settings.heartbeat_interval_s:
            self._hb_out = self._hb_out % 0xFFFF + 1
            beat: dict[str, float] = {"heartbeat_in": self._hb_out}
            if self.lease.token:  # the lease is renewed with the heartbeat
                beat.update(lease_token=self.lease.token, lease_s=self.lease.lease_s)
            await self._write_values(beat)
            self._hb_written = loop.time()
        values = await self._read_values(self._polled, self._spans)
        if self.lease.token and self.lease.check(int(values["lease_owner"]),
                                                 float(values["lease_age_s"]), self._where()):
            log.warning("robot %s: the ownership lease had lapsed and was taken again; "
                        "sequence numbers restart", self.name)
            self._seq = int(values["ack_seq"])
        now = loop.time()
        beat = int(values["heartbeat"])
        stayed = self._hb.seen(beat, now, self.settings.heartbeat_timeout_s)
        if stayed is not None:
            raise RobotHeartbeatLost(
                f"robot {self.name!r}: the controller's HEARTBEAT has stayed {beat} for "
                f"{stayed:.2f} s: controller frozen")
        return values

    def _bits(self, values: Mapping[str, float]) -> dict[str, bool]:
        word = int(values["status"])
        m = self.map
        return {
            "ready": bool(word >> m.bit_ready & 1),
            "moving": bool(word >> m.bit_moving & 1),
            "in_position": bool(word >> m.bit_in_position & 1),
            "fault": bool(word >> m.bit_fault & 1),
            "estop": bool(word >> m.bit_estop & 1),
            "rejected": bool(word >> m.bit_rejected & 1),
        }

    async def read_joints(self) -> Joints:
        """The actual (encoder) joints: x, y, z mm; azimuth, tilt deg."""
        values = await self._read_values(self.map.joints_names("actual"),
                                         self.map.read_spans(self.map.joints_names("actual")))
        self.lease.mark_read()
        return joints_from_values(values, "actual")

    async def status(self) -> RobotStatus:
        """The controller's status; ``connected=False`` (everything else False) if the link is
        down or the controller does not answer. Modbus exception answers raise RobotRefused."""
        try:
            values = await self._poll()
        except (RobotConnectionLost, RobotTimeout, RobotHeartbeatLost) as exc:
            log.debug("robot %s: status: %s", self.name, exc)
            return RobotStatus(connected=False, ready=False, moving=False, in_position=False,
                               fault=False, fault_code=0, estop=False)
        b = self._bits(values)
        return RobotStatus(connected=True, ready=b["ready"], moving=b["moving"],
                           in_position=b["in_position"], fault=b["fault"],
                           fault_code=int(values["fault_code"]), estop=b["estop"])

    def _next_seq(self) -> int:
        # 1..65535; 0 is never used, so a controller at power-on (SEQ 0) sees a change.
        self._seq = self._seq % 0xFFFF + 1
        return self._seq

    async def _command(self, code: int, extra: Mapping[str, float] | None = None) -> int:
        """Write ``extra`` registers, the command code and a new sequence number; wait for the
        acknowledgement. Returns the sequence number. Never re-sends the write."""
        if self.lease.token and code != self.map.cmd_stop:
            # renew the lease first (one heartbeat write, one status read): after a quiet
            # spell longer than the comm timeout it has lapsed; the poll takes it again and
            # the sequence numbers restart
            await self._poll(beat=True)
            if code == self.map.cmd_move:
                self.lease.require_since_read(self._where())
            else:
                self.lease.require(self._where())
        seq = self._next_seq()
        values: dict[str, float] = dict(extra or {})
        values["command"] = code
        values["seq"] = seq
        if self.lease.token:
            # the token says who commands; HEARTBEAT_IN (unchanged) makes it one request
            values.update(heartbeat_in=self._hb_out, lease_token=self.lease.token)
        try:
            await self._write_values(values)
        except RobotRefused:
            await self._check_owner()
            raise
        except (RobotTimeout, RobotConnectionLost) as exc:
            # The write may or may not have arrived: ask the controller instead of re-sending.
            try:
                acked = int((await self._poll())["ack_seq"]) == seq
            except RobotError:
                acked = False
            if not acked:
                raise exc from None
            log.info("robot %s: write of seq %d failed (%s) but was acknowledged",
                     self.name, seq, exc)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.settings.ack_timeout_s
        while True:
            values = await self._poll()
            if int(values["ack_seq"]) == seq:
                bits = self._bits(values)
                if bits["rejected"]:
                    self._raise_state(values, bits, f"command {code} (seq {seq}) rejected")
                    raise RobotRefused(f"robot {self.name!r}: command {code} (seq {seq}) rejected "
                                       f"(reason {int(values['reject_reason'])})")
                return seq
            if loop.time() >= deadline:
                raise RobotTimeout(f"robot {self.name!r}: command seq {seq} not acknowledged "
                                   f"within {self.settings.ack_timeout_s:g} s")
            await asyncio.sleep(self.settings.poll_interval_s)

    async def _check_owner(self) -> None:
        """After a refused command write: RobotOwnedElsewhere if that is why."""
        if not self.lease.token:
            return
        try:
            v = await self._read_values(LEASE_REGISTERS, self.map.read_spans(LEASE_REGISTERS))
        except RobotError:
            return
        self.lease.check(int(v["lease_owner"]), float(v["lease_age_s"]), self._where())

    def _raise_state(
        self, values: Mapping[str, float], bits: Mapping[str, bool], what: str
    ) -> None:
        if bits["estop"]:
            raise RobotEStop(f"robot {self.name!r}: {what}: e-stop active")
        if bits["fault"]:
            code = int(values["fault_code"])
            err = RobotFault(f"robot {self.name!r}: {what}: controller fault {code}")
            err.fault_code = code  # type: ignore[attr-defined]
            raise err

    async def move_to(
        self, target: Joints, speed: float = 1.0, timeout_s: float | None = None
    ) -> Joints:
        """Move to ``target`` (mm, deg) at ``speed`` (fraction of the maximum, 0 < speed <= 1)
        and wait until in position; return the actual joints.

        ``timeout_s``: in-position timeout (real seconds; None = ``move_timeout_s``). On timeout
        a stop is sent (best effort) and RobotTimeout raised.
        """
        self.limits.check(target)  # RobotLimitError: nothing has been sent
        if not (math.isfinite(speed) and 0.0 < speed <= 1.0):
            raise RobotLimitError(f"speed {speed} is not in (0, 1]")
        limit = self.settings.move_timeout_s if timeout_s is None else float(timeout_s)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + limit
        extra: dict[str, float] = {f"target_{a}": getattr(target, a) for a in AXIS_NAMES}
        extra["speed"] = speed
        await self.wait_alive()
        seq = await self._command(self.map.cmd_move, extra)
        while True:
            try:
                values = await self._poll()
            except RobotHeartbeatLost:
                try:
                    await self.stop()
                except RobotError as exc:
                    log.warning("robot %s: stop after a frozen heartbeat failed: %s",
                                self.name, exc)
                raise
            bits = self._bits(values)
            self._raise_state(values, bits, f"move seq {seq}")
            if int(values["done_seq"]) == seq and bits["in_position"]:
                return joints_from_values(values, "actual")
            if int(values["ack_seq"]) != seq:
                raise RobotRefused(f"robot {self.name!r}: move seq {seq} superseded by command "
                                   f"seq {int(values['ack_seq'])}")
            if loop.time() >= deadline:
                try:
                    await self.stop()
                except RobotError as exc:
                    log.warning("robot %s: stop after timeout failed: %s", self.name, exc)
                raise RobotTimeout(f"robot {self.name!r}: move seq {seq} not in position within "
                                   f"{limit:g} s")
            await asyncio.sleep(self.settings.poll_interval_s)

    async def wait_alive(self) -> None:
        """Return once the controller's HEARTBEAT is proven alive (drivers/robot/heartbeat.py:
        seen to change within half of ``heartbeat_timeout_s``); RobotHeartbeatLost (207) if it
        stays put for the timeout. Every MOVE waits for this: a live controller costs at most
        one heartbeat period, and only after a connect or a pause in the polls."""
        loop = asyncio.get_running_loop()
        timeout = self.settings.heartbeat_timeout_s
        while not self._hb.alive(loop.time(), timeout):
            await self._poll()  # raises RobotHeartbeatLost once unchanged for the timeout
            if self._hb.alive(loop.time(), timeout):
                return
            await asyncio.sleep(self.settings.poll_interval_s)

    async def stop(self) -> None:
        """Stop any motion now (STOP command with a new sequence number). A stop that could
        not be sent (link lost, no answer) is remembered and sent before anything else once
        the link is back: a transient drop must not let the robot finish its move."""
        self._stop_pending = False
        try:
            await self._command(self.map.cmd_stop)
        except (RobotConnectionLost, RobotTimeout):
            self._stop_pending = True
            raise

    async def reset_fault(self) -> None:
        """Clear a latched fault (and the simulated e-stop): RESET_FAULT command."""
        await self._command(self.map.cmd_reset_fault)

    async def read_command_registers(self) -> dict[str, float]:
        """The command group as the controller holds it (diagnostics, commissioning)."""
        return await self._read_values(COMMAND_REGISTERS, self.map.read_spans(COMMAND_REGISTERS))


class ModbusTcpRobot(_ModbusRobot):
    """Robot controller over Modbus TCP (driver ``modbus-tcp``).

    Settings keys (``robot:`` section of the daemon config):
      host (required), port (502), device_id (1), timeout_s (1.0, per request),
      reconnect_min_s (0.1) / reconnect_max_s (2.0): bounded reconnect backoff, seconds,
      limits ({lower: {x, y, z, azimuth, tilt}, upper: {...}}, mm / deg; give all five axes),
      move_timeout_s (60), ack_timeout_s (1.0), poll_interval_s (0.02),
      verify_map (true: check TEST_FLOAT at connect), register_map ({} overrides).
    Unknown keys raise ConfigError naming the key path.
    """

    kind = "modbus-tcp"
    settings_class = ModbusTcpSettings

    def __init__(self, name: str, settings: ModbusTcpSettings,
                 register_map: RegisterMap | None = None) -> None:
        super().__init__(name, settings, register_map)
        self.tcp = settings

    def _make_client(self) -> Any:
        from pymodbus.client import AsyncModbusTcpClient

        return AsyncModbusTcpClient(
            self.tcp.host, port=self.tcp.port, timeout=self.settings.timeout_s, retries=0,
            reconnect_delay=0, reconnect_delay_max=0, name=f"robot-{self.name}",
        )

    def _where(self) -> str:
        return f"{self.tcp.host}:{self.tcp.port}"


class ModbusRtuRobot(_ModbusRobot):
    """Robot controller over Modbus RTU on a serial line (driver ``modbus-rtu``).

    Settings keys: port (required, the serial device), baudrate (19200), parity (N/E/O),
    stopbits (1/2), bytesize (7/8), handle_local_echo (false), plus every common key of
    :class:`ModbusTcpRobot` except host (device_id, timeout_s, reconnect_min_s,
    reconnect_max_s, limits, move_timeout_s, ack_timeout_s, poll_interval_s, verify_map,
    register_map). Unknown keys raise ConfigError naming the key path.
    """

    kind = "modbus-rtu"
    settings_class = ModbusRtuSettings
    address_keys = "robot.port (the serial device) is right"
    answer_keys = ", robot.baudrate, robot.parity, robot.stopbits and the RS-485 wiring"

    def __init__(self, name: str, settings: ModbusRtuSettings,
                 register_map: RegisterMap | None = None) -> None:
        super().__init__(name, settings, register_map)
        self.rtu = settings

    def _make_client(self) -> Any:
        from pymodbus.client import AsyncModbusSerialClient

        s = self.rtu
        return AsyncModbusSerialClient(
            s.port, baudrate=s.baudrate, parity=s.parity, stopbits=s.stopbits,
            bytesize=s.bytesize, handle_local_echo=s.handle_local_echo,
            timeout=self.settings.timeout_s, retries=0, reconnect_delay=0,
            reconnect_delay_max=0, name=f"robot-{self.name}",
        )

    def _where(self) -> str:
        return self.rtu.port
