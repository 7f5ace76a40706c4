"""The daemon's OPC UA server, run in a process of its own (pivotd.opcua.child).

Why a process: asyncua decodes, checks and answers each request in Python on the event loop
that runs it. In the daemon's loop, one client asking for 500 monitored items held it for
tens of milliseconds (py-spy: most of it decoding the request), and a client doing that over
and over pushed the PLC's Modbus p99 from 3 ms to 30 ms (benchmarks/opcua.py, hostile phase).
A thread would not help (it holds the same interpreter). In its own process the server takes
CPU, never the daemon's loop.

What stays in the daemon: the core. The values go to the process as snapshots
(pivotd.opcua.door.SnapshotFeed); the operator's calls and writes come back as requests that
the daemon's CoreDoor answers (the same checks as before, on the core's loop); the process's
log records are logged by the daemon's loggers, its stats (sessions, calls, refusals) are
kept for the status page and /metrics.

A server process that dies is started again (after 1 s, doubling up to 30 s while it keeps
dying), each time logged at ERROR; the PLC's Modbus door never notices. The process ends when
the daemon closes its end of the socket pair (also when the daemon is killed).
"""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import socket
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pivotd.errors import OpcuaServerError
from pivotd.opcua.channel import Channel, ChannelClosed
from pivotd.opcua.config import endpoint_url
from pivotd.opcua.status import BAD_INTERNAL_ERROR, Answer

log = logging.getLogger("pivotd.opcua")

#: how long the process may take to load the standard address space, to listen (s)
PREPARE_TIMEOUT_S = 60.0
START_TIMEOUT_S = 30.0
#: how long a stop waits for the process to end before it is killed (s)
STOP_WAIT_S = 1.0
#: restart back-off after an unexpected exit (s): first, cap
RESTART_FIRST_S = 1.0
RESTART_MAX_S = 30.0
#: snapshots are held back while this many bytes wait for a stalled process
BACKLOG_LIMIT_BYTES = 1 << 20


class OpcuaProcess:
    """The OPC UA server of one daemon, in a child process.

    Args:
        config: the ``opcua`` section (pivotd.opcua.config.OpcuaConfig).
        tools: the tool table {id: ToolConfig}.
        cell_name: the PackML TagID.
        base: the folder relative certificate paths resolve against (the config's).

    :meth:`prepare` starts the process (it loads asyncua's standard address space,
    pivotd.opcua.ns0, beside the daemon's warm-up); :meth:`start` gives it the core's values
    and waits until it listens (OpcuaServerError with the reason when it cannot).
    """

    def __init__(self, config: Any, tools: Mapping[int, Any], cell_name: str,
                 base: Path) -> None:
        self.config = config
        self.tools = dict(tools)
        self.cell_name = cell_name
        self.base = base
        self.core: Any = None
        self._feed: Any = None
        self._door: Any = None
        self._proc: asyncio.subprocess.Process | None = None
        self._channel: Channel | None = None
        self._reader: asyncio.Task[None] | None = None
        self._waiting: dict[str, asyncio.Future[dict[str, Any]]] = {}
        self._calls: set[asyncio.Task[None]] = set()
        self._port: int | None = None
        self._stats: dict[str, Any] = {}
        self._stopping = False
        self._supervisor: asyncio.Task[None] | None = None
        self.restarts = 0

    # --- what the daemon reads ----------------------------------------------------------
    @property
    def port(self) -> int:
        if self._port is None:
            raise RuntimeError("the OPC UA server is not running")
        return self._port

    @property
    def url(self) -> str:
        return endpoint_url(self.config.host, self.port)

    @property
    def running(self) -> bool:
        return self._channel is not None and self._port is not None

    @property
    def pid(self) -> int | None:
        """The server process's pid (None while it is not running)."""
        return self._proc.pid if self._proc is not None else None

    @property
    def sessions(self) -> int:
        return int(self._stats.get("sessions", 0)) if self.running else 0

    def stats(self) -> dict[str, Any]:
        """Sessions, calls and refusals (status page, /metrics), as the process last sent
        them; ``restarts``: how often the process was started again after dying."""
        stats = {"sessions": 0, "calls": {}, "refused_logins": 0,
                 "refused": {"sessions": 0, "subscriptions": 0, "monitored_items": 0}}
        stats.update(self._stats)
        stats["sessions"] = self.sessions
        stats["restarts"] = self.restarts
        return stats

    # --- lifecycle ----------------------------------------------------------------------
    async def prepare(self) -> None:
        """Start the server process; return when it has its standard address space."""
        if self._channel is not None:
            return
        parent_end, child_end = socket.socketpair()
        try:
            self._proc = await self._spawn(child_end.fileno())
        except OSError as exc:
            parent_end.close()
            raise OpcuaServerError(f"opcua: cannot start the OPC UA server process ({exc})"
                                   ) from exc
        finally:
            child_end.close()
        self._channel = await Channel.over(parent_end)
        self._reader = asyncio.get_running_loop().create_task(self._read(self._channel),
                                                              name="opcua-channel")
        self._channel.send({"op": "init", "config": self.config, "tools": self.tools,
                            "cell_name": self.cell_name, "base": self.base,
                            "log_level": logging.getLogger("pivotd").getEffectiveLevel()})
        await self._wait("prepared", PREPARE_TIMEOUT_S)

    @staticmethod
    async def _spawn(fd: int) -> asyncio.subprocess.Process:
        """``python -m pivotd.opcua.child FD``. The environment goes as a copy: with none,
        the vfork'd child reads the C ``environ`` while the daemon's other threads run. A
        start that fails with EFAULT or EAGAIN (transient: "Bad address" from the exec was
        seen on a loaded 2-core machine) is tried again: 3 tries in all."""
        def spawn() -> Any:
            return asyncio.create_subprocess_exec(
                sys.executable, "-m", "pivotd.opcua.child", str(fd), pass_fds=(fd,),
                stdin=subprocess.DEVNULL, env=dict(os.environ))

        for attempt in (1, 2):
            try:
                return await spawn()
            except OSError as exc:
                if exc.errno not in (errno.EFAULT, errno.EAGAIN):
                    raise
                log.warning("OPC UA server process: start failed (%s), trying again", exc)
                await asyncio.sleep(0.05 * attempt)
        return await spawn()

    async def start(self, core: Any) -> None:
        """Serve ``core``: the process builds the address space and listens."""
        from pivotd.opcua.door import CoreDoor, SnapshotFeed

        if self._feed is None:
            self.core = core
            self._feed = SnapshotFeed(core, self.tools, self.cell_name, self._send_snapshot)
            self._door = CoreDoor(core, changed=self._feed.poke)
        await self.prepare()
        await self._listen()
        self._feed.start()  # the server process has logged "OPC UA server on ..."

    async def _listen(self) -> None:
        assert self._channel is not None and self._feed is not None
        self._channel.send({"op": "start", "snapshot": self._feed.snapshot()})
        self._feed.forget()  # the next snapshot goes too: the process starts from this one
        answer = await self._wait("started", START_TIMEOUT_S)
        self._port = int(answer["port"])

    async def _wait(self, op: str, timeout_s: float) -> dict[str, Any]:
        future: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._waiting[op] = future
        try:
            return await asyncio.wait_for(future, timeout_s)
        except TimeoutError:
            await self._kill()
            raise OpcuaServerError(f"opcua: the OPC UA server process did not answer "
                                   f"{op!r} within {timeout_s:g} s") from None
        finally:
            self._waiting.pop(op, None)

    async def stop(self) -> None:
        self._stopping = True
        if self._supervisor is not None:
            self._supervisor.cancel()
            await asyncio.gather(self._supervisor, return_exceptions=True)
            self._supervisor = None
        if self._feed is not None:
            await self._feed.stop()
        channel, proc = self._channel, self._proc
        if channel is not None and proc is not None and proc.returncode is None:
            try:
                channel.send({"op": "stop"})
                await asyncio.wait_for(proc.wait(), STOP_WAIT_S)
            except (ChannelClosed, TimeoutError):
                pass
        await self._kill()
        for task in list(self._calls):
            task.cancel()
        await asyncio.gather(*self._calls, return_exceptions=True)

    async def _kill(self) -> None:
        """End the process (if it still runs) and close the channel."""
        channel, proc, reader = self._channel, self._proc, self._reader
        self._channel = self._proc = self._reader = None
        self._port = None
        if channel is not None:
            channel.close()
        if proc is not None and proc.returncode is None:
            try:
                proc.kill()
            except ProcessLookupError:
                pass
            await proc.wait()
        if reader is not None and reader is not asyncio.current_task():
            reader.cancel()
            await asyncio.gather(reader, return_exceptions=True)

    # --- the channel --------------------------------------------------------------------
    def _send_snapshot(self, snap: Any) -> None:
        channel = self._channel
        if channel is None or not self.running:
            self._feed.forget()
            return
        if channel.backlog > BACKLOG_LIMIT_BYTES:
            # the process is stalled (a flood of clients): newer values will do; this one is
            # sent when it has caught up
            self._feed.forget()
            return
        try:
            channel.send({"op": "snapshot", "snapshot": snap})
        except ChannelClosed:
            self._feed.forget()

    async def _read(self, channel: Channel) -> None:
        try:
            while True:
                message = await channel.receive()
                try:
                    self._dispatch(channel, message)
                except Exception:  # one bad message must not stop the link
                    log.exception("OPC UA server process: message %r", message.get("op"))
        except ChannelClosed:
            pass
        await self._ended(channel)

    def _dispatch(self, channel: Channel, message: dict[str, Any]) -> None:
        op = message.get("op")
        if op == "call":
            task = asyncio.get_running_loop().create_task(self._answer(channel, message))
            self._calls.add(task)
            task.add_done_callback(self._calls.discard)
        elif op == "stats":
            self._stats = dict(message["stats"])
        elif op == "log":
            logging.getLogger(str(message["name"])).log(int(message["level"]), "%s",
                                                        message["message"])
        elif op == "error":
            future = self._waiting.get("started")
            if future is not None and not future.done():
                future.set_exception(OpcuaServerError(message["message"]))
        elif op in self._waiting and not self._waiting[op].done():
            self._waiting[op].set_result(message)

    async def _answer(self, channel: Channel, message: dict[str, Any]) -> None:
        kind, args = message["kind"], message["args"]
        try:
            if kind == "command":
                answer: Any = await self._door.command(*args)
            elif kind == "start_job":
                answer = await self._door.start_job(*args)
            else:
                answer = await self._door.write(*args)
        except Exception:
            log.exception("OPC UA %s %r failed", kind, args)
            answer = BAD_INTERNAL_ERROR if kind == "write" else Answer(BAD_INTERNAL_ERROR)
        try:
            channel.send({"op": "reply", "id": message["id"], "answer": answer})
        except ChannelClosed:
            pass

    async def _ended(self, channel: Channel) -> None:
        """The channel closed: at a stop, or the process died."""
        for future in self._waiting.values():
            if not future.done():
                future.set_exception(OpcuaServerError(
                    "opcua: the OPC UA server process ended"))
        if self._stopping or channel is not self._channel:
            return
        proc = self._proc
        code = await proc.wait() if proc is not None else None
        was_running = self._port is not None
        self._channel = self._proc = self._reader = None
        self._port = None
        if was_running and self._feed is not None:
            log.error("the OPC UA server process ended (exit code %s); starting it again",
                      code)
            self._supervisor = asyncio.get_running_loop().create_task(self._restart(),
                                                                      name="opcua-restart")

    async def _restart(self) -> None:
        delay = RESTART_FIRST_S
        while not self._stopping:
            await asyncio.sleep(delay)
            try:
                await self.prepare()
                await self._listen()
            except OpcuaServerError as exc:
                await self._kill()
                delay = min(delay * 2.0, RESTART_MAX_S)
                log.error("the OPC UA server process did not start again: %s; next try in "
                          "%g s", exc, delay)
                continue
            self.restarts += 1
            self._supervisor = None
            log.warning("the OPC UA server process runs again on %s (restart %d)", self.url,
                        self.restarts)
            return

