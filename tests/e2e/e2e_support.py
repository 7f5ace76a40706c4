"""Processes and helpers for the end-to-end tests: `pivotd sim-cell`, `pivotd run`, mbpoll.

Every process is started in its own session (process group) with its output in files, and
stopped by signalling that group: SIGTERM, then SIGKILL if it has not exited within 15 s. All
listeners are on 127.0.0.1 with port 0 (the process prints or logs the port it bound).
"""

from __future__ import annotations

import asyncio
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Awaitable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import yaml

from pivotd.drivers.sim.scene import load_scene
from pivotd.plc import client as plc
from tests.lean import ONE_PROCESS_KEYS

T = TypeVar("T")

REPO = Path(__file__).resolve().parents[2]
SCENES = Path(__file__).resolve().parent / "scenes"
#: The cross-process scene: the default cell with small frames and a settle time longer than
#: two frame-feeder cycles (see the file).
FEEDER_SCENE = SCENES / "feeder.yaml"
STOP_TIMEOUT_S = 15.0


def run(coro: Awaitable[T], timeout: float = 120.0) -> T:
    """Run one async test body with a hard timeout (s)."""

    async def bounded() -> T:
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


def true_tcp_mm(scene: Path) -> tuple[float, float, float]:
    """The scene's true TCP (flange -> pivot, mm): the truth the daemon never reads."""
    x, y, z = load_scene(scene).tool.true_tcp_mm
    return (float(x), float(y), float(z))


def error_um(tcp: Sequence[float], truth: Sequence[float]) -> float:
    return 1000.0 * sum((a - b) ** 2 for a, b in zip(tcp, truth, strict=True)) ** 0.5


class Proc:
    """A pivotd sub-command in its own process group, output in ``<folder>/<name>.out|err``."""

    def __init__(self, name: str, args: Sequence[str], folder: Path) -> None:
        self.name = name
        self.args = [sys.executable, "-m", "pivotd", *args]
        self.out_path = folder / f"{name}.out"
        self.err_path = folder / f"{name}.err"
        self.proc: subprocess.Popen[bytes] | None = None
        self.extra_env: dict[str, str] = {}  # e.g. PYLON_CAMEMU for the pylon emulator

    def start(self) -> Proc:
        env = dict(os.environ, PYTHONUNBUFFERED="1", **self.extra_env)
        env.pop("NOTIFY_SOCKET", None)
        with open(self.out_path, "ab") as out, open(self.err_path, "ab") as err:
            self.proc = subprocess.Popen(self.args, cwd=REPO, stdout=out, stderr=err,
                                         stdin=subprocess.DEVNULL, env=env,
                                         start_new_session=True)
        return self

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def output(self) -> str:
        return self.out_path.read_text(errors="replace") if self.out_path.exists() else ""

    def log(self) -> str:
        return self.err_path.read_text(errors="replace") if self.err_path.exists() else ""

    def wait_for(self, pattern: str, *, stream: str = "out", timeout: float = 30.0,
                 after: int = 0) -> re.Match[str]:
        """Wait until ``pattern`` appears in stdout ("out") or stderr ("err") after byte
        ``after``; AssertionError with the output if the process exits or time runs out."""
        deadline = time.monotonic() + timeout
        while True:
            text = (self.output() if stream == "out" else self.log())[after:]
            match = re.search(pattern, text)
            if match:
                return match
            if not self.alive() or time.monotonic() > deadline:
                raise AssertionError(
                    f"{self.name}: no {pattern!r} (alive {self.alive()})\n--- stdout\n"
                    f"{self.output()[-3000:]}\n--- stderr\n{self.log()[-3000:]}")
            time.sleep(0.05)

    def signal_group(self, signum: int) -> None:
        if self.proc is None:
            return
        try:
            os.killpg(self.proc.pid, signum)
        except ProcessLookupError:
            pass

    def kill9(self) -> None:
        """SIGKILL the whole process group and reap it."""
        self.signal_group(signal.SIGKILL)
        if self.proc is not None:
            self.proc.wait(timeout=STOP_TIMEOUT_S)

    def stop(self) -> int | None:
        """SIGTERM the group, wait up to 15 s, else SIGKILL; the exit code (None if killed)."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.signal_group(signal.SIGTERM)
            try:
                return self.proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.kill9()
                return None
        # the leader exited: make sure nothing of its group is left behind
        self.signal_group(signal.SIGKILL)
        return self.proc.returncode


class SimCellProc(Proc):
    """`pivotd sim-cell --scene S --robot-port 0 [--frames-dir D]`; ``robot_port`` once ready."""

    def __init__(self, folder: Path, scene: Path, frames: bool = True,
                 name: str = "sim-cell") -> None:
        args = ["sim-cell", "--scene", str(scene), "--robot-host", "127.0.0.1",
                "--robot-port", "0"]
        self.frames_dir = folder / "frames" if frames else None
        if self.frames_dir is not None:
            args += ["--frames-dir", str(self.frames_dir), "--frame-interval", "0"]
        super().__init__(name, args, folder)
        self.scene = scene
        self.robot_port = 0

    def start(self) -> SimCellProc:
        super().start()
        self.wait_for(r"(?m)^ready$", timeout=60.0)
        match = self.wait_for(r"robot modbus-tcp 127\.0\.0\.1:(\d+)")
        self.robot_port = int(match.group(1))
        return self


class DaemonProc(Proc):
    """`pivotd run --config C [--set ...]`; ``plc_port`` once it logged "ready"."""

    def __init__(self, folder: Path, config: Path, overrides: Sequence[str] = (),
                 name: str = "daemon") -> None:
        args = ["run", "--config", str(config)]
        for item in overrides:
            args += ["--set", item]
        super().__init__(name, args, folder)
        self.config = config
        self.plc_port = 0

    def start(self) -> DaemonProc:
        offset = len(self.log())
        super().start()
        match = self.wait_for(r"ready: PLC server on 127\.0\.0\.1:(\d+)", stream="err",
                              timeout=60.0, after=offset)
        self.plc_port = int(match.group(1))
        return self

    def client(self, **kwargs: Any) -> plc.PlcClient:
        return plc.PlcClient("127.0.0.1", self.plc_port, **kwargs)


def write_daemon_config(folder: Path, robot_port: int, *, frames_dir: Path | None,
                        sim_scene: Path | None = None, name: str = "pivotd.yaml",
                        one_process: bool = True) -> Path:
    """A daemon config for the cell of another process: the ``modbus-tcp`` robot at
    127.0.0.1:robot_port; folder cameras on ``frames_dir``/x and /y (fed by sim-cell), or,
    without ``frames_dir``, ``sim`` cameras on the daemon's own cell of ``sim_scene``. PLC
    server on a free port; state and reports in ``folder``/state. ``one_process``: the daemon's
    work on threads (tests/lean.py), False: the default worker processes."""
    cameras: dict[str, Any]
    if frames_dir is not None:
        # settle_s 0: the feeder renames finished files in; wait_for_new: never the same
        # frame twice; only_after_grab: never a frame from before the last move
        cameras = {view: {"driver": "folder", "folder": str(frames_dir / view),
                          "settle_s": 0.0, "wait_for_new": True, "only_after_grab": True,
                          "grab_timeout_s": 5.0}
                   for view in ("x", "y")}
    else:
        cameras = {view: {"driver": "sim"} for view in ("x", "y")}
    config: dict[str, Any] = {
        "plc": {"host": "127.0.0.1", "port": 0},
        "http": {"host": "127.0.0.1", "port": 0},  # the status page on a free port
        "robot": {"driver": "modbus-tcp", "host": "127.0.0.1", "port": robot_port,
                  "timeout_s": 1.0, "reconnect_max_s": 0.5},
        "cameras": cameras,
        "cell": {"reference_point_mm": [0.0, 0.0, 0.0],
                 "cameras": {"x": {"ppmm": 359.774, "image_y_sign": 1},
                             "y": {"ppmm": 359.774, "image_y_sign": 1}}},
        "tools": {1: {"name": "stylus 1 mm", "nominal_tcp_mm": [0.0, 0.0, -120.0],
                      "tip_radius_mm": 0.5},
                  2: {"name": "spare", "nominal_tcp_mm": [0.0, 0.0, -150.0],
                      "tip_radius_mm": 0.5}},
        "state_dir": str(folder / "state"),
        "logging": {"level": "INFO"},
    }
    if frames_dir is None:
        # the daemon's own sim cameras show its own cell's robot at home, not the sim-cell's
        # moving one: the tool check's look at the standoff of a longer tool would see the
        # tip there and stop the job (511); with one tool the approach has no such stop
        config["tools"] = {1: config["tools"][1]}
    if sim_scene is not None:
        config["sim"] = {"scene": str(sim_scene)}
    if one_process:
        config.update(ONE_PROCESS_KEYS)
        config.setdefault("sim", {})["render_processes"] = False
    path = folder / name
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


# --- the robot, seen from the test -----------------------------------------------------------
async def robot_status(port: int, timeout_s: float = 5.0) -> tuple[Any, tuple[float, ...]]:
    """The simulated controller's status and joints through the modbus-tcp driver
    (``timeout_s`` per request: long enough for a controller that answers slowly). Only
    reads: no ownership lease (lease_s 0), the daemon may still hold it."""
    from pivotd.registry import DriverContext, create_driver

    robot = create_driver("robot", "robot", {"driver": "modbus-tcp", "host": "127.0.0.1",
                                             "port": port, "timeout_s": timeout_s,
                                             "lease_s": 0.0},
                          DriverContext(key_path="robot"))
    await robot.connect()
    try:
        status = await robot.status()
        joints = await robot.read_joints()
    finally:
        await robot.close()
    return status, tuple(float(v) for v in joints.as_array())


async def assert_robot_stopped(port: int) -> Any:
    """The robot reports not moving and its joints do not change over 0.3 s; its status."""
    first, joints_a = await robot_status(port)
    await asyncio.sleep(0.3)
    second, joints_b = await robot_status(port)
    assert not first.moving and not second.moving, (first, second)
    assert joints_a == joints_b, (joints_a, joints_b)
    return second


# --- mbpoll -----------------------------------------------------------------------------------
def mbpoll_read(port: int, address: int, count: int, kind: str = "4") -> list[float]:
    """``mbpoll -t KIND -0 -r ADDRESS -c COUNT -1``: the values it prints, in order."""
    args = ["mbpoll", "-m", "tcp", "-p", str(port), "-a", "1", "-t", kind, "-0",
            "-r", str(address), "-c", str(count), "-1", "-o", "2"]
    if kind.endswith(":float"):
        args.insert(args.index("-t"), "-B")
    args.append("127.0.0.1")
    done = subprocess.run(args, capture_output=True, text=True, timeout=10)
    assert done.returncode == 0, done.stdout + done.stderr
    values = [float(m.group(2)) for m in re.finditer(r"^\[(\d+)\]:\s+(\S+)", done.stdout, re.M)]
    assert len(values) == count, done.stdout
    return values


def mbpoll_write(port: int, address: int, values: Sequence[int]) -> subprocess.CompletedProcess:
    """``mbpoll -t 4 -0 -r ADDRESS -1 127.0.0.1 V1 V2 ...``: one FC16 write (FC6 for one)."""
    args = ["mbpoll", "-m", "tcp", "-p", str(port), "-a", "1", "-t", "4", "-0",
            "-r", str(address), "-1", "-o", "2", "127.0.0.1", *[str(v) for v in values]]
    return subprocess.run(args, capture_output=True, text=True, timeout=10)
