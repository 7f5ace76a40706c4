"""The link between the daemon and its OPC UA server process: the channel's framing, the
server side's calls answered by the daemon (or BadTimeout when it does not answer), and the
snapshot feed sending a snapshot only when the core changed."""

from __future__ import annotations

import asyncio
import socket

import pytest
from asyncua import ua

from pivotd.daemon.core import DaemonCore
from pivotd.opcua import child
from pivotd.opcua.channel import Channel, ChannelClosed
from pivotd.opcua.door import CoreDoor, SnapshotFeed
from pivotd.opcua.status import Answer
from pivotd.plc import registers as reg
from tests.daemon_plc.plc_support import FakeStore, JobFactory
from tests.opcua.opcua_support import TOOLS


async def _pair() -> tuple[Channel, Channel]:
    a, b = socket.socketpair()
    return await Channel.over(a), await Channel.over(b)


def test_messages_cross_whole_and_a_closed_end_is_channel_closed() -> None:
    async def body() -> None:
        left, right = await _pair()
        big = {"op": "snapshot", "words": list(range(50_000))}  # > one socket buffer
        left.send(big)
        left.send({"op": "stop"})
        assert await right.receive() == big
        assert await right.receive() == {"op": "stop"}
        left.close()
        with pytest.raises(ChannelClosed):
            await right.receive()
        right.close()

    asyncio.run(body())


def test_calls_go_to_the_daemon_and_a_silent_daemon_is_bad_timeout(monkeypatch) -> None:
    monkeypatch.setattr(child, "CALL_TIMEOUT_S", 0.3)

    async def body() -> None:
        server_end, daemon_end = await _pair()
        door = child.RemoteDoor(server_end)
        core = DaemonCore(JobFactory(step_s=10.0), TOOLS.keys(), FakeStore())
        daemon_door = CoreDoor(core)
        answering = True

        async def daemon() -> None:  # what OpcuaProcess._answer does, in short
            while True:
                message = await daemon_end.receive()
                if not answering:
                    continue
                kind, args = message["kind"], message["args"]
                answer = await getattr(daemon_door, kind)(*args)
                daemon_end.send({"op": "reply", "id": message["id"], "answer": answer})

        async def server() -> None:  # the server process's channel reader
            while True:
                message = await server_end.receive()
                door.answered(message["id"], message["answer"])

        tasks = [asyncio.create_task(daemon()), asyncio.create_task(server())]
        # Start in STOPPED: the core's PackML check, answered across the channel
        assert (await door.command("Start", "START")).status == ua.StatusCodes.BadInvalidState
        assert await door.command("Reset", "RESET") == Answer(ua.StatusCodes.Good)
        assert core.image[reg.ACK_SEQ] == 1
        bad = await door.start_job(9, 1)
        assert bad.status == ua.StatusCodes.BadInvalidArgument
        assert bad.input_results == (ua.StatusCodes.BadOutOfRange, ua.StatusCodes.Good)
        answering = False
        assert (await door.command("Stop", "STOP")).status == ua.StatusCodes.BadTimeout
        assert await door.write("JOB", 1) == ua.StatusCodes.BadTimeout
        assert not door.pending  # nothing left waiting
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        for task in list(core._tasks):
            task.cancel()
        await asyncio.gather(*core._tasks, return_exceptions=True)

    asyncio.run(body())


def test_the_feed_sends_a_snapshot_only_when_the_core_changed() -> None:
    async def body() -> None:
        core = DaemonCore(JobFactory(step_s=10.0), TOOLS.keys(), FakeStore())
        sent = []
        feed = SnapshotFeed(core, TOOLS, "cell", sent.append)
        feed.poke()
        feed.poke()
        assert len(sent) == 1
        core.image.set_u16(reg.JOB, 2)
        feed.poke()
        assert len(sent) == 2 and sent[-1].words[reg.JOB] == 2
        feed.forget()  # the last one did not arrive
        feed.poke()
        assert len(sent) == 3
        feed.poke(force=True)
        assert len(sent) == 4

    asyncio.run(body())


def test_the_daemons_status_codes_are_those_of_the_standard() -> None:
    from pivotd.opcua import status

    for name, value in status.CODES.items():
        assert getattr(ua.StatusCodes, name) == value, name


def test_the_daemon_does_not_import_asyncua() -> None:
    """Only the server process does (its ~28 MB stay out of the daemon)."""
    import subprocess
    import sys

    code = ("import sys, pivotd.daemon.service, pivotd.opcua.process, pivotd.opcua.door; "
            "print('asyncua' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


def test_a_publish_response_carries_at_most_the_bound_and_keeps_the_rest_in_order() -> None:
    from types import SimpleNamespace

    from asyncua.server.internal_subscription import InternalSubscription

    from pivotd.opcua import publish

    publish.install()
    assert InternalSubscription._pop_triggered_datachanges is publish._pop_triggered_datachanges
    bound = publish.MAX_NOTIFICATIONS_PER_PUBLISH
    queued = {h: [ua.MonitoredItemNotification(ClientHandle=h, Value=ua.DataValue(k))
                  for k in range(100)] for h in range(1, 51)}  # 5 000 data changes
    sub = SimpleNamespace(_triggered_datachanges=queued)
    got: list[tuple[int, int]] = []
    sizes = []
    while sub._triggered_datachanges:
        result = ua.PublishResult()
        publish._pop_triggered_datachanges(sub, result)
        items = result.NotificationMessage.NotificationData[0].MonitoredItems
        sizes.append(len(items))
        got += [(n.ClientHandle, n.Value.Value.Value) for n in items]
    assert sizes == [bound, bound, 5000 - 2 * bound]
    assert got == [(h, k) for h in range(1, 51) for k in range(100)]  # nothing lost, in order


def test_namespace_0_comes_from_a_shelf_and_a_broken_shelf_is_rebuilt(tmp_path, monkeypatch,
                                                                       caplog) -> None:
    """The server process builds the shelf once in the cache folder and loads it; a broken
    one is removed and the space built in memory (the next start builds a new shelf)."""
    from pathlib import Path

    from pivotd.opcua import ns0
    from pivotd.opcua.config import OpcuaConfig
    from pivotd.opcua.process import OpcuaProcess

    monkeypatch.delenv("CACHE_DIRECTORY", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    folder = ns0.shelf_folder()
    assert folder.parent == tmp_path / "pivotd"

    async def prepared() -> None:
        server = OpcuaProcess(OpcuaConfig(port=0), {}, "cell", Path("."))
        try:
            await server.prepare()
        finally:
            await server.stop()

    asyncio.run(prepared())
    assert ns0.shelf_path(folder).is_file()
    data = [p for p in folder.iterdir() if p.stat().st_size > 1_000_000]
    assert data, list(folder.iterdir())  # the nodes (~20 MB), whatever the dbm backend
    with open(data[0], "r+b") as f:
        f.truncate(1000)
    asyncio.run(prepared())
    assert not folder.exists()
    assert any("shelf" in r.getMessage() and "unusable" in r.getMessage()
               for r in caplog.records)
