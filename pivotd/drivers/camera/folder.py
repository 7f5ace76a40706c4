"""Folder camera: frames from image files instead of a device.

Two modes (exactly one of ``folder`` / ``files`` is configured):

* ``folder``: every grab returns the newest image in the folder (by modification time, then
  name). Files still being written are skipped: a file counts only once its modification time is
  at least ``settle_s`` old, and a file that cannot be decoded while younger than
  ``settle_s + poll_interval_s`` is treated as incomplete and retried, not reported. With
  ``wait_for_new: true`` a grab waits for an image newer than the previous one. Writers that
  rename finished files into the folder (as
  :class:`pivotd.drivers.sim.feeder.FrameFeeder` does) can use
  ``settle_s: 0``.
* ``files``: a fixed list of images replayed in order, one per grab (to replay a recorded
  calibration); at the end the list starts again with ``loop: true``, otherwise every further
  grab raises CameraError "replay finished".

Images are converted to 8-bit greyscale (colour -> luma, 16-bit -> the high byte). An unreadable
image, or one whose size differs from ``width`` x ``height`` (or from the first frame's size when
these are not configured), raises BadFrame naming the file. Relative paths are resolved against
``context.extra["config_dir"]`` when the config loader provides it, else the working directory.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np

from pivotd.configtools import from_mapping
from pivotd.errors import BadFrame, CameraError, CameraTimeout, ConfigError
from pivotd.protocols import Frame
from pivotd.registry import DriverContext

T = TypeVar("T")

IMAGE_SUFFIXES = (".png", ".bmp", ".tif", ".tiff", ".jpg", ".jpeg", ".pgm", ".pnm")


@dataclass(frozen=True)
class FolderSettings:
    """Settings of the ``folder`` driver (see the module docstring)."""

    folder: str | None = field(
        default=None, metadata={"doc": "folder to take the newest image from"}
    )
    files: tuple[str, ...] | None = field(
        default=None, metadata={"doc": "images replayed in order, one per grab"}
    )
    loop: bool = field(default=False, metadata={"doc": "replay: start again after the last file"})
    pattern: str = field(
        default="*", metadata={"doc": "folder: glob of the files considered (image suffixes only)"}
    )
    wait_for_new: bool = field(
        default=False, metadata={"doc": "folder: wait for an image newer than the last one"}
    )
    only_after_grab: bool = field(
        default=False,
        metadata={"doc": "folder: use only an image written after the grab began (a software "
                         "trigger's semantics: never a frame from before the robot's last move)"},
    )
    settle_s: float = field(
        default=0.2,
        metadata={"min": 0.0, "max": 60.0, "doc": "folder: minimum age of a file before use, s"},
    )
    poll_interval_s: float = field(
        default=0.02, metadata={"min": 0.001, "max": 5.0, "doc": "folder: polling period, s"}
    )
    width: int | None = field(default=None, metadata={"min": 1, "doc": "expected width, px"})
    height: int | None = field(default=None, metadata={"min": 1, "doc": "expected height, px"})
    exposure_us: float = field(
        default=0.0, metadata={"min": 0.0, "doc": "exposure reported in frames, us (0: unknown)"}
    )
    grab_timeout_s: float = field(
        default=2.0, metadata={"min": 0.0, "max": 600.0, "doc": "default grab timeout, s"}
    )

    def validate(self) -> None:
        if (self.folder is None) == (self.files is None):
            raise ConfigError("folder: give exactly one of 'folder' or 'files'")
        if self.files is not None and len(self.files) == 0:
            raise ConfigError("files: the replay list is empty")


def to_mono8(image: np.ndarray, source: str) -> np.ndarray:
    """Convert a decoded image (grey, BGR, BGRA; 8 or 16 bit) to uint8 HxW; BadFrame otherwise."""
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        image = cv2.cvtColor(image, code)
    if image.ndim != 2:
        raise BadFrame(f"{source}: unsupported image shape {image.shape}")
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)  # keep the high byte: 16-bit full scale -> 255
    elif image.dtype != np.uint8:
        raise BadFrame(f"{source}: unsupported pixel type {image.dtype}")
    return np.ascontiguousarray(image)


def read_image(path: Path) -> np.ndarray:
    """Decode ``path`` to Mono8; BadFrame naming the file if it cannot be decoded."""
    data = np.fromfile(path, dtype=np.uint8) if path.exists() else None
    if data is None or data.size == 0:
        raise BadFrame(f"{path}: missing or empty image file")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise BadFrame(f"{path}: not a readable image")
    return to_mono8(image, str(path))


class FolderCamera:
    """A camera whose frames are image files (newest in a folder, or a replay list)."""

    def __init__(self, name: str, settings: FolderSettings, base_dir: Path | None = None) -> None:
        self.name = name
        self.settings = settings
        base = base_dir or Path.cwd()
        self._folder = _resolve(settings.folder, base) if settings.folder is not None else None
        self._files = tuple(_resolve(f, base) for f in settings.files or ())
        self._is_open = False
        self._sequence = 0
        self._replay_index = 0
        self._last_key: tuple[int, str] | None = None  # (mtime_ns, name) of the last image
        self._expected_shape: tuple[int, int] | None = (
            (settings.height, settings.width)
            if settings.width is not None and settings.height is not None
            else None
        )
        self._executor: ThreadPoolExecutor | None = None
        self._lock = asyncio.Lock()

    @classmethod
    def from_config(
        cls, name: str, settings: Mapping[str, Any], context: DriverContext
    ) -> FolderCamera:
        parsed = from_mapping(FolderSettings, dict(settings), context.key_path)
        config_dir = context.extra.get("config_dir") if context.extra else None
        return cls(name, parsed, Path(config_dir) if config_dir else None)

    async def _call(self, fn: Callable[..., T], *args: Any) -> T:
        # One dedicated worker thread per camera: file I/O never blocks the event loop, and two
        # calls on the same camera never run in two threads at once.
        executor = self._executor
        if executor is None:  # closed while this grab was waiting
            raise CameraError(f"camera {self.name!r}: closed during the grab")
        return await asyncio.get_running_loop().run_in_executor(executor, fn, *args)

    async def open(self) -> None:
        if self._is_open:
            return
        if self._folder is not None and not self._folder.is_dir():
            raise ConfigError(f"camera {self.name!r}: folder {self._folder} does not exist")
        missing = [str(f) for f in self._files if not f.is_file()]
        if missing:
            raise ConfigError(f"camera {self.name!r}: replay file {missing[0]} does not exist")
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"cam-{self.name}")
        self._is_open = True

    async def close(self) -> None:
        self._is_open = False
        if self._executor is not None:
            self._executor.shutdown(wait=False)
            self._executor = None

    async def grab(self, timeout_s: float | None = None) -> Frame:
        timeout = self.settings.grab_timeout_s if timeout_s is None else timeout_s
        if not self._is_open:
            raise CameraError(f"camera {self.name!r}: grab on a camera that is not open")
        async with self._lock:
            if self._folder is not None:
                path, image = await self._newest(timeout)
            else:
                path, image = await self._call(self._next_replay)
            self._check_shape(path, image)
            self._sequence += 1
            return Frame(
                image=image,
                timestamp=time.monotonic(),
                camera=self.name,
                exposure_us=self.settings.exposure_us,
                sequence=self._sequence,
            )

    def _check_shape(self, path: Path, image: np.ndarray) -> None:
        if self._expected_shape is None:
            self._expected_shape = (int(image.shape[0]), int(image.shape[1]))
        elif image.shape != self._expected_shape:
            h, w = self._expected_shape
            raise BadFrame(
                f"{path}: image is {image.shape[1]}x{image.shape[0]} px, "
                f"camera {self.name!r} expects {w}x{h} px"
            )

    def _next_replay(self) -> tuple[Path, np.ndarray]:
        if self._replay_index >= len(self._files):
            if not self.settings.loop:
                raise CameraError(
                    f"camera {self.name!r}: replay finished after {len(self._files)} files "
                    "(set loop: true to start again)"
                )
            self._replay_index = 0
        path = self._files[self._replay_index]
        self._replay_index += 1
        return path, read_image(path)

    async def _newest(self, timeout_s: float) -> tuple[Path, np.ndarray]:
        deadline = time.monotonic() + timeout_s
        not_before_ns = time.time_ns() if self.settings.only_after_grab else 0
        while True:
            found = await self._call(self._try_newest, not_before_ns)
            if found is not None:
                return found
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                what = ("image written after the grab began" if self.settings.only_after_grab
                        else "new image" if self.settings.wait_for_new else "complete image")
                raise CameraTimeout(
                    f"camera {self.name!r}: no {what} in {self._folder} within {timeout_s:g} s"
                )
            await asyncio.sleep(min(self.settings.poll_interval_s, remaining))

    def _try_newest(self, not_before_ns: int = 0) -> tuple[Path, np.ndarray] | None:
        """The newest complete image (written at or after ``not_before_ns``, wall-clock ns), or
        None if there is none (yet)."""
        assert self._folder is not None
        now_ns = time.time_ns()
        settle_ns = int(self.settings.settle_s * 1e9)
        young_ns = settle_ns + int(self.settings.poll_interval_s * 1e9) + 50_000_000
        candidates: list[tuple[int, str, Path]] = []
        for path in self._folder.glob(self.settings.pattern):
            if path.suffix.lower() not in IMAGE_SUFFIXES or path.name.startswith("."):
                continue
            try:
                stat = path.stat()
            except FileNotFoundError:  # renamed or deleted between glob and stat
                continue
            if not path.is_file() or now_ns - stat.st_mtime_ns < settle_ns:
                continue  # still being written
            candidates.append((stat.st_mtime_ns, path.name, path))
        candidates.sort(reverse=True)
        for mtime_ns, name, path in candidates:
            if mtime_ns < not_before_ns:
                return None  # the newest is from before the grab: wait for the next one
            key = (mtime_ns, name)
            if self.settings.wait_for_new and self._last_key is not None and key <= self._last_key:
                return None
            try:
                image = read_image(path)
            except BadFrame:
                if now_ns - mtime_ns < young_ns:
                    continue  # probably incomplete: try an older file, and this one next poll
                raise
            self._last_key = key
            return path, image
        return None


def _resolve(path: str, base: Path) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() else base / p
