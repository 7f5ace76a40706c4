"""Helpers of the simulated-cell tests: a hand-driven clock, small scenes, direct moves."""

from __future__ import annotations

import itertools
from typing import Any

from pivotd.drivers.sim.clock import SimClock
from pivotd.drivers.sim.controller import Command
from pivotd.drivers.sim.scene import Scene, scene_from_mapping
from pivotd.drivers.sim.world import SimCell
from pivotd.joints import Joints


class ManualTime:
    """A monotonic time source the test advances by hand (seconds)."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def small_scene(**overrides: Any) -> Scene:
    """A scene with small frames (800 x 600 px at 100 px/mm: an 8 x 6 mm field) for speed."""
    cameras = {"x": {"width_px": 800, "height_px": 600, "ppmm": 100.0},
               "y": {"width_px": 800, "height_px": 600, "ppmm": 100.0}}
    data: dict[str, Any] = {"seed": 3, "robot": {"home": {"z": 120.0}}, "cameras": cameras}
    for key, value in overrides.items():
        if key == "cameras":
            for view, cam in value.items():
                data["cameras"][view] = {**data["cameras"].get(view, {}), **cam}
        else:
            data[key] = value
    return scene_from_mapping(data)


class Driver:
    """Moves a cell's controller directly (no Modbus) with hand-driven time."""

    #: this test master's session token (the controller's ownership lease)
    TOKEN = 0x5E55_1011

    def __init__(self, cell: SimCell, time: ManualTime) -> None:
        self.cell = cell
        self.time = time
        self._seq = itertools.count(1)

    def move(self, joints: Joints, wait_s: float = 60.0) -> Joints:
        """Command a move, let ``wait_s`` simulated seconds pass, return the true joints."""
        c = self.cell.controller
        c.write(lease_token=self.TOKEN, lease_s=60.0)  # take / renew the lease
        c.write(target=joints, speed=1.0, command=int(Command.MOVE),
                seq=next(self._seq) & 0xFFFF, lease_token=self.TOKEN)
        self.time.now += wait_s / self.cell.clock.time_scale
        assert self.cell.controller.snapshot().in_position
        return self.cell.controller.true_joints


def make_cell(scene: Scene, time: ManualTime) -> tuple[SimCell, Driver]:
    cell = SimCell(scene, SimClock(scene.time_scale, monotonic=time))
    return cell, Driver(cell, time)
