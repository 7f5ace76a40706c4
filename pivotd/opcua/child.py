"""The OPC UA server process: ``python -m pivotd.opcua.child FD`` (started by
pivotd.opcua.process, FD its end of the socket pair).

Messages from the daemon: ``init`` (config, tools, cell name, base folder, log level) - the
standard address space is loaded and ``prepared`` answered; ``start`` (a snapshot) - the
server listens and answers ``started`` with its port, or ``error`` with the reason;
``snapshot`` - the values of now; ``reply`` - the answer to a call or a write; ``stop``. To the
daemon: ``call`` (the operator's method calls and writes, answered by the daemon's CoreDoor),
``stats`` (sessions, calls, refusals; at most once a second when they changed) and ``log``
(this process's log records, logged again by the daemon's loggers). The process ends when the
daemon's end of the socket closes.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import shutil
import socket
import sys
from typing import Any

from asyncua import ua

from pivotd.errors import PivotdError
from pivotd.opcua.channel import Channel, ChannelClosed
from pivotd.opcua.ns0 import ensure_shelf
from pivotd.opcua.server import OpcuaServer
from pivotd.opcua.status import Answer

#: how long a call waits for the daemon's answer (s) before it answers BadTimeout
CALL_TIMEOUT_S = 5.0
#: how often the stats are sent when they changed (s)
STATS_PERIOD_S = 1.0


class ChannelLogHandler(logging.Handler):
    """This process's log records, sent to the daemon."""

    def __init__(self, channel: Channel) -> None:
        super().__init__()
        self.channel = channel

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = record.getMessage()
            if record.exc_info:
                text += "\n" + logging.Formatter().formatException(record.exc_info)
            self.channel.send({"op": "log", "name": record.name, "level": record.levelno,
                               "message": text})
        except Exception:  # noqa: BLE001 - a log line must never take the server down
            pass


class RemoteDoor:
    """The daemon's CoreDoor, through the channel (pivotd.opcua.server.Door)."""

    def __init__(self, channel: Channel) -> None:
        self.channel = channel
        self._ids = itertools.count(1)
        self.pending: dict[int, asyncio.Future[Any]] = {}

    async def _ask(self, kind: str, *args: Any) -> Any:
        call_id = next(self._ids)
        future: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self.pending[call_id] = future
        try:
            self.channel.send({"op": "call", "id": call_id, "kind": kind, "args": args})
            return await asyncio.wait_for(future, CALL_TIMEOUT_S)
        except (TimeoutError, ChannelClosed):
            return None
        finally:
            self.pending.pop(call_id, None)

    def answered(self, call_id: int, answer: Any) -> None:
        future = self.pending.get(call_id)
        if future is not None and not future.done():
            future.set_result(answer)

    async def command(self, name: str, command_name: str, unit_mode: int = 0) -> Answer:
        answer = await self._ask("command", name, command_name, unit_mode)
        return answer if isinstance(answer, Answer) else Answer(ua.StatusCodes.BadTimeout)

    async def start_job(self, job: int, tool: int) -> Answer:
        answer = await self._ask("start_job", job, tool)
        return answer if isinstance(answer, Answer) else Answer(ua.StatusCodes.BadTimeout)

    async def write(self, register: str, value: int) -> int:
        answer = await self._ask("write", register, value)
        return answer if isinstance(answer, int) else ua.StatusCodes.BadTimeout


async def _stats_loop(channel: Channel, server: Any) -> None:
    last: dict[str, Any] | None = None
    while True:
        await asyncio.sleep(STATS_PERIOD_S)
        stats = server.stats()
        if stats != last:
            channel.send({"op": "stats", "stats": stats})
            last = stats


async def serve(fd: int) -> None:
    channel = await Channel.over(socket.socket(fileno=fd))
    init = await channel.receive()
    root = logging.getLogger()
    root.addHandler(ChannelLogHandler(channel))
    root.setLevel(logging.WARNING)
    logging.getLogger("pivotd").setLevel(init["log_level"])
    logging.getLogger("asyncua").setLevel(logging.ERROR)  # dropped sockets, bad passwords
    door = RemoteDoor(channel)
    server = OpcuaServer(init["config"], door, init["tools"], init["cell_name"], init["base"])
    shelf = await ensure_shelf()
    try:
        await server.prepare(shelf)
    except Exception as exc:  # noqa: BLE001 - a broken shelf (truncated, another version)
        if shelf is None:
            raise
        logging.getLogger("pivotd.opcua").warning(
            "OPC UA: the namespace 0 shelf in %s is unusable (%s); removed, building the "
            "space in memory", shelf.parent, exc)
        shutil.rmtree(shelf.parent, ignore_errors=True)
        await server.prepare(None)
    channel.send({"op": "prepared"})
    stats_task: asyncio.Task[None] | None = None
    try:
        while True:
            message = await channel.receive()
            op = message["op"]
            if op == "snapshot":
                server.publish(message["snapshot"])
            elif op == "reply":
                door.answered(message["id"], message["answer"])
            elif op == "start":
                try:
                    await server.start(snap=message["snapshot"])
                except PivotdError as exc:
                    channel.send({"op": "error", "code": exc.code, "message": str(exc)})
                    continue
                channel.send({"op": "started", "port": server.port})
                stats_task = asyncio.get_running_loop().create_task(_stats_loop(channel,
                                                                               server))
            elif op == "stop":
                break
    except ChannelClosed:
        pass  # the daemon is gone
    finally:
        if stats_task is not None:
            stats_task.cancel()
        await server.stop()
    try:
        channel.send({"op": "stopped"})
        await channel.writer.drain()
    except (ChannelClosed, ConnectionError):
        pass
    channel.close()


def main(argv: list[str]) -> int:
    asyncio.run(serve(int(argv[1])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
