"""The config loader names the key path and the reason for every mistake."""

from dataclasses import dataclass, field
from typing import Literal

import pytest

from pivotd.configtools import from_mapping, load_yaml, set_key
from pivotd.errors import ConfigError
from pivotd.kinematics import RobotLimits


@dataclass(frozen=True)
class Inner:
    speed: float = field(default=1.0, metadata={"min": 0.0, "max": 10.0})
    point_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Outer:
    inner: Inner = field(default_factory=Inner)
    mode: Literal["bottom", "centre"] = "bottom"
    table: dict[int, Inner] = field(default_factory=dict)
    name: str | None = None
    count: int = 1


def test_valid_mapping_builds_nested_frozen_dataclasses() -> None:
    cfg = from_mapping(Outer, {"inner": {"speed": 2, "point_mm": [1, 2, 3]}, "table": {1: {}}})
    assert cfg.inner == Inner(2.0, (1.0, 2.0, 3.0))
    assert cfg.table == {1: Inner()}
    assert isinstance(cfg.inner.speed, float)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"inner": {"speed": 20}}, "cfg.inner.speed: 20.0 is above the maximum 10.0"),
        ({"inner": {"speed": -1}}, "cfg.inner.speed: -1.0 is below the minimum 0.0"),
        ({"inner": {"sped": 1}},
         "cfg.inner.sped: unknown key, did you mean 'speed'? (known here: point_mm, speed)"),
        ({"inner": {"colour": 1}}, "cfg.inner.colour: unknown key (known here: point_mm, speed)"),
        ({"mode": "top"}, "cfg.mode: 'top' is not one of ['bottom', 'centre']"),
        ({"inner": {"point_mm": [1, 2]}}, "cfg.inner.point_mm: expected 3 values, got 2"),
        ({"inner": {"speed": "fast"}}, "cfg.inner.speed: expected a number, got 'fast'"),
        ({"count": 1.5}, "cfg.count: expected an integer, got 1.5"),
        ({"count": True}, "cfg.count: expected an integer, got True"),
        ({"table": {1: {"speed": 11}}}, "cfg.table.1.speed: 11.0 is above the maximum 10.0"),
        ({"inner": [1]}, "cfg.inner: expected a mapping, got [1]"),
        ({"inner": {"speed": float("nan")}}, "cfg.inner.speed: expected a finite number, got nan"),
    ],
)
def test_errors_name_the_key_path_and_reason(data: dict, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        from_mapping(Outer, data, "cfg")
    assert str(info.value) == message


def test_joint_limits_must_name_every_axis() -> None:
    with pytest.raises(ConfigError, match=r"^robot.limits.upper.y: required key is missing$"):
        from_mapping(RobotLimits, {"upper": {"x": 1, "z": 1, "azimuth": 1, "tilt": 1}},
                     "robot.limits")
    # a typo is reported as the unknown key, not as a missing one
    with pytest.raises(ConfigError, match=r"^robot.limits.lower.tlit: unknown key"):
        from_mapping(RobotLimits, {"lower": {"tlit": 0}}, "robot.limits")


@pytest.mark.parametrize(("path", "unit"), [
    ("tools.1.tip_radius_mm", "mm"), ("robot.limits.upper.tilt", "deg"),
    ("robot.home.z", "mm"), ("calibration.safety.max_speed_mm_s", "mm/s"),
    ("plc.watchdog_s", "s"), ("keep_in.min_mm[2]", "mm"), ("cameras.x.exposure_us", "us"),
    ("plc.port", ""), ("cameras.x.ppmm", ""), ("calibration.poses", "")])
def test_units_come_from_the_key_names(path: str, unit: str) -> None:
    from pivotd.configtools import unit_of

    assert unit_of(path) == unit


def test_range_errors_say_the_unit() -> None:
    from pivotd.config import default_config_path, load_config

    with pytest.raises(ConfigError) as info:
        load_config(default_config_path(), ["calibration.safety.max_tilt_deg=70"])
    assert str(info.value) == ("calibration.safety.max_tilt_deg: 70.0 deg is above the maximum "
                               "61.0 deg")

    with pytest.raises(ConfigError) as info:
        load_config(default_config_path(), ["tools.1={name: a, nominal_tcp_mm: [0, 0, -120], "
                           "tip_radius_mm: -0.5}"])
    assert str(info.value) == "tools.1.tip_radius_mm: -0.5 mm is below the minimum 0.01 mm"
    with pytest.raises(ConfigError) as info:
        load_config(default_config_path(), ["plc.prot=5021"])
    assert str(info.value).startswith("plc.prot: unknown key, did you mean 'port'? (known ")
    with pytest.raises(ConfigError) as info:
        load_config(default_config_path(), ["sttae_dir=/tmp"])
    assert str(info.value).startswith("sttae_dir: unknown key, did you mean 'state_dir'? ")


def test_set_key_parses_yaml_values() -> None:
    data: dict = {"plc": {"port": 5020}}
    set_key(data, "plc.port", "5021")
    set_key(data, "sim.scene", "scenes/fast.yaml")
    set_key(data, "cell.reference_point_mm", "[1, 2, 3]")
    assert data == {"plc": {"port": 5021}, "sim": {"scene": "scenes/fast.yaml"},
                    "cell": {"reference_point_mm": [1, 2, 3]}}


def test_set_key_inside_a_section_turned_off_turns_it_on_and_a_scalar_is_named() -> None:
    data: dict = {"http": {"port": 8080}}
    set_key(data, "http", "null")
    set_key(data, "http.port", "0")  # the later --set wins: the page is on again, port 0
    assert data == {"http": {"port": 0}}
    with pytest.raises(ConfigError) as info:
        set_key({"plc": {"port": 5020}}, "plc.port.x", "1")
    assert str(info.value) == "--set plc.port.x: plc.port is 5020, not a mapping"


def test_load_yaml_names_the_file_and_line(tmp_path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("plc:\n  port: [1, 2\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: line \d+: not valid YAML"):
        load_yaml(bad)
    # the line that holds the mistake, not the next one (where the parser noticed it)
    cases = {"plc:\n  host: 127.0.0.1\n  port 5020\nrobot:\n  driver: sim\n":
             "line 3: not valid YAML (could not find expected ':')",
             "tools:\n  1: {name: a, tip: \"x}\n":
             "line 2: not valid YAML (found unexpected end of stream)",
             "plc:\n  host: [127.0.0.1\n  port: 5020\n":
             "line 3: not valid YAML (expected ',' or ']', but got ':'; while parsing a flow "
             "sequence at line 2)"}
    for text, message in cases.items():
        bad.write_text(text)
        with pytest.raises(ConfigError) as info:
            load_yaml(bad)
        assert str(info.value) == f"{bad}: {message}"
    with pytest.raises(ConfigError, match=r"missing.yaml: cannot read"):
        load_yaml(tmp_path / "missing.yaml")
