"""GenICam cameras through harvesters and a GenTL producer (.cti): Mono8 frames.

harvesters and genicam are imported at module level on purpose: when they are missing,
importing this module fails and the registry turns the ImportError into "camera 'x' uses driver
'genicam': install pivotd[genicam]".

Producer: ``cti`` (path to the vendor's GenTL producer). The GenTL simulator shipped in the
``genicam`` wheel (viky.cti) is used only when no ``cti`` is configured *and* ``simulator: true``
is set, so a real cell never silently grabs simulated frames. A producer is loaded once per
process: every camera on the same .cti shares one :class:`harvesters.core.Harvester` (a second
Harvester on the same producer sees no devices).

Device selection: ``serial_number`` if given, else the ``index``-th device of the producer.

Pixels: the driver asks for ``pixel_format`` (default Mono8) when the device offers it and
converts what arrives to Mono8: Mono10/12/14/16 (unpacked, 16-bit containers) keep the 8 most
significant bits, RGB8/BGR8/RGBa8/BGRa8 become luma, Bayer*8 are demosaiced to grey; any other
format raises BadFrame.

Triggering (``trigger``): ``software`` sets TriggerSelector=FrameStart, TriggerMode=On,
TriggerSource=Software and fires TriggerSoftware on every grab (acquisition runs from open);
``free_run`` lets the camera stream, drops the frames queued before the grab and skips the next
one (its exposure may have begun before the grab was asked for), so the frame returned was
exposed after the grab started (a grab costs up to two frame periods); ``auto`` (default) is
``software`` when the device has a TriggerSoftware node, else ``free_run`` (viky has none).
Exposure, gain and frame rate are set only when the device has the node (else a warning).
Acquisition runs from open to close (stopping it blocks, with the GIL held, until the current
frame is done).

Fresh frames (the base's rule, drivers/camera/base.py): the buffers queued before the
grab are flushed, the trigger (or, free-running, the frame after the skipped one) comes only
after the grab's ``not_before``; a buffer whose ``frame_id`` does not increase over the previous
one is dropped; when the device has a timestamp latch (``TimestampLatch`` /
``TimestampLatchValue`` or ``GevTimestampControlLatch`` / ``GevTimestampValue``) and its
buffers carry a timestamp, a buffer older than the device time latched before the trigger is
dropped. The GenTL simulator (viky) has frame ids but no timestamps (measured).

Tip windows (``set_window``, pivotd.protocols.WindowedCamera): OffsetX / OffsetY / Width /
Height of the window within the frame configured at open, widened to the device's increments.
A window the current one's size can hold keeps that size and moves by the offsets alone,
where the device lets them change while acquiring; any other change stops the acquisition
around it. The stop blocks, with the GIL held, until the frame being exposed is done (up to
a frame period free-running; software-triggered, no frame is in flight between grabs), so a
calibration stops only when its windows grow. A device without OffsetX /
OffsetY (the GenTL simulator) or one that refuses a value keeps the whole frame, and the caller
cuts the window from it. Every frame's size is checked against the window set (BadFrame).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import genicam as genicam_package
import numpy as np
from genicam.genapi import EAccessMode
from genicam.genapi import GenericException as GenApiError
from genicam.gentl import GenericException as GenTLError
from genicam.gentl import TimeoutException as GenTLTimeout
from harvesters.core import Harvester

from pivotd.drivers.camera.base import (
    RawFrame,
    ThreadedCamera,
    read_back_window,
    widened_window,
)
from pivotd.errors import (
    BadFrame,
    CameraConnectionLost,
    CameraError,
    CameraTimeout,
    ConfigError,
)

log = logging.getLogger("pivotd.camera.genicam")

SIMULATOR_NAMES = ("viky.cti", "TLSimu.cti")


def simulator_cti() -> Path:
    """The GenTL simulator producer inside the installed ``genicam`` wheel."""
    package_dir = Path(genicam_package.__file__).parent
    for name in SIMULATOR_NAMES:
        if (package_dir / name).is_file():
            return package_dir / name
    found = sorted(package_dir.glob("*.cti"))
    if not found:
        raise CameraConnectionLost(f"no GenTL simulator (.cti) in {package_dir}")
    return found[0]


@dataclass(frozen=True)
class GenicamSettings:
    """Settings of the ``genicam`` driver (see the module docstring)."""

    cti: str | None = field(default=None, metadata={"doc": "path of the GenTL producer (.cti)"})
    simulator: bool = field(
        default=False, metadata={"doc": "use the genicam wheel's GenTL simulator (no cti)"}
    )
    serial_number: str | None = field(
        default=None, metadata={"doc": "device serial number (default: select by index)"}
    )
    index: int = field(
        default=0, metadata={"min": 0, "doc": "n-th device of the producer when no serial"}
    )
    pixel_format: str = field(
        default="Mono8", metadata={"doc": "PixelFormat asked for; converted to Mono8"}
    )
    trigger: Literal["auto", "software", "free_run"] = field(
        default="auto", metadata={"doc": "software trigger, free run, or auto-detect"}
    )
    exposure_us: float | None = field(
        default=None, metadata={"min": 1.0, "doc": "exposure time, us (if the node exists)"}
    )
    gain_db: float | None = field(
        default=None, metadata={"min": 0.0, "doc": "gain, dB (if the node Gain exists)"}
    )
    frame_rate_hz: float | None = field(
        default=None,
        metadata={"min": 0.001, "doc": "AcquisitionFrameRate, Hz (free run; if it exists)"},
    )
    grab_timeout_s: float = field(
        default=2.0, metadata={"min": 0.0, "max": 600.0, "doc": "default grab timeout, s"}
    )

    def validate(self) -> None:
        if self.cti is not None and self.simulator:
            raise ConfigError("simulator: give cti or simulator: true, not both")
        if self.cti is None and not self.simulator:
            raise ConfigError(
                "cti: required (path of the GenTL producer .cti; simulator: true selects the "
                "GenTL simulator of the genicam wheel)"
            )


class _Producer:
    """One Harvester per .cti path, shared by the cameras on it and reset with the last one."""

    lock = threading.RLock()
    _shared: dict[str, tuple[Harvester, int]] = {}

    @classmethod
    def acquire(cls, cti: Path) -> Harvester:
        key = str(cti.resolve())
        with cls.lock:
            if key in cls._shared:
                # No update() here: it destroys the acquirers already open on this producer,
                # so devices plugged in later are seen once every camera on it has closed.
                harvester, users = cls._shared[key]
            else:
                harvester, users = Harvester(), 0
                try:
                    harvester.add_file(key, check_existence=True, check_validity=True)
                    harvester.update()
                except Exception:
                    harvester.reset()
                    raise
            cls._shared[key] = (harvester, users + 1)
            return harvester

    @classmethod
    def release(cls, cti: Path) -> None:
        key = str(cti.resolve())
        with cls.lock:
            if key not in cls._shared:
                return
            harvester, users = cls._shared[key]
            if users > 1:
                cls._shared[key] = (harvester, users - 1)
                return
            del cls._shared[key]
            harvester.reset()


def to_mono8(data: np.ndarray, width: int, height: int, pixel_format: str) -> np.ndarray:
    """Convert one GenTL image component (flat ``data``) to uint8 HxW; BadFrame if impossible."""
    fmt = pixel_format
    try:
        if fmt == "Mono8":
            return np.array(data, dtype=np.uint8).reshape(height, width)
        if fmt in ("Mono10", "Mono12", "Mono14", "Mono16"):
            bits = int(fmt[4:])
            wide = np.asarray(data).view(np.uint16).reshape(height, width)
            return (wide >> (bits - 8)).astype(np.uint8)
        if fmt in ("RGB8", "BGR8", "RGBa8", "BGRa8"):
            channels = 3 if fmt in ("RGB8", "BGR8") else 4
            pixels = np.asarray(data, dtype=np.uint8).reshape(height, width, channels)
            codes = {"RGB8": cv2.COLOR_RGB2GRAY, "BGR8": cv2.COLOR_BGR2GRAY,
                     "RGBa8": cv2.COLOR_RGBA2GRAY, "BGRa8": cv2.COLOR_BGRA2GRAY}
            return cv2.cvtColor(pixels, codes[fmt])
        if fmt in _BAYER_TO_GREY:
            raw = np.asarray(data, dtype=np.uint8).reshape(height, width)
            return cv2.cvtColor(raw, _BAYER_TO_GREY[fmt])
    except ValueError as exc:  # reshape: the buffer does not hold width x height pixels
        raise BadFrame(
            f"{fmt} buffer of {np.asarray(data).size} elements is not {width}x{height} px"
        ) from exc
    raise BadFrame(f"pixel format {fmt} cannot be converted to Mono8")


# GenICam names the 2x2 pattern from the top-left pixel; OpenCV names it from the second row's
# second pixel, hence the crossed names (GenICam BayerRG = OpenCV BayerBG).
_BAYER_TO_GREY = {
    "BayerRG8": cv2.COLOR_BayerBG2GRAY,
    "BayerBG8": cv2.COLOR_BayerRG2GRAY,
    "BayerGR8": cv2.COLOR_BayerGB2GRAY,
    "BayerGB8": cv2.COLOR_BayerGR2GRAY,
}


#: (latch command, latched value) node pairs, SFNC first, then GigE Vision
TIMESTAMP_LATCHES = (("TimestampLatch", "TimestampLatchValue"),
                     ("GevTimestampControlLatch", "GevTimestampValue"))


class GenicamCamera(ThreadedCamera):
    """A GenICam (GenTL) camera through harvesters delivering Mono8 frames."""

    thread_prefix = "genicam"
    settings_class = GenicamSettings

    def __init__(self, name: str, settings: GenicamSettings, key_path: str = "",
                 base_dir: Path | None = None) -> None:
        super().__init__(name, settings.grab_timeout_s)
        self.settings = settings
        self.key_path = key_path or f"cameras.{name}"
        if settings.cti is not None:
            cti = Path(settings.cti).expanduser()
            self.cti: Path | None = cti if cti.is_absolute() else (base_dir or Path.cwd()) / cti
        else:
            self.cti = None  # the simulator, located on open
        self.serial_number = ""
        self.trigger_mode: Literal["software", "free_run"] = "free_run"
        self._acquirer: Any = None
        self._harvester_cti: Path | None = None
        self._latch: tuple[str, str] | None = None
        # the frame configured at open (rows, columns px; OffsetX, OffsetY) and the size every
        # frame must have (None: the device has no Width / Height nodes)
        self._frame_shape: tuple[int, int] | None = None
        self._frame_offset = (0, 0)
        self._expected_shape: tuple[int, int] | None = None

    @property
    def node_map(self) -> Any:
        """The remote device's GenICam node map (None when closed), for diagnostics."""
        return self._acquirer.remote_device.node_map if self._acquirer is not None else None

    # --- open / close -------------------------------------------------------------------
    def _open_blocking(self) -> None:
        cti = self.cti or simulator_cti()
        if not cti.is_file():
            raise ConfigError(f"{self.key_path}.cti: {cti} does not exist")
        try:
            harvester = _Producer.acquire(cti)
        except (GenTLError, OSError, ValueError) as exc:
            raise CameraConnectionLost(
                f"camera {self.name!r}: cannot load GenTL producer {cti}: {exc}"
            ) from exc
        self._harvester_cti = cti
        try:
            self._acquirer = self._create(harvester, cti)
            self._configure()
        except BaseException:
            self._close_blocking()
            raise

    def _needs_release(self) -> bool:
        return self._acquirer is not None or self._harvester_cti is not None

    def _create(self, harvester: Harvester, cti: Path) -> Any:
        infos = list(harvester.device_info_list)
        serials = [str(getattr(info, "serial_number", "?")) for info in infos]
        found = ", ".join(serials) or "none"
        wanted = self.settings.serial_number
        if wanted is not None:
            matches = [info for info in infos if str(info.serial_number) == wanted]
            if not matches:
                raise CameraConnectionLost(
                    f"camera {self.name!r}: no device with serial {wanted} on {cti.name} "
                    f"(found: {found})"
                )
            info = matches[0]
        else:
            if self.settings.index >= len(infos):
                raise CameraConnectionLost(
                    f"camera {self.name!r}: device #{self.settings.index} not found on "
                    f"{cti.name} ({len(infos)} found: {found})"
                )
            info = infos[self.settings.index]
        try:
            with _Producer.lock:  # one create at a time on a shared Harvester
                acquirer = harvester.create(info)
        except (GenTLError, ValueError) as exc:
            raise CameraConnectionLost(
                f"camera {self.name!r}: cannot open {info.serial_number} on {cti.name}: {exc}"
            ) from exc
        self.serial_number = str(info.serial_number)
        return acquirer

    def _configure(self) -> None:
        s = self.settings
        nodes = self._acquirer.remote_device.node_map
        pixel_format = _node(nodes, "PixelFormat")
        if pixel_format is not None and s.pixel_format in pixel_format.symbolics:
            pixel_format.value = s.pixel_format
        elif pixel_format is not None and s.pixel_format != pixel_format.value:
            raise ConfigError(
                f"{self.key_path}.pixel_format: {s.pixel_format} is not offered "
                f"(device offers {', '.join(pixel_format.symbolics)})"
            )
        self._set_if_present(nodes, ("ExposureTime", "ExposureTimeAbs"), s.exposure_us,
                             "exposure_us")
        self._set_if_present(nodes, ("Gain",), s.gain_db, "gain_db")
        self._set_if_present(nodes, ("AcquisitionFrameRate", "AcquisitionFrameRateAbs"),
                             s.frame_rate_hz, "frame_rate_hz")
        exposures = [n for n in (_node(nodes, k) for k in ("ExposureTime", "ExposureTimeAbs"))
                     if n is not None]
        self.exposure_us = float(exposures[0].value) if exposures else 0.0
        self._latch = next(((c, v) for c, v in TIMESTAMP_LATCHES
                            if nodes.has_node(c) and nodes.has_node(v)), None)
        has_trigger = _node(nodes, "TriggerSoftware") is not None
        if s.trigger == "software" and not has_trigger:
            raise ConfigError(
                f"{self.key_path}.trigger: device {self.serial_number} has no TriggerSoftware "
                "node (use trigger: free_run)"
            )
        self.trigger_mode = "software" if s.trigger == "software" or (
            s.trigger == "auto" and has_trigger) else "free_run"
        if self.trigger_mode == "software":
            for key, value in (("TriggerSelector", "FrameStart"), ("TriggerMode", "On"),
                               ("TriggerSource", "Software")):
                node = _node(nodes, key)
                if node is not None:
                    node.value = value
        elif _node(nodes, "TriggerMode") is not None:
            nodes.TriggerMode.value = "Off"
        if nodes.has_node("Width") and nodes.has_node("Height"):
            self._frame_shape = (int(nodes.Height.value), int(nodes.Width.value))
        self._frame_offset = tuple(int(getattr(nodes, n).value) if nodes.has_node(n) else 0
                                   for n in ("OffsetX", "OffsetY"))  # type: ignore[assignment]
        self._expected_shape = self._frame_shape
        # Acquisition runs from open to close: stopping it blocks until the frame being exposed
        # is done, and the GenTL bindings hold the GIL meanwhile (measured with viky.cti), which
        # would stall the whole daemon for up to a frame period on every grab.
        self._acquirer.start()

    def _set_if_present(self, nodes: Any, names: tuple[str, ...], value: float | None,
                        key: str) -> None:
        if value is None:
            return
        for name in names:
            node = _node(nodes, name)
            if node is None:
                continue
            try:
                node.value = value
            except Exception as exc:  # genapi OutOfRange/Access errors have no common base here
                raise ConfigError(
                    f"{self.key_path}.{key}: device refused {value} for {name}: {exc}"
                ) from exc
            return
        log.warning("camera %r: device %s has no %s node; %s ignored", self.name,
                    self.serial_number, "/".join(names), key)

    def _set_window_blocking(self, window: tuple[int, int, int, int] | None
                             ) -> tuple[int, int, int, int] | None:
        """OffsetX/OffsetY/Width/Height of ``window`` within the frame configured at open,
        widened to the device's increments (see the module docstring); None: refused, the
        whole frame stays."""
        acquirer = self._acquirer
        if acquirer is None or self._frame_shape is None:
            return None
        nodes = acquirer.remote_device.node_map
        names = ("OffsetX", "OffsetY", "Width", "Height")
        if not all(nodes.has_node(n) for n in names):
            if window is not None:
                log.info("camera %r: device %s has no OffsetX/OffsetY: the tip window is cut "
                         "from whole frames", self.name, self.serial_number)
            return None
        fh, fw = self._frame_shape
        ox, oy = self._frame_offset
        node = {n: getattr(nodes, n) for n in names}
        increments = tuple(_increment(node[n]) for n in names)
        widened = widened_window(window, self._frame_shape, self._frame_offset, increments)
        if widened is None:
            return None
        x0, y0, w, h = widened
        ix, iy = increments[:2]
        current = {n: int(node[n].value) for n in names}
        cw, ch = current["Width"], current["Height"]
        if window is not None and (cw, ch) != (fw, fh) and cw >= w and ch >= h:
            # keep the window's size where it holds this one (never narrower than asked):
            # a move by the offsets needs no stop, so a calibration stops the acquisition
            # only when its windows grow
            sx = min(x0, fw - cw)
            sy = min(y0, fh - ch)
            sx -= (ox + sx) % ix
            sy -= (oy + sy) % iy
            # the asked window's far edges must stay inside
            ax, ay, aw, ah = (int(v) for v in window)
            if sx >= 0 and sy >= 0 and sx + cw >= ax + aw and sy + ch >= ay + ah:
                x0, y0, w, h = sx, sy, cw, ch
        target = {"OffsetX": ox + x0, "OffsetY": oy + y0, "Width": w, "Height": h}
        if target == current:
            self._expected_shape = (h, w)
            return (x0, y0, w, h)
        # a window of the same size moves by its offsets alone where the device allows that
        # while acquiring; a new size needs the acquisition stopped (TLParamsLocked)
        moves_only = (target["Width"], target["Height"]) == (current["Width"],
                                                             current["Height"])
        stop = not (moves_only and _writable(node["OffsetX"]) and _writable(node["OffsetY"]))
        acquiring = bool(acquirer.is_acquiring())
        if stop and acquiring:
            acquirer.stop()
        try:
            if moves_only and not stop:
                order = (("OffsetX", target["OffsetX"]), ("OffsetY", target["OffsetY"]))
            else:  # the offsets of the frame first, so that any size fits, then the window's
                order = (("OffsetX", ox), ("OffsetY", oy), ("Width", w), ("Height", h),
                         ("OffsetX", target["OffsetX"]), ("OffsetY", target["OffsetY"]))
            for name, value in order:
                node[name].value = value
            device = tuple(int(node[n].value) for n in names)
            self._expected_shape = (device[3], device[2])
            got: tuple[int, int, int, int] | None = read_back_window(
                (x0, y0, w, h), device, (ox, oy), (fh, fw), self.name)  # type: ignore[arg-type]
        except (GenApiError, GenTLError, ValueError) as exc:
            log.info("camera %r: window %s refused: %s", self.name, window,
                     str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
            for name, value in (("OffsetX", ox), ("OffsetY", oy), ("Width", fw),
                                ("Height", fh)):
                try:
                    node[name].value = value
                except (GenApiError, GenTLError, ValueError):
                    pass  # best effort: the frame's size is checked on every grab
            self._expected_shape = (int(node["Height"].value), int(node["Width"].value))
            got = None
        finally:
            if stop and acquiring:
                acquirer.start()
        return got

    def _close_blocking(self) -> None:
        acquirer, self._acquirer = self._acquirer, None
        if acquirer is not None:
            try:
                if acquirer.is_acquiring():
                    acquirer.stop()
                acquirer.destroy()
            except GenTLError:
                pass  # the device may be gone already; releasing is best effort
        cti, self._harvester_cti = self._harvester_cti, None
        if cti is not None:
            _Producer.release(cti)

    # --- grab -----------------------------------------------------------------------------
    def _grab_blocking(self, deadline: float, not_before: float | None) -> RawFrame:
        acquirer = self._acquirer
        if acquirer is None:
            raise CameraError(f"camera {self.name!r}: grab on a camera that is not open")
        timeout_s = self.current_timeout_s

        def remaining() -> float:
            # harvesters treats timeout=0 as "wait forever": never pass 0.
            return max(deadline - time.monotonic(), 1e-3)

        floor = None
        try:
            self._drop_stale_buffers(acquirer)
            nodes = acquirer.remote_device.node_map
            if self._latch is not None:
                getattr(nodes, self._latch[0]).execute()
                floor = int(getattr(nodes, self._latch[1]).value)
            triggered_s = time.monotonic()
            if self.trigger_mode == "software":
                nodes.TriggerSoftware.execute()
            else:
                # Free run: the first frame to arrive may have started its exposure before
                # this grab was asked for (e.g. while the robot was still settling): skip it.
                with acquirer.fetch(timeout=remaining()):
                    pass
            with acquirer.fetch(timeout=remaining()) as buffer:
                component = buffer.payload.components[0]
                image = to_mono8(component.data, int(component.width),
                                 int(component.height), str(component.data_format))
                if self._expected_shape is not None and image.shape != self._expected_shape:
                    eh, ew = self._expected_shape
                    raise BadFrame(f"frame of {image.shape[1]} x {image.shape[0]} px, "
                                   f"{ew} x {eh} px expected (the window set)")
                frame_id = _buffer_int(buffer, "frame_id")
                stamp = _buffer_int(buffer, "timestamp")
        except GenTLTimeout as exc:
            raise CameraTimeout(f"camera {self.name!r}: no frame within {timeout_s:g} s") from exc
        except BadFrame as exc:
            raise BadFrame(f"camera {self.name!r}: {exc}") from exc
        except GenTLError as exc:
            raise CameraConnectionLost(f"camera {self.name!r}: GenTL error: {exc}") from exc
        except IndexError as exc:  # a buffer without an image component
            raise BadFrame(f"camera {self.name!r}: buffer holds no image") from exc
        device_time = stamp if stamp else None  # 0: the device has no timestamps
        return RawFrame(image=image, triggered_s=triggered_s, frame_id=frame_id,
                        device_time=device_time,
                        device_time_floor=floor if device_time is not None else None)

    @staticmethod
    def _drop_stale_buffers(acquirer: Any) -> None:
        # Frames left from an earlier timed-out trigger must not be taken for this one.
        for _ in range(64):
            buffer = acquirer.try_fetch(timeout=1e-3)
            if buffer is None:
                return
            buffer.queue()


def _buffer_int(buffer: Any, name: str) -> int | None:
    """An integer attribute of a harvesters buffer, None when the producer has none."""
    try:
        value = getattr(buffer, name)
    except (GenTLError, AttributeError):
        return None
    return int(value) if value is not None else None


def _increment(node: Any) -> int:
    """An integer node's increment (1 when it has none)."""
    try:
        return max(int(node.inc), 1)
    except (GenApiError, AttributeError, TypeError, ValueError):
        return 1


def _writable(node: Any) -> bool:
    """True when ``node`` can be written now (its access mode is RW or WO)."""
    try:
        return node.node.get_access_mode() in (EAccessMode.RW, EAccessMode.WO)
    except (GenApiError, AttributeError):
        return False


def _node(nodes: Any, name: str) -> Any:
    """The node ``name`` of a harvesters node map, or None if the device has none."""
    return getattr(nodes, name) if nodes.has_node(name) else None
