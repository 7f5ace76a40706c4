"""systemd/pivotd.service passes `systemd-analyze verify` with nothing printed.

systemd-analyze comes with the systemd package (.ci/run installs it). verify checks that
ExecStart's binary exists; it resolves it under ``--root``, so the test
builds a small root: the host's unit library (for the targets the unit names), /usr/bin/kill
(ExecReload) and a stand-in /usr/local/bin/pivotd.
"""

from __future__ import annotations

import configparser
import os
import shutil
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
UNIT = REPO / "systemd" / "pivotd.service"
SYSUSERS = REPO / "systemd" / "pivotd.sysusers"

def _unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None,
                                       delimiters=("=",), comment_prefixes=("#",))
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read(UNIT)
    return parser


def _exec_path(unit: configparser.ConfigParser) -> str:
    return unit["Service"]["ExecStart"].split()[0].lstrip("-:+!@")


def _root(tmp_path: Path, exec_path: str) -> Path:
    root = tmp_path / "root"
    lib = root / "usr" / "lib" / "systemd"
    lib.mkdir(parents=True)
    # copy, not link: verify resolves every symlink inside --root
    shutil.copytree("/usr/lib/systemd/system", lib / "system", symlinks=True)
    (root / "usr" / "bin").mkdir(parents=True)
    shutil.copy2(shutil.which("kill") or "/usr/bin/kill", root / "usr" / "bin" / "kill")
    os.symlink("usr/bin", root / "bin")
    binary = root / exec_path.lstrip("/")
    binary.parent.mkdir(parents=True, exist_ok=True)
    binary.write_text("#!/bin/sh\nexit 0\n")
    binary.chmod(0o755)
    (root / "etc" / "systemd" / "system").mkdir(parents=True)
    shutil.copy2(UNIT, root / "etc" / "systemd" / "system" / UNIT.name)
    return root


def test_unit_verifies_with_nothing_printed(tmp_path: Path) -> None:
    root = _root(tmp_path, _exec_path(_unit()))
    proc = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", f"--root={root}", UNIT.name],
        capture_output=True, text=True, timeout=30,
    )
    assert (proc.returncode, proc.stdout, proc.stderr) == (0, "", "")


def test_verify_catches_a_misplaced_key(tmp_path: Path) -> None:
    # the reason for asserting empty output: verify only warns (rc 0) about unknown keys
    root = _root(tmp_path, _exec_path(_unit()))
    unit = root / "etc" / "systemd" / "system" / UNIT.name
    unit.write_text(unit.read_text().replace("[Service]\n", "[Service]\nWatchdogSecs=3s\n"))
    proc = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", f"--root={root}", UNIT.name],
        capture_output=True, text=True, timeout=30,
    )
    assert "Unknown key" in proc.stderr


def test_unit_contract() -> None:
    unit = _unit()
    service = unit["Service"]
    assert service["Type"] == "notify"
    assert service["Restart"] == "on-failure"
    assert "WatchdogSec" in service and service["TimeoutStopSec"] == "15s"
    assert service["User"] == "pivotd" and service["StateDirectory"] == "pivotd"
    assert service["CacheDirectory"] == "pivotd"  # the OPC UA server's namespace 0 shelf
    assert "PrivateDevices" not in service
    assert service["DevicePolicy"] == "closed"
    text = UNIT.read_text()
    for device in ("char-ttyUSB rw", "char-usb_device rw"):
        assert f"DeviceAllow={device}" in text
    assert service["ExecStart"].split()[1:3] == ["run", "--config"]
    assert "u pivotd" in SYSUSERS.read_text()
