"""One master per robot: `pivotd robot move` while `pivotd run` holds the controller.

The daemon under systemd has its state dir ($STATE_DIRECTORY) and an operator's shell another
(~/.local/state/pivotd): the state dir's lock cannot see the other; the host-wide lock keyed
by the controller's endpoint does. Across hosts (no shared lock) the controller's ownership
lease refuses the second master (tests/robot/test_lease.py for the protocol)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from pivotd.cli import main
from pivotd.joints import Joints
from tests.daemon_service.daemon_proc import Daemon
from tests.robot.test_robot_cli import ServedController

pytestmark = pytest.mark.slow

IDLE, RESET = 4, 1


def _robot_args(served: ServedController) -> list[str]:
    return ["--set", "robot.driver=modbus-tcp", "--set", "robot.host=127.0.0.1",
            "--set", f"robot.port={served.port}", "--set", "robot.timeout_s=0.5"]


def test_the_cli_is_refused_while_a_daemon_of_another_state_dir_holds_the_robot(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with ServedController(home=Joints(0, 0, 140)) as served:
        daemon = Daemon(tmp_path, extra=_robot_args(served))
        try:
            daemon.wait_ready()
            daemon.command(RESET, 1)
            daemon.wait_state(IDLE)
            assert served.controller.snapshot().lease_owner != 0  # the daemon's lease
            operator_state = tmp_path / "operator-state"
            args = ["robot", "move", *_robot_args(served), "--set",
                    f"state_dir={operator_state}", "--z", "139"]
            assert main(args) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1, err
            assert err[0].startswith(
                f"pivotd robot: the robot at 127.0.0.1:{served.port} is held by pid "
                f"{daemon.proc.pid} (pivotd run) (lock "), err
            assert err[0].endswith("; stop that daemon first (systemctl stop pivotd, or "
                                   "SIGTERM to its pid), or pause its job with the PLC's Hold "
                                   "command and stop it then")
            assert served.controller.moves_accepted == 0
            # reading needs neither lock nor lease: the daemon keeps its lease
            owner = served.controller.snapshot().lease_owner
            assert main(["robot", "joints", *_robot_args(served), "--set",
                         f"state_dir={operator_state}"]) == 0
            assert capsys.readouterr().out.startswith("robot (modbus-tcp): x=0.0000 mm")
            assert served.controller.snapshot().lease_owner == owner
            rc, _ = daemon.terminate()
            assert rc == 0
            # the daemon gone: its lease released at close (or run out within lease_s)
            deadline = time.monotonic() + 5.0
            while served.controller.snapshot().lease_owner and time.monotonic() < deadline:
                time.sleep(0.02)
            assert served.controller.snapshot().lease_owner == 0
            # the operator's move runs
            assert main([*args, "--speed", "1"]) == 0
            assert served.controller.moves_accepted == 1
        finally:
            daemon.close()


def test_a_master_on_another_host_is_refused_by_the_controllers_lease(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with ServedController(home=Joints(0, 0, 140)) as served:
        # another host's pivotd holds the lease (no lock file of ours knows of it)
        served.controller.write(heartbeat_in=1, lease_token=0xC0FFEE, lease_s=60.0)
        args = ["robot", "move", *_robot_args(served), "--set", f"state_dir={tmp_path}",
                "--z", "139"]
        assert main(args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "robot is owned by another master (token 0x00c0ffee, since " \
            in err[0], err
        assert served.controller.moves_accepted == 0
