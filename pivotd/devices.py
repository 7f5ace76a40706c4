"""Build the robot and camera drivers a config names, and hold them with their health.

``open_robot(config)`` and ``open_cameras(config)`` build the drivers through the registry
(:func:`pivotd.registry.create_driver`) without connecting them: call ``await robot.connect()``
and ``await camera.open()``, or use :class:`Devices`, which does both and tracks health.

When any device uses the ``sim`` driver, the simulated cell (``pivotd.drivers.sim.world.SimCell``)
is built once from ``sim.scene`` and shared through ``DriverContext.sim_cell``, so the simulated
cameras see the simulated robot. Pass the same ``sim_cell`` to both functions, or let
:func:`open_devices` build it.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass, field
from typing import Any

from pivotd.config import CAMERA_NAMES, PivotdConfig
from pivotd.errors import CameraConnectionLost, ConfigError, PivotdError, RobotError
from pivotd.protocols import Camera, Frame, Robot
from pivotd.registry import DriverContext, create_driver

log = logging.getLogger("pivotd.devices")


def open_sim_cell(config: PivotdConfig) -> Any:
    """The simulated cell of ``sim.scene``, or None when no device uses the ``sim`` driver."""
    if not config.uses_sim():
        return None
    if config.sim.scene is None:
        raise ConfigError("sim.scene: required when a driver is sim")
    from pivotd.drivers.sim.world import SimCell

    cell = SimCell.from_file(config.sim.scene)
    if config.sim.render_processes:  # the cameras' renderer off the event loop's process
        cell.start_render_workers()
    return cell


def _context(config: PivotdConfig, key_path: str, sim_cell: Any) -> DriverContext:
    # config_dir lets drivers resolve their own relative paths (a folder camera's images).
    return DriverContext(key_path=key_path, sim_cell=sim_cell,
                         extra={"config_dir": config.config_dir})


def open_robot(config: PivotdConfig, sim_cell: Any = None) -> Robot:
    """Build (not connect) the robot driver of ``config.robot``.

    ``sim_cell``: the shared simulated cell; built from ``sim.scene`` when the driver is ``sim``
    and none is given.
    """
    if sim_cell is None and config.robot.get("driver") == "sim":
        sim_cell = open_sim_cell(config)
    return create_driver("robot", "robot", config.robot, _context(config, "robot", sim_cell))


def open_cameras(config: PivotdConfig, sim_cell: Any = None) -> dict[str, Camera]:
    """Build (not open) the cameras ``x`` and ``y`` of ``config.cameras``."""
    if sim_cell is None and any(c.get("driver") == "sim" for c in config.cameras.values()):
        sim_cell = open_sim_cell(config)
    return {
        name: create_driver("camera", name, config.cameras[name],
                            _context(config, f"cameras.{name}", sim_cell))
        for name in CAMERA_NAMES
    }


class HealthTrackedCamera:
    """A camera wrapper that records in ``flags[name]`` whether the device is still there.

    A grab that raises CameraConnectionLost marks the camera not ok; a good grab marks it ok
    again. Every other attribute is the wrapped driver's.
    """

    def __init__(self, camera: Camera, flags: dict[str, bool]) -> None:
        self._camera = camera
        self._flags = flags
        self.name = camera.name

    @property
    def wrapped(self) -> Camera:
        return self._camera

    async def open(self) -> None:
        await self._camera.open()
        self._flags[self.name] = True

    async def close(self) -> None:
        await self._camera.close()

    async def grab(self, timeout_s: float | None = None,
                   not_before: float | None = None) -> Frame:
        """Grab through the driver; None uses the driver's configured grab timeout."""
        try:
            frame = await self._camera.grab(timeout_s, not_before=not_before)
        except CameraConnectionLost:
            self._flags[self.name] = False
            raise
        self._flags[self.name] = True
        return frame

    def __getattr__(self, item: str) -> Any:
        return getattr(self._camera, item)


@dataclass
class Devices:
    """The robot, the two cameras and the shared simulated cell (None on a real cell).

    Health flags (read by the PLC status bits and the watchdog health check): ``robot_ok`` is
    True while the robot link is up and the controller reports neither fault nor e-stop;
    ``camera_ok[name]`` while the camera is open and its last grab did not lose the device.
    """

    robot: Robot
    cameras: dict[str, Camera]
    sim_cell: Any = None
    robot_ok: bool = False
    camera_ok: dict[str, bool] = field(default_factory=dict)
    connected: bool = False

    async def connect_all(self, timeout_s: float = 20.0) -> None:
        """Connect the robot, open both cameras (each bounded by ``timeout_s``).

        Raises the driver's typed error (RobotConnectionLost, CameraConnectionLost, ...) after
        closing whatever was already opened. The simulated cell needs no start: it runs
        inside the drivers' calls.
        """
        device = "robot"
        try:
            await asyncio.wait_for(self.robot.connect(), timeout_s)
            self.robot_ok = True
            for name, camera in self.cameras.items():
                device = f"camera {name}"
                await asyncio.wait_for(camera.open(), timeout_s)
                self.camera_ok[name] = True
        except TimeoutError:
            await self.close_all()
            error = RobotError if device == "robot" else CameraConnectionLost
            raise error(f"{device} did not connect within {timeout_s:g} s") from None
        except BaseException:
            await self.close_all()
            raise
        self.connected = True

    async def refresh_health(self, timeout_s: float = 2.0) -> bool:
        """Poll the robot's status (bounded by ``timeout_s``) and update ``robot_ok``.

        Returns True if every device is healthy. Never raises for a device problem.
        """
        if not self.connected:
            return False
        try:
            status = await asyncio.wait_for(self.robot.status(), timeout_s)
            self.robot_ok = bool(status.connected and not status.fault and not status.estop)
        except (PivotdError, OSError, TimeoutError) as exc:
            if self.robot_ok:
                log.warning("robot health check failed: %s", exc)
            self.robot_ok = False
        return self.healthy()

    def healthy(self) -> bool:
        """True if the robot and both cameras are ok (as last seen)."""
        return self.robot_ok and all(self.camera_ok.get(n, False) for n in self.cameras)

    async def stop_robot(self, timeout_s: float = 5.0) -> None:
        """Stop any motion (best effort, bounded)."""
        try:
            await asyncio.wait_for(self.robot.stop(), timeout_s)
        except (PivotdError, OSError, TimeoutError) as exc:
            log.warning("robot stop failed: %s", exc)

    async def close_all(self, timeout_s: float = 5.0) -> None:
        """Close the cameras, the robot and stop the simulated cell; safe to call twice."""
        for name, camera in self.cameras.items():
            try:
                await asyncio.wait_for(camera.close(), timeout_s)
            except Exception as exc:  # closing must go on for the others
                log.warning("camera %s close failed: %s", name, exc)
            self.camera_ok[name] = False
        try:
            await asyncio.wait_for(self.robot.close(), timeout_s)
        except Exception as exc:
            log.warning("robot close failed: %s", exc)
        self.robot_ok = False
        if self.sim_cell is not None:
            # SimCell.stop: its render threads and any Modbus servers it started; idempotent
            try:
                await asyncio.wait_for(self.sim_cell.stop(), timeout_s)
            except Exception as exc:
                log.warning("simulated cell stop failed: %s", exc)
        self.connected = False


def open_devices(config: PivotdConfig) -> Devices:
    """Build (not connect) every device of ``config``, sharing one simulated cell."""
    sim_cell = open_sim_cell(config)
    robot = open_robot(config, sim_cell)
    cameras = open_cameras(config, sim_cell)
    flags = {n: False for n in cameras}
    tracked: dict[str, Camera] = {n: HealthTrackedCamera(c, flags) for n, c in cameras.items()}
    return Devices(robot=robot, cameras=tracked, sim_cell=sim_cell, camera_ok=flags)
