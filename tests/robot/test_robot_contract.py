"""The Robot protocol contract, run against every robot backend (python-can back2back style):
``sim`` in process, ``modbus-tcp`` over loopback, ``modbus-rtu`` through a socat pty pair."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from pivotd.drivers.sim.controller import ControllerSettings
from pivotd.errors import RobotEStop, RobotFault, RobotLimitError, RobotRefused, RobotTimeout
from pivotd.joints import Joints
from pivotd.kinematics import RobotLimits
from pivotd.protocols import Robot

from .robot_support import BACKENDS, TIME_SCALE, arm, controller_settings, rig, run

TARGET = Joints(12.5, -7.25, 3.0, 30.0, 20.0)


def _close(a: Joints, b: Joints, mm: float, deg: float) -> bool:
    d = np.abs(a.as_array() - b.as_array())
    return bool(np.all(d[:3] <= mm) and np.all(d[3:] <= deg))


@pytest.mark.parametrize("kind", BACKENDS)
class TestRobotContract:
    def test_connect_status_and_joints(self, kind: str) -> None:
        async def body() -> None:
            home = Joints(1.0, 2.0, 3.0, 4.0, 5.0)
            async with rig(kind, controller_settings(home=home)) as r:
                assert isinstance(r.robot, Robot)
                status = await r.robot.status()
                assert (status.connected, status.ready, status.moving, status.in_position,
                        status.fault, status.fault_code, status.estop) == (
                            True, True, False, True, False, 0, False)
                joints = await r.robot.read_joints()
                # float32 on the wire: 1e-5 mm is far below the 0.1 um encoder step
                assert _close(joints, home, 1e-5, 1e-5)

        run(body())

    def test_move_reaches_target_and_settles(self, kind: str) -> None:
        async def body() -> None:
            async with rig(kind) as r:
                t0 = time.monotonic()
                actual = await r.robot.move_to(TARGET, speed=1.0, timeout_s=5.0)
                elapsed_sim = (time.monotonic() - t0) * TIME_SCALE
                # 1 um / 0.001 deg repeatability: 6 sigma, plus float32 and encoder steps
                assert _close(actual, TARGET, 0.006, 0.006)
                assert _close(actual, r.controller.true_joints, 1e-4, 1e-4)
                snap = r.controller.snapshot()
                assert snap.in_position and not snap.moving and snap.done_seq == snap.ack_seq
                # azimuth 30 deg at 30 deg/s, 120 deg/s^2 -> 1.25 s, + 0.1 s settle
                assert elapsed_sim >= 1.35
                assert r.controller.moves_accepted == 1
                status = await r.robot.status()
                assert status.in_position and not status.moving

        run(body())

    def test_half_speed_takes_longer(self, kind: str) -> None:
        async def body() -> None:
            settings = controller_settings(time_per_move_s=1.0, settle_s=0.0)
            async with rig(kind, settings) as r:
                t0 = time.monotonic()
                await r.robot.move_to(Joints(10, 0, 0, 0, 0), speed=1.0, timeout_s=5.0)
                fast = time.monotonic() - t0
                t0 = time.monotonic()
                await r.robot.move_to(Joints(0, 0, 0, 0, 0), speed=0.5, timeout_s=5.0)
                slow = time.monotonic() - t0
                # 1 s vs 2 s simulated = 25 ms vs 50 ms real (lower bounds: polling and a busy
                # machine only add time); the controller got the speed fraction
                assert fast >= 1.0 / TIME_SCALE
                assert slow >= 2.0 / TIME_SCALE
                assert r.controller.snapshot().speed == 0.5

        run(body())

    def test_target_outside_limits_is_never_written(self, kind: str) -> None:
        async def body() -> None:
            limits = {"lower": {"x": -50, "y": -50, "z": -50, "azimuth": -90, "tilt": 0},
                      "upper": {"x": 50, "y": 50, "z": 50, "azimuth": 90, "tilt": 45}}
            async with rig(kind, driver_settings={"limits": limits}) as r:
                before = r.controller.writes_received
                bad = [TARGET.replace(x=50.001), TARGET.replace(tilt=-0.5),
                       TARGET.replace(azimuth=90.01), TARGET.replace(y=float("nan")),
                       TARGET.replace(z=-1e9)]
                for target in bad:
                    with pytest.raises(RobotLimitError):
                        await r.robot.move_to(target)
                with pytest.raises(RobotLimitError):
                    await r.robot.move_to(TARGET, speed=1.5)
                with pytest.raises(RobotLimitError):
                    await r.robot.move_to(TARGET, speed=0.0)
                assert r.controller.writes_received == before
                assert r.controller.moves_accepted == 0
                await r.robot.move_to(TARGET, timeout_s=5.0)
                assert r.controller.writes_received == before + 1
                lo = np.array([-50, -50, -50, -90, 0.0])
                hi = np.array([50, 50, 50, 90, 45.0])
                for written in r.controller.targets_written:
                    v = written.as_array()
                    assert np.all(v >= lo) and np.all(v <= hi)

        run(body())

    def test_stop_halts_between_start_and_target(self, kind: str) -> None:
        async def body() -> None:
            settings = controller_settings(time_per_move_s=8.0)
            async with rig(kind, settings) as r:
                move = asyncio.create_task(r.robot.move_to(Joints(100, 0, 0, 0, 0), timeout_s=5))
                await asyncio.sleep(4.0 / TIME_SCALE)  # half way; 2 s simulated = 50 ms slack
                await r.robot.stop()
                with pytest.raises(RobotRefused):  # the move was superseded by the stop
                    await move
                x = (await r.robot.read_joints()).x
                assert 5.0 < x < 95.0
                await asyncio.sleep(1.0 / TIME_SCALE)
                assert abs((await r.robot.read_joints()).x - x) < 1e-4  # it stays there
                status = await r.robot.status()
                assert not status.moving and not status.in_position
                await r.robot.stop()  # stopping a stopped robot is fine

        run(body())

    def test_fault_during_move_then_reset(self, kind: str) -> None:
        async def body() -> None:
            async with rig(kind, controller_settings(time_per_move_s=1.0)) as r:
                arm(r, fault_during_move=1, fault_code=42)
                with pytest.raises(RobotFault) as info:
                    await r.robot.move_to(TARGET, timeout_s=5.0)
                assert info.value.fault_code == 42
                status = await r.robot.status()
                assert status.fault and status.fault_code == 42 and not status.ready
                with pytest.raises(RobotFault):  # rejected while faulted; nothing moves
                    await r.robot.move_to(TARGET, timeout_s=5.0)
                assert r.controller.moves_accepted == 1
                await r.robot.reset_fault()
                actual = await r.robot.move_to(TARGET, timeout_s=5.0)
                assert _close(actual, TARGET, 0.006, 0.006)

        run(body())

    def test_estop_during_move(self, kind: str) -> None:
        async def body() -> None:
            async with rig(kind, controller_settings(time_per_move_s=1.0)) as r:
                arm(r, estop_during_move=1, fault_at_fraction=0.25)
                with pytest.raises(RobotEStop):
                    await r.robot.move_to(TARGET, timeout_s=5.0)
                status = await r.robot.status()
                assert status.estop and not status.ready and not status.moving
                await r.robot.reset_fault()
                assert (await r.robot.status()).ready

        run(body())

    def test_move_that_never_arrives_times_out_and_stops(self, kind: str) -> None:
        async def body() -> None:
            async with rig(kind, controller_settings(time_per_move_s=0.5)) as r:
                arm(r, stall_move=1)
                t0 = time.monotonic()
                with pytest.raises(RobotTimeout):
                    await r.robot.move_to(TARGET, timeout_s=0.3)
                elapsed = time.monotonic() - t0
                assert 0.3 <= elapsed < 0.3 + 1.0
                snap = r.controller.snapshot()
                assert not snap.moving  # the driver sent STOP after the timeout
                actual = await r.robot.move_to(TARGET, timeout_s=5.0)
                assert _close(actual, TARGET, 0.006, 0.006)

        run(body())


def test_contract_backends_agree_on_true_positions() -> None:
    """The same seed and the same moves give the same true positions on every backend."""

    async def body() -> dict[str, np.ndarray]:
        out = {}
        for kind in BACKENDS:
            async with rig(kind, ControllerSettings(seed=3, settle_s=0.0)) as r:
                for target in (TARGET, Joints(0, 0, 0, 0, 0), TARGET.replace(z=-5)):
                    await r.robot.move_to(target, timeout_s=5.0)
                out[kind] = r.controller.true_joints.as_array()
        return out

    positions = run(body())
    for kind in BACKENDS[1:]:
        # float32 targets on the wire round the goal by < 1e-6 mm before quantisation
        np.testing.assert_allclose(positions[kind], positions["sim"], atol=1e-9)


def test_driver_limits_default_to_robot_limits() -> None:
    async def body() -> None:
        limits = RobotLimits(Joints(-1, -1, -1, -1, -1), Joints(1, 1, 1, 1, 1))
        async with rig("sim", controller_settings(limits=limits)) as r:
            with pytest.raises(RobotLimitError):
                await r.robot.move_to(Joints(2, 0, 0, 0, 0))
            assert r.controller.writes_received == 0

    run(body())
