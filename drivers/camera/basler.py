"""Basler cameras through pypylon: Mono8, software trigger, exposure, gain and ROI from config.

pypylon is imported at module level on purpose: when it is missing, importing this module fails
and the registry turns the ImportError into "camera 'x' uses driver 'basler': install
pivotd[basler]".

Device selection: ``serial_number`` if given, else the ``index``-th device pylon enumerates
(0 = first). On open the driver sets PixelFormat=Mono8, the ROI (width/height first, then the
offsets, since the offsets' maxima depend on the size), exposure and gain, then
TriggerSelector=FrameStart, TriggerMode=On, TriggerSource=Software. A grab executes the software
trigger and waits for the frame.

Pylon camera emulator (``PYLON_CAMEMU=N`` in the environment before the devices are enumerated;
serials 0815-0000, 0815-0001, ...): with ``emulator_image_folder`` set, the driver sets
ImageFilename to that folder, ImageFileMode=On and TestImageSelector=Off. The emulator loads the
folder's images when acquisition starts (measured with pypylon 26.10), so in that mode the
driver starts and stops acquisition around every grab (~15 ms): each grab then shows the file
the feeder (:mod:`pivotd.drivers.sim.feeder`) wrote last. The emulator delivers the file's own size
when the ROI is larger than the file; the driver checks every frame's size against the
configured ROI and raises BadFrame on a mismatch.

Tip windows (``set_window``, pivotd.protocols.WindowedCamera): OffsetX / OffsetY / Width /
Height of the window within the configured ROI, widened to the device's increments, set with
the acquisition stopped; a device that refuses keeps the ROI (the caller cuts the window from
whole frames). Not with ``emulator_image_folder`` (the emulator does not cut fed files at the
offsets): refused there.

Every SDK call runs on one dedicated worker thread per camera, so the event loop never blocks
and one camera is never used by two threads at once (drivers/camera/base.py).

Fresh frames (the base's rule): the software trigger is executed only after the grab's
``not_before`` (the jobs: the robot's in-position plus the settle time); results queued before
the trigger are flushed; a result whose ``BlockID`` does not increase over the previous one is
a repeat and is dropped; when the device has a timestamp latch (``TimestampLatch`` /
``TimestampLatchValue`` on USB3, ``GevTimestampControlLatch`` / ``GevTimestampValue`` on
GigE) the device time is latched just before the trigger and a result whose ``TimeStamp`` is
older is dropped. The emulator has neither timestamps nor a latch (TimeStamp 0, measured) and
restarts its ``BlockID`` at every acquisition start, so with ``emulator_image_folder`` the
frame's age is the fed file's modification time: the driver starts the acquisition only once
the folder holds an image written at or after ``not_before``. The frame feeder stamps each
file with the instant its render began, on a robot at rest (drivers/sim/feeder.py), so
the feeder and the camera agree on when a frame shows the robot at rest.
"""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pypylon import genicam, pylon

from pivotd.drivers.camera.base import (
    RawFrame,
    ThreadedCamera,
    monotonic_from_wall,
    read_back_window,
    wall_from_monotonic,
    widened_window,
)
from pivotd.errors import (
    BadFrame,
    CameraConnectionLost,
    CameraError,
    ConfigError,
)

EMULATOR_DEVICE_CLASS = "BaslerCamEmu"
EXPOSURE_NODES = ("ExposureTimeAbs", "ExposureTime")
_RETURN = pylon.TimeoutHandling_Return  # time-outs return an invalid result, not raise


@dataclass(frozen=True)
class RoiSettings:
    """Region of interest on the sensor, px. Unset width/height keep the camera's value."""

    offset_x: int = field(default=0, metadata={"min": 0, "doc": "left edge of the ROI, px"})
    offset_y: int = field(default=0, metadata={"min": 0, "doc": "top edge of the ROI, px"})
    width: int | None = field(default=None, metadata={"min": 1, "doc": "ROI width, px"})
    height: int | None = field(default=None, metadata={"min": 1, "doc": "ROI height, px"})


@dataclass(frozen=True)
class BaslerSettings:
    """Settings of the ``basler`` driver (see the module docstring)."""

    serial_number: str | None = field(
        default=None, metadata={"doc": "device serial number (default: select by index)"}
    )
    index: int = field(
        default=0, metadata={"min": 0, "doc": "n-th enumerated device when no serial is given"}
    )
    exposure_us: float | None = field(
        default=None, metadata={"min": 1.0, "doc": "exposure time, us (default: keep)"}
    )
    gain_db: float | None = field(
        default=None, metadata={"min": 0.0, "doc": "gain, dB (node Gain; default: keep)"}
    )
    gain_raw: int | None = field(
        default=None, metadata={"min": 0, "doc": "raw gain (node GainRaw, older GigE models)"}
    )
    roi: RoiSettings = field(default_factory=RoiSettings, metadata={"doc": "region of interest"})
    grab_timeout_s: float = field(
        default=2.0, metadata={"min": 0.0, "max": 600.0, "doc": "default grab timeout, s"}
    )
    emulator_image_folder: str | None = field(
        default=None,
        metadata={"doc": "pylon emulator only: folder whose image every grab delivers"},
    )

    def validate(self) -> None:
        if self.gain_db is not None and self.gain_raw is not None:
            raise ConfigError("gain_db: give gain_db or gain_raw, not both")


log = logging.getLogger(__name__)


def _fed_image_size(folder: Path) -> tuple[int, int] | None:
    """(width, height) px of the first image in an emulator folder, None if there is none."""
    import cv2

    for path in sorted(folder.iterdir()) if folder.is_dir() else ():
        if path.suffix.lower() in (".bmp", ".png", ".tif", ".tiff", ".jpg", ".jpeg"):
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if image is not None:
                return int(image.shape[1]), int(image.shape[0])
    return None


#: how often the emulator path looks for a fed image newer than the grab's not_before, s
FED_IMAGE_POLL_S = 0.005
FED_IMAGE_SUFFIXES = (".bmp", ".png", ".tif", ".tiff", ".jpg", ".jpeg")
#: (latch command, latched value) node pairs, SFNC (USB3) first, then GigE
TIMESTAMP_LATCHES = (("TimestampLatch", "TimestampLatchValue"),
                     ("GevTimestampControlLatch", "GevTimestampValue"))


class BaslerCamera(ThreadedCamera):
    """A Basler camera (or the pylon emulator) delivering Mono8 frames on a software trigger."""

    thread_prefix = "basler"
    settings_class = BaslerSettings

    def __init__(
        self, name: str, settings: BaslerSettings, key_path: str = "", base_dir: Path | None = None
    ) -> None:
        super().__init__(name, settings.grab_timeout_s)
        self.settings = settings
        self.key_path = key_path or f"cameras.{name}"
        folder = settings.emulator_image_folder
        if folder is not None and not Path(folder).is_absolute():
            folder = str((base_dir or Path.cwd()) / folder)
        self._image_folder = folder
        self._camera: Any = None
        self._restart_per_grab = folder is not None
        self._expected_shape: tuple[int, int] = (0, 0)
        self._frame_shape: tuple[int, int] = (0, 0)
        self._frame_offset: tuple[int, int] = (0, 0)
        self._latch: tuple[Any, Any] | None = None
        self.serial_number = ""

    @property
    def instant_camera(self) -> Any:
        """The open pylon InstantCamera (None when closed), for diagnostics and fault injection.

        Only touch it from the camera's own worker thread or while no grab is running.
        """
        return self._camera

    def _open_blocking(self) -> None:
        factory = pylon.TlFactory.GetInstance()
        try:
            devices = list(factory.EnumerateDevices())
        except genicam.GenericException as exc:
            raise CameraConnectionLost(
                f"camera {self.name!r}: pylon enumeration failed: {_first_line(exc)}"
            ) from exc
        device = self._select(devices)
        try:
            camera = pylon.InstantCamera(factory.CreateDevice(device))
            # pylon's own software-trigger configuration: on open it switches every other
            # trigger off and FrameStart to software (a camera left with, say, an
            # AcquisitionStart trigger by another program would never deliver).
            camera.RegisterConfiguration(pylon.SoftwareTriggerConfiguration(),
                                         pylon.RegistrationMode_ReplaceAll, pylon.Cleanup_Delete)
            camera.Open()
        except genicam.GenericException as exc:
            raise CameraConnectionLost(
                f"camera {self.name!r}: cannot open Basler {device.GetSerialNumber()}: "
                f"{_first_line(exc)}"
            ) from exc
        self._camera = camera
        self.serial_number = device.GetSerialNumber()
        try:
            self._configure(camera, device.GetDeviceClass() == EMULATOR_DEVICE_CLASS)
        except BaseException:
            self._close_blocking()
            raise

    def _needs_release(self) -> bool:
        return self._camera is not None

    def _select(self, devices: list[Any]) -> Any:
        serials = [d.GetSerialNumber() for d in devices]
        wanted = self.settings.serial_number
        if wanted is not None:
            for device in devices:
                if device.GetSerialNumber() == wanted:
                    return device
            found = ", ".join(serials) or "none"
            raise CameraConnectionLost(
                f"camera {self.name!r}: no Basler camera with serial {wanted} (found: {found})"
            )
        if self.settings.index >= len(devices):
            found = ", ".join(serials) or "none"
            raise CameraConnectionLost(
                f"camera {self.name!r}: Basler camera #{self.settings.index} not found "
                f"({len(devices)} found: {found})"
            )
        return devices[self.settings.index]

    def _configure(self, camera: Any, is_emulator: bool) -> None:
        s = self.settings
        node_map = camera.GetNodeMap()
        if "Mono8" not in camera.PixelFormat.Symbolics:
            raise CameraError(f"camera {self.name!r}: Basler {self.serial_number} has no Mono8")
        camera.PixelFormat.Value = "Mono8"
        if s.emulator_image_folder is not None:
            if not is_emulator:
                raise ConfigError(
                    f"{self.key_path}.emulator_image_folder: Basler {self.serial_number} is "
                    "not a pylon camera emulator"
                )
            folder = Path(self._image_folder or "")
            if not folder.is_dir():
                raise ConfigError(
                    f"{self.key_path}.emulator_image_folder: {folder} does not exist"
                )
            camera.ImageFilename.Value = str(folder)
            camera.ImageFileMode.Value = "On"
            camera.TestImageSelector.Value = "Off"
        roi = s.roi
        width, height = roi.width, roi.height
        if s.emulator_image_folder is not None and (width is None or height is None):
            # The emulator's default ROI (1024 x 1040) would silently deliver the top-left
            # crop of a fed frame: default the size to the fed image's.
            fed = _fed_image_size(Path(self._image_folder or ""))
            if fed is None:
                log.warning("camera %r: no image in %s yet; the emulator's default ROI applies",
                            self.name, self._image_folder)
            else:
                width = fed[0] if width is None else width
                height = fed[1] if height is None else height
        # Offsets first to 0 so any size fits, then the size, then the offsets.
        self._set(camera.OffsetX, 0, "roi.offset_x")
        self._set(camera.OffsetY, 0, "roi.offset_y")
        if width is not None:
            self._set(camera.Width, width, "roi.width")
        if height is not None:
            self._set(camera.Height, height, "roi.height")
        self._set(camera.OffsetX, roi.offset_x, "roi.offset_x")
        self._set(camera.OffsetY, roi.offset_y, "roi.offset_y")
        self._expected_shape = (int(camera.Height.Value), int(camera.Width.Value))
        self._frame_shape = self._expected_shape  # the configured frame (windows are in it)
        self._frame_offset = (int(camera.OffsetX.Value), int(camera.OffsetY.Value))
        # GigE models name the exposure ExposureTimeAbs, USB/SFNC ones ExposureTime; some (the
        # emulator) expose both and honour only ExposureTimeAbs, so every one present is set.
        exposures = [n for n in (_first_node(node_map, k) for k in EXPOSURE_NODES) if n]
        if s.exposure_us is not None:
            if not exposures:
                raise ConfigError(f"{self.key_path}.exposure_us: camera has no exposure node")
            for node in exposures:
                self._set(node, s.exposure_us, "exposure_us")
        self.exposure_us = float(exposures[0].GetValue()) if exposures else 0.0
        if s.gain_db is not None:
            gain = _first_node(node_map, "Gain")
            if gain is None:
                raise ConfigError(f"{self.key_path}.gain_db: camera has no Gain node (gain_raw?)")
            self._set(gain, s.gain_db, "gain_db")
        if s.gain_raw is not None:
            gain = _first_node(node_map, "GainRaw")
            if gain is None:
                raise ConfigError(f"{self.key_path}.gain_raw: camera has no GainRaw node")
            self._set(gain, s.gain_raw, "gain_raw")
        camera.TriggerSelector.Value = "FrameStart"
        camera.TriggerMode.Value = "On"
        camera.TriggerSource.Value = "Software"
        self._latch = None
        for command, value in TIMESTAMP_LATCHES:
            latch, latched = node_map.GetNode(command), node_map.GetNode(value)
            if (latch is not None and latch.IsValid() and latched is not None
                    and latched.IsValid()):
                self._latch = (latch, latched)
                break
        if not self._restart_per_grab:
            camera.StartGrabbing(pylon.GrabStrategy_OneByOne)

    def _set_window_blocking(self, window: tuple[int, int, int, int] | None
                             ) -> tuple[int, int, int, int] | None:
        """OffsetX/OffsetY/Width/Height of ``window`` within the configured ROI, widened to
        the device's increments; acquisition is stopped meanwhile (the size cannot change
        while grabbing). A device that refuses keeps the configured frame (None). Not with
        fed images: the emulator does not cut a fed file at the offsets."""
        camera = self._camera
        if camera is None or (window is not None and self._restart_per_grab):
            return None
        fh, fw = self._frame_shape
        ox, oy = self._frame_offset

        def inc(node: Any) -> int:
            try:
                return max(int(node.GetInc()), 1)
            except genicam.GenericException:
                return 1

        widened = widened_window(window, self._frame_shape, self._frame_offset, tuple(
            inc(n) for n in (camera.OffsetX, camera.OffsetY, camera.Width, camera.Height)))
        if widened is None:
            return None
        x0, y0, w, h = widened
        grabbing = camera.IsGrabbing()
        if grabbing:
            camera.StopGrabbing()
        try:
            for node, value in ((camera.OffsetX, ox), (camera.OffsetY, oy), (camera.Width, w),
                                (camera.Height, h), (camera.OffsetX, ox + x0),
                                (camera.OffsetY, oy + y0)):
                node.SetValue(value)
            device = tuple(int(n.Value) for n in (camera.OffsetX, camera.OffsetY,
                                                   camera.Width, camera.Height))
            self._expected_shape = (device[3], device[2])
            got: tuple[int, int, int, int] | None = read_back_window(
                (x0, y0, w, h), device, (ox, oy), (fh, fw), self.name)  # type: ignore[arg-type]
        except (genicam.GenericException, ValueError) as exc:
            log.info("camera %r: window %s refused: %s", self.name, window, _first_line(exc))
            for node, value in ((camera.OffsetX, ox), (camera.OffsetY, oy),
                                (camera.Width, fw), (camera.Height, fh)):
                with contextlib.suppress(genicam.GenericException):
                    node.SetValue(value)
            self._expected_shape = (int(camera.Height.Value), int(camera.Width.Value))
            got = None
        finally:
            if grabbing:
                camera.StartGrabbing(pylon.GrabStrategy_OneByOne)
        return got

    def _set(self, node: Any, value: float, key: str) -> None:
        try:
            node.SetValue(value)
        except genicam.OutOfRangeException as exc:
            raise ConfigError(
                f"{self.key_path}.{key}: {value} is outside the camera's range "
                f"[{node.GetMin()}, {node.GetMax()}]"
            ) from exc
        except genicam.GenericException as exc:
            raise ConfigError(
                f"{self.key_path}.{key}: camera refused {value}: {_first_line(exc)}"
            ) from exc

    def _close_blocking(self) -> None:
        camera, self._camera = self._camera, None
        if camera is None:
            return
        try:
            if camera.IsGrabbing():
                camera.StopGrabbing()
            camera.Close()
            camera.DestroyDevice()
        except genicam.GenericException:
            pass  # the device may already be gone; releasing it is best effort

    # --- grab -----------------------------------------------------------------------------
    def _grab_blocking(self, deadline: float, not_before: float | None) -> RawFrame:
        camera = self._camera
        timeout_s = self.current_timeout_s
        if camera is None:
            raise CameraError(f"camera {self.name!r}: grab on a camera that is not open")

        def remaining_ms() -> int:
            return max(0, int((deadline - time.monotonic()) * 1000))

        origin_s = None
        frame_id = device_time = floor = None
        try:
            if self._restart_per_grab:
                if not_before is not None:
                    origin_s = self._wait_for_fed_image(deadline, not_before, timeout_s)
                camera.StartGrabbing(pylon.GrabStrategy_OneByOne)
            else:
                self._drop_stale_results(camera)
            try:
                ready = camera.WaitForFrameTriggerReady(remaining_ms(), _RETURN)
                if not ready:
                    raise self._timeout(timeout_s, "not ready for a trigger")
                if self._latch is not None:
                    self._latch[0].Execute()
                    floor = int(self._latch[1].GetValue())
                triggered_s = time.monotonic()
                camera.ExecuteSoftwareTrigger()
                result = camera.RetrieveResult(remaining_ms(), _RETURN)
                if result is None or not result.IsValid():
                    raise self._timeout(timeout_s, "no frame")
                try:
                    if not result.GrabSucceeded():
                        raise BadFrame(
                            f"camera {self.name!r}: grab failed: {result.ErrorDescription} "
                            f"(error 0x{result.ErrorCode:x})"
                        )
                    image = np.array(result.GetArray(), dtype=np.uint8, copy=True)
                    if not self._restart_per_grab:  # the emulator restarts BlockID per start
                        frame_id = int(result.BlockID)
                    stamp = int(result.TimeStamp)
                    device_time = stamp if stamp > 0 else None  # 0: no device timestamp
                finally:
                    result.Release()
            finally:
                if self._restart_per_grab and camera.IsGrabbing():
                    camera.StopGrabbing()
        except genicam.TimeoutException as exc:
            raise self._timeout(timeout_s, "no frame") from exc
        except genicam.GenericException as exc:
            if _device_removed(camera):
                raise CameraConnectionLost(
                    f"camera {self.name!r}: Basler {self.serial_number} was removed"
                ) from exc
            raise CameraConnectionLost(
                f"camera {self.name!r}: pylon error: {_first_line(exc)}"
            ) from exc
        if image.ndim != 2 or image.shape != self._expected_shape:
            h, w = self._expected_shape
            raise BadFrame(
                f"camera {self.name!r}: frame is {image.shape[1] if image.ndim > 1 else '?'}x"
                f"{image.shape[0]} px, expected {w}x{h} px"
            )
        return RawFrame(image=image, triggered_s=triggered_s, frame_id=frame_id,
                        device_time=device_time,
                        device_time_floor=floor if device_time is not None else None,
                        origin_s=origin_s)

    def _wait_for_fed_image(self, deadline: float, not_before: float, timeout_s: float) -> float:
        """Wait until the emulator's folder holds an image written at or after
        ``not_before``; its modification time on the host monotonic clock."""
        folder = Path(self._image_folder or "")
        not_before_ns = int(wall_from_monotonic(not_before) * 1e9)
        while True:
            newest = _newest_mtime_ns(folder)
            if newest is not None and newest >= not_before_ns:
                return monotonic_from_wall(newest / 1e9)
            if time.monotonic() >= deadline:
                raise self._timeout(timeout_s, f"no image fed into {folder} after the grab's "
                                    "not_before (robot in position)")
            time.sleep(FED_IMAGE_POLL_S)

    @staticmethod
    def _drop_stale_results(camera: Any) -> None:
        # A frame that arrived after an earlier grab timed out must not be taken for this one.
        for _ in range(64):  # bounded: the queue holds at most MaxNumBuffer results
            result = camera.RetrieveResult(0, _RETURN)
            if result is None or not result.IsValid():
                return
            result.Release()



def _newest_mtime_ns(folder: Path) -> int | None:
    """Modification time (wall ns) of the newest image in ``folder``, None if there is none."""
    newest = None
    try:
        entries = list(folder.iterdir())
    except OSError:
        return None
    for path in entries:
        if path.suffix.lower() not in FED_IMAGE_SUFFIXES:
            continue
        try:
            mtime = path.stat().st_mtime_ns
        except OSError:
            continue
        newest = mtime if newest is None else max(newest, mtime)
    return newest


def _first_node(node_map: Any, *names: str) -> Any:
    for name in names:
        node = node_map.GetNode(name)  # a PlaceholderParameter (IsValid() False) when absent
        if node is not None and node.IsValid() and genicam.IsWritable(node):
            return node
    return None


def _device_removed(camera: Any) -> bool:
    try:
        return bool(camera.IsCameraDeviceRemoved())
    except genicam.GenericException:
        return True  # the device cannot even answer that


def _first_line(exc: BaseException) -> str:
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
