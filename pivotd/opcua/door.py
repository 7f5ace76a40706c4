"""The DaemonCore side of the OPC UA door: what a call, a write and the served values do to
and read from the core, apart from asyncua (the daemon does not import it: only the server
process does).

The asyncua server (pivotd.opcua.server) runs in its own process (pivotd.opcua.process):
decoding and answering OPC UA requests then never holds the daemon's event loop, so a client
that floods the server cannot delay the PLC's Modbus answers. The server checks the caller's
role itself (its sessions know the users) and hands the rest to a door:

* :class:`CoreDoor` - the operations on the core (PackML transition checks, the PLC watchdog,
  the job and tool tables, the register writes), answering plain status codes; used in the
  daemon for the server process's requests, and directly by an in-process server (tests).
* :class:`SnapshotFeed` - the values: a snapshot of the core at every state change and every
  100 ms, given to a sink (the in-process server, or the channel to the server process) when
  anything in it changed.
"""

from __future__ import annotations

import asyncio
import logging
import pickle
from collections.abc import Callable, Mapping
from typing import Any

from pivotd.daemon.packml import Command
from pivotd.errors import CommandNotAllowed, PlcWatchdogExpired, ShuttingDown
from pivotd.opcua.status import (
    BAD_INVALID_ARGUMENT,
    BAD_INVALID_STATE,
    BAD_NOT_SUPPORTED,
    BAD_OUT_OF_RANGE,
    GOOD,
    Answer,
)
from pivotd.opcua.values import Snapshot, snapshot
from pivotd.plc import registers as reg
from pivotd.procedure.jobs import JOB_NAMES

log = logging.getLogger("pivotd.opcua")

#: how often the values are brought up to date (s); 100 ms sampling
UPDATE_PERIOD_S = 0.1

_REFUSAL_NAMES = {CommandNotAllowed.code: "not allowed in this state",
                  PlcWatchdogExpired.code: "the PLC heartbeat watchdog has expired",
                  ShuttingDown.code: "shutting down"}


class CoreDoor:
    """The operations an operator's call or write performs on one DaemonCore."""

    def __init__(self, core: Any, changed: Callable[[], None] | None = None) -> None:
        """``changed``: called after a command or a write went through (the feed's poke, so
        that ACK_SEQ and the state show before the call is answered)."""
        self.core = core
        self.changed = changed or (lambda: None)

    def _refused_state(self, name: str, command: Command) -> Answer | None:
        code = self.core.refusal(command)
        if not code:
            return None
        log.info("OPC UA %s refused in %s: error %d (%s)", name, self.core.state.name, code,
                 _REFUSAL_NAMES.get(code, ""))
        return Answer(BAD_INVALID_STATE)

    async def command(self, name: str, command_name: str, unit_mode: int = 0) -> Answer:
        """A PackML state method (Reset, Start, ...); Start takes the job and the tool of
        Pivotd.Job / Pivotd.ToolId and no unit mode but 0."""
        command = Command[command_name]
        refused = self._refused_state(name, command)
        if refused is not None:
            return refused
        job = tool = 0
        if command == Command.START:
            if unit_mode:
                return Answer(BAD_NOT_SUPPORTED)
            job, tool = self.core.image[reg.JOB], self.core.image[reg.TOOL_ID]
            if job not in JOB_NAMES or tool not in self.core.tool_ids:
                log.info("OPC UA Start refused: Pivotd.Job %d / Pivotd.ToolId %d is not a "
                         "job and a configured tool", job, tool)
                return Answer(BAD_OUT_OF_RANGE)
        self.core.command(command, self.core.next_command_seq(), job, tool)
        self.changed()
        return Answer(GOOD)

    async def start_job(self, job: int, tool: int) -> Answer:
        """Pivotd.StartJob(job, tool): the command's sequence number (UInt16)."""
        if job not in JOB_NAMES or tool not in self.core.tool_ids:
            return Answer(BAD_INVALID_ARGUMENT, input_results=(
                GOOD if job in JOB_NAMES else BAD_OUT_OF_RANGE,
                GOOD if tool in self.core.tool_ids else BAD_OUT_OF_RANGE))
        refused = self._refused_state("StartJob", Command.START)
        if refused is not None:
            return refused
        seq = self.core.next_command_seq()
        self.core.command(Command.START, seq, job, tool)
        self.changed()
        return Answer(GOOD, outputs=((seq, "UInt16"),))

    async def write(self, register: str, value: int) -> int:
        """An operator's write of a writable register (reg.ADDRESS name): its status."""
        address = reg.ADDRESS[register]
        if address == reg.HEARTBEAT_IN:
            self.core.heartbeat_in(value)
        elif await self.core.write_registers(address, [value]) != 0:
            return BAD_OUT_OF_RANGE
        self.changed()
        return GOOD


class SnapshotFeed:
    """The core's values for the server: a snapshot at every state change (chained onto
    ``core.on_state``), after :meth:`poke` and every :data:`UPDATE_PERIOD_S`, given to
    ``sink`` when it differs from the last one given."""

    def __init__(self, core: Any, tools: Mapping[int, Any], cell_name: str,
                 sink: Callable[[Snapshot], None]) -> None:
        self.core = core
        self.tools = dict(tools)
        self.cell_name = cell_name
        self.sink = sink
        self._last: bytes = b""
        self._chained: Any = None
        self._task: asyncio.Task[None] | None = None

    def snapshot(self) -> Snapshot:
        return snapshot(self.core, self.tools, self.cell_name)

    def start(self) -> None:
        self._chained = self.core.on_state
        self.core.on_state = self._on_state
        self._task = asyncio.get_running_loop().create_task(self._loop(), name="opcua-feed")
        self.poke()

    async def stop(self) -> None:
        if self.core.on_state == self._on_state:
            self.core.on_state = self._chained
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None

    def poke(self, force: bool = False) -> None:
        """Give the sink the snapshot of now if it changed (or ``force``)."""
        snap = self.snapshot()
        # the pickled snapshot is what the server process gets; comparing it is cheaper and
        # surer than comparing the records field by field (~50 us for the whole image)
        key = pickle.dumps((snap.words, snap.state, snap.watchdog_tripped, snap.shown,
                            snap.last_good), protocol=pickle.HIGHEST_PROTOCOL)
        if key == self._last and not force:
            return
        self._last = key
        self.sink(snap)

    def forget(self) -> None:
        """The last snapshot did not reach the server: give the next one whatever it is."""
        self._last = b""

    def _on_state(self, old: Any, new: Any) -> None:
        if self._chained is not None:
            self._chained(old, new)
        try:
            self.poke()
        except Exception:
            log.exception("OPC UA value update failed")

    async def _loop(self) -> None:
        while True:
            await asyncio.sleep(UPDATE_PERIOD_S)
            try:
                self.poke()
            except Exception:
                log.exception("OPC UA value update failed")

