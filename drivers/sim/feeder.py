"""Frame feeder for the Basler pylon camera emulator (and for folder cameras).

The pylon camera emulator (``PYLON_CAMEMU=N``, ``ImageFileMode=On``, ``ImageFilename=<folder>``)
delivers the images found in a folder. Measured with pypylon 26.10: it loads the folder when
acquisition *starts* and then cycles through every image in it, so

* each camera's folder must hold exactly one image, the feeder's ``frame.bmp`` (any other
  image in it would be delivered every other frame);
* the ``basler`` driver restarts acquisition on every grab when ``emulator_image_folder`` is
  set, so every grab shows the frame fed last.

Each file's modification time is the instant the feeder asked its source for the frame (the
render's start), not the write: a camera that takes only files at or after the robot's
in-position (the ``basler`` driver on the emulator, the folder camera's ``only_after_grab``)
then never takes a frame whose render began before it, and the cell's source renders only a
robot at rest (drivers/sim/world.py ``feed_frames``): the feeder and the camera agree on
when a frame shows the robot at rest.

The feeder never lets a reader see half a file: it writes to a temporary file in a directory
*outside* the camera folder (a sibling directory, so on the same file system) and renames it
into place with :func:`os.replace`, which is atomic on POSIX. A reader sees the old or the new
image, never a mix, and a folder camera never sees the temporary file.

Format: uncompressed BMP by default: lossless like PNG, but a 2448 x 2048 frame encodes in
~4 ms and the emulator loads it in ~30 ms, against ~200 ms and ~120 ms for PNG (measured on
the 2-core CI machine). ``.png`` and ``.tif`` file names are accepted too.
"""

from __future__ import annotations

import asyncio
import os
import tempfile
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import cv2
import numpy as np

FrameSource = Callable[[], Mapping[str, np.ndarray]]
"""Returns the current image of each camera: {camera name: uint8 HxW greyscale image}."""

DEFAULT_FILENAME = "frame.bmp"
LOSSLESS_SUFFIXES = (".bmp", ".png", ".tif", ".tiff")


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


class FrameFeeder:
    """Write each camera's current frame into that camera's folder, atomically.

    ``source`` returns {camera name: image}; ``folders`` maps each camera name to its folder
    (created if missing). ``tmp_dir`` holds the temporary files; it must be on the same file
    system as the folders and outside them (default: ``<folder parent>/.<folder name>.tmp``).
    ``filename`` is the frame's name in each folder; its suffix picks a lossless format
    (BMP, PNG or uncompressed TIFF), so the emulator delivers exactly the pixels written.
    """

    def __init__(
        self,
        source: FrameSource,
        folders: Mapping[str, str | Path],
        *,
        filename: str = DEFAULT_FILENAME,
        tmp_dir: str | Path | None = None,
        png_compression: int = 1,
    ) -> None:
        suffix = Path(filename).suffix.lower()
        if suffix not in LOSSLESS_SUFFIXES:
            raise ValueError(
                f"feeder filename {filename!r}: must end with one of {', '.join(LOSSLESS_SUFFIXES)}"
                " (a lossless format)"
            )
        self.source = source
        self.folders = {name: Path(f) for name, f in folders.items()}
        self.filename = filename
        self._suffix = suffix
        self._tmp_dir = Path(tmp_dir) if tmp_dir is not None else None
        self._params: list[int] = []
        if suffix == ".png":
            self._params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
        elif suffix in (".tif", ".tiff"):
            self._params = [cv2.IMWRITE_TIFF_COMPRESSION, 1]  # 1: no compression
        self.frames_written = 0
        for name, folder in self.folders.items():
            folder.mkdir(parents=True, exist_ok=True)
            tmp = self.tmp_dir_for(name)
            if tmp.resolve() == folder.resolve() or folder.resolve() in tmp.resolve().parents:
                raise ValueError(f"feeder tmp_dir {tmp} is inside the camera folder {folder}")
            tmp.mkdir(parents=True, exist_ok=True)

    def tmp_dir_for(self, camera: str) -> Path:
        """Where the temporary file for ``camera`` is written before the rename."""
        if self._tmp_dir is not None:
            return self._tmp_dir
        folder = self.folders[camera]
        return folder.parent / f".{folder.name}.tmp"

    def path_for(self, camera: str) -> Path:
        """The file the emulator (or a folder camera) reads for ``camera``."""
        return self.folders[camera] / self.filename

    def write(self, camera: str, image: np.ndarray, origin_ns: int | None = None) -> Path:
        """Atomically replace ``camera``'s frame with ``image`` (uint8 HxW); return its path.

        ``origin_ns``: the file's modification time (wall-clock ns): when the image was taken
        (None: now, the write)."""
        if camera not in self.folders:
            raise KeyError(f"feeder has no folder for camera {camera!r}")
        if image.dtype != np.uint8 or image.ndim != 2:
            raise ValueError(
                f"camera {camera!r}: feeder needs a uint8 HxW image, got {image.dtype} "
                f"{image.shape}"
            )
        ok, encoded = cv2.imencode(self._suffix, image, self._params)
        if not ok:
            raise ValueError(f"camera {camera!r}: {self._suffix} encoding failed")
        target = self.path_for(camera)
        fd, tmp_name = tempfile.mkstemp(
            prefix=f"{camera}-", suffix=self._suffix, dir=self.tmp_dir_for(camera)
        )
        try:
            # mkstemp creates 0600; an emulator or folder camera running as another user must
            # still read the frame, so give it the mode a plain open() would (0666 & ~umask).
            os.fchmod(fd, 0o666 & ~_UMASK)
            with os.fdopen(fd, "wb") as fh:
                fh.write(encoded.tobytes())
            if origin_ns is not None:
                os.utime(tmp_name, ns=(origin_ns, origin_ns))
            os.replace(tmp_name, target)
        except BaseException:
            Path(tmp_name).unlink(missing_ok=True)
            raise
        self.frames_written += 1
        return target

    def feed_once(self) -> dict[str, Path]:
        """Ask the source for the current frames and write each one; return the files written."""
        started_ns = time.time_ns()  # the files' time: the frames show the scene after it
        frames = self.source()
        return {camera: self.write(camera, image, started_ns) for camera, image in frames.items()}

    async def run(self, interval_s: float = 0.05, stop: asyncio.Event | None = None) -> None:
        """Feed every ``interval_s`` s until ``stop`` is set (or the task is cancelled).

        Rendering and encoding run in a worker thread so the event loop stays responsive.
        """
        stop = stop or asyncio.Event()
        while not stop.is_set():
            await asyncio.to_thread(self.feed_once)
            try:
                await asyncio.wait_for(stop.wait(), timeout=interval_s)
            except TimeoutError:
                pass
