"""The robot controller's Modbus register map, as data (docs/robot-register-map.md).

The default map is the one the simulated controller serves; a real controller with other
addresses, types, scaling or word order is described by overrides in the driver config::

    register_map:
      word_order: CDAB              # low word first for every 32-bit register (= little)
      actual_x: {address: 200, datatype: int32, scale: 0.001}   # encoder in um -> mm

Every register is a :class:`RegisterSpec`. Engineering value = raw value x ``scale`` (mm, deg,
fraction of the maximum speed, plain counts); 32-bit values span two registers, ``word_order``
ABCD (= "big", high word first, the default) or CDAB (= "little", low word first). Bytes
within a register are always big-endian (Modbus). Pure functions only: no sockets.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from pivotd.configtools import from_mapping
from pivotd.errors import ConfigError
from pivotd.joints import AXIS_NAMES, Joints

DataTypeName = Literal["uint16", "int16", "uint32", "int32", "float32"]
#: ABCD = "big" (high word first), CDAB = "little" (low word first); both spellings are
#: accepted in a config, the map holds the big/little form.
WordOrder = Literal["ABCD", "CDAB", "big", "little"]
_CANONICAL_ORDER: dict[str, str] = {"ABCD": "big", "CDAB": "little", "big": "big",
                                    "little": "little"}


def canonical_word_order(order: str | None) -> Any:
    """``big`` / ``little`` for any accepted spelling (ABCD, CDAB, big, little); None stays."""
    return None if order is None else _CANONICAL_ORDER[order]

_STRUCT: dict[str, tuple[str, int]] = {
    "uint16": (">H", 1),
    "int16": (">h", 1),
    "uint32": (">I", 2),
    "int32": (">i", 2),
    "float32": (">f", 2),
}

MAP_VERSION = 0x0102  # 1.2: the ownership lease (1.1: the limits group)
TEST_FLOAT = 123456.0  # registers 0x47F1 0x2000 in ABCD: integrators check word order with it


@dataclass(frozen=True)
class RegisterSpec:
    """One value in the map: holding-register address (0-based PDU address), type, scaling."""

    address: int = field(default=0, metadata={"min": 0, "max": 65535,
                                              "doc": "0-based PDU address"})
    datatype: DataTypeName = field(default="uint16", metadata={"doc": "register data type"})
    scale: float = field(default=1.0, metadata={"doc": "engineering value = raw x scale"})
    word_order: WordOrder | None = field(default=None, metadata={
        "doc": "32-bit word order: ABCD (= big) or CDAB (= little); null = the map's"})

    def __post_init__(self) -> None:
        object.__setattr__(self, "word_order", canonical_word_order(self.word_order))

    @property
    def count(self) -> int:
        """Number of 16-bit registers."""
        return _STRUCT[self.datatype][1]

    def validate(self) -> None:
        if self.scale == 0.0 or not math.isfinite(self.scale):
            raise ConfigError(f"scale: {self.scale} must be a finite non-zero number")
        if self.address + self.count - 1 > 65535:
            raise ConfigError(f"address: {self.address} + {self.count} registers exceed 65535")


def _reg(address: int, datatype: DataTypeName = "uint16") -> Any:
    spec = RegisterSpec(address=address, datatype=datatype)
    return field(default_factory=lambda: spec)


# Names of the registers in the two groups. The status group is read-only on the controller;
# the command group is written by the client (and readable).
STATUS_REGISTERS: tuple[str, ...] = (
    "map_version", "heartbeat", "status", "ack_seq", "done_seq", "fault_code", "reject_reason",
    "moves_accepted", "test_float",
    "actual_x", "actual_y", "actual_z", "actual_azimuth", "actual_tilt",
    "lease_owner", "lease_age_s", "lease_left_s",
)
#: what the controller reports about itself (read once at connect; read-only): joint limits,
#: axis speeds at speed fraction 1 and the comm timeout of its HEARTBEAT_IN watchdog
LIMIT_REGISTERS: tuple[str, ...] = (
    "limit_lower_x", "limit_lower_y", "limit_lower_z", "limit_lower_azimuth",
    "limit_lower_tilt", "limit_upper_x", "limit_upper_y", "limit_upper_z",
    "limit_upper_azimuth", "limit_upper_tilt", "max_speed_mm_s", "max_speed_deg_s",
    "comm_timeout_s",
)
STATUS_REGISTERS = STATUS_REGISTERS + LIMIT_REGISTERS
COMMAND_REGISTERS: tuple[str, ...] = (
    "target_x", "target_y", "target_z", "target_azimuth", "target_tilt",
    "speed", "command", "seq", "heartbeat_in", "lease_token", "lease_s",
)


@dataclass(frozen=True)
class RegisterMap:
    """The controller's registers (all holding registers) and code values.

    Defaults: docs/robot-register-map.md. Status bits are bit numbers (0 = LSB) in ``status``;
    ``cmd_*`` are the values of the ``command`` register.
    """

    word_order: WordOrder = field(default="big", metadata={
        "doc": "word order of every 32-bit register without its own: ABCD (= big, the "
        "default) or CDAB (= little)"})
    max_read_gap: int = field(default=8, metadata={
        "min": 0, "max": 100, "doc": "read unused registers between wanted ones if the gap is at "
        "most this many (0 for controllers that refuse reads of undefined registers)"})
    status_function: Literal[3, 4] = field(default=3, metadata={
        "doc": "function code reading the status group: 3 holding, 4 input registers"})
    map_version: RegisterSpec = _reg(0)
    heartbeat: RegisterSpec = _reg(1)
    status: RegisterSpec = _reg(2)
    ack_seq: RegisterSpec = _reg(3)
    done_seq: RegisterSpec = _reg(4)
    fault_code: RegisterSpec = _reg(5)
    reject_reason: RegisterSpec = _reg(6)
    moves_accepted: RegisterSpec = _reg(7)
    test_float: RegisterSpec = _reg(8, "float32")
    actual_x: RegisterSpec = _reg(10, "float32")
    actual_y: RegisterSpec = _reg(12, "float32")
    actual_z: RegisterSpec = _reg(14, "float32")
    actual_azimuth: RegisterSpec = _reg(16, "float32")
    actual_tilt: RegisterSpec = _reg(18, "float32")
    lease_owner: RegisterSpec = _reg(20, "uint32")
    lease_age_s: RegisterSpec = _reg(22, "float32")
    lease_left_s: RegisterSpec = _reg(24, "float32")
    limit_lower_x: RegisterSpec = _reg(64, "float32")
    limit_lower_y: RegisterSpec = _reg(66, "float32")
    limit_lower_z: RegisterSpec = _reg(68, "float32")
    limit_lower_azimuth: RegisterSpec = _reg(70, "float32")
    limit_lower_tilt: RegisterSpec = _reg(72, "float32")
    limit_upper_x: RegisterSpec = _reg(74, "float32")
    limit_upper_y: RegisterSpec = _reg(76, "float32")
    limit_upper_z: RegisterSpec = _reg(78, "float32")
    limit_upper_azimuth: RegisterSpec = _reg(80, "float32")
    limit_upper_tilt: RegisterSpec = _reg(82, "float32")
    max_speed_mm_s: RegisterSpec = _reg(84, "float32")
    max_speed_deg_s: RegisterSpec = _reg(86, "float32")
    comm_timeout_s: RegisterSpec = _reg(88, "float32")
    target_x: RegisterSpec = _reg(32, "float32")
    target_y: RegisterSpec = _reg(34, "float32")
    target_z: RegisterSpec = _reg(36, "float32")
    target_azimuth: RegisterSpec = _reg(38, "float32")
    target_tilt: RegisterSpec = _reg(40, "float32")
    speed: RegisterSpec = _reg(42, "float32")
    command: RegisterSpec = _reg(44)
    seq: RegisterSpec = _reg(45)
    heartbeat_in: RegisterSpec = _reg(46)
    lease_token: RegisterSpec = _reg(47, "uint32")
    lease_s: RegisterSpec = _reg(49, "float32")
    bit_ready: int = field(default=0, metadata={"min": 0, "max": 15})
    bit_moving: int = field(default=1, metadata={"min": 0, "max": 15})
    bit_in_position: int = field(default=2, metadata={"min": 0, "max": 15})
    bit_fault: int = field(default=3, metadata={"min": 0, "max": 15})
    bit_estop: int = field(default=4, metadata={"min": 0, "max": 15})
    bit_rejected: int = field(default=5, metadata={"min": 0, "max": 15})
    cmd_move: int = field(default=1, metadata={"min": 0, "max": 65535})
    cmd_stop: int = field(default=2, metadata={"min": 0, "max": 65535})
    cmd_reset_fault: int = field(default=3, metadata={"min": 0, "max": 65535})

    def __post_init__(self) -> None:
        object.__setattr__(self, "word_order", canonical_word_order(self.word_order))

    def validate(self) -> None:
        """No two registers overlap; the status bits are distinct; command codes distinct."""
        used: dict[int, str] = {}
        for name in STATUS_REGISTERS + COMMAND_REGISTERS:
            spec = self.spec(name)
            for a in range(spec.address, spec.address + spec.count):
                if a in used:
                    raise ConfigError(f"{name}.address: register {a} is also used by {used[a]}")
                used[a] = name
        bits = [self.bit_ready, self.bit_moving, self.bit_in_position, self.bit_fault,
                self.bit_estop, self.bit_rejected]
        if len(set(bits)) != len(bits):
            raise ConfigError("bit_*: two status flags share a bit")
        codes = [self.cmd_move, self.cmd_stop, self.cmd_reset_fault]
        if len(set(codes)) != len(codes) or 0 in codes:
            raise ConfigError("cmd_*: command codes must be distinct and non-zero")

    def spec(self, name: str) -> RegisterSpec:
        """The RegisterSpec of register ``name``."""
        spec = getattr(self, name)
        if not isinstance(spec, RegisterSpec):
            raise KeyError(name)
        return spec

    def word_order_of(self, name: str) -> WordOrder:
        return self.spec(name).word_order or self.word_order

    def encode(self, name: str, value: float) -> list[int]:
        """Raw registers of engineering ``value`` for register ``name``."""
        return encode_value(self.spec(name), value, self.word_order_of(name))

    def decode(self, name: str, registers: list[int]) -> float:
        """Engineering value of register ``name`` from its raw registers."""
        return decode_value(self.spec(name), registers, self.word_order_of(name))

    def joints_names(self, prefix: str) -> tuple[str, ...]:
        """('<prefix>_x', ..., '<prefix>_tilt') for prefix 'actual' or 'target'."""
        return tuple(f"{prefix}_{axis}" for axis in AXIS_NAMES)

    def read_spans(self, names: tuple[str, ...], max_count: int = 125) -> list[tuple[int, int]]:
        """(address, count) reads covering the registers ``names``: neighbours are merged when
        the gap between them is at most ``max_read_gap`` and the read stays <= max_count."""
        ranges = sorted((self.spec(n).address, self.spec(n).count) for n in names)
        spans: list[list[int]] = []
        for addr, count in ranges:
            if spans:
                start, n = spans[-1]
                end = start + n
                if addr - end <= self.max_read_gap and addr + count - start <= max_count:
                    spans[-1][1] = max(end, addr + count) - start
                    continue
            spans.append([addr, count])
        return [(a, n) for a, n in spans]

    def values_from_spans(
        self, names: tuple[str, ...], spans: list[tuple[int, int]], data: list[list[int]]
    ) -> dict[str, float]:
        """Decode ``names`` from the registers read for ``spans`` (same order)."""
        image: dict[int, int] = {}
        for (addr, _count), regs in zip(spans, data, strict=True):
            for i, r in enumerate(regs):
                image[addr + i] = r
        out: dict[str, float] = {}
        for n in names:
            spec = self.spec(n)
            out[n] = self.decode(n, [image[a] for a in range(spec.address,
                                                               spec.address + spec.count)])
        return out

    def write_runs(self, values: Mapping[str, float], last: str) -> list[tuple[int, list[int]]]:
        """(address, registers) writes for ``values``: contiguous registers share one write
        (FC16), and the run holding register ``last`` (the sequence number, which triggers the
        command) is written after every other run."""
        image: dict[int, int] = {}
        for n, v in values.items():
            spec = self.spec(n)
            for i, r in enumerate(self.encode(n, v)):
                image[spec.address + i] = r
        runs: list[tuple[int, list[int]]] = []
        for addr in sorted(image):
            if runs and runs[-1][0] + len(runs[-1][1]) == addr:
                runs[-1][1].append(image[addr])
            else:
                runs.append((addr, [image[addr]]))
        last_addr = self.spec(last).address if last in values else -1
        runs.sort(key=lambda r: r[0] <= last_addr < r[0] + len(r[1]))
        return runs


def encode_value(spec: RegisterSpec, value: float, word_order: WordOrder = "big") -> list[int]:
    """Raw 16-bit registers for engineering ``value`` (raw = value / scale, rounded for ints).

    Raises ValueError if the value does not fit the data type.
    """
    fmt, count = _STRUCT[spec.datatype]
    raw = value / spec.scale
    if spec.datatype == "float32":
        if not math.isfinite(raw) or abs(raw) > 3.4028234e38:
            raise ValueError(f"{value} does not fit a float32")
        data = struct.pack(fmt, raw)
    else:
        if not math.isfinite(raw):
            raise ValueError(f"{value} is not finite")
        try:
            data = struct.pack(fmt, int(round(raw)))
        except struct.error as exc:
            raise ValueError(f"{value} does not fit a {spec.datatype}") from exc
    regs = [int.from_bytes(data[i:i + 2], "big") for i in range(0, 2 * count, 2)]
    if count == 2 and canonical_word_order(word_order) == "little":
        regs.reverse()
    return regs


def decode_value(spec: RegisterSpec, registers: list[int], word_order: WordOrder = "big") -> float:
    """Engineering value (raw x scale) from the raw 16-bit registers."""
    fmt, count = _STRUCT[spec.datatype]
    if len(registers) != count:
        raise ValueError(f"{spec.datatype} needs {count} registers, got {len(registers)}")
    regs = list(registers)
    if count == 2 and canonical_word_order(word_order) == "little":
        regs.reverse()
    data = b"".join(int(r & 0xFFFF).to_bytes(2, "big") for r in regs)
    raw = struct.unpack(fmt, data)[0]
    if spec.datatype == "float32" or spec.scale != 1.0:
        return float(raw) * spec.scale
    return int(raw)


DEFAULT_REGISTER_MAP = RegisterMap()


def register_map_from_config(overrides: Any, path: str = "register_map") -> RegisterMap:
    """The default map with ``overrides`` (a mapping as in the module docstring) applied.

    A register given as a mapping overrides only the keys it names (``{address: 200}`` keeps the
    default type). Unknown keys and bad values raise ConfigError naming the key path.
    """
    if overrides is None:
        return DEFAULT_REGISTER_MAP
    if isinstance(overrides, RegisterMap):
        return overrides
    if not isinstance(overrides, Mapping):
        raise ConfigError(f"{path}: expected a mapping, got {overrides!r}")
    merged: dict[str, Any] = {}
    for f in dataclasses.fields(RegisterMap):
        default = getattr(DEFAULT_REGISTER_MAP, f.name)
        merged[f.name] = dataclasses.asdict(default) if isinstance(default, RegisterSpec) \
            else default
    for key, value in overrides.items():
        if isinstance(merged.get(key), dict) and isinstance(value, Mapping):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return from_mapping(RegisterMap, merged, path)


def joints_from_values(values: Mapping[str, float], prefix: str) -> Joints:
    """Joints from decoded values '<prefix>_x' .. '<prefix>_tilt'."""
    return Joints.from_array(values[f"{prefix}_{axis}"] for axis in AXIS_NAMES)
