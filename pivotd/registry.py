"""Driver registry: drivers are chosen by name from the config and imported lazily.

Modelled on python-can's ``BACKENDS`` table: the table maps a driver name to ``(module, class)``,
and the module is imported only when a device uses it, so a missing optional SDK (pypylon,
harvesters) costs nothing until it is asked for, and then gives one clear line.

Every driver class provides ``from_config(name, settings, context) -> driver`` where
``settings`` is the device's mapping from the config (already validated by the driver's own
``from_config``: unknown keys raise ConfigError naming the key path) and ``context`` is a
:class:`DriverContext`.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from pivotd.errors import CameraDriverMissing, ConfigError, RobotError

BACKENDS: dict[str, dict[str, tuple[str, str]]] = {
    "robot": {
        "modbus-tcp": ("pivotd.drivers.robot.modbus", "ModbusTcpRobot"),
        "modbus-rtu": ("pivotd.drivers.robot.modbus", "ModbusRtuRobot"),
        "sim": ("pivotd.drivers.sim.robot_driver", "SimRobot"),
    },
    "camera": {
        "basler": ("pivotd.drivers.camera.basler", "BaslerCamera"),
        "genicam": ("pivotd.drivers.camera.genicam", "GenicamCamera"),
        "folder": ("pivotd.drivers.camera.folder", "FolderCamera"),
        "sim": ("pivotd.drivers.sim.camera", "SimCamera"),
    },
}

# The pip extra that brings a driver's SDK, for the one-line "install" hint.
EXTRAS: dict[str, str] = {"basler": "basler", "genicam": "genicam"}


@dataclass
class DriverContext:
    """What a driver may need beyond its own settings.

    ``sim_cell`` is the in-process simulated cell shared by the ``sim`` robot and cameras;
    ``key_path`` is where the device's settings sit in the config (for error messages).
    """

    key_path: str = ""
    sim_cell: Any = None
    extra: dict[str, Any] = field(default_factory=dict)


def driver_class(kind: str, driver: str, device: str = "", key_path: str = "") -> type:
    """The class registered for ``driver`` of ``kind`` ("robot" or "camera"), imported lazily.

    ``key_path``: where the device sits in the config (``cameras.x``), for the error line."""
    table = BACKENDS.get(kind)
    if table is None:
        raise ConfigError(f"unknown device kind {kind!r}")
    if driver not in table:
        known = ", ".join(sorted(table))
        where = f"{key_path}.driver" if key_path else f"{kind} {device!r}"
        raise ConfigError(f"{where}: unknown driver {driver!r} (known: {known})")
    module_name, class_name = table[driver]
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        extra = EXTRAS.get(driver)
        hint = f": install pivotd[{extra}]" if extra else f" ({exc})"
        message = f"{kind} {device!r} uses driver {driver!r}{hint}"
        if kind == "camera":
            raise CameraDriverMissing(message) from exc
        raise RobotError(message) from exc
    return getattr(module, class_name)


def create_driver(
    kind: str, name: str, settings: Mapping[str, Any], context: DriverContext | None = None
) -> Any:
    """Build the driver named by ``settings["driver"]`` for device ``name``."""
    ctx = context or DriverContext(key_path=f"{kind}.{name}")
    driver = settings.get("driver")
    if not isinstance(driver, str):
        raise ConfigError(f"{ctx.key_path}.driver: missing or not a string")
    cls = driver_class(kind, driver, name, ctx.key_path)
    rest = {k: v for k, v in settings.items() if k != "driver"}
    return cls.from_config(name, rest, ctx)
