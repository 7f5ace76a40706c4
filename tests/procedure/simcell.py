"""Build the in-process simulated cell (scene, SimRobot, SimCamera) for the procedure tests.

The cell config the daemon would hold is nominal only: PPMM 359.774 for both cameras,
reference point (0, 0, 0), tool 1 nominal TCP (0, 0, -120) mm; the scene's truth differs.
"""

from __future__ import annotations

import asyncio
import copy
from dataclasses import dataclass
from typing import Any

from pivotd.calibration.camera_transform import NominalCameraMapping
from pivotd.configtools import load_yaml
from pivotd.drivers.sim.camera import SimCamera
from pivotd.drivers.sim.robot_driver import SimRobot
from pivotd.drivers.sim.scene import DEFAULT_SCENE_PATH, scene_from_mapping
from pivotd.drivers.sim.world import SimCell
from pivotd.procedure.jobs import CellSetup, ToolSetup

NOMINAL_TCP_MM = (0.0, 0.0, -120.0)
NOMINAL_PPMM = 359.774
DEFAULT_SCENE: dict[str, Any] = load_yaml(DEFAULT_SCENE_PATH)


def _merge(base: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


@dataclass
class Rig:
    """A running simulated cell and the objects a job is built from."""

    cell: SimCell
    robot: SimRobot
    cameras: tuple[SimCamera, SimCamera]
    setup: CellSetup
    tool: ToolSetup

    def robot_is_stopped(self) -> bool:
        snap = self.cell.controller.snapshot()
        return not snap.moving


def make_rig(time_scale: float = 50.0, **changes: Any) -> Rig:
    """The default scene with ``changes`` merged in (nested dicts merge key by key)."""
    data = _merge(DEFAULT_SCENE, {"time_scale": time_scale, **changes})
    cell = SimCell.from_scene(scene_from_mapping(data))
    robot = SimRobot("robot", cell.controller)
    cameras = (SimCamera("x", cell, "x"), SimCamera("y", cell, "y"))

    async def connect() -> None:
        await robot.connect()
        for cam in cameras:
            await cam.open()

    asyncio.run(connect())
    setup = CellSetup((0.0, 0.0, 0.0), NominalCameraMapping(NOMINAL_PPMM),
                      joint_limits=cell.controller.settings.limits)
    return Rig(cell, robot, cameras, setup, ToolSetup(1, NOMINAL_TCP_MM))
