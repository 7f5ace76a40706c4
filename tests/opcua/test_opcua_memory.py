"""The memory a flood of OPC UA clients costs the daemon (a `pivotd run` subprocess and its
OPC UA server process): sessions
to the cap, each with its monitored items to the cap on a variable that changes every 100 ms,
then all of them vanishing without a word (their queues fill until the session timeout). The
daemon's resident memory grows by less than MEMORY_BOUND_MB, the PLC is answered throughout
(every read within the Modbus client's timeout), and the caps are free again once the
sessions timed out."""

from __future__ import annotations

import asyncio
import re
import threading
import time
from pathlib import Path

import pytest
from asyncua import Client, ua

from pivotd.opcua.users import hash_password
from tests.daemon_plc.plc_support import run
from tests.daemon_service.daemon_proc import Daemon

pytestmark = pytest.mark.slow

#: the stated bound: 4 sessions x 1000 monitored items x 100 queued values
MEMORY_BOUND_MB = 100.0
SESSIONS = 4
ITEMS = 1000
#: long enough that a client creating its items on a slow, loaded machine keeps its session
#: (3 s was not, once); the vanished sessions are gone this long after their last request
SESSION_TIMEOUT_S = 6.0
#: a request's time-out (s): a 500-item CreateMonitoredItems answered by a server process that
#: samples 4 000 items while the suite loads a slow machine took more than 10 s once
REQUEST_TIMEOUT_S = 30.0
#: the clients' liveness probe (s): asyncua reads ServerState this often and drops the
#: connection when the answer takes longer than this (at most half the session timeout); with
#: its default 1 s a probe queued behind a 500-item CreateMonitoredItems on a loaded 2-core
#: machine timed out and a flood client disconnected itself. The flood measures the server's
#: memory, not the clients' patience
WATCHDOG_S = REQUEST_TIMEOUT_S
#: how long the caps may take to be free again after the clients vanished (s)
FREE_AGAIN_S = 30.0


def _rss_mb(pid: int) -> float:
    text = Path(f"/proc/{pid}/status").read_text()
    match = re.search(r"VmRSS:\s+(\d+) kB", text)
    assert match
    return int(match.group(1)) / 1024


def _opcua_process(pid: int) -> int:
    """The pid of the daemon's OPC UA server process (pivotd.opcua.child)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid and b"pivotd.opcua.child" in cmdline:
            return int(entry.name)
    raise AssertionError(f"no OPC UA server process under the daemon {pid}")


def _items(subscription_id: int, first: int, count: int) -> ua.CreateMonitoredItemsParameters:
    params = ua.CreateMonitoredItemsParameters()
    params.SubscriptionId = subscription_id
    params.TimestampsToReturn = ua.TimestampsToReturn.Both
    for handle in range(first, first + count):
        item = ua.MonitoredItemCreateRequest()
        item.ItemToMonitor = ua.ReadValueId(NodeId=ua.NodeId("Pivotd.HeartbeatOut", 3),
                                            AttributeId=ua.AttributeIds.Value)
        item.MonitoringMode = ua.MonitoringMode.Reporting
        item.RequestedParameters = ua.MonitoringParameters(
            ClientHandle=handle, SamplingInterval=100, QueueSize=100000, DiscardOldest=True)
        params.ItemsToCreate.append(item)
    return params


class _Ignore:
    def datachange_notification(self, node: object, value: object, data: object) -> None:
        pass

    def status_change_notification(self, status: object) -> None:
        pass


def test_a_vanishing_flood_costs_a_bounded_amount_of_memory(tmp_path: Path) -> None:
    digest = hash_password("mon-secret", log2_n=10)
    daemon = Daemon(tmp_path, extra=[
        "--set", "opcua.port=0", "--set", f"opcua.max_sessions={SESSIONS}",
        "--set", f"opcua.max_monitored_items_per_session={ITEMS}",
        "--set", f"opcua.session_timeout_s={SESSION_TIMEOUT_S:g}",
        "--set", f"opcua.users={{mon: {{role: monitor, password_hash: '{digest}'}}}}"])
    stop_poll, stop_sampling = threading.Event(), threading.Event()
    try:
        daemon.wait_ready(60)
        ready = next(m for m in daemon.messages if m.startswith("READY=1"))
        match = re.search(r"OPC UA (opc\.tcp://\S+/pivotd)", ready)
        assert match, ready
        url = match.group(1)
        pid = daemon.proc.pid
        server_pid = _opcua_process(pid)  # the flood lands there, the daemon is counted too
        time.sleep(1.0)

        def rss() -> float:
            return _rss_mb(pid) + _rss_mb(server_pid)

        before = rss()
        peak = [before]

        def sample() -> None:
            while not stop_sampling.is_set():
                peak[0] = max(peak[0], rss())
                time.sleep(0.05)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()

        async def flood() -> None:
            clients = []
            for _ in range(SESSIONS):
                client = Client(url, timeout=REQUEST_TIMEOUT_S, watchdog_intervall=WATCHDOG_S)
                client.set_user("mon")
                client.set_password("mon-secret")
                client.session_timeout = int(SESSION_TIMEOUT_S * 1000)
                await client.connect()
                subscription = await client.create_subscription(100, _Ignore())
                for start in range(0, ITEMS, 500):
                    results = await client.uaclient.create_monitored_items(
                        _items(subscription.subscription_id, start, 500))
                    assert all(r.StatusCode.is_good() for r in results)
                    assert all(r.RevisedQueueSize <= 100 for r in results)
                clients.append(client)
            await asyncio.sleep(1.0)
            for client in clients:  # gone without closing: no publish, no CloseSession
                client.disconnect_socket()
            # the sessions time out and their queues are dropped: then the cap is free again
            # (polled: the expiry check runs on the server's own clock)
            deadline = time.monotonic() + FREE_AGAIN_S
            await asyncio.sleep(SESSION_TIMEOUT_S)
            while True:
                again = []
                try:
                    for _ in range(SESSIONS):
                        client = Client(url, timeout=REQUEST_TIMEOUT_S,
                                        watchdog_intervall=WATCHDOG_S)
                        client.set_user("mon")
                        client.set_password("mon-secret")
                        await client.connect()
                        again.append(client)
                    break
                except ua.UaStatusCodeError as exc:
                    if exc.code != ua.StatusCodes.BadTooManySessions \
                            or time.monotonic() > deadline:
                        raise
                finally:
                    for client in again:
                        await client.disconnect()
                await asyncio.sleep(0.5)

        polled = []

        failures: list[BaseException] = []

        def poll() -> None:
            while not stop_poll.is_set():
                started = time.perf_counter()
                try:
                    daemon.read(0, 16)  # pymodbus client, 3 s timeout
                except Exception as exc:  # noqa: BLE001 - reported below
                    failures.append(exc)
                    return
                polled.append(time.perf_counter() - started)
                time.sleep(0.02)

        poller = threading.Thread(target=poll, daemon=True)
        poller.start()
        run(flood(), timeout=120)
        stop_poll.set()
        poller.join(5)
        stop_sampling.set()
        sampler.join(5)
        grown = peak[0] - before
        print(f"daemon + OPC UA server process RSS {before:.1f} MB before, peak "
              f"{peak[0]:.1f} MB: +{grown:.1f} MB")
        assert grown < MEMORY_BOUND_MB, grown
        # the PLC answered every read within its client's timeout (latency: benchmarks/opcua.py)
        assert not failures and len(polled) > 50, (failures, len(polled))
        print(f"PLC polls: {len(polled)}, slowest {max(polled) * 1e3:.1f} ms")
    finally:
        # the threads end before the processes they read (a failed flood included)
        stop_poll.set()
        stop_sampling.set()
        daemon.terminate()
