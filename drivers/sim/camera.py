"""The ``sim`` camera driver: a camera of the in-process simulated cell
(drivers/sim/world.py).

Implements the Camera protocol of pivotd/protocols.py. Each grab renders what the camera sees
of the tool at the robot's TRUE pose at that instant, and applies the scene's camera faults
that are due on this grab (scene ``camera_faults``): timeout (CameraTimeout after the grab's
timeout), slow (the frame after ``delay_s``, or CameraTimeout if that is longer than the
timeout), disconnect (CameraConnectionLost), and the image faults (blank, saturated,
half-exposed frames, the tool out of view, a second object or tool, dust on the tip), which
deliver a frame that the vision pipeline has to refuse or survive, and the stale faults
(repeat_previous, frozen: an image of another moment under a fresh frame counter and
timestamp, drivers/sim/stale.py).

Fresh frames: the same guarantee as the SDK drivers (drivers/camera/base.py): a grab
with ``not_before`` (host ``time.monotonic()`` s) waits until then and renders the robot's
true pose after it; ``Frame.frame_id`` is the camera's grab number.

Times (timeouts, delays, frame timestamps) are simulated seconds of the cell's SimClock. A
grab takes ``cameras.<view>.transfer_s`` of simulated time (exposure and readout; the frame's
timestamp is the exposure instant); the rendering itself takes none (the cell's clock stands
still meanwhile).

Config (``cameras.<name>``)::

    driver: sim
    view: x        # which camera of the cell: x or y (default: the camera's name)
    windows: true  # deliver a window of the frame when asked (false: refuse)
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from pivotd.configtools import from_mapping
from pivotd.drivers.sim.scene import STALE_FAULTS
from pivotd.errors import CameraConnectionLost, CameraTimeout, ConfigError
from pivotd.protocols import Frame
from pivotd.registry import DriverContext


@dataclass(frozen=True)
class SimCameraSettings:
    """Settings of a ``sim`` camera."""

    view: Literal["x", "y"] | None = field(default=None, metadata={
        "doc": "which camera of the simulated cell (x or y); default: the camera's name"})
    grab_timeout_s: float = field(default=2.0, metadata={
        "min": 0.001, "max": 600.0, "doc": "grab timeout when the caller gives none (sim s)"})
    windows: bool = field(default=True, metadata={
        "doc": "deliver a window of the frame when asked (set_window); false: refuse, as a "
               "camera without the feature"})


class SimCamera:
    """A simulated camera of ``cell`` (a pivotd.drivers.sim.world.SimCell) looking as ``view``."""

    def __init__(self, name: str, cell: Any, view: str, grab_timeout_s: float = 2.0,
                 windows: bool = True) -> None:
        if view not in ("x", "y"):
            raise ValueError(f"camera {name!r}: view must be 'x' or 'y', got {view!r}")
        self.name = name
        self.cell = cell
        self.view = view
        self.grab_timeout_s = grab_timeout_s
        self.exposure_us = float(cell.scene.cameras.camera(view).exposure_us)
        self.transfer_s = float(cell.scene.cameras.camera(view).transfer_s)
        self.is_open = False
        self.last_frame: Any = None  # the last CellFrame (image, truth, faults): for tests
        self.frames_delivered = 0
        self.grabs_attempted = 0
        section = cell.scene.cameras.camera(view)
        self.sensor_shape = (int(section.height_px), int(section.width_px))
        self.windows = windows
        self.window: tuple[int, int, int, int] | None = None
        self.windows_set = 0  # set_window calls that changed the window (for tests)

    @classmethod
    def from_config(cls, name: str, settings: Mapping[str, Any],
                    context: DriverContext) -> SimCamera:
        """Build from the camera's config mapping (without ``driver``); the cell comes from
        ``context.sim_cell``."""
        path = context.key_path or f"cameras.{name}"
        parsed = from_mapping(SimCameraSettings, dict(settings), path)
        view = parsed.view
        if view is None:
            if name not in ("x", "y"):
                raise ConfigError(f"{path}.view: required (x or y) for the sim camera {name!r}")
            view = name
        if context.sim_cell is None:
            raise ConfigError(f"{path}: the sim camera needs the simulated cell "
                              "(sim.scene in the config)")
        return cls(name, context.sim_cell, view, parsed.grab_timeout_s, parsed.windows)

    async def open(self) -> None:
        self.is_open = True

    async def set_window(self, window: tuple[int, int, int, int] | None
                         ) -> tuple[int, int, int, int] | None:
        """Deliver ``window`` (x0, y0, width, height) px of the frame from the next grab on
        (None: the whole frame); None when refused (``windows: false``, or a window not
        inside the sensor)."""
        if window is None:
            if self.window is not None:
                self.windows_set += 1
            self.window = None
            return None
        if not self.windows:
            return None
        x0, y0, w, h = (int(v) for v in window)
        height, width = self.sensor_shape
        if x0 < 0 or y0 < 0 or w < 16 or h < 16 or x0 + w > width or y0 + h > height:
            return None
        if self.window != (x0, y0, w, h):
            self.windows_set += 1
        self.window = (x0, y0, w, h)
        return self.window

    async def close(self) -> None:
        self.is_open = False

    async def grab(self, timeout_s: float | None = None,
                   not_before: float | None = None) -> Frame:
        """Render one frame (simulated seconds for the timeout, None: ``grab_timeout_s``),
        exposed after ``not_before`` (host monotonic s); see the module docstring."""
        if timeout_s is None:
            timeout_s = self.grab_timeout_s
        if not self.is_open:
            raise CameraConnectionLost(f"camera {self.name!r}: not open")
        if not timeout_s > 0:
            raise ValueError(f"camera {self.name!r}: timeout_s must be > 0, got {timeout_s}")
        if not_before is not None and not_before > time.monotonic():
            await asyncio.sleep(not_before - time.monotonic())
        self.grabs_attempted += 1
        clock = self.cell.clock
        number, faults = self.cell.next_grab(self.view)
        kinds = {f.kind for f in faults}
        if "disconnect" in kinds:
            raise CameraConnectionLost(
                f"camera {self.name!r}: device lost (simulated fault, grab {number})")
        if "timeout" in kinds:
            await clock.sleep(timeout_s)
            raise CameraTimeout(
                f"camera {self.name!r}: no frame within {timeout_s:g} s (simulated timeout, "
                f"grab {number})")
        delays = [f.delay_s for f in faults if f.kind == "slow"]
        if delays:
            delay = max(delays)
            if delay >= timeout_s:
                await clock.sleep(timeout_s)
                raise CameraTimeout(
                    f"camera {self.name!r}: no frame within {timeout_s:g} s (the simulated "
                    f"camera answers after {delay:g} s, grab {number})")
            await clock.sleep(delay)
        time_s = clock.now()
        joints = self.cell.flange_joints  # the exposure instant (unobserved error included)
        # in the cell's render process per view when started (render_worker.py), else threads
        frame = await self.cell.render_frame_async(self.view, faults, joints=joints,
                                                   grab_number=number, time_s=time_s)
        frame = self.cell.stale_frames.deliver(
            self.view, joints, frame, {f.kind for f in faults if f.kind in STALE_FAULTS})
        if self.transfer_s > 0:
            await clock.sleep(self.transfer_s)  # exposure and readout of a real camera
        self.last_frame = frame
        self.frames_delivered += 1
        image, window = frame.image, self.window
        if window is not None:  # the sensor reads out the window only
            x0, y0, w, h = window
            image = np.ascontiguousarray(image[y0:y0 + h, x0:x0 + w])
        return Frame(image=image, timestamp=time_s, camera=self.name,
                     exposure_us=self.exposure_us, sequence=self.frames_delivered,
                     frame_id=number, not_before=not_before, window=window)

    def __repr__(self) -> str:
        return f"SimCamera({self.name!r}, view={self.view!r}, open={self.is_open})"
