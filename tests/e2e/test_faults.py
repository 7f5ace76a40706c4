"""Faults of the simulated cell, through the daemon, seen by the PLC.

Each case: a scene with one fault class armed, `pivotd sim-cell` serving its robot controller
on Modbus TCP and `pivotd run` with the modbus-tcp robot driver. The cameras here are the
daemon's own ``sim`` cameras on the same scene (a camera fault is counted per grab only by the
camera that delivers it, and the frame feeder cannot express timeouts): the fault strikes at
the first reorientation (the robot's move 2, the cameras' grab 2), before any image of a moved
tool is needed. Every case must end in Aborted (9) with the fault's ERROR_CODE and RESULT_CODE,
DONE_SEQ = the Start's CMD_SEQ, the robot not moving, and Clear + Reset must bring the daemon
back to Idle (4).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from pivotd.plc import client as plc

from .e2e_support import (
    DaemonProc,
    Proc,
    SimCellProc,
    assert_robot_stopped,
    run,
    write_daemon_config,
)

pytestmark = pytest.mark.slow

BASE_SCENE: dict[str, Any] = {
    "seed": 11,
    "time_scale": 20.0,
    "robot": {"home": {"x": 0.0, "y": 0.0, "z": 120.0, "azimuth": 0.0, "tilt": 0.0}},
    "tool": {"true_tcp_mm": [0.1, -0.1, -120.2]},
    "cameras": {view: {"width_px": 1024, "height_px": 1024} for view in ("x", "y")},
}

# The daemon's own sim cameras show the scene's robot at home, not the sim-cell's moving one:
# from the first reorientation of the tool axis (pose 2, tilt 45 deg) on, the image-follows-
# the-motion check (305) would refuse them. Cases whose fault is seen only in the images of
# such a pose (tool out of view at grab 2) or strikes later run without that check.
FOLLOWS_NOT = "calibration.motion_check.enabled=false"

# (case, robot.faults, camera_faults, extra daemon --set, expected error code)
CASES: list[tuple[str, dict[str, Any], list[dict[str, Any]], list[str], int]] = [
    ("robot-fault", {"fault_during_move": 2, "fault_code": 31}, [], [], 203),
    ("e-stop", {"estop_during_move": 2}, [], [], 204),
    ("connection-drop", {"drop_connection_after_requests": 40}, [], [FOLLOWS_NOT], 201),
    ("move-never-in-position", {"stall_move": 2}, [], ["calibration.move_timeout_s=2"], 202),
    # every FC16 answered with an exception: without the ownership lease (lease_s 0, as a
    # map-1.1 controller), whose write at connect would already fail the start
    ("modbus-exception", {"exception_code": 4, "exception_function": 16,
                          "exception_after_requests": 0, "exception_count": 0}, [],
     ["robot.lease_s=0"], 205),
    ("slow-answers", {"slow_response_s": 3.0, "slow_after_requests": 40, "slow_count": 3},
     [], [FOLLOWS_NOT], 202),
    ("camera-timeout", {}, [{"kind": "timeout", "camera": "y", "from_grab": 2, "grabs": 1}],
     [], 302),
    ("camera-lost", {}, [{"kind": "disconnect", "camera": "x", "from_grab": 2, "grabs": 1}],
     [], 301),
    ("camera-slow", {}, [{"kind": "slow", "camera": "x", "from_grab": 2, "grabs": 1,
                          "delay_s": 5.0}], [], 302),
    ("bad-frame", {}, [{"kind": "blank", "camera": "x", "from_grab": 2, "grabs": 1}], [], 303),
    ("saturated-frame", {}, [{"kind": "saturated", "camera": "y", "from_grab": 2, "grabs": 1}],
     [], 303),
    ("half-exposed-frame", {}, [{"kind": "half_exposed", "camera": "x", "from_grab": 2,
                                 "grabs": 1}], [], 303),
    ("tool-out-of-view", {}, [{"kind": "out_of_view", "camera": "y", "from_grab": 2,
                               "grabs": 1}], [FOLLOWS_NOT], 401),
]


@pytest.fixture
def processes() -> Iterator[list[Proc]]:
    """Processes a test starts; all stopped (process groups) when it ends."""
    procs: list[Proc] = []
    yield procs
    for proc in reversed(procs):
        proc.stop()


def _scene(folder: Path, faults: dict[str, Any], camera_faults: list[dict[str, Any]]) -> Path:
    scene = yaml.safe_load(yaml.safe_dump(BASE_SCENE))
    scene["robot"]["faults"] = faults
    scene["camera_faults"] = camera_faults
    path = folder / "scene.yaml"
    path.write_text(yaml.safe_dump(scene, sort_keys=False))
    return path


@pytest.mark.parametrize(("case", "faults", "camera_faults", "overrides", "code"), CASES,
                         ids=[c[0] for c in CASES])
def test_fault_ends_in_aborted_with_its_error_code(
        tmp_path: Path, processes: list[Proc], case: str, faults: dict[str, Any],
        camera_faults: list[dict[str, Any]], overrides: list[str], code: int) -> None:
    scene = _scene(tmp_path, faults, camera_faults)
    sim = SimCellProc(tmp_path, scene, frames=False)
    processes.append(sim)
    sim.start()
    config = write_daemon_config(tmp_path, sim.robot_port, frames_dir=None, sim_scene=scene)
    daemon = DaemonProc(tmp_path, config, overrides)
    processes.append(daemon)
    daemon.start()

    async def body() -> None:
        async with daemon.client() as client:
            await client.reset()
            seq = await client.start(plc.JOB_PIVOT, 1)
            result = await client.wait_done(seq, timeout_s=60, check=False)
            status = await client.wait_state(plc.ABORTED, timeout_s=15)
            assert (result.seq, result.code, result.tool_id, result.job_id) == (seq, code, 1, 1)
            assert all(v != v for v in (*result.tcp_mm, result.rms_mm))  # NaN: no figures
            assert (status.error_code, status.done_seq) == (code, seq), str(status)
            assert status.error and not status.result_valid and not status.busy

            robot = await assert_robot_stopped(sim.robot_port)
            if case == "robot-fault":
                assert robot.fault and robot.fault_code == 31
            if case == "e-stop":
                assert robot.estop

            status = await client.clear()
            assert status.state == plc.STOPPED and status.error_code == 0
            status = await client.reset()
            assert status.state == plc.IDLE and status.error_code == 0 and not status.error
            # the failure is in the history, with its code
            assert f"failed with error {code}" in daemon.log()

    run(body(), timeout=90)
