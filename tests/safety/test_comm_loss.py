"""Communication loss stops the robot both ways; one owner of the robot; reset-fault."""

from __future__ import annotations

import asyncio
import time

import pytest

from pivotd.drivers.sim.clock import SimClock
from pivotd.drivers.sim.controller import (
    FAULT_CODE_COMM_LOST,
    ControllerSettings,
    RobotFaults,
    SimRobotController,
)
from pivotd.drivers.sim.robot_driver import SimRobot
from pivotd.errors import RobotBusy, RobotHeartbeatLost
from pivotd.joints import Joints
from tests.robot.robot_support import controller_settings, rig


class _Time:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _controller(**settings: object) -> tuple[SimRobotController, _Time]:
    t = _Time()
    # a raw client of the registers without the ownership lease (tests/robot/test_lease.py)
    base = ControllerSettings(time_per_move_s=10.0, settle_s=0.0, repeatability_mm=0.0,
                              repeatability_deg=0.0, lease_required=False)
    from dataclasses import replace

    return SimRobotController(replace(base, **settings), SimClock(1.0, monotonic=t)), t


def test_the_controller_halts_a_move_when_heartbeat_in_stops() -> None:
    c, t = _controller()
    c.write(heartbeat_in=1)  # a client that keeps the link alive
    c.write(target=Joints(10, 0, 0, 0, 0), speed=1.0, command=1, seq=1)
    for k in range(2, 9):  # 0.1 s heartbeats for 0.7 s: the move goes on
        t.now += 0.1
        c.write(heartbeat_in=k)
    assert c.snapshot().moving and c.snapshot().fault_code == 0
    t.now += 0.49  # quiet, below comm_timeout_s 0.5
    assert c.snapshot().moving
    t.now += 0.31  # 0.8 s quiet: the watchdog halted the axes at 0.5 s
    snap = c.snapshot()
    assert not snap.moving and snap.fault and snap.fault_code == FAULT_CODE_COMM_LOST == 20
    record = c.move_log[-1]
    assert record.end_reason == "comm"
    assert record.t_end == pytest.approx(0.7 + 0.5)
    # halted where the axes were at 1.2 s of a 10 s smooth move, not where they are "now"
    assert 0.0 < record.end_fraction < 0.05
    assert snap.reported.x == pytest.approx(10 * record.end_fraction, abs=1e-3)
    # a MOVE while the fault is latched is rejected; RESET_FAULT clears it
    c.write(command=1, seq=2)
    assert c.snapshot().rejected
    c.write(heartbeat_in=99)
    c.write(command=3, seq=3)
    assert c.snapshot().fault_code == 0


def test_a_quiet_link_halts_at_the_comm_timeout_even_when_the_lease_ran_out_since() -> None:
    """The controller is brought up to date lazily: when the first access after a quiet
    link comes after the lease has also run out, the comm watchdog (earlier) decides, and the
    axes halt where they were then; a lease that runs out first halts them at its expiry."""
    for lease_s, reason, t_end in ((2.0, "comm", 0.7 + 0.5), (0.3, "lease expired", 0.7 + 0.3)):
        c, t = _controller(lease_required=True)
        c.write(heartbeat_in=1, lease_token=7, lease_s=lease_s)
        c.write(target=Joints(10, 0, 0, 0, 0), speed=1.0, command=1, seq=1, lease_token=7)
        for k in range(2, 9):  # heartbeats (renewing the lease) for 0.7 s
            t.now += 0.1
            c.write(heartbeat_in=k, lease_token=7, lease_s=lease_s)
        t.now += 2.5  # nobody asks the controller until after both have run out
        c.write(heartbeat_in=99, lease_token=7, lease_s=lease_s)  # the link is back
        record = c.move_log[-1]
        assert record.end_reason == reason
        assert record.t_end == pytest.approx(t_end)
        assert 0.0 < record.end_fraction < 0.05  # where the axes were then, not at 3.2 s
        assert not c.snapshot().moving


def test_no_watchdog_for_a_client_that_never_wrote_heartbeat_in_or_when_off() -> None:
    for c, t in (_controller(), _controller(comm_timeout_s=0.0)):
        if c.settings.comm_timeout_s == 0.0:
            c.write(heartbeat_in=1)
        c.write(target=Joints(1, 0, 0, 0, 0), speed=1.0, command=1, seq=1)
        t.now += 20.0
        assert c.snapshot().done_seq == 1 and c.snapshot().fault_code == 0


def test_the_sim_driver_reports_a_frozen_controller_within_a_second() -> None:
    c = SimRobotController(ControllerSettings(time_per_move_s=5.0, faults=RobotFaults(
        freeze_heartbeat_move=1)), SimClock(1.0))
    robot = SimRobot("robot", c)

    async def body() -> float:
        await robot.connect()
        started = time.monotonic()
        with pytest.raises(RobotHeartbeatLost) as info:
            await robot.move_to(Joints(5, 0, 0, 0, 0), timeout_s=30.0)
        assert info.value.code == 207
        return time.monotonic() - started

    took = asyncio.run(body())
    assert 0.7 < took < 1.5  # 0.8 s without a change (loaded CI machine: 1.5); not 30 s
    snap = c.snapshot()
    assert not snap.moving and c.move_log[-1].end_reason == "stop"  # the driver stopped it


@pytest.mark.parametrize("kind", ["modbus-tcp"])
def test_the_modbus_driver_reports_a_frozen_controller_within_a_second(kind: str) -> None:
    async def body() -> None:
        async with rig(kind, controller_settings(time_per_move_s=200.0)) as r:
            r.controller.set_faults(RobotFaults(freeze_heartbeat_move=1))
            started = time.monotonic()
            with pytest.raises(RobotHeartbeatLost):
                await r.robot.move_to(Joints(5, 0, 0, 0, 0), timeout_s=30.0)
            assert time.monotonic() - started < 1.5
            assert not r.controller.snapshot().moving
            assert r.robot.controller_limits is not None
            assert r.robot.controller_limits.comm_timeout_s == pytest.approx(0.5)
            assert r.robot.controller_limits.upper.tilt == pytest.approx(61.0)
            assert r.controller.heartbeats_received > 0

    asyncio.run(body())


@pytest.mark.parametrize("kind", ["sim", "modbus-tcp"])
def test_no_move_goes_to_a_controller_frozen_before_the_connect(kind: str) -> None:
    """Another master's move froze the controller's HEARTBEAT; a master that connects after
    that (a CLI, the daemon after a restart) must not command a move on the first frozen
    read: it watches the heartbeat change first and gets RobotHeartbeatLost (207) within the
    heartbeat timeout, with no move accepted."""

    async def body() -> None:
        async with rig(kind, controller_settings(time_per_move_s=200.0)) as r:
            r.controller.set_faults(RobotFaults(freeze_heartbeat_move=1))
            with pytest.raises(RobotHeartbeatLost):  # frozen during the first master's move
                await r.robot.move_to(Joints(5, 0, 0, 0, 0), timeout_s=30.0)
            accepted = r.controller.moves_accepted
            await r.robot.close()
            await r.robot.connect()
            started = time.monotonic()
            with pytest.raises(RobotHeartbeatLost) as info:
                await r.robot.move_to(Joints(0, 0, 0, 0, 0), timeout_s=30.0)
            assert info.value.code == 207
            assert time.monotonic() - started < 1.5  # 0.8 s without a change; not 30 s
            assert r.controller.moves_accepted == accepted  # nothing was commanded

    asyncio.run(body())


def test_the_robot_lock_has_one_owner(tmp_path) -> None:  # noqa: ANN001
    from pivotd.daemon.robot_lock import RobotLock

    daemon = RobotLock(tmp_path, "pivotd run")
    daemon.acquire()
    other = RobotLock(tmp_path, "pivotd robot move")
    with pytest.raises(RobotBusy, match=r"held by pid \d+ \(pivotd run\)") as info:
        other.acquire()
    assert info.value.code == 209
    daemon.release()
    with other:
        assert other.held
    assert not other.held


def test_robot_move_refuses_while_a_daemon_holds_the_robot(tmp_path, capsys) -> None:  # noqa: ANN001
    from pivotd.cli import main
    from pivotd.daemon.robot_lock import RobotLock

    state = tmp_path / "state"
    with RobotLock(state, "pivotd run"):
        code = main(["robot", "move", "--set", f"state_dir={state}", "--x", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and "held by pid" in err[0] and "pivotd run" in err[0]
    # without the daemon the same command moves (the embedded simulated cell)
    assert main(["robot", "move", "--set", f"state_dir={state}", "--z", "121"]) == 0
    assert "moved to" in capsys.readouterr().out
    assert main(["robot", "reset-fault", "--set", f"state_dir={state}"]) == 0
    assert "fault reset; ready, fault code 0" in capsys.readouterr().out


def test_the_plcs_clear_resets_a_latched_controller_fault_before_stopped() -> None:
    """Clearing's work is the reset: Stopped comes only after it, so a Reset / Start right
    after Stopped cannot race the reset (a Reset during Clearing is refused)."""
    from pivotd.config import default_config_path, load_config
    from pivotd.daemon.core import DaemonCore
    from pivotd.daemon.packml import Command, State
    from pivotd.daemon.service import Service
    from pivotd.protocols import RobotStatus
    from tests.daemon_plc.plc_support import FakeStore, JobFactory

    class _Robot:
        def __init__(self) -> None:
            self.fault = True
            self.resets = 0

        async def status(self) -> RobotStatus:
            return RobotStatus(True, not self.fault, False, False, self.fault,
                               20 if self.fault else 0, False)

        async def reset_fault(self) -> None:
            await asyncio.sleep(0.3)  # a controller that takes its time
            self.resets += 1
            self.fault = False

    class _Devices:
        robot = _Robot()

    async def body() -> None:
        service = Service(load_config(default_config_path()))
        service.devices = _Devices()  # type: ignore[assignment]
        core = DaemonCore(JobFactory(), tool_ids=[1], result_store=FakeStore(), simulated=True,
                          clearing=service._reset_robot_fault)  # noqa: SLF001
        await core.start()
        try:
            assert core.command(Command.ABORT, 1)
            for _ in range(100):
                if core.state == State.ABORTED:
                    break
                await asyncio.sleep(0.01)
            assert core.command(Command.CLEAR, 2)
            await asyncio.sleep(0.1)
            assert core.state == State.CLEARING and _Devices.robot.resets == 0
            assert not core.command(Command.RESET, 3)  # not before Stopped
            for _ in range(100):
                if core.state == State.STOPPED:
                    break
                await asyncio.sleep(0.01)
            assert core.state == State.STOPPED and _Devices.robot.resets == 1
            assert not _Devices.robot.fault
            # nothing latched: Clear goes straight through, no reset
            assert core.command(Command.ABORT, 4)
            await asyncio.sleep(0.05)
            assert core.command(Command.CLEAR, 5)
            await asyncio.sleep(0.05)
            assert core.state == State.STOPPED and _Devices.robot.resets == 1
        finally:
            await core.shutdown()

    asyncio.run(body())
