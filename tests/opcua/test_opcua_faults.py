"""Hostile and broken OPC UA clients cost a bounded amount and leave the Modbus side serving:
sessions opened until the cap, a subscription of 10 000 items, a client that vanishes in the
middle of a call (its session and subscriptions end with the session timeout). The Modbus
latency figures are benchmarks/opcua.py's; here the PLC is polled throughout and every read
must be answered within the client's timeout."""

from __future__ import annotations

import asyncio
import time

import pytest
from asyncua import Client, ua

from pivotd.opcua.config import OpcuaConfig
from pivotd.plc import registers as reg
from tests.daemon_plc.plc_support import run
from tests.opcua.opcua_support import PASSWORDS, USERS, both, nid

pytestmark = pytest.mark.slow


def _client(url: str, user: str = "mon") -> Client:
    client = Client(url, timeout=5)
    client.set_user(user)
    client.set_password(PASSWORDS[user])
    client.session_timeout = 3000  # ms: the server's cap below anyway
    return client


def test_floods_and_a_vanished_client_are_bounded() -> None:
    config = OpcuaConfig(port=0, users=USERS, max_sessions=4, max_subscriptions_per_session=2,
                         max_monitored_items_per_session=1000, session_timeout_s=3.0)

    async def body() -> None:
        async with both(config) as cell:
            gaps: list[float] = []
            polling = True

            async def poll_plc() -> None:
                while polling:
                    started = time.perf_counter()
                    words = await cell.plc.read(0, reg.STATUS_BLOCK[1])
                    assert words[reg.MAP_VERSION] == reg.MAP_VERSION_VALUE
                    gaps.append(time.perf_counter() - started)
                    await asyncio.sleep(0.01)

            poller = asyncio.get_running_loop().create_task(poll_plc())
            # sessions until the cap, then one more
            clients = [_client(cell.url) for _ in range(4)]
            for client in clients:
                await client.connect()
            extra = _client(cell.url)
            with pytest.raises(ua.UaStatusCodeError) as refused:
                await extra.connect()
            assert refused.value.code == ua.StatusCodes.BadTooManySessions
            extra.disconnect_socket()
            # 10 000 monitored items in one request: refused at the transport (too large to
            # decode); in requests of 500 from the next session: the first 1000 are taken
            too_large = await clients[0].create_subscription(100, _Ignore())
            with pytest.raises(Exception):  # noqa: B017 - the server drops the request
                await clients[0].uaclient.create_monitored_items(
                    _items(too_large.subscription_id, 0, 10_000))
            clients[0].disconnect_socket()
            deadline = time.monotonic() + 20  # its session ends with the session timeout
            while cell.server.sessions >= 4 and time.monotonic() < deadline:
                await asyncio.sleep(0.1)
            clients[0] = _client(cell.url)
            await clients[0].connect()
            subscription = await clients[0].create_subscription(100, _Ignore())
            results = []
            for start in range(0, 10_000, 500):
                results += await clients[0].uaclient.create_monitored_items(
                    _items(subscription.subscription_id, start, 500))
            taken = [r for r in results if r.StatusCode.is_good()]
            assert len(taken) == 1000
            assert all(r.StatusCode.value == ua.StatusCodes.BadTooManyMonitoredItems
                       for r in results[1000:])
            assert all(r.RevisedQueueSize <= 100 for r in taken)  # queues are bounded too
            # a client that vanishes in the middle of a call: its session ends after the
            # session timeout (3 s), with its subscriptions
            for client in clients[1:]:  # idle sessions may have timed out meanwhile
                client.disconnect_socket()
            vanishing = _client(cell.url, "op")
            await vanishing.connect()
            await vanishing.create_subscription(100, _Ignore())
            pending = asyncio.ensure_future(vanishing.get_node(nid("Pivotd")).call_method(
                nid("Pivotd.StartJob"), ua.Variant(1, ua.VariantType.UInt16),
                ua.Variant(1, ua.VariantType.UInt16)))
            await asyncio.sleep(0)
            vanishing.disconnect_socket()
            clients[0].disconnect_socket()
            try:
                await asyncio.wait_for(pending, 2)
            except Exception:  # noqa: BLE001 - the answer has nowhere to go
                pass
            iserver = cell.server.server.iserver  # type: ignore[union-attr]
            deadline = time.monotonic() + 20
            while (cell.server.sessions or len(iserver.subscription_service.subscriptions)) \
                    and time.monotonic() < deadline:
                await asyncio.sleep(0.1)
            assert cell.server.sessions == 0  # the vanished ones are gone
            assert not iserver.subscription_service.subscriptions  # with their subscriptions
            # the cap is free again
            again = _client(cell.url)
            await again.connect()
            await again.disconnect()
            polling = False
            await poller
            # every read answered within the client's timeout (3 s; the latency figures are
            # benchmarks/opcua.py's: a timing bound here would measure the shared machine)
            assert len(gaps) > 50, len(gaps)
            print(f"PLC polls during the floods: {len(gaps)}, slowest {max(gaps) * 1e3:.1f} ms")

    run(body(), timeout=180)


def _items(subscription_id: int, first: int, count: int) -> ua.CreateMonitoredItemsParameters:
    params = ua.CreateMonitoredItemsParameters()
    params.SubscriptionId = subscription_id
    params.TimestampsToReturn = ua.TimestampsToReturn.Neither
    for handle in range(first, first + count):
        item = ua.MonitoredItemCreateRequest()
        item.ItemToMonitor = ua.ReadValueId(NodeId=nid("Pivotd.HeartbeatOut"),
                                            AttributeId=ua.AttributeIds.Value)
        item.MonitoringMode = ua.MonitoringMode.Reporting
        item.RequestedParameters = ua.MonitoringParameters(
            ClientHandle=handle, SamplingInterval=100, QueueSize=1000, DiscardOldest=True)
        params.ItemsToCreate.append(item)
    return params


class _Ignore:
    def datachange_notification(self, node: object, value: object, data: object) -> None:
        pass
