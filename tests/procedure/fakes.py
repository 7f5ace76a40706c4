"""Small in-process stand-ins for unit tests of the guard and the job logic.

FakeRobot keeps its joints in memory and counts what it was sent; FakeCell adds two cameras
that return a tiny frame and remember the true pivot, and TruthMeasurer turns that truth into
image shifts through ideal telecentric cameras (misalignment and PPMM error configurable), so
the job logic can be checked without the image pipeline.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field

import numpy as np

from pivotd.errors import RobotEStop, RobotFault
from pivotd.joints import Joints
from pivotd.kinematics import pivot_position
from pivotd.procedure.measure import PairShift, ViewCircle, ViewShift
from pivotd.protocols import Frame, RobotStatus


@dataclass
class FakeRobot:
    name: str = "fake-robot"
    joints: Joints = field(default_factory=lambda: Joints(0.0, 0.0, 120.0))
    moves: list[Joints] = field(default_factory=list)
    stops: int = 0
    fault_on_move: int = 0  # move N raises RobotFault (1-based); 0 off
    estop_on_move: int = 0
    move_delay_s: float = 0.0
    estop: bool = False

    async def connect(self) -> None:
        return None

    async def close(self) -> None:
        return None

    async def read_joints(self) -> Joints:
        return self.joints

    async def move_to(self, target: Joints, speed: float = 1.0, timeout_s: float = 30.0) -> Joints:
        self.moves.append(target)
        n = len(self.moves)
        if self.move_delay_s:
            await asyncio.sleep(self.move_delay_s)
        if n == self.fault_on_move:
            raise RobotFault(f"fake fault during move {n}")
        if n == self.estop_on_move:
            self.estop = True
            raise RobotEStop(f"fake e-stop during move {n}")
        self.joints = target
        return target

    async def stop(self) -> None:
        self.stops += 1

    async def status(self) -> RobotStatus:
        return RobotStatus(True, not self.estop, False, True, False, 0, self.estop)


class FakeCell:
    """The fake robot, the true TCP and two cameras at ``ppmm`` seeing the reference point."""

    def __init__(self, true_tcp_mm: tuple[float, float, float], ppmm: float = 359.774,
                 misalignment_deg: float = 0.0, noise_px: float = 0.0, seed: int = 0) -> None:
        self.robot = FakeRobot()
        self.true_tcp = np.asarray(true_tcp_mm, dtype=float)
        self.ppmm = ppmm
        c, s = np.cos(np.radians(misalignment_deg)), np.sin(np.radians(misalignment_deg))
        self.rot = np.array([[c, -s], [s, c]])  # image-plane rotation of both cameras
        self.noise_px = noise_px
        self.rng = np.random.default_rng(seed)
        self.last_pivot = np.zeros(3)
        self.cameras = (FakeCamera(self, "x"), FakeCamera(self, "y"))

    def true_pivot(self) -> np.ndarray:
        return pivot_position(self.robot.joints, self.true_tcp)

    def image_point(self, view: str, pivot: np.ndarray) -> np.ndarray:
        """(u, v) px of a base point: u follows +z, v follows x (x view) or y (y view)."""
        uv = np.array([pivot[2], pivot[0] if view == "x" else pivot[1]]) * self.ppmm
        return self.rot @ uv + self.noise_px * self.rng.standard_normal(2)


class FakeCamera:
    def __init__(self, cell: FakeCell, view: str) -> None:
        self.cell = cell
        self.name = f"fake-{view}"
        self.view = view
        self.sequence = 0
        self.timeout_on_grab = 0

    async def open(self) -> None:
        return None

    async def close(self) -> None:
        return None

    async def grab(self, timeout_s: float = 2.0, not_before: float | None = None) -> Frame:
        from pivotd.errors import CameraTimeout

        self.sequence += 1
        if self.sequence == self.timeout_on_grab:
            raise CameraTimeout(f"{self.name}: fake timeout")
        self.cell.last_pivot = self.cell.true_pivot()
        # a different pattern per grab: the motion check's unchanged-frame test must not see
        # the fake's frames as a frozen camera (its images carry no tool: no stem is judged)
        image = np.random.default_rng(self.sequence).integers(60, 255, (16, 16), np.uint8)
        return Frame(image, 0.0, self.name, 1000.0, self.sequence, self.sequence, not_before)


class TruthMeasurer:
    """Image shifts of the true pivot since the reference grab (what a perfect vision sees)."""

    def __init__(self, cell: FakeCell) -> None:
        self.cell = cell
        self.reference: dict[str, np.ndarray] = {}

    def _circles(self) -> tuple[ViewCircle, ViewCircle]:
        out = []
        for view in "xy":
            u, v = self.cell.image_point(view, self.cell.last_pivot)
            out.append(ViewCircle((u, v), (u - 180.0, v), 180.0, "raw"))
        return out[0], out[1]

    def set_reference(self, x_image, y_image, azimuth_deg, tilt_deg):  # noqa: ANN001
        self.reference = {v: self.cell.image_point(v, self.cell.last_pivot) for v in "xy"}
        return self._circles()

    def shift(self, x_image, y_image, azimuth_deg, tilt_deg) -> PairShift:  # noqa: ANN001
        views = {}
        for view in "xy":
            d = self.cell.image_point(view, self.cell.last_pivot) - self.reference[view]
            views[view] = ViewShift((float(d[0]), float(d[1])), "raw", 1.0,
                                    {"raw": 1.0, "ransac": 0.9})
        return PairShift(views["x"], views["y"], 0.5)

    def locate(self, x_image, y_image, azimuth_deg, tilt_deg):  # noqa: ANN001
        return self._circles()
