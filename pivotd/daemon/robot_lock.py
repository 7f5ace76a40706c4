"""One owner of the robot: lock files in the state dir (``<state_dir>/robot.lock``) and, for
a controller on the field bus, one per controller endpoint for the whole host
(``/run/lock/pivotd/robot-<endpoint>.lock``, or under ``$XDG_RUNTIME_DIR``).

``pivotd run`` holds both (fcntl.flock, exclusive, non-blocking) from before it connects the
robot until it exits; ``pivotd robot move`` / ``reset-fault`` take them for their one action
and refuse with RobotBusy (209) while a daemon holds either: the state dir's catches a daemon
of the same config, the endpoint's one of *another* state dir (the daemon under systemd with
``$STATE_DIRECTORY`` and an operator's shell with ``~/.local/state/pivotd`` talk to the same
controller). Across hosts the controller's own ownership lease decides
(docs/robot-register-map.md). The kernel drops a flock when its process dies, so a crashed
daemon never leaves a stale lock behind; the file holds the owner's pid and command for the
refusal message only.
"""

from __future__ import annotations

import fcntl
import os
import re
import sys
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pivotd.errors import RobotBusy, StateError

LOCK_NAME = "robot.lock"


#: how to free the robot, for the refusal messages
HOW_TO_FREE = ("stop that daemon first (systemctl stop pivotd, or SIGTERM to its pid), or pause "
               "its job with the PLC's Hold command and stop it then")


def robot_endpoint(robot: Mapping[str, Any]) -> str | None:
    """The controller's endpoint of a ``robot:`` config section (``host:port`` for
    modbus-tcp, the serial device for modbus-rtu); None for a driver with a controller of
    its own process (``sim``: every process simulates its own)."""
    driver = robot.get("driver")
    if driver == "modbus-tcp":
        return f"{robot.get('host', '')}:{robot.get('port', 502)}"
    if driver == "modbus-rtu":
        return str(robot.get("port", ""))
    return None


def host_lock_dir() -> Path:
    """Where the host-wide endpoint locks live: /run/lock/pivotd when it can be made,
    else $XDG_RUNTIME_DIR/pivotd, else a per-user directory in the temp dir."""
    candidates = [Path("/run/lock/pivotd")]
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime:
        candidates.append(Path(runtime) / "pivotd")
    candidates.append(Path(tempfile.gettempdir()) / f"pivotd-{os.getuid()}")
    for path in candidates:
        try:
            path.mkdir(mode=0o1777 if str(path).startswith("/run/lock") else 0o700,
                       parents=True, exist_ok=True)
        except OSError:
            continue
        if os.access(path, os.W_OK):
            return path
    raise StateError("no writable directory for the robot's host lock (/run/lock, "
                     "$XDG_RUNTIME_DIR, the temp dir)")


def endpoint_lock_path(endpoint: str) -> Path:
    """The host-wide lock file of a controller endpoint."""
    slug = re.sub(r"[^A-Za-z0-9.]+", "-", endpoint).strip("-") or "robot"
    return host_lock_dir() / f"robot-{slug}.lock"


class _Flock:
    """One exclusive flock on a file holding its owner's pid and command."""

    def __init__(self, path: Path, what: str) -> None:
        self.path = path
        self.what = what
        self.fd: int | None = None

    def acquire(self, owner: str) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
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
                f"{self.what} is held by {holder or 'another pivotd process'} (lock "
                f"{self.path}); {HOW_TO_FREE}") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} ({owner})\n".encode(), 0)
        self.fd = fd

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            os.ftruncate(self.fd, 0)
            fcntl.flock(self.fd, fcntl.LOCK_UN)
        finally:
            os.close(self.fd)
            self.fd = None


class RobotLock:
    """The robot's lock files (the state dir's and, with ``endpoint``, the host-wide one of
    that controller); ``acquire`` / ``release`` or ``with``."""

    def __init__(self, state_dir: str | Path, owner: str = "", endpoint: str | None = None
                 ) -> None:
        self.path = Path(state_dir) / LOCK_NAME
        self.owner = owner or " ".join(Path(a).name if i == 0 else a
                                       for i, a in enumerate(sys.argv[:3]))
        self.endpoint = endpoint
        self._locks = [_Flock(self.path, "the robot")]
        if endpoint:
            self._locks.append(_Flock(endpoint_lock_path(endpoint),
                                      f"the robot at {endpoint}"))

    @property
    def held(self) -> bool:
        return all(lock.fd is not None for lock in self._locks)

    def acquire(self) -> None:
        """Take every lock or raise RobotBusy naming the holder (StateError: no state dir);
        nothing stays held after a refusal."""
        if self.held:
            return
        try:
            for lock in self._locks:
                if lock.fd is None:
                    lock.acquire(self.owner)
        except BaseException:
            self.release()
            raise

    def release(self) -> None:
        """Drop the locks (safe to call twice)."""
        for lock in reversed(self._locks):
            lock.release()

    def __enter__(self) -> RobotLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
