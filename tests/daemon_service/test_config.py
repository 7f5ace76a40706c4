"""Config validation: exact messages with key paths, --set overrides, every shipped config."""

from __future__ import annotations

from pathlib import Path

import pytest

from pivotd.cli import main
from pivotd.config import (
    PivotdConfig,
    config_from_mapping,
    default_config_path,
    load_config,
)
from pivotd.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]
EXAMPLES = sorted((REPO / "config" / "examples").glob("*.yaml"))
REAL_DEVICES = {
    "robot": {"driver": "modbus-tcp", "host": "127.0.0.1"},
    "cameras": {"x": {"driver": "folder"}, "y": {"driver": "folder"}},
    "tools": {1: {"name": "stylus"}},
}


def _with_devices(data: dict) -> dict:
    out = dict(REAL_DEVICES)
    out.update(data)
    return out


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"plc": {"port": 70000}}, "plc.port: 70000 is above the maximum 65535"),
        ({"plc": {"port": "x"}}, "plc.port: expected an integer, got 'x'"),
        ({"plc": {"allow": ["10.0.0.1", "10.0.0.300"]}},
         "plc.allow[1]: '10.0.0.300' is not an IP address or network"),
        ({"plc": {"bogus": 1}},
         "plc.bogus: unknown key (known here: allow, device_id, frame_timeout_s, host, "
         "idle_timeout_s, max_connections, max_connections_per_address, plain_tcp, port, rtu, "
         "tls, unit_ids, watchdog_s)"),
        ({"plc": {"watchdog_s": 0}}, "plc.watchdog_s: 0.0 s is below the minimum 0.05 s"),
        ({"plc": {"rtu": {"port": "/dev/ttyUSB0", "parity": "X"}}},
         "plc.rtu.parity: 'X' is not one of ['N', 'E', 'O']"),
        ({"plc": {"rtu": {"baudrate": 9600}}}, "plc.rtu.port: required key is missing"),
        ({"robot": {"host": "h"}}, "robot.driver: required key is missing"),
        ({"cameras": {"x": {"driver": "basler"}}}, "cameras.y: required key is missing"),
        ({"cameras": {"x": {"driver": "sim"}, "y": {"driver": "sim"}, "z": {"driver": "sim"}}},
         "cameras.z: unknown camera (known here: x, y)"),
        ({"tools": {"one": {}}}, "tools.one: tool id must be an integer 1..65535"),
        ({"tools": {0: {}}}, "tools.0: tool id must be an integer 1..65535"),
        ({"tools": {1: {"nominal_tcp_mm": [0, 0]}}},
         "tools.1.nominal_tcp_mm: expected 3 values, got 2"),
        ({"tools": {1: {"tip_radius_mm": 0}}},
         "tools.1.tip_radius_mm: 0.0 mm is below the minimum 0.01 mm"),
        ({"tools": {1: {"tip_roundness_mm": -0.01}}},
         "tools.1.tip_roundness_mm: -0.01 mm is below the minimum 0.0 mm"),
        ({"cell": {"cameras": {"y": {"image_y_sign": 0}}}},
         "cell.cameras.y.image_y_sign: 0 is not one of [1, -1]"),
        ({"cell": {"reference_point_mm": [0, 0, "a"]}},
         "cell.reference_point_mm[2]: expected a number, got 'a'"),
        ({"logging": {"level": "LOUD"}},
         "logging.level: 'LOUD' is not one of ['DEBUG', 'INFO', 'WARNING', 'ERROR']"),
        ({"sttae_dir": "/tmp"}, "sttae_dir: unknown key, did you mean 'state_dir'? (known "
         "here: calibration, cameras, cell, http, logging, mqtt, opcua, plc, report_dir, "
         "reports, robot, sim, state_dir, tools, vision, worker_processes)"),
        ({"worker_processes": "yes"},
         "worker_processes: expected true or false, got 'yes'"),
        ({"state_dir": "$PIVOTD_TEST_UNSET_VAR/x"},
         "state_dir: environment variable PIVOTD_TEST_UNSET_VAR is not set"),
        ({"robot": {"driver": "sim"}}, "sim.scene: required when a driver is sim"),
        ({"sim": {"scene": "x.yaml", "seed": 1}},
         "sim.seed: unknown key, did you mean 'scene'? (known here: render_processes, scene)"),
        ({"cell": {"cameras": {"y": {"image_y_sign": -1}}}, "vision": {"y_image_y_sign": 1}},
         "vision.y_image_y_sign: 1 disagrees with cell.cameras.y.image_y_sign -1 "
         "(set it in cell.cameras only)"),
    ],
)
def test_bad_values_name_the_key_path(data: dict, message: str) -> None:
    with pytest.raises(ConfigError) as err:
        config_from_mapping(_with_devices(data), REPO / "config" / "x.yaml")
    assert str(err.value) == message


def test_paths_resolve_relative_to_the_config_file(tmp_path: Path, monkeypatch) -> None:
    (tmp_path / "scenes").mkdir()
    (tmp_path / "scenes" / "s.yaml").write_text("{}\n")
    monkeypatch.setenv("PIVOTD_TEST_BASE", str(tmp_path / "abs"))
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text(
        "robot: {driver: sim}\ncameras: {x: {driver: sim}, y: {driver: folder}}\n"
        "sim: {scene: scenes/s.yaml}\nstate_dir: st\nreport_dir: $PIVOTD_TEST_BASE/rep\n"
        "tools: {1: {name: a}}\n"
    )
    cfg = load_config(cfg_file)
    assert cfg.sim.scene == tmp_path / "scenes" / "s.yaml"
    assert cfg.state_dir == tmp_path / "st"
    assert cfg.report_dir == tmp_path / "abs" / "rep"
    assert cfg.source == cfg_file
    assert cfg.uses_sim()


def test_vision_and_calibration_sections_are_validated_by_their_owners() -> None:
    from pivotd.procedure.config import ProcedureConfig
    from pivotd.vision.config import VisionConfig

    cfg = config_from_mapping(_with_devices({
        "cell": {"cameras": {"x": {"image_y_sign": -1}}},
        "calibration": {"poses": 10}, "vision": {"blur_ksize": 7}}))
    assert isinstance(cfg.vision, VisionConfig) and isinstance(cfg.calibration, ProcedureConfig)
    assert (cfg.vision.x_image_y_sign, cfg.vision.y_image_y_sign) == (-1, 1)
    assert cfg.vision.blur_ksize == 7 and cfg.calibration.poses == 10
    with pytest.raises(ConfigError) as err:
        config_from_mapping(_with_devices({"calibration": {"posses": 10}}))
    assert str(err.value).startswith("calibration.posses: unknown key")


def test_missing_scene_file_is_named(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("sim: {scene: nope.yaml}\n")
    with pytest.raises(ConfigError) as err:
        load_config(f)
    assert str(err.value) == f"sim.scene: {tmp_path / 'nope.yaml'}: no such file"


def test_defaults_and_overrides(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "var"))
    f = tmp_path / "c.yaml"
    f.write_text("robot: {driver: modbus-tcp}\n"
                 "cameras: {x: {driver: folder}, y: {driver: folder}}\n"
                 "tools:\n  1: {name: a}\n")
    cfg = load_config(f, ["plc.port=1502", "plc.allow=[127.0.0.1, 10.1.0.0/16]",
                          "tools.1.name=stylus", "tools.2.nominal_tcp_mm=[0, 0, -90]",
                          "robot.host=10.0.0.2"])
    assert cfg.plc.host == "127.0.0.1"
    assert cfg.plc.port == 1502
    assert cfg.plc.allow == ("127.0.0.1", "10.1.0.0/16")
    assert cfg.plc.watchdog_s is None
    assert cfg.tools[1].name == "stylus"
    assert cfg.tools[1].nominal_tcp_mm == (0.0, 0.0, -120.0)
    assert cfg.tools[1].tip_roundness_mm is None  # not given: the bound assumes a round tip
    assert cfg.tools[2].nominal_tcp_mm == (0.0, 0.0, -90.0)
    assert cfg.robot == {"driver": "modbus-tcp", "host": "10.0.0.2"}
    assert cfg.state_dir == tmp_path / "var"
    assert cfg.report_dir == tmp_path / "var" / "reports"
    with pytest.raises(ConfigError) as err:
        load_config(f, ["plc.port"])
    assert str(err.value) == "--set plc.port: expected key.path=value"
    with pytest.raises(ConfigError) as err:
        load_config(f, ["plc.port=99999"])
    assert str(err.value) == "plc.port: 99999 is above the maximum 65535"
    with pytest.raises(ConfigError) as err:
        cfg.tool(7)
    assert str(err.value) == "tools.7: no such tool (known: 1, 2)"


def test_bad_yaml_names_the_file_and_line(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("plc:\n  port: [1,\n")
    with pytest.raises(ConfigError) as err:
        load_config(f)
    assert str(err.value).startswith(f"{f}: line ")


def test_embedded_default_is_the_simulated_cell() -> None:
    cfg = load_config(default_config_path())
    assert isinstance(cfg, PivotdConfig)
    assert cfg.robot["driver"] == "sim"
    assert {n: c["driver"] for n, c in cfg.cameras.items()} == {"x": "sim", "y": "sim"}
    assert cfg.sim.scene == REPO / "config" / "scenes" / "default.yaml"
    assert (cfg.plc.host, cfg.plc.port) == ("127.0.0.1", 5020)
    assert cfg.tools[1].nominal_tcp_mm == (0.0, 0.0, -120.0)


@pytest.mark.parametrize("path", [default_config_path(), *EXAMPLES], ids=lambda p: p.name)
def test_check_config_passes_on_every_shipped_config(path: Path, capsys, tmp_path) -> None:
    # the examples' /var/lib/pivotd is writable only for root or the service's user: that is
    # the machine's business, checked separately (tests/config), not the file's
    assert main(["check-config", str(path), "--set", f"state_dir={tmp_path}",
                 "--set", f"report_dir={tmp_path / 'reports'}"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "ok"
    assert any(line.strip().startswith("plc: modbus tcp") for line in out)


def test_check_config_without_a_file_checks_the_embedded_default(capsys) -> None:
    assert main(["check-config"]) == 0
    assert f"config: {default_config_path()}" in capsys.readouterr().out


def test_examples_exist() -> None:
    assert {p.name for p in EXAMPLES} >= {"basler-modbus-tcp.yaml", "genicam-modbus-rtu.yaml"}


def test_check_config_reports_one_line_and_exit_2(capsys) -> None:
    rc = main(["check-config", str(default_config_path()), "--set", "plc.port=-1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err == ["pivotd check-config: plc.port: -1 is below the minimum 0"]
