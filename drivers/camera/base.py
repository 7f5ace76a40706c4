"""The threaded camera base: the asynchronous shell every SDK camera driver shares, and the
freshness rule, written once.

A backend (``basler``, ``genicam``, ``folder``) writes only three blocking methods, run on the
camera's own worker thread (one per camera: the event loop never blocks, and one device is
never used by two threads at once):

* :meth:`ThreadedCamera._open_blocking` - find and configure the device;
* :meth:`ThreadedCamera._grab_blocking` ``(deadline, not_before)`` - one frame as a
  :class:`RawFrame`: the image plus what the device says about when it was exposed;
* :meth:`ThreadedCamera._close_blocking` - release it (best effort, never raises).

The base owns the worker thread, the lock, the open check, the sequence counter, building the
:class:`pivotd.protocols.Frame` and the **freshness rule**: a grab's ``not_before`` (host
``time.monotonic()`` s; by default the instant the grab was asked for; the jobs pass the
instant the robot reported in position plus the settle time) is a promise that every frame it
returns was exposed after that instant (without ``not_before`` only rules 1-3 apply, with the
instant of the call: a tool such as ``pivotd camera grab`` may take a fed file of any age):

1. the trigger is issued only after ``not_before`` (the base waits until then before calling
   the backend; a backend flushes queued stream buffers before it triggers);
2. a frame whose device frame counter (pylon ``BlockID``, GenTL frame id) does not increase
   over the previous frame's is a repeat and is dropped;
3. a frame whose device timestamp is below the device time latched just before the trigger
   (when the device has a timestamp latch) was exposed before the trigger and is dropped;
4. a frame whose origin time is known on the host clock (an image file's modification time:
   the folder camera, the pylon emulator fed by the frame feeder) older than ``not_before``
   shows the scene before the robot was at rest and is dropped.

A dropped frame is counted (``stale_frames_dropped``) and logged at DEBUG, and the grab tries
again until its timeout; if only stale frames arrive it raises :class:`StaleFrame` (306).
Which of 2-4 a driver can apply depends on its device: each backend's docstring says.
"""

from __future__ import annotations

import abc
import asyncio
import logging
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np

from pivotd.errors import CameraError, CameraTimeout, StaleFrame
from pivotd.protocols import Frame

T = TypeVar("T")
log = logging.getLogger("pivotd.camera")

#: pause between two attempts after a stale frame, s (bounded by the grab's deadline)
STALE_RETRY_PAUSE_S = 0.005
#: slack of comparing a wall-clock file time with a monotonic instant, s (the two clocks are
#: read at slightly different moments on each conversion)
CLOCK_CONVERSION_SLACK_S = 0.001


def wall_from_monotonic(monotonic_s: float) -> float:
    """The ``time.time()`` (s) of a ``time.monotonic()`` instant (file mtimes are wall time)."""
    return time.time() - (time.monotonic() - monotonic_s)


def monotonic_from_wall(wall_s: float) -> float:
    """The ``time.monotonic()`` (s) of a ``time.time()`` instant."""
    return time.monotonic() - (time.time() - wall_s)


@dataclass(frozen=True)
class RawFrame:
    """What a backend's blocking grab delivers.

    ``image``: uint8 HxW. ``frame_id``: the device's frame counter if it has one that keeps
    counting across grabs (None otherwise). ``device_time`` / ``device_time_floor``: the
    frame's device timestamp and the device time latched just before the trigger, same ticks
    (None when the device has no timestamp or no latch). ``origin_s``: when the image came
    into being on the host clock (``time.monotonic()`` s; a file's modification time), None
    when unknown. ``triggered_s``: host monotonic instant of the trigger (or of the fetch
    for a free-running camera).
    """

    image: np.ndarray
    triggered_s: float
    frame_id: int | None = None
    device_time: int | None = None
    device_time_floor: int | None = None
    origin_s: float | None = None


def stale_reason(raw: RawFrame, not_before: float | None,
                 last_frame_id: int | None) -> str | None:
    """Why ``raw`` cannot be a frame exposed after ``not_before`` (None: it is fresh; a
    ``not_before`` of None skips the host-time rules).

    The freshness rule of the module docstring, as a pure function (tested on its own)."""
    if raw.frame_id is not None and last_frame_id is not None and raw.frame_id <= last_frame_id:
        return f"frame id {raw.frame_id} does not follow the previous frame's {last_frame_id}"
    if (raw.device_time is not None and raw.device_time_floor is not None
            and raw.device_time < raw.device_time_floor):
        return (f"device timestamp {raw.device_time} is before the trigger's "
                f"{raw.device_time_floor}")
    if not_before is None:
        return None
    if raw.origin_s is not None and raw.origin_s < not_before - CLOCK_CONVERSION_SLACK_S:
        return (f"image is {not_before - raw.origin_s:.3f} s older than the instant the "
                "frame had to be exposed after")
    if raw.triggered_s < not_before:
        return "triggered before the frame had to be exposed after"
    return None


class ThreadedCamera(abc.ABC):
    """The Camera protocol over a blocking backend (see the module docstring)."""

    #: the worker thread's name prefix
    thread_prefix = "camera"
    #: the driver's settings dataclass (its keys under cameras.<view>); from_config parses
    #: the config section into it and builds ``cls(name, settings, key_path, base_dir)``
    settings_class: ClassVar[type]

    @classmethod
    def from_config(cls, name: str, settings: Mapping[str, Any], context: Any) -> Any:
        """The driver for config section ``settings`` (a pivotd.registry.DriverContext gives
        the key path for messages and the config file's folder, against which relative paths
        are resolved)."""
        from pivotd.configtools import from_mapping

        parsed = from_mapping(cls.settings_class, dict(settings), context.key_path)
        config_dir = context.extra.get("config_dir") if context.extra else None
        return cls(name, parsed, context.key_path,  # type: ignore[call-arg]
                   Path(config_dir) if config_dir else None)

    def __init__(self, name: str, grab_timeout_s: float, exposure_us: float = 0.0) -> None:
        self.name = name
        self.grab_timeout_s = float(grab_timeout_s)
        self.exposure_us = float(exposure_us)
        self.stale_frames_dropped = 0
        self.current_timeout_s = self.grab_timeout_s
        self._is_open = False
        self._sequence = 0
        self._last_frame_id: int | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._lock = asyncio.Lock()
        self.window: tuple[int, int, int, int] | None = None  # delivered window (set_window)

    # --- what a backend writes -------------------------------------------------------------
    @abc.abstractmethod
    def _open_blocking(self) -> None:
        """Open and configure the device (worker thread); raise a CameraError on failure."""

    @abc.abstractmethod
    def _grab_blocking(self, deadline: float, not_before: float | None) -> RawFrame:
        """One frame exposed after ``not_before`` if the device can be told so, by
        ``deadline`` (both host ``time.monotonic()`` s; ``not_before`` None: the caller set
        none); CameraTimeout / BadFrame / CameraConnectionLost on failure. Called only at or
        after ``not_before``."""

    @abc.abstractmethod
    def _close_blocking(self) -> None:
        """Release the device (worker thread); best effort, never raises."""

    def _set_window_blocking(self, window: tuple[int, int, int, int] | None
                             ) -> tuple[int, int, int, int] | None:
        """Deliver ``window`` (x0, y0, width, height px of the configured frame; None: the
        whole frame) from the next grab on (worker thread): the window set, widened to the
        device's increments, or None when refused (then the whole frame stays). Backends
        whose device can set one override this; the default refuses."""
        return None

    # --- the shell -------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._is_open

    async def _call(self, fn: Callable[..., T], *args: Any) -> T:
        if self._executor is None:
            self._executor = ThreadPoolExecutor(
                max_workers=1, thread_name_prefix=f"{self.thread_prefix}-{self.name}")
        return await asyncio.get_running_loop().run_in_executor(self._executor, fn, *args)

    async def open(self) -> None:
        async with self._lock:
            if self._is_open:
                return
            await self._call(self._open_blocking)
            self.window = None  # opened with the configured frame
            self._last_frame_id = None  # a reopened device may count from 0 again
            self._is_open = True

    async def close(self) -> None:
        async with self._lock:
            was_open, self._is_open = self._is_open, False
            if self._executor is not None:
                if was_open or self._needs_release():
                    await self._call(self._close_blocking)
                self._executor.shutdown(wait=True)
                self._executor = None

    def _needs_release(self) -> bool:
        """True if a failed open left something to release (backends override)."""
        return False

    async def set_window(self, window: tuple[int, int, int, int] | None
                         ) -> tuple[int, int, int, int] | None:
        """The :class:`pivotd.protocols.WindowedCamera` call: deliver ``window`` of the frame
        from the next grab on (None: the whole frame); the window set or None (refused)."""
        async with self._lock:
            if not self._is_open:
                raise CameraError(f"camera {self.name!r}: set_window on a camera that is not "
                                  "open")
            got = await self._call(self._set_window_blocking, window)
            self.window = got if window is not None else None
            return self.window

    async def grab(self, timeout_s: float | None = None,
                   not_before: float | None = None) -> Frame:
        """One frame exposed after ``not_before`` (host ``time.monotonic()`` s; None: now).

        Waits until ``not_before`` first (that wait is not part of ``timeout_s``, which
        bounds the grab itself; None: the driver's ``grab_timeout_s``). StaleFrame (306) if
        only frames from before ``not_before`` arrive within the timeout."""
        timeout = self.grab_timeout_s if timeout_s is None else float(timeout_s)
        async with self._lock:
            if not self._is_open:
                raise CameraError(f"camera {self.name!r}: grab on a camera that is not open")
            now = time.monotonic()
            if not_before is not None and not_before > now:
                await asyncio.sleep(not_before - now)
            deadline = time.monotonic() + timeout
            self.current_timeout_s = timeout  # for the backends' messages
            dropped: list[str] = []
            while True:
                try:
                    raw = await self._call(self._grab_blocking, deadline, not_before)
                except CameraTimeout as exc:
                    if dropped:
                        raise self._stale(timeout, dropped) from exc
                    raise
                why = stale_reason(raw, not_before, self._last_frame_id)
                if raw.frame_id is not None:
                    self._last_frame_id = raw.frame_id
                if why is None:
                    break
                self.stale_frames_dropped += 1
                dropped.append(why)
                log.debug("camera %r: stale frame dropped: %s", self.name, why)
                if time.monotonic() >= deadline:
                    raise self._stale(timeout, dropped)
                await asyncio.sleep(STALE_RETRY_PAUSE_S)
            self._sequence += 1
            exposed = raw.origin_s if raw.origin_s is not None else raw.triggered_s
            return Frame(image=raw.image, timestamp=exposed, camera=self.name,
                         exposure_us=self.exposure_us, sequence=self._sequence,
                         frame_id=raw.frame_id, not_before=not_before, window=self.window)

    def _stale(self, timeout_s: float, dropped: list[str]) -> StaleFrame:
        return StaleFrame(
            f"camera {self.name!r}: only stale frames within {timeout_s:g} s "
            f"({len(dropped)} dropped; last: {dropped[-1]})",
            details={"camera": self.name, "stale_frames": len(dropped), "last": dropped[-1]})

    def _timeout(self, timeout_s: float, what: str) -> CameraTimeout:
        return CameraTimeout(f"camera {self.name!r}: {what} within {timeout_s:g} s")


def widened_window(window: tuple[int, int, int, int] | None, frame_shape: tuple[int, int],
                   frame_offset: tuple[int, int], increments: tuple[int, int, int, int]
                   ) -> tuple[int, int, int, int] | None:
    """The window (x0, y0, width, height px of the configured frame; None: the whole frame) a
    device with these increments (OffsetX, OffsetY, Width, Height) can deliver: its left and
    top edges moved down to their increments (counted on the sensor, from ``frame_offset``
    (x, y) px), its size up to its increments, clipped to the frame (``frame_shape`` (rows,
    columns) px); None when ``window`` does not lie within the frame."""
    fh, fw = frame_shape
    ox, oy = frame_offset
    if window is None:
        x0, y0, w, h = 0, 0, fw, fh
    else:
        x0, y0, w, h = (int(v) for v in window)
        if x0 < 0 or y0 < 0 or w < 1 or h < 1 or x0 + w > fw or y0 + h > fh:
            return None
    ix, iy, iw, ih = increments
    x1, y1 = x0 + w, y0 + h
    x0 -= (ox + x0) % ix
    y0 -= (oy + y0) % iy
    w = min(-(-(x1 - x0) // iw) * iw, fw - x0)
    h = min(-(-(y1 - y0) // ih) * ih, fh - y0)
    return x0, y0, w, h


def remaining_s(deadline: float, floor: float = 0.0) -> float:
    """Seconds left until ``deadline`` (host monotonic), at least ``floor``."""
    return max(floor, deadline - time.monotonic())


def read_back_window(written: tuple[int, int, int, int], device: tuple[int, int, int, int],
                     frame_offset: tuple[int, int], frame_shape: tuple[int, int], camera: str
                     ) -> tuple[int, int, int, int]:
    """The window (x0, y0, width, height px of the configured frame, ``frame_shape`` rows,
    columns) the device reports after ``written`` was set: its OffsetX, OffsetY, Width,
    Height (``device``) less the frame's offsets. A device may adjust a value it accepted (an
    increment it does not report, a size it rounds): the frames are then labelled with where
    the window really is, not where it was asked to be - a window labelled a pixel off would
    move every tip centre measured in it by that pixel. ValueError when the device's window
    does not lie within the frame (the caller restores the whole frame)."""
    ox, oy = frame_offset
    got = (device[0] - ox, device[1] - oy, device[2], device[3])
    fh, fw = frame_shape
    if not (got[0] >= 0 and got[1] >= 0 and got[2] > 0 and got[3] > 0
            and got[0] + got[2] <= fw and got[1] + got[3] <= fh):
        raise ValueError(f"the device set the window to {got}, outside the {fw} x {fh} px "
                         "frame")
    if got != tuple(written):
        log.info("camera %r: the device set the window to %s (written: %s)", camera, got,
                 tuple(written))
    return got  # type: ignore[return-value]
