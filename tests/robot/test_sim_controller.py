"""The simulated controller without Modbus: clock, motion model, repeatability and resolution
statistics, sequence semantics, faults on demand, settings validation."""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import pytest

from pivotd.configtools import from_mapping
from pivotd.drivers.sim.clock import SimClock
from pivotd.drivers.sim.controller import (
    Command,
    ControllerRefusal,
    ControllerSettings,
    RobotFaults,
    SimRobotController,
)
from pivotd.errors import ConfigError
from pivotd.joints import Joints


class ManualTime:
    """A monotonic() the test advances by hand (real seconds)."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def manual(time_scale: float = 1.0, **settings: object
           ) -> tuple[SimRobotController, ManualTime]:
    t = ManualTime()
    clock = SimClock(time_scale, monotonic=t)
    # the motion model without the ownership lease (tests/robot/test_lease.py has that)
    settings.setdefault("lease_required", False)
    return SimRobotController(ControllerSettings(**settings), clock), t  # type: ignore[arg-type]


def move(c: SimRobotController, target: Joints, seq: int, speed: float = 1.0) -> None:
    c.write(target=target, speed=speed, command=Command.MOVE, seq=seq)


def test_clock_scales_real_time() -> None:
    t = ManualTime()
    clock = SimClock(25.0, monotonic=t)
    assert clock.now() == 0.0
    t.t += 0.2
    assert clock.now() == pytest.approx(5.0)
    assert clock.to_real(5.0) == pytest.approx(0.2) and clock.to_sim(0.2) == pytest.approx(5.0)
    with pytest.raises(ValueError):
        SimClock(0.0)

    async def sleep_once() -> float:
        real = SimClock(50.0)
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        await real.sleep(1.0)  # 1 simulated second = 20 ms
        return loop.time() - t0

    assert 0.018 <= asyncio.run(sleep_once()) < 0.5


def test_trapezoid_motion_timing_and_settle() -> None:
    # x: 100 mm at 50 mm/s, 200 mm/s^2 -> 100/50 + 50/200 = 2.25 s; y 10 mm is faster
    c, t = manual(time_scale=10.0, settle_s=0.5, repeatability_mm=0.0, repeatability_deg=0.0)
    move(c, Joints(100, 10, 0, 0, 0), seq=1)
    t.t += 0.1125  # 1.125 s simulated: half the time, half the way (symmetric profile)
    mid = c.snapshot()
    assert mid.moving and not mid.in_position and mid.ack_seq == 1 and mid.done_seq == 0
    assert mid.reported.x == pytest.approx(50.0, abs=1e-3)
    assert mid.reported.y == pytest.approx(5.0, abs=1e-3)  # axes synchronised
    t.t += 0.1125 - 1e-4  # just before arrival
    assert c.snapshot().moving
    t.t += 2e-4  # arrived, settling
    s = c.snapshot()
    assert not s.moving and not s.in_position and s.reported.x == 100.0
    t.t += 0.05 - 2e-4  # 0.5 s settle not yet over
    assert not c.snapshot().in_position
    t.t += 4e-4
    s = c.snapshot()
    assert s.in_position and s.done_seq == 1


def test_short_move_never_reaches_full_speed_and_time_per_move_mode() -> None:
    c, t = manual(settle_s=0.0, repeatability_mm=0.0)
    move(c, Joints(2, 0, 0, 0, 0), seq=1)  # 2 mm < v^2/a = 12.5 mm: 2 sqrt(2/200) = 0.2 s
    t.t += 0.199
    assert c.snapshot().moving
    t.t += 0.002
    assert c.snapshot().in_position
    c2, t2 = manual(time_per_move_s=3.0, settle_s=0.0, repeatability_mm=0.0)
    move(c2, Joints(0.5, 0, 0, 0, 0), seq=1, speed=0.5)  # 3 s / 0.5
    t2.t += 5.99
    assert c2.snapshot().moving
    t2.t += 0.02
    assert c2.snapshot().in_position


def test_same_sequence_number_is_a_no_op() -> None:
    c, t = manual(settle_s=0.0)
    move(c, Joints(1, 0, 0, 0, 0), seq=5)
    t.t += 10
    move(c, Joints(-1, 0, 0, 0, 0), seq=5)  # a re-sent write
    t.t += 10
    assert c.moves_accepted == 1 and c.reported_joints.x == pytest.approx(1.0, abs=0.006)
    assert c.writes_received == 2
    assert c.snapshot().target == Joints(-1, 0, 0, 0, 0)  # stored, not run
    c.write(seq=6)  # a new SEQ runs the stored command (MOVE) on the stored target
    t.t += 10
    assert c.moves_accepted == 2 and c.reported_joints.x == pytest.approx(-1.0, abs=0.006)


def test_refused_write_changes_nothing() -> None:
    c, _ = manual()
    before = c.snapshot()
    for kwargs in ({"target": Joints(0, 0, 0, 0, 70)}, {"speed": 0.0}, {"command": 7},
                   {"seq": 70000}, {"target": Joints(0, 0, float("nan"), 0, 0), "seq": 1,
                                    "command": 1}):
        with pytest.raises(ControllerRefusal) as info:
            c.write(**kwargs)  # type: ignore[arg-type]
        assert info.value.code == 3
    after = c.snapshot()
    assert dataclasses.replace(after, time_s=0, heartbeat=0) == dataclasses.replace(
        before, time_s=0, heartbeat=0)
    assert c.writes_received == 5 and c.writes_refused == 5 and c.targets_written == []


def test_repeatability_statistics() -> None:
    """300 moves to one target: the true end positions scatter with the configured sigma
    (1 um, 0.001 deg) around the target; the encoder follows the truth to 0.05 um."""
    c, t = manual(settle_s=0.0, seed=11)
    target = Joints(10.0, -20.0, 30.0, 40.0, 25.0)
    ends, reported = [], []
    for i in range(300):
        move(c, target if i % 2 == 0 else Joints(), seq=i + 1)
        t.t += 20
        if i % 2 == 0:
            ends.append(c.true_joints.as_array())
            reported.append(c.reported_joints.as_array())
    ends_a, rep_a = np.array(ends), np.array(reported)
    err = ends_a - target.as_array()
    sigma = err.std(axis=0, ddof=1)
    # 150 samples: the sample sigma is within +-20 % of the true one with > 99 % probability
    assert np.all((sigma > 0.8e-3) & (sigma < 1.2e-3)), sigma
    assert np.all(np.abs(err.mean(axis=0)) < 4 * 1e-3 / np.sqrt(150))
    assert np.all(np.abs(rep_a - ends_a) <= 0.5e-4 + 1e-12)  # encoder step 0.1 um
    steps = rep_a / 1e-4
    assert np.allclose(steps, np.round(steps), atol=1e-6)


def test_command_resolution_statistics() -> None:
    """With 10 um resolution and no noise, the robot goes to the nearest 10 um step: targets
    spread over one step give errors uniform in [-5, 5] um (sigma 10/sqrt(12) = 2.89 um)."""
    c, t = manual(settle_s=0.0, repeatability_mm=0.0, repeatability_deg=0.0,
                  command_resolution_mm=0.01, command_resolution_deg=0.01,
                  encoder_resolution_mm=0.0, encoder_resolution_deg=0.0)
    rng = np.random.default_rng(5)
    errors = []
    for i in range(400):
        target = Joints(*rng.uniform(-50, 50, 3), *rng.uniform(0, 40, 2))
        move(c, target, seq=i + 1)
        t.t += 30
        true = c.true_joints.as_array()
        errors.append(true - target.as_array())
        assert np.allclose(true / 0.01, np.round(true / 0.01), atol=1e-6)
    e = np.array(errors)
    assert np.all(np.abs(e) <= 0.005 + 1e-9)
    assert e.std() == pytest.approx(0.01 / np.sqrt(12), rel=0.1)
    # default 1 um resolution: the goal is the target rounded to 1 um
    c2, t2 = manual(settle_s=0.0, repeatability_mm=0.0, repeatability_deg=0.0)
    move(c2, Joints(1.23456, 0, 0, 0, 0), seq=1)
    t2.t += 10
    assert c2.true_joints.x == pytest.approx(1.235, abs=1e-12)


def test_stall_fault_and_estop_on_demand() -> None:
    faults = RobotFaults(stall_move=2, fault_during_move=3, fault_code=33, estop_during_move=4,
                         fault_at_fraction=0.5)
    c, t = manual(settle_s=0.0, repeatability_mm=0.0, repeatability_deg=0.0, faults=faults)
    move(c, Joints(10, 0, 0, 0, 0), seq=1)
    t.t += 60
    assert c.snapshot().done_seq == 1
    move(c, Joints(20, 0, 0, 0, 0), seq=2)  # stalls half way, forever "moving"
    t.t += 600
    s = c.snapshot()
    assert s.moving and not s.in_position and s.done_seq == 1
    assert c.true_joints.x == pytest.approx(15.0, abs=1e-9)
    c.write(command=Command.STOP, seq=3)
    move(c, Joints(30, 0, 0, 0, 0), seq=4)  # move 3: fault half way
    t.t += 60
    s = c.snapshot()
    assert s.fault and s.fault_code == 33 and not s.ready and not s.moving
    assert c.true_joints.x == pytest.approx(22.5, abs=1e-9)
    move(c, Joints(0, 0, 0, 0, 0), seq=5)
    assert c.snapshot().rejected and c.moves_accepted == 3
    c.write(command=Command.RESET_FAULT, seq=6)
    move(c, Joints(40, 0, 0, 0, 0), seq=7)  # move 4: e-stop
    t.t += 60
    s = c.snapshot()
    assert s.estop and s.fault_code == 1 and not s.ready
    c.write(command=Command.RESET_FAULT, seq=8)
    assert c.snapshot().ready
    c.set_faults(RobotFaults(stall_move=1))  # counts restart at the next move
    move(c, Joints(0, 0, 0, 0, 0), seq=9)
    t.t += 600
    assert c.snapshot().moving


def test_settings_from_scene_mapping() -> None:
    s = from_mapping(ControllerSettings, {
        "settle_s": 0.3, "command_resolution_mm": 0.01, "seed": 4,
        "limits": {"lower": {"x": -10, "y": -10, "z": -10, "azimuth": -90, "tilt": 0},
                   "upper": {"x": 10, "y": 10, "z": 10, "azimuth": 90, "tilt": 50}},
        "faults": {"stall_move": 3, "exception_code": 4, "exception_function": 3},
    }, "robot")
    assert s.settle_s == 0.3 and s.limits.upper.tilt == 50 and s.faults.stall_move == 3
    errors = {
        "robot.faults.bogus": {"faults": {"bogus": 1}},
        "robot.settle_s": {"settle_s": -1},
        "robot.faults.exception_code": {"faults": {"exception_code": 12}},
        "robot.faults.fault_at_fraction": {"faults": {"fault_at_fraction": 1.5}},
        "robot.home": {"home": {"x": 300}},
        "robot.limits": {"limits": {"lower": {"x": 5}, "upper": {"x": -5}}},
    }
    for path, data in errors.items():
        with pytest.raises(ConfigError) as info:
            from_mapping(ControllerSettings, data, "robot")
        assert str(info.value).startswith(path), str(info.value)
