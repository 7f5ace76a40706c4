"""The two device protocols every driver implements, and the values they exchange.

Drivers are asyncio-first: one task owns each connection. Blocking SDK calls (camera grabs) run
in a worker thread inside the driver. Every failure is raised as a typed error from
:mod:`pivotd.errors` (RobotConnectionLost, RobotTimeout, RobotFault, RobotEStop, RobotRefused,
RobotLimitError; CameraConnectionLost, CameraTimeout, BadFrame, CameraDriverMissing), which the
state machine maps to its error code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from pivotd.joints import Joints


@dataclass(frozen=True)
class RobotStatus:
    """What the controller reports: link, readiness, motion and faults."""

    connected: bool
    ready: bool
    moving: bool
    in_position: bool
    fault: bool
    fault_code: int
    estop: bool


@dataclass(frozen=True)
class ControllerLimits:
    """What the controller reports about itself at connect (robot register map, limits
    group): its joint limits (mm, deg), its axes' speed at speed fraction 1 (mm/s, deg/s) and
    its comm timeout (s without a HEARTBEAT_IN change before it halts a move; 0: off).

    A driver that read them exposes them as ``controller_limits`` (None before connect or
    when the controller does not report them); the motion guard uses the intersection with
    the configured limits and converts its speed caps with the speeds."""

    lower: Joints
    upper: Joints
    max_speed_mm_s: float
    max_speed_deg_s: float
    comm_timeout_s: float = 0.0


@runtime_checkable
class Robot(Protocol):
    """A 5-axis robot (x, y, z mm; azimuth, tilt deg)."""

    name: str

    async def connect(self) -> None:
        """Open the link; raise RobotConnectionLost if the controller cannot be reached."""

    async def close(self) -> None:
        """Close the link; safe to call twice."""

    async def read_joints(self) -> Joints:
        """The actual joint position."""

    async def move_to(
        self, target: Joints, speed: float = 1.0, timeout_s: float | None = None
    ) -> Joints:
        """Move to ``target`` and wait until in position (settled); return the actual joints.

        ``speed`` is a fraction of the configured maximum (0 < speed <= 1). The target is checked
        against the driver's joint limits before anything is sent (RobotLimitError). Raises
        RobotTimeout if not in position within ``timeout_s`` (None: the driver's configured move
        timeout), RobotFault/RobotEStop if the
        controller reports one during the move.
        """

    async def stop(self) -> None:
        """Stop any motion now (best effort: never raises for an already stopped robot)."""

    async def status(self) -> RobotStatus:
        """The controller's status bits."""


@dataclass(frozen=True)
class Frame:
    """One grabbed image. ``image`` is uint8 greyscale HxW; ``timestamp`` in s (driver clock:
    host ``time.monotonic()`` for the SDK and folder drivers, simulated s for ``sim``), the
    exposure instant as well as the driver knows it.

    ``frame_id``: the device's own frame counter when it has one (pylon BlockID, GenTL frame
    id, the simulated camera's grab number), else None. ``not_before``: the host monotonic
    instant (s) the grab guaranteed the frame was exposed after (None: no guarantee given).
    ``window``: (x0, y0, width, height) px of the sensor's frame that ``image`` is, when the
    camera delivered a window (:class:`WindowedCamera`); None: the whole frame.
    """

    image: np.ndarray
    timestamp: float
    camera: str
    exposure_us: float
    sequence: int
    frame_id: int | None = None
    not_before: float | None = None
    window: tuple[int, int, int, int] | None = None


@runtime_checkable
class Camera(Protocol):
    """A machine-vision camera delivering Mono8 frames on a software trigger."""

    name: str

    async def open(self) -> None:
        """Open the device; raise CameraConnectionLost / CameraDriverMissing on failure."""

    async def close(self) -> None:
        """Release the device; safe to call twice."""

    async def grab(self, timeout_s: float | None = None,
                   not_before: float | None = None) -> Frame:
        """Trigger and return one frame; CameraTimeout / BadFrame / StaleFrame on failure.

        ``timeout_s`` None means the driver's configured grab timeout. ``not_before`` (host
        ``time.monotonic()`` s; None: the moment of the call): the frame must be exposed after
        it - the driver triggers no earlier (waiting until then, not counted in the timeout),
        flushes frames queued before it and refuses frames its device says are older
        (drivers/camera/base.py).
        """


@runtime_checkable
class WindowedCamera(Protocol):
    """A camera that can deliver a window of its frame (fewer bytes per grab)."""

    async def set_window(self, window: tuple[int, int, int, int] | None
                         ) -> tuple[int, int, int, int] | None:
        """Deliver the window (x0, y0, width, height) px of the frame from the next grab on
        (None: the whole frame again). Returns the window set - the camera may widen it to
        its increments, never narrow it - or None when the camera refuses (then the caller
        cuts the window from whole frames itself)."""
