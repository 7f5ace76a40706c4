"""every config mistake is exit 2 and one line naming the key, at check-config AND
at run, before any device is opened or any INFO line is logged; the silent cases are refused.

The run cases are run in process (``main(["run", ...])``): the preflight raises before the
daemon's logging is set up, so a line on stderr other than the error would be a log line.
One subprocess case proves the real exit status that systemd sees.
"""

from __future__ import annotations

import configparser
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pivotd.cli import main

REPO = Path(__file__).resolve().parents[2]
SCENE = REPO / "config" / "scenes" / "fast.yaml"

BASE = f"""\
plc: {{host: 127.0.0.1, port: 0}}
robot: {{driver: sim}}
cameras: {{x: {{driver: sim}}, y: {{driver: sim}}}}
sim: {{scene: {SCENE}}}
tools:
  1: {{name: stylus, nominal_tcp_mm: [0, 0, -120], tip_radius_mm: 0.5}}
state_dir: STATE
"""


@pytest.fixture(autouse=True)
def _never_serve(monkeypatch) -> None:
    """A config that wrongly passes must not start a daemon that serves until killed: the
    service's run answers 99 at once (the preflight happens before it)."""
    from pivotd.daemon.service import Service

    async def refuse(self) -> int:
        return 99

    monkeypatch.setattr(Service, "run", refuse)


def _config(tmp_path: Path, text: str = BASE) -> Path:
    path = tmp_path / "pivotd.yaml"
    path.write_text(text.replace("STATE", str(tmp_path / "state")))
    return path


def _both(capsys, config: Path, sets: list[str]) -> list[tuple[int, list[str]]]:
    """(exit code, stderr lines) of check-config and of run with the same config."""
    out = []
    for argv in (["check-config", str(config)], ["run", "--config", str(config)]):
        args = list(argv)
        for s in sets:
            args += ["--set", s]
        code = main(args)
        captured = capsys.readouterr()
        out.append((code, captured.err.splitlines()))
    return out


LIMITS_INVERTED = ("robot.limits={lower: {x: 5, y: -1, z: -1, azimuth: -1, tilt: -1}, "
                   "upper: {x: 1, y: 1, z: 1, azimuth: 1, tilt: 1}}")


@pytest.mark.parametrize(
    ("sets", "line"),
    [
        (["robot.speed_cap=1"], "robot.speed_cap: unknown key (known here: ack_timeout_s, "
         "heartbeat_timeout_s, lease_s, limits, move_timeout_s, poll_interval_s)"),
        (["cameras.x.exposure=1"], "cameras.x.exposure: unknown key (known here: "
         "grab_timeout_s, view, windows)"),
        (["robot.driver=modbus"], "robot.driver: unknown driver 'modbus' (known: modbus-rtu, "
         "modbus-tcp, sim)"),
        (["cameras.y.driver=pylon"], "cameras.y.driver: unknown driver 'pylon' (known: "
         "basler, folder, genicam, sim)"),
        ([LIMITS_INVERTED], "robot.limits.lower.x: 5 is above upper.x 1 (the joint limits of "
         "x are inverted: lower must be <= upper)"),
        (["robot={driver: modbus-tcp, host: 127.0.0.1, port: 5020}", "plc.port=5020"],
         "robot.port: the robot 127.0.0.1:5020 is the PLC server's own address (plc.host "
         "127.0.0.1, plc.port 5020); give the robot controller's address, or move the PLC "
         "server to another port"),
        (["robot={driver: modbus-tcp, host: localhost, port: 502}", "plc.port=502",
          "plc.host=0.0.0.0", "plc.allow=[127.0.0.1]"],
         "robot.port: the robot localhost:502 is the PLC server's own address (plc.host "
         "0.0.0.0, plc.port 502); give the robot controller's address, or move the PLC server "
         "to another port"),
        (["robot={driver: modbus-rtu, port: /dev/ttyUSB0}", "plc.rtu={port: /dev/ttyUSB0}"],
         "robot.port: the robot's serial device /dev/ttyUSB0 is also plc.rtu.port; the PLC and "
         "the robot need a serial line each"),
        (["robot={driver: modbus-tcp, host: 10.0.0.5, register_map: {word_order: BADC}}"],
         "robot.register_map.word_order: 'BADC' is not one of ['ABCD', 'CDAB', 'big', "
         "'little']"),
    ],
)
def test_config_mistake_is_one_line_and_exit_2_at_check_config_and_run(
        tmp_path: Path, capsys, sets: list[str], line: str) -> None:
    config = _config(tmp_path)
    results = _both(capsys, config, sets)
    assert results == [(2, [f"pivotd check-config: {line}"]), (2, [f"pivotd run: {line}"])]
    assert not (tmp_path / "state").exists()  # nothing was started


def test_unwritable_state_dir_and_report_dir(tmp_path: Path, capsys) -> None:
    config = _config(tmp_path)
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    cases = [
        (f"state_dir={blocker}", f"state_dir: {blocker} exists and is not a directory"),
        (f"report_dir={blocker}/reports",
         f"report_dir: {blocker}/reports does not exist and cannot be created: {blocker} is "
         "not a directory; create it, or point the key at a writable directory"),
    ]
    for setting, line in cases:
        results = _both(capsys, config, [setting])
        assert results == [(2, [f"pivotd check-config: {line}"]), (2, [f"pivotd run: {line}"])]


def test_state_dir_on_a_filesystem_nobody_may_write(tmp_path: Path, capsys) -> None:
    # /proc refuses new entries even for root (os.access would say yes to root)
    results = _both(capsys, _config(tmp_path), ["state_dir=/proc/pivotd-state"])
    for (code, lines), cmd in zip(results, ("check-config", "run"), strict=True):
        assert code == 2 and len(lines) == 1
        assert lines[0] == (
            f"pivotd {cmd}: state_dir: /proc/pivotd-state cannot be created: /proc takes no new "
            "directories (a virtual file system such as /proc or /sys holds only what the kernel "
            "puts there); point the key at a directory on a disk, e.g. /var/lib/pivotd")


def test_writable_dirs_leave_nothing_behind(tmp_path: Path, capsys) -> None:
    config = _config(tmp_path)
    (tmp_path / "state").mkdir()
    assert main(["check-config", str(config)]) == 0
    assert "ok" in capsys.readouterr().out
    assert list((tmp_path / "state").iterdir()) == []
    assert list(tmp_path.iterdir()) == [config, tmp_path / "state"] or \
        sorted(tmp_path.iterdir()) == sorted([config, tmp_path / "state"])


@pytest.mark.parametrize(
    ("tools_yaml", "line"),
    [
        ("tools:\n  1: {name: a}\n  '1': {name: b}\n",
         "tools.1: tool id given twice (as 1 and '1'); keep one"),
        ("tools:\n  1: {name: a}\n  0x1: {name: b}\n",
         "tools.0x1: given twice in CONFIG (lines 6 and 7); the second would silently replace "
         "the first: keep one"),
        ("tools:\n  1: {name: a}\n  2: {name: b}\n  1: {name: c}\n",
         "tools.1: given twice in CONFIG (lines 6 and 8); the second would silently replace "
         "the first: keep one"),
        ("", "tools: required key is missing (the tool table, e.g. tools: {1: {name: stylus, "
         "nominal_tcp_mm: [0, 0, -120], tip_radius_mm: 0.5}})"),
    ],
)
def test_silent_tool_table_cases_are_refused(tmp_path: Path, capsys, tools_yaml: str,
                                             line: str) -> None:
    head = BASE.split("tools:")[0]
    config = _config(tmp_path, head + tools_yaml + "state_dir: STATE\n")
    line = line.replace("CONFIG", str(config))
    assert _both(capsys, config, []) == [(2, [f"pivotd check-config: {line}"]),
                                         (2, [f"pivotd run: {line}"])]


def test_repeated_key_anywhere_names_its_path(tmp_path: Path, capsys) -> None:
    config = _config(tmp_path, BASE + "plc: {port: 5020}\n")
    code = main(["check-config", str(config)])
    assert code == 2
    assert capsys.readouterr().err == (
        f"pivotd check-config: plc: given twice in {config} (lines 1 and 8); the second would "
        "silently replace the first: keep one\n")
    nested = _config(tmp_path, BASE.replace("port: 0}", "port: 0, port: 1}"))
    assert main(["check-config", str(nested)]) == 2
    assert capsys.readouterr().err.startswith("pivotd check-config: plc.port: given twice in ")


@pytest.mark.parametrize("order", ["ABCD", "CDAB", "big", "little"])
def test_word_order_names(tmp_path: Path, capsys, order: str) -> None:
    from pivotd.config import load_config
    from pivotd.devices import open_robot

    config = _config(tmp_path)
    sets = [f"robot={{driver: modbus-tcp, host: 10.0.0.5, register_map: {{word_order: {order},"
            f" actual_x: {{address: 10, datatype: float32, word_order: {order}}}}}}}"]
    assert main(["check-config", str(config), "--set", sets[0]]) == 0
    capsys.readouterr()
    robot = open_robot(load_config(config, sets))
    expected = "little" if order in ("CDAB", "little") else "big"
    assert robot.map.word_order == expected and robot.map.actual_x.word_order == expected
    # 1.5 as float32 is 0x3FC0 0x0000: CDAB puts the low word first
    regs = robot.map.encode("actual_x", 1.5)
    assert regs == ([0, 0x3FC0] if expected == "little" else [0x3FC0, 0])
    assert robot.map.decode("actual_x", regs) == 1.5


def test_run_exit_status_is_2_for_systemd_with_no_log_line(tmp_path: Path) -> None:
    """The real process: exit status 2 (RestartPreventExitStatus=2), one stderr line, and the
    unit really does not restart on it."""
    config = _config(tmp_path)
    proc = subprocess.run(
        [sys.executable, "-m", "pivotd", "run", "--config", str(config),
         "--set", "cameras.x.driver=pylon"],
        capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONWARNINGS": ""})
    assert proc.returncode == 2
    assert proc.stderr == ("pivotd run: cameras.x.driver: unknown driver 'pylon' (known: "
                           "basler, folder, genicam, sim)\n")
    unit = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",),
                                     comment_prefixes=("#",))
    unit.read(REPO / "systemd" / "pivotd.service")
    service = unit["Service"]
    assert service["Restart"] == "on-failure"
    assert proc.returncode in [int(v) for v in service["RestartPreventExitStatus"].split()]
    assert str(proc.returncode) not in service.get("SuccessExitStatus", "").split()


def test_sim_cameras_beside_a_modbus_robot_are_a_warning(tmp_path: Path, capsys) -> None:
    """`robot: modbus-tcp` (e.g. the sim cell's server) with `cameras: sim` passes (a valid
    config) but cannot work: check-config says why, on stderr, exit 0; real cameras: silent."""
    config = _config(tmp_path)
    robot = "robot={driver: modbus-tcp, host: 127.0.0.1, port: 5021}"
    assert main(["check-config", str(config), "--set", robot]) == 0
    captured = capsys.readouterr()
    assert captured.out.startswith("ok\n")
    assert captured.err.splitlines() == [
        f"pivotd check-config: warning: cameras.x, cameras.y: driver sim renders the in-process "
        f"simulated cell ({SCENE}), not the robot of robot.driver modbus-tcp: the images will "
        "not follow its moves (error 305 at the first reorientation); give real cameras, or "
        "folder cameras fed by `pivotd sim-cell --frames-dir DIR` for the simulated cell's "
        "robot"]
    assert main(["check-config", str(config)]) == 0  # all sim: one cell, no warning
    assert capsys.readouterr().err == ""
    frames = tmp_path / "frames"
    (frames / "x").mkdir(parents=True)
    (frames / "y").mkdir()
    folder = (f"cameras={{x: {{driver: folder, folder: {frames}/x}}, "
              f"y: {{driver: folder, folder: {frames}/y}}}}")
    assert main(["check-config", str(config), "--set", robot, "--set", folder]) == 0
    assert capsys.readouterr().err == ""
