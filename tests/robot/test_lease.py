"""One master per controller: the ownership lease of register map 1.2, in the simulated
controller (grant, renewal, refusal of a foreign command, STOP from anyone, sequence numbers
per lease, expiry, release on comm loss) and in the drivers (taken at connect, renewed with
the heartbeat, RobotOwnedElsewhere for a second master)."""

from __future__ import annotations

import pytest

from pivotd.drivers.robot.modbus import ModbusTcpRobot
from pivotd.drivers.sim.clock import SimClock
from pivotd.drivers.sim.controller import Command, ControllerRefusal, SimRobotController
from pivotd.errors import RobotOwnedElsewhere
from pivotd.joints import Joints
from pivotd.registry import DriverContext

from .robot_support import controller_settings, rig, run


class Time:
    def __init__(self) -> None:
        self.t = 10.0

    def __call__(self) -> float:
        return self.t


def _controller(**settings: object) -> tuple[SimRobotController, Time]:
    t = Time()
    return SimRobotController(controller_settings(**{"time_per_move_s": 1.0, **settings}),
                              SimClock(1.0, monotonic=t)), t


A, B = 0x1111_1111, 0x2222_2222


def test_only_the_lease_owner_commands_and_stop_runs_from_anyone() -> None:
    c, t = _controller()
    with pytest.raises(ControllerRefusal, match="not leased"):  # nobody owns it yet
        c.write(target=Joints(1, 0, 0, 0, 0), command=Command.MOVE, seq=1, lease_token=A)
    c.write(heartbeat_in=1, lease_token=A, lease_s=2.0)
    assert c.snapshot().lease_owner == A and c.lease.granted == 1
    c.write(heartbeat_in=2, lease_token=B, lease_s=2.0)  # B asks too: not granted
    assert c.snapshot().lease_owner == A
    c.write(target=Joints(5, 0, 0, 0, 0), speed=1.0, command=Command.MOVE, seq=1, lease_token=A)
    assert c.snapshot().ack_seq == 1 and c.moves_accepted == 1
    refused = c.writes_refused
    with pytest.raises(ControllerRefusal, match="owned by token 0x11111111"):
        c.write(target=Joints(-5, 0, 0, 0, 0), speed=1.0, command=Command.MOVE, seq=1,
                lease_token=B)
    with pytest.raises(ControllerRefusal):
        c.write(command=Command.RESET_FAULT, seq=9, lease_token=B)
    snap = c.snapshot()
    # nothing of B's is stored: A's target, A's sequence numbers
    assert snap.target == Joints(5, 0, 0, 0, 0) and snap.cmd_seq == 1 and snap.ack_seq == 1
    assert c.writes_refused == refused + 2 and c.foreign_writes_refused == 3
    t.t += 0.3
    c.write(command=Command.STOP, seq=7, lease_token=B)  # STOP from anyone halts
    snap = c.snapshot()
    assert not snap.moving and c.foreign_stops == 1
    assert snap.ack_seq == 1 and snap.done_seq == 0 and snap.cmd_seq == 1  # A's, untouched
    assert c.move_log[-1].end_reason == "stop"


def test_stop_runs_when_nobody_holds_the_lease() -> None:
    c, _ = _controller(time_per_move_s=5.0)
    c.write(heartbeat_in=1, lease_token=A, lease_s=2.0)
    c.write(target=Joints(10, 0, 0, 0, 0), speed=1.0, command=Command.MOVE, seq=1, lease_token=A)
    assert c.snapshot().moving
    c.write(lease_token=A, lease_s=0.0)  # released: the move halts with it
    assert c.snapshot().lease_owner == 0 and not c.snapshot().moving
    assert c.move_log[-1].end_reason == "lease released"
    c.write(command=Command.STOP, seq=2, lease_token=B)  # never refused
    assert c.snapshot().ack_seq == 2 and c.snapshot().done_seq == 2 and not c.snapshot().moving


def test_sequence_numbers_are_per_lease_and_a_lease_ends() -> None:
    c, t = _controller()
    c.write(heartbeat_in=1, lease_token=A, lease_s=2.0)
    c.write(target=Joints(1, 0, 0, 0, 0), speed=1.0, command=Command.MOVE, seq=41, lease_token=A)
    t.t += 1.5
    c.write(heartbeat_in=2, lease_token=A, lease_s=2.0)  # renewed: until 13.5
    t.t += 1.9
    assert c.snapshot().lease_owner == A and c.snapshot().lease_left_s == pytest.approx(0.1)
    t.t += 0.2  # not renewed in time: the lease ends
    assert c.snapshot().lease_owner == 0
    c.write(heartbeat_in=3, lease_token=B, lease_s=2.0)  # B takes it: its own numbers from 0
    snap = c.snapshot()
    assert snap.lease_owner == B and (snap.cmd_seq, snap.ack_seq, snap.done_seq) == (0, 0, 0)
    assert snap.lease_age_s == 0.0
    c.write(lease_token=B, lease_s=0.0)  # released by its owner
    assert c.snapshot().lease_owner == 0


def test_the_comm_watchdog_ends_the_lease_with_the_move() -> None:
    c, t = _controller(time_per_move_s=5.0)
    c.write(heartbeat_in=1, lease_token=A, lease_s=30.0)
    c.write(target=Joints(10, 0, 0, 0, 0), speed=1.0, command=Command.MOVE, seq=1, lease_token=A)
    t.t += 1.0  # no HEARTBEAT_IN for 1 s > comm_timeout_s 0.5: fault 20, the lease is gone
    snap = c.snapshot()
    assert snap.fault_code == 20 and snap.lease_owner == 0


def test_a_second_master_may_read_but_not_command() -> None:
    async def body() -> None:
        async with rig("modbus-tcp", controller_settings(time_per_move_s=2.0)) as r:
            assert r.controller.snapshot().lease_owner == r.robot.lease.token != 0
            other = ModbusTcpRobot.from_config(
                "other", {"host": "127.0.0.1", "port": r.endpoint.port, "timeout_s": 0.5},
                DriverContext(key_path="robot"))
            await other.connect()  # reading is fine (status, joints) ...
            assert (await other.status()).connected and not other.lease.held
            with pytest.raises(RobotOwnedElsewhere) as info:  # ... commanding is not
                await other.move_to(Joints(0, 0, 9, 0, 0), timeout_s=5.0)
            assert info.value.code == 211 and r.controller.moves_accepted == 0
            token = r.robot.lease.token
            assert (f"robot 'other' at 127.0.0.1:{r.endpoint.port}: robot is owned by another "
                    f"master (token {token:#010x}, since ") in str(info.value)
            # the owner moves on undisturbed: its own sequence numbers, its own DONE
            reached = await r.robot.move_to(Joints(0, 0, 3, 0, 0), timeout_s=10.0)
            assert reached.z == pytest.approx(3.0, abs=0.006)
            await other.close()
            await r.robot.close()  # releases the lease: the next master gets it at once
            assert r.controller.snapshot().lease_owner == 0
            await other.connect()
            assert r.controller.snapshot().lease_owner == other.lease.token
            assert r.controller.snapshot().ack_seq == 0  # the new lease's numbers
            await other.close()

    run(body())


def test_the_in_process_driver_holds_the_lease_too() -> None:
    async def body() -> None:
        async with rig("sim", controller_settings(time_per_move_s=0.2)) as r:
            c = r.controller
            assert c.snapshot().lease_owner == r.robot.lease.token != 0
            c.write(heartbeat_in=999, lease_token=B, lease_s=2.0)  # a second master asks
            assert c.snapshot().lease_owner == r.robot.lease.token
            await r.robot.move_to(Joints(0, 0, 1, 0, 0), timeout_s=10.0)
            # the lease taken by someone else while we were away: our next poll says so
            c.lease.release()
            c.write(heartbeat_in=1000, lease_token=B, lease_s=2.0)
            with pytest.raises(RobotOwnedElsewhere, match="token 0x22222222"):
                await r.robot.move_to(Joints(0, 0, 2, 0, 0), timeout_s=10.0)
            assert c.moves_accepted == 1

    run(body())


def test_a_move_is_never_sent_from_a_start_read_before_the_lease_was_held() -> None:
    # two CLIs on two hosts: B reads the joints (and checks its path) while A holds the
    # lease; A moves the robot and lets go; B then gets the lease - and must not send its
    # move from the start it read (the robot is elsewhere now)
    from pivotd.drivers.sim.robot_driver import SimRobot
    from pivotd.errors import RobotRefused

    async def body() -> None:
        c = SimRobotController(controller_settings(time_per_move_s=0.5, settle_s=0.0),
                               SimClock(50.0))
        a, b = SimRobot("a", c), SimRobot("b", c)
        await a.connect()
        await b.connect()
        stale = await b.read_joints()
        await a.move_to(stale.replace(z=stale.z + 5.0), timeout_s=5.0)
        await a.close()
        with pytest.raises(RobotRefused, match="the ownership lease was taken after the joints "
                                               "were read"):
            await b.move_to(stale.replace(x=1.0), timeout_s=5.0)
        assert c.moves_accepted == 1
        fresh = await b.read_joints()  # read again, within its lease: the move goes
        await b.move_to(fresh.replace(x=1.0), timeout_s=5.0)
        assert c.moves_accepted == 2

    run(body())
