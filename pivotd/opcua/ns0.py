"""The OPC UA standard address space (namespace 0) as a shelf on disk.

asyncua builds namespace 0 from generated code at every server start: ~1 s of CPU and
~55 MB of the server process's memory for ~6 000 nodes, of which pivotd's model and a client's
browsing touch a few hundred. Given a shelf (asyncua's ``Server.init(shelf_file)``, meant for
small devices), it loads a node from disk the first time it is used and keeps it. The shelf
is built once per asyncua version, in a process of its own (so the server process never holds
the whole space), into the cache folder: ``$CACHE_DIRECTORY`` (systemd's
``CacheDirectory=pivotd``), else ``$XDG_CACHE_HOME/pivotd`` or ``~/.cache/pivotd``. A folder
that cannot be written costs only the memory: the server then builds the space as before.

Run as ``python -m pivotd.opcua.ns0 FOLDER`` it builds the shelf into FOLDER.
"""

from __future__ import annotations

import asyncio
import logging
import os
import shutil
import sys
from importlib.metadata import version
from pathlib import Path

log = logging.getLogger("pivotd.opcua")

#: how long building the shelf may take (s)
BUILD_TIMEOUT_S = 120.0
SHELF_NAME = "ns0"


def cache_folder() -> Path:
    """Where the shelf lives (see the module docstring)."""
    systemd = os.environ.get("CACHE_DIRECTORY")
    if systemd:
        return Path(systemd.split(":")[0])
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "pivotd"


def shelf_folder(cache: Path | None = None) -> Path:
    return (cache or cache_folder()) / f"opcua-ns0-asyncua-{version('asyncua')}"


def shelf_path(folder: Path) -> Path:
    """The path asyncua is given: it looks for this file (or a ``.db`` beside it)."""
    return folder / SHELF_NAME


async def ensure_shelf(cache: Path | None = None) -> Path | None:
    """The shelf's path, built first if it is missing; None when it cannot be built."""
    folder = shelf_folder(cache)
    path = shelf_path(folder)
    if path.is_file():
        return path
    try:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "pivotd.opcua.ns0", str(folder),
            stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE, env=dict(os.environ))
        _, err = await asyncio.wait_for(proc.communicate(), BUILD_TIMEOUT_S)
    except (OSError, TimeoutError) as exc:
        log.info("OPC UA: no standard address space shelf in %s (%s); building it in memory",
                 folder, exc or "timeout")
        return None
    if proc.returncode != 0 or not path.is_file():
        text = err.decode(errors="replace").strip().splitlines()
        log.info("OPC UA: no standard address space shelf in %s (%s); building it in memory",
                 folder, text[-1] if text else f"exit code {proc.returncode}")
        return None
    return path


def build(folder: Path) -> None:
    """Build the shelf into ``folder`` (atomically: a temporary folder renamed; when another
    process won the race, its shelf stays)."""
    from asyncua import Server

    folder.parent.mkdir(parents=True, exist_ok=True)
    work = folder.with_name(f"{folder.name}.{os.getpid()}.tmp")
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    try:
        # asyncua writes the shelf when the file it is given does not exist yet
        asyncio.run(Server().init(shelf_path(work)))
        marker = shelf_path(work)
        if not marker.exists():  # dbm.dumb / ndbm write <name>.dat/.dir or <name>.db
            marker.touch()
        try:
            os.rename(work, folder)
        except OSError:
            if not shelf_path(folder).is_file():
                raise
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    build(Path(sys.argv[1]))
