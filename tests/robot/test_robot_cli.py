"""`pivotd robot status|joints|move` against the simulated controller served on loopback (in a
background thread with its own event loop), and its one-line errors."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator
from typing import Any

import pytest

from pivotd.cli import main
from pivotd.drivers.sim.clock import SimClock
from pivotd.drivers.sim.controller import SimRobotController
from pivotd.drivers.sim.robot_server import start_tcp
from pivotd.joints import Joints

from .robot_support import controller_settings


class ServedController:
    """A controller served over Modbus TCP from a thread (the CLI runs its own asyncio loop)."""

    def __init__(self, home: Joints = Joints(1, 2, 3, 4, 5)) -> None:
        self.controller = SimRobotController(controller_settings(home=home), SimClock(50.0))
        self.loop = asyncio.new_event_loop()
        self.ready = threading.Event()
        self.port = 0
        import tempfile

        self._state = tempfile.TemporaryDirectory(prefix="pivotd-robot-cli-")
        self.state_dir = self._state.name
        self._stop: asyncio.Event | None = None
        self.thread = threading.Thread(target=self._main, daemon=True)

    def _main(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_until_complete(self._serve())

    async def _serve(self) -> None:
        endpoint = await start_tcp(self.controller, "127.0.0.1", 0)
        self.port = endpoint.port
        self._stop = asyncio.Event()
        self.ready.set()
        await self._stop.wait()
        await endpoint.stop()

    def __enter__(self) -> ServedController:
        self.thread.start()
        assert self.ready.wait(10)
        return self

    def __exit__(self, *exc: Any) -> None:
        assert self._stop is not None
        self.loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(10)
        self.loop.close()

    def args(self) -> list[str]:
        # a state dir of its own: `robot move` takes the robot lock there
        return ["--set", "robot.driver=modbus-tcp", "--set", "robot.host=127.0.0.1",
                "--set", f"robot.port={self.port}", "--set", "robot.timeout_s=0.5",
                "--set", f"state_dir={self.state_dir}"]


@pytest.fixture
def served() -> Iterator[ServedController]:
    with ServedController() as s:
        yield s


def test_status_joints_move(served: ServedController, capsys: pytest.CaptureFixture[str]
                            ) -> None:
    assert main(["robot", "status", *served.args()]) == 0
    out = capsys.readouterr().out
    assert out.startswith("robot (modbus-tcp): connected; ready in-position; fault code 0")
    assert main(["robot", "joints", *served.args()]) == 0
    out = capsys.readouterr().out
    assert "x=1.0000 mm, y=2.0000 mm, z=3.0000 mm, azimuth=4.0000 deg, tilt=5.0000 deg" in out
    assert main(["robot", "move", *served.args(), "--x", "10", "--tilt", "20", "--speed",
                 "1"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("robot (modbus-tcp): moved to x=10.00")
    true = served.controller.true_joints
    assert true.x == pytest.approx(10, abs=0.006) and true.y == pytest.approx(2, abs=0.006)
    assert true.tilt == pytest.approx(20, abs=0.006)
    assert served.controller.moves_accepted == 1


def test_move_outside_limits_is_one_error_line_and_nothing_written(
        served: ServedController, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["robot", "move", *served.args(), "--tilt", "75"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["pivotd robot: manual move refused, joint limit: tilt 75.0000 deg is above "
                   "the upper limit "
                   "61.0000 deg"]
    assert served.controller.writes_received == 0


def test_usage_errors(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["robot", "move", "--speed", "0.5"]) == 2
    assert "give at least one of --x" in capsys.readouterr().err
    assert main(["robot", "move", "--x", "1", "--speed", "0"]) == 2
    assert "--speed 0: expected 0 < speed <= 1" in capsys.readouterr().err
    assert main(["robot", "status", "--set", "robot.driver=modbus-tcp",
                 "--set", "robot.hots=1"]) == 2
    err = capsys.readouterr().err
    assert "robot.hots: unknown key" in err and len(err.strip().splitlines()) == 1


def test_unreachable_controller_is_one_error_line(capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert main(["robot", "joints", "--set", "robot.driver=modbus-tcp",
                 "--set", "robot.host=127.0.0.1", "--set", f"robot.port={port}",
                 "--set", "robot.timeout_s=0.3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"pivotd robot: robot 'robot': cannot connect to 127.0.0.1:{port}: check "
                   "that the controller is on and reachable and that robot.host and robot.port "
                   "are right"]


def test_unreachable_controller_is_one_line_from_the_real_command() -> None:
    """As an integrator runs it: a subprocess, so pymodbus' own log lines would show too."""
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    done = subprocess.run(
        [sys.executable, "-m", "pivotd", "robot", "joints", "--set", "robot.driver=modbus-tcp",
         "--set", "robot.host=127.0.0.1", "--set", f"robot.port={port}",
         "--set", "robot.timeout_s=0.3"],
        capture_output=True, text=True, timeout=60,
    )
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert f"cannot connect to 127.0.0.1:{port}: check that the controller" in lines[0]
    assert "next attempt" not in lines[0] and "lost" not in lines[0]


def test_a_move_to_where_the_robot_is_is_a_no_op_line(
        served: ServedController, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["robot", "move", *served.args(), "--x", "1", "--y", "2.0"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out == ["robot (modbus-tcp): already at x=1.0000 mm, y=2.0000 mm, z=3.0000 mm, "
                   "azimuth=4.0000 deg, tilt=5.0000 deg; nothing to move"]
    assert served.controller.moves_accepted == 0


@pytest.mark.parametrize(("options", "line"), [
    (["--x", "-1e308"], "pivotd robot: manual move refused, joint limit: x -1e+308 mm is "
                        "below the lower limit"),
    (["--x", "1e308"], "pivotd robot: manual move refused, joint limit: x 1e+308 mm is "
                       "above the upper limit"),
    (["--x", "-inf"], "pivotd robot: manual move target: x=-inf is not a finite number"),
    (["--z", "-1e309"], "pivotd robot: manual move target: z=-inf is not a finite number"),
    (["--tilt", "-1e-3", "--timeout", "-5e1"], "pivotd robot: --timeout -50: expected 0 < S"),
    (["--x", "1", "--speed", "-1e-1"], "pivotd robot: --speed -0.1: expected 0 < speed <= 1"),
])
def test_negative_and_huge_numbers_reach_the_command_and_are_refused_in_one_line(
        served: ServedController, capsys: pytest.CaptureFixture[str], options: list[str],
        line: str) -> None:
    assert main(["robot", "move", *served.args(), *options]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(line), err
    assert served.controller.moves_accepted == 0


def test_a_negative_number_in_exponent_form_is_a_move(
        served: ServedController, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["robot", "move", *served.args(), "--x", "-1.5e1", "--z", "1.2e2",
                 "--speed", "1"]) == 0
    assert capsys.readouterr().out.startswith("robot (modbus-tcp): moved to x=-15.00")
    assert served.controller.true_joints.x == pytest.approx(-15.0, abs=0.006)


#: tools 1 (TCP z 120 mm) and 2 (60 mm) in the table
TWO_TOOLS = ["--set", "tools={1: {nominal_tcp_mm: [0, 0, -120], tip_radius_mm: 0.5}, "
             "2: {nominal_tcp_mm: [0, 0, -60], tip_radius_mm: 0.5}}"]


def test_a_move_checks_every_tool_of_the_table_until_one_is_confirmed(
        capsys: pytest.CaptureFixture[str]) -> None:
    with ServedController(home=Joints(0, 0, 140)) as served:
        # --tool 2 --z 61: tool 2's tip 1 mm above the reference point; tool 1, if it is the
        # one mounted, 59 mm below: refused, nothing sent
        assert main(["robot", "move", *served.args(), *TWO_TOOLS, "--tool", "2",
                     "--z", "61"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1
        assert err[0].startswith("pivotd robot: manual move refused as if tool 1 were mounted "
                                 "(the mounted tool is not confirmed yet): the tip would leave "
                                 "safety.keep_in"), err
        assert err[0].endswith("once `pivotd camera grab` shows tool 2 mounted, give --tool 2 "
                               "--confirmed")
        assert served.controller.moves_accepted == 0
        assert main(["robot", "move", *served.args(), *TWO_TOOLS, "--tool", "2", "--confirmed",
                     "--z", "61", "--speed", "1"]) == 0
        assert capsys.readouterr().out.startswith("robot (modbus-tcp): moved to x=0.0000 mm")
        assert served.controller.true_joints.z == pytest.approx(61.0, abs=0.006)
        assert served.controller.moves_accepted == 1
    assert main(["robot", "move", "--confirmed", "--z", "61"]) == 2
    assert "--confirmed: give --tool N, the tool seen mounted" in capsys.readouterr().err
