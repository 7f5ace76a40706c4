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

Fresh frames (drivers/camera/base.py): with ``only_after_grab: true`` a frame is an image
whose modification time is at or after the grab's ``not_before`` (the jobs: the robot's
in-position plus the settle time); the frame feeder stamps each file with the instant its
render of the robot at rest began, so such a file shows the robot after the move. Without it
the folder camera gives no freshness guarantee (a folder of fixed test images): the
image-follows-the-motion checks of the jobs (pivotd/procedure/motion_check.py) still refuse
a frame that does not follow the robot.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pivotd.drivers.camera.base import (
    RawFrame,
    ThreadedCamera,
    monotonic_from_wall,
    wall_from_monotonic,
)
from pivotd.errors import BadFrame, CameraError, CameraTimeout, ConfigError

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


class FolderCamera(ThreadedCamera):
    """A camera whose frames are image files (newest in a folder, or a replay list)."""

    thread_prefix = "cam"
    settings_class = FolderSettings

    def __init__(self, name: str, settings: FolderSettings, key_path: str = "",
                 base_dir: Path | None = None) -> None:
        super().__init__(name, settings.grab_timeout_s, settings.exposure_us)
        self.settings = settings
        self.key_path = key_path or f"cameras.{name}"
        base = base_dir or Path.cwd()
        self._folder = _resolve(settings.folder, base) if settings.folder is not None else None
        self._files = tuple(_resolve(f, base) for f in settings.files or ())
        self._replay_index = 0
        self._last_key: tuple[int, str] | None = None  # (mtime_ns, name) of the last image
        self._expected_shape: tuple[int, int] | None = (
            (settings.height, settings.width)
            if settings.width is not None and settings.height is not None
            else None
        )

    def _open_blocking(self) -> None:
        if self._folder is not None and not self._folder.is_dir():
            raise ConfigError(f"camera {self.name!r}: folder {self._folder} does not exist")
        missing = [str(f) for f in self._files if not f.is_file()]
        if missing:
            raise ConfigError(f"camera {self.name!r}: replay file {missing[0]} does not exist")

    def _close_blocking(self) -> None:
        pass  # nothing held between grabs

    def _grab_blocking(self, deadline: float, not_before: float | None) -> RawFrame:
        triggered_s = time.monotonic()
        asked = not_before is not None
        if not_before is None:  # only_after_grab: at least after the grab began
            not_before = triggered_s
        origin_s = None
        if self._folder is not None:
            path, image, mtime_ns = self._newest(deadline, not_before, asked)
            if self.settings.only_after_grab:
                origin_s = monotonic_from_wall(mtime_ns / 1e9)
        else:
            path, image = self._next_replay()
        self._check_shape(path, image)
        return RawFrame(image=image, triggered_s=triggered_s, origin_s=origin_s)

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

    def _newest(self, deadline: float, not_before: float,
                asked: bool = False) -> tuple[Path, np.ndarray, int]:
        timeout_s = self.current_timeout_s
        not_before_ns = (int(wall_from_monotonic(not_before) * 1e9)
                         if self.settings.only_after_grab else 0)
        while True:
            found = self._try_newest(not_before_ns)
            if found is not None:
                return found
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                what = (("image written after the robot was in position" if asked else
                         "image written after the grab began") if self.settings.only_after_grab
                        else "new image" if self.settings.wait_for_new else "complete image")
                raise CameraTimeout(
                    f"camera {self.name!r}: no {what} in {self._folder} within {timeout_s:g} s"
                )
            time.sleep(min(self.settings.poll_interval_s, remaining))

    def _try_newest(self, not_before_ns: int = 0) -> tuple[Path, np.ndarray, int] | None:
        """The newest complete image (written at or after ``not_before_ns``, wall-clock ns)
        and its modification time (ns), or None if there is none (yet)."""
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
            return path, image, mtime_ns
        return None


def _resolve(path: str, base: Path) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() else base / p
