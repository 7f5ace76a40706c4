"""The OPC UA server beside its core in one process (tests: the server's logic without the
daemon's process link between; the daemon runs it in a process of its own,
pivotd.opcua.process)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pivotd.opcua.door import CoreDoor, SnapshotFeed
from pivotd.opcua.server import OpcuaServer
from pivotd.opcua.values import Snapshot


class InProcessServer(OpcuaServer):
    """The OPC UA server beside its core in one process, with a CoreDoor and a SnapshotFeed
    of its own (tests: the server's logic without a process between)."""

    def __init__(self, config: Any, core: Any, tools: Mapping[int, Any], cell_name: str,
                 base: Path) -> None:
        super().__init__(config, None, tools, cell_name, base)
        self.core = core
        self.feed = SnapshotFeed(core, tools, cell_name, self.publish)
        self.door = CoreDoor(core, changed=self.feed.poke)

    async def start(self, snap: Snapshot | None = None) -> None:
        await super().start(snap or self.feed.snapshot())
        self.feed.start()

    async def stop(self) -> None:
        await self.feed.stop()
        await super().stop()
