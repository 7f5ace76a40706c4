"""One owner of the robot: a lock file in the state dir (``<state_dir>/robot.lock``).

``pivotd run`` holds it (fcntl.flock, exclusive, non-blocking) from before it connects the
robot until it exits; ``pivotd robot move`` / ``reset-fault`` take it for their one action and
refuse with RobotBusy (209) while a daemon of the same state dir holds it. The kernel drops a
flock when its process dies, so a crashed daemon never leaves a stale lock behind; the file
holds the owner's pid and command for the refusal message only.
"""

from __future__ import annotations

import fcntl
import os
import sys
from pathlib import Path

from pivotd.errors import RobotBusy, StateError

LOCK_NAME = "robot.lock"


class RobotLock:
    """The robot's lock file of one state dir; ``acquire`` / ``release`` or ``with``."""

    def __init__(self, state_dir: str | Path, owner: str = "") -> None:
        self.path = Path(state_dir) / LOCK_NAME
        self.owner = owner or " ".join(Path(a).name if i == 0 else a
                                       for i, a in enumerate(sys.argv[:3]))
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> None:
        """Take the lock or raise RobotBusy naming the holder (StateError: no state dir)."""
        if self._fd is not None:
            return
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StateError(f"robot lock {self.path}: {exc.strerror or exc}") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = ""
            try:
                holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip()
            except OSError:
                pass
            os.close(fd)
            raise RobotBusy(
                f"the robot is held by {holder or 'another pivotd process'} (lock "
                f"{self.path}); stop it first") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} ({self.owner})\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        """Drop the lock (safe to call twice)."""
        if self._fd is None:
            return
        try:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RobotLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
