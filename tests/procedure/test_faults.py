"""Each fault class of the simulated cell ends the job with its error code, robot stopped."""

from __future__ import annotations

import asyncio
from dataclasses import replace
from typing import Any

import pytest

from pivotd.procedure.config import ProcedureConfig, TipWindowSettings
from pivotd.procedure.jobs import make_job
from tests.procedure.simcell import Rig, make_rig

pytestmark = pytest.mark.slow  # each runs (part of) a job on the simulated cell


def _count_stops(rig: Rig) -> list[int]:
    calls = [0]
    original = rig.robot.stop

    async def stop() -> None:
        calls[0] += 1
        await original()

    rig.robot.stop = stop  # type: ignore[method-assign]
    return calls


def _fail(rig: Rig, job_id: int = 1, config: ProcedureConfig = ProcedureConfig()
          ) -> tuple[BaseException, list[int]]:
    stops = _count_stops(rig)
    job = make_job(job_id, rig.tool, rig.robot, rig.cameras, rig.setup, config)
    with pytest.raises(Exception) as info:
        asyncio.run(job.run(lambda p: None))
    return info.value, stops


@pytest.mark.parametrize("faults, code", [
    ({"fault_during_move": 3}, 203),
    ({"estop_during_move": 2}, 204),
])
def test_robot_faults(faults: dict[str, Any], code: int) -> None:
    rig = make_rig(robot={"faults": faults})
    exc, stops = _fail(rig)
    assert getattr(exc, "code", None) == code, exc
    assert stops[0] >= 1 and rig.robot_is_stopped()
    assert rig.cell.controller.moves_accepted == max(faults.values())


def test_estop_active_before_the_start_sends_nothing() -> None:
    rig = make_rig()
    rig.cell.controller.trigger_estop()
    writes = rig.cell.controller.writes_received
    exc, _ = _fail(rig)
    assert exc.code == 204
    assert rig.cell.controller.moves_accepted == 0
    # only the stop command reached the controller
    assert rig.cell.controller.writes_received - writes <= 1


@pytest.mark.parametrize("fault, code", [
    ({"kind": "timeout", "from_grab": 3, "grabs": 1}, 302),
    ({"kind": "disconnect", "from_grab": 2, "grabs": 1}, 301),
    ({"kind": "blank", "from_grab": 2, "grabs": 1}, 303),
    ({"kind": "saturated", "from_grab": 2, "grabs": 1}, 303),
    ({"kind": "half_exposed", "camera": "x", "from_grab": 2, "grabs": 1}, 303),
    ({"kind": "out_of_view", "from_grab": 1}, 401),
])
def test_camera_faults(fault: dict[str, Any], code: int) -> None:
    rig = make_rig(camera_faults=[fault])
    exc, stops = _fail(rig)
    assert getattr(exc, "code", None) == code, exc
    assert stops[0] >= 1 and rig.robot_is_stopped()


@pytest.mark.parametrize("fault", [
    # a large dark fixture in the lower left of both frames, away from the tip
    {"kind": "second_object"},
    # a particle (0.04 mm) stuck on the tip's outline 20 deg from the bottom point, in every
    # frame of both cameras: the data-selection methods leave the bent part of the edge out
    {"kind": "dust_on_tip"},
])
def test_camera_faults_the_vision_copes_with(fault: dict[str, Any]) -> None:
    import numpy as np

    rig = make_rig(camera_faults=[fault])
    job = make_job(1, rig.tool, rig.robot, rig.cameras, rig.setup, ProcedureConfig())
    result = asyncio.run(job.run(lambda p: None))
    error_um = (np.asarray(result.tcp_mm) - rig.cell.true_tcp_mm) * 1000.0
    # as without the fault (the default scene: 1.2 um, the tip's 0.1 % out of roundness)
    assert np.linalg.norm(error_um) <= 2.0, error_um
    assert result.rms_mm is not None and result.rms_mm < 0.001  # measured 0.17-0.19 um
    assert result.image_pairs <= 12
    assert rig.robot_is_stopped()


@pytest.mark.parametrize("fault, code", [
    # a second tool-like silhouette 0.8 mm / 1.6 mm (image x / y) from the tip in every frame
    # of both cameras: the vision does not refuse a frame with two tips, it measures one of
    # them, not always the same one, so the servo follows jumps of up to 2 mm (within the
    # step and deviation limits) and the estimate walks off (z -122.3 mm after pose 6);
    # the measured tip area reaches the frame edge: 401. (The merged silhouette of the two
    # tools points ~7 deg away from the commanded direction: within the stem check's 10 deg,
    # set for the small frames' clipped stems, so that check does not end it earlier)
    ({"kind": "second_tool"}, 401),
    # the second tool appears in the x camera's view from its 7th frame on (pose 4; the first
    # frame is the tool check's look at the first pose); located on the full frames (no tip
    # window) that view follows it and the servo moves the pose by about 1.3 mm: the poses no
    # longer share one pivot, the residuals say so and the 95 % bound (~1.4 mm) is far above
    # the gate: 403, never a success
    ({"kind": "second_tool", "camera": "x", "from_grab": 7}, 403),
])
def test_second_tool_ends_the_job_with_its_code(fault: dict[str, Any], code: int) -> None:
    rig = make_rig(camera_faults=[fault])
    exc, stops = _fail(rig, config=replace(ProcedureConfig(),
                                           tip_window=TipWindowSettings(enabled=False)))
    assert getattr(exc, "code", None) == code, exc
    assert stops[0] >= 1 and rig.robot_is_stopped()


def test_a_second_tool_appearing_outside_the_tip_window_is_not_measured() -> None:
    import numpy as np

    # the 403 case above with the tip window (the default): from pose 4 on the windows
    # around the tracked tip leave the second tool out, every view is the tool's own
    rig = make_rig(camera_faults=[{"kind": "second_tool", "camera": "x", "from_grab": 6}])
    job = make_job(1, rig.tool, rig.robot, rig.cameras, rig.setup, ProcedureConfig())
    result = asyncio.run(job.run(lambda p: None))
    error_um = (np.asarray(result.tcp_mm) - rig.cell.true_tcp_mm) * 1000.0
    assert np.linalg.norm(error_um) <= 2.0, error_um
    assert result.details["tip_window"]["windowed"] >= 10
    assert result.image_pairs <= 12


def test_cancellation_stops_the_robot() -> None:
    rig = make_rig(time_scale=5.0)
    stops = _count_stops(rig)
    job = make_job(1, rig.tool, rig.robot, rig.cameras, rig.setup, ProcedureConfig())

    async def main() -> None:
        started = asyncio.Event()

        def progress(p: Any) -> None:
            if p.pose_index >= 2:
                started.set()

        task = asyncio.create_task(job.run(progress))
        await started.wait()
        await asyncio.sleep(0.05)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(main())
    assert stops[0] >= 1 and rig.robot_is_stopped()


def test_robot_connection_lost_over_modbus() -> None:
    from pivotd.drivers.robot.modbus import ModbusTcpRobot, ModbusTcpSettings
    from pivotd.drivers.sim.controller import RobotFaults

    rig = make_rig()

    async def main() -> BaseException:
        endpoint = await rig.cell.start_robot_tcp()
        await rig.robot.close()  # the rig's in-process driver lets go of the ownership lease
        robot = ModbusTcpRobot("robot", ModbusTcpSettings(host=endpoint.host, port=endpoint.port))
        await robot.connect()
        rig.cell.controller.set_faults(RobotFaults(drop_connection_after_requests=10))
        job = make_job(1, rig.tool, robot, rig.cameras, rig.setup, ProcedureConfig())
        try:
            await job.run(lambda p: None)
        except Exception as exc:  # noqa: BLE001 - the test inspects it
            return exc
        finally:
            await robot.close()
            await rig.cell.stop()
        raise AssertionError("the job survived a lost connection")

    exc = asyncio.run(main())
    assert getattr(exc, "code", None) == 201, exc
    assert rig.robot_is_stopped()


def test_a_failed_job_says_how_far_it_got() -> None:
    """A camera timeout at the 4th grab (the 1st is the tool check's look at the first pose,
    not a calibration pair): the job measured the reference pose, grabbed two pairs and moved
    the robot; work_done (what the failure's history record keeps) says so."""
    rig = make_rig(camera_faults=[{"kind": "timeout", "from_grab": 4, "grabs": 1}])
    job = make_job(1, rig.tool, rig.robot, rig.cameras, rig.setup, ProcedureConfig())
    with pytest.raises(Exception) as info:
        asyncio.run(job.run(lambda p: None))
    assert getattr(info.value, "code", None) == 302
    work = job.work_done()
    assert work["image_pairs"] == 2
    # pose 2's first pair needed a servo move; its second pair was the one that timed out:
    # one pose (the reference) fully measured
    assert work["poses_used"] == 1
    assert work["robot_moves"] == rig.cell.controller.moves_accepted >= 2
