"""`pivotd sim-cell` as a subprocess: port 0, printed endpoints, Modbus reads, clean stop."""

from __future__ import annotations

import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import pytest
from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.framer import FramerType

from pivotd.cli import main
from pivotd.drivers.robot.register_map import DEFAULT_REGISTER_MAP, MAP_VERSION, TEST_FLOAT
from pivotd.drivers.sim.feeder import DEFAULT_FILENAME
from pivotd.errors import CliError
from pivotd.resources import resolve_scene, scenes_dir, shipped_scene_names

ROOT = Path(__file__).resolve().parents[2]
FAST = ROOT / "config" / "scenes" / "fast.yaml"


class Running:
    """A `pivotd sim-cell` child process whose stdout lines are read by a thread."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "pivotd", "sim-cell", *args], cwd=ROOT,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def until(self, prefix: str, timeout_s: float = 60.0) -> str:
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self.proc.poll() is not None and self.lines.empty():
                err = self.proc.stderr.read() if self.proc.poll() is not None else ""
                raise AssertionError(f"no line {prefix!r}; got {self.seen}; stderr {err}")
            try:
                line = self.lines.get(timeout=min(remaining, 0.5))
            except queue.Empty:
                continue
            self.seen.append(line)
            if line.startswith(prefix):
                return line

    def stop(self, signum: int = signal.SIGTERM) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signum)
        try:
            return self.proc.wait(timeout=30)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()


def read_status(client: ModbusTcpClient | ModbusSerialClient) -> tuple[int, float, float]:
    m = DEFAULT_REGISTER_MAP
    rr = client.read_holding_registers(0, count=20, device_id=1)
    assert not rr.isError(), rr
    regs = rr.registers
    z = m.spec("actual_z").address
    t = m.spec("test_float").address
    return (regs[0], m.decode("test_float", regs[t:t + 2]), m.decode("actual_z", regs[z:z + 2]))


@pytest.mark.slow
def test_sim_cell_serves_modbus_tcp_on_a_free_port_and_stops_on_sigterm(tmp_path: Path) -> None:
    run = Running("--scene", str(FAST), "--robot-port", "0", "--frames-dir", str(tmp_path))
    try:
        assert run.until("scene ").startswith(f"scene {FAST} seed 7 time_scale 20")
        assert run.until("truth ") == "truth tool 1 true_tcp_mm 0.2300 -0.1700 -120.6200"
        robot = run.until("robot ")
        kind, where = robot.split()[1:3]
        assert kind == "modbus-tcp"
        host, port = where.rsplit(":", 1)
        assert host == "127.0.0.1" and int(port) > 0
        frames = [run.until("frames x"), run.until("frames y")]
        assert frames == [f"frames x {tmp_path / 'x'}", f"frames y {tmp_path / 'y'}"]
        run.until("ready")
        client = ModbusTcpClient(host, port=int(port), timeout=5)
        assert client.connect()
        try:
            version, test_float, z = read_status(client)
        finally:
            client.close()
        assert version == MAP_VERSION and test_float == TEST_FLOAT
        assert z == pytest.approx(120.0, abs=1e-3)  # the scene's home
        image = cv2.imread(str(tmp_path / "x" / DEFAULT_FILENAME), cv2.IMREAD_UNCHANGED)
        assert image is not None and image.shape == (2048, 2448) and image.dtype.name == "uint8"
        assert image.min() < 60 < 150 < image.max()  # the tool on the backlight
        assert run.stop(signal.SIGTERM) == 0
        stopped = run.until("stopped")
        simulated_s = float(stopped.split()[2])
        assert simulated_s > 0 and stopped.endswith("on the simulated clock (time_scale 20)")
    finally:
        run.stop(signal.SIGKILL)


@pytest.mark.slow
def test_sim_cell_sigint_without_frames() -> None:
    run = Running("--scene", str(FAST), "--robot-port", "0")
    try:
        run.until("ready")
        assert not any(line.startswith("frames") for line in run.seen)
        assert run.stop(signal.SIGINT) == 0
    finally:
        run.stop(signal.SIGKILL)


@pytest.mark.slow
def test_sim_cell_serves_modbus_rtu_through_a_socat_pty_pair(tmp_path: Path) -> None:
    socat_bin = shutil.which("socat")
    assert socat_bin, "socat is needed (.ci/run installs it)"
    a, b = tmp_path / "robot", tmp_path / "client"
    socat = subprocess.Popen([socat_bin, f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
                             stderr=subprocess.DEVNULL)
    run = None
    try:
        deadline = time.monotonic() + 10
        while not (a.exists() and b.exists()):
            assert time.monotonic() < deadline, "socat made no pty pair"
            time.sleep(0.05)
        run = Running("--scene", str(FAST), "--robot-serial", str(a), "--robot-baudrate", "38400")
        assert run.until("robot ") == f"robot modbus-rtu {a} 38400 N81 unit 1"
        run.until("ready")
        client = ModbusSerialClient(str(b), framer=FramerType.RTU, baudrate=38400, timeout=2)
        assert client.connect()
        try:
            version, test_float, z = read_status(client)
        finally:
            client.close()
        assert version == MAP_VERSION and test_float == TEST_FLOAT
        assert z == pytest.approx(120.0, abs=1e-3)
        assert run.stop() == 0
    finally:
        if run is not None:
            run.stop(signal.SIGKILL)
        socat.terminate()
        socat.wait(timeout=10)


def test_bad_arguments_exit_2_with_one_line(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("tool:\n  tip_radius_mm: 7\n")
    assert main(["sim-cell", "--scene", str(bad), "--robot-port", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"pivotd sim-cell: {bad}: tool.tip_radius_mm: 7.0 mm is above the maximum "
                   "5.0 mm"]
    assert main(["sim-cell", "--scene", str(FAST), "--robot-serial", "/dev/null",
                 "--robot-port", "1"]) == 2
    assert "exclude each other" in capsys.readouterr().err
    assert main(["sim-cell", "--scene", str(tmp_path / "missing.yaml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"pivotd sim-cell: --scene {tmp_path / 'missing.yaml'}: no such file, and "
                   f"not a shipped scene (shipped: {', '.join(shipped_scene_names())}, in "
                   f"{scenes_dir()})"]
    assert main(["sim-cell", "--scene", "fats"]) == 2
    assert "--scene fats: no such file, and not a shipped scene (shipped: camera-faults, " \
        "coarse-robot, cone," in capsys.readouterr().err


def test_scene_names_mean_the_shipped_scenes(tmp_path: Path, monkeypatch) -> None:
    """``--scene fast`` (or ``fast.yaml``, or the README's ``config/scenes/fast.yaml`` from a
    directory without that file, as from an installed wheel) is the shipped scene; no
    ``--scene`` is the default scene; an existing file wins over a shipped name."""
    monkeypatch.chdir(tmp_path)
    shipped = ROOT / "config" / "scenes"
    assert resolve_scene(None) == shipped / "default.yaml"
    assert resolve_scene("fast") == shipped / "fast.yaml"
    assert resolve_scene("fast.yaml") == shipped / "fast.yaml"
    assert resolve_scene("config/scenes/needle.yaml") == shipped / "needle.yaml"
    (tmp_path / "fast.yaml").write_text("seed: 3\n")
    assert resolve_scene("fast.yaml") == tmp_path / "fast.yaml"
    assert resolve_scene("fast") == shipped / "fast.yaml"
    with pytest.raises(CliError, match="^--scene other/fast.yaml: no such file"):
        resolve_scene("other/fast.yaml")  # a folder that is not scenes/: not a name


@pytest.mark.slow
def test_sim_cell_by_scene_name_outside_the_checkout(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "pivotd", "sim-cell", "--scene", "fast", "--robot-port", "0"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)})
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline().strip()
        assert first.startswith(f"scene {FAST} seed 7 "), first + proc.stderr.read()
        while (line := proc.stdout.readline()) and line.strip() != "ready":
            pass  # SIGTERM is handled once it serves
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
