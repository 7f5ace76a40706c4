"""Robot driver settings through the registry: defaults, unknown keys and bad values as
ConfigError naming the key path, limits and register-map overrides."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from pivotd.drivers.robot.modbus import ModbusRtuRobot, ModbusTcpRobot
from pivotd.drivers.sim.controller import SimRobotController
from pivotd.drivers.sim.robot_driver import SimRobot
from pivotd.errors import ConfigError
from pivotd.kinematics import DEFAULT_LIMITS
from pivotd.registry import DriverContext, create_driver


@dataclass
class Cell:
    controller: SimRobotController


def test_registry_builds_each_backend_with_defaults() -> None:
    tcp = create_driver("robot", "robot", {"driver": "modbus-tcp", "host": "10.0.0.5"})
    assert isinstance(tcp, ModbusTcpRobot)
    assert (tcp.tcp.port, tcp.settings.device_id, tcp.settings.timeout_s) == (502, 1, 1.0)
    assert tcp.settings.reconnect_max_s == 2.0 and tcp.limits == DEFAULT_LIMITS
    rtu = create_driver("robot", "robot", {"driver": "modbus-rtu", "port": "/dev/ttyUSB0",
                                           "baudrate": 115200, "parity": "E", "stopbits": 2})
    assert isinstance(rtu, ModbusRtuRobot)
    assert (rtu.rtu.baudrate, rtu.rtu.parity, rtu.rtu.stopbits, rtu.rtu.bytesize) == (
        115200, "E", 2, 8)
    controller = SimRobotController()
    sim = create_driver("robot", "robot", {"driver": "sim"},
                        DriverContext(key_path="robot", sim_cell=Cell(controller)))
    assert isinstance(sim, SimRobot) and sim.controller is controller
    assert sim.limits == controller.settings.limits


def test_limits_and_register_map_from_config() -> None:
    robot = ModbusTcpRobot.from_config("robot", {
        "host": "h",
        "limits": {"lower": {"x": -1, "y": -2, "z": -3, "azimuth": -4, "tilt": 0},
                   "upper": {"x": 1, "y": 2, "z": 3, "azimuth": 4, "tilt": 5}},
        "register_map": {"word_order": "little", "seq": {"address": 400}},
    }, DriverContext(key_path="robot"))
    assert robot.limits.upper.tilt == 5 and robot.limits.lower.z == -3
    assert robot.map.word_order == "little" and robot.map.seq.address == 400


@pytest.mark.parametrize(("driver", "settings", "path"), [
    ("modbus-tcp", {"host": "h", "hots": 1}, "robot.hots"),
    ("modbus-tcp", {}, "robot.host"),
    ("modbus-tcp", {"host": "h", "port": 0}, "robot.port"),
    ("modbus-tcp", {"host": "h", "timeout_s": 0}, "robot.timeout_s"),
    ("modbus-tcp", {"host": "h", "reconnect_max_s": 1000}, "robot.reconnect_max_s"),
    ("modbus-tcp", {"host": "h", "reconnect_min_s": 3, "reconnect_max_s": 1},
     "robot.reconnect_max_s"),
    ("modbus-tcp", {"host": "h", "limits": {"upper": {"tilt": -5}}}, "robot.limits.upper"),
    ("sim", {"limits": {"lower": {"x": -5, "y": -5}}}, "robot.limits.lower"),
    ("modbus-tcp", {"host": "h", "limits": {"lower": {"tlit": 0}}}, "robot.limits.lower.tlit"),
    ("modbus-tcp", {"host": "h", "register_map": {"seq": {"adress": 1}}},
     "robot.register_map.seq.adress"),
    ("modbus-rtu", {"port": "/dev/ttyS0", "parity": "X"}, "robot.parity"),
    ("modbus-rtu", {"port": "/dev/ttyS0", "host": "h"}, "robot.host"),
    ("modbus-rtu", {"baudrate": 9600}, "robot.port"),
    ("modbus-rtu", {"port": "/dev/ttyS0", "device_id": 300}, "robot.device_id"),
    ("sim", {"poll_interval_s": 0}, "robot.poll_interval_s"),
    ("sim", {"speed": 1}, "robot.speed"),
])
def test_bad_settings_name_the_key_path(driver: str, settings: dict, path: str) -> None:
    context = DriverContext(key_path="robot", sim_cell=Cell(SimRobotController()))
    with pytest.raises(ConfigError) as info:
        create_driver("robot", "robot", {"driver": driver, **settings}, context)
    assert str(info.value).startswith(path), str(info.value)


def test_sim_driver_without_a_simulated_cell() -> None:
    with pytest.raises(ConfigError) as info:
        create_driver("robot", "robot", {"driver": "sim"}, DriverContext(key_path="robot"))
    assert "robot.driver" in str(info.value) and "sim.scene" in str(info.value)
