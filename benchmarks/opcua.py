"""Benchmark: OPC UA read and method-call latency beside the PLC's Modbus round trip, idle and
during real pivot calibrations, in one run.

Processes on 127.0.0.1 (free ports): `pivotd run` holding the simulated cell (the default
config's cell on ``--scene``; status page off; OPC UA on with an operator user); the Modbus
PLCs (``--clients`` raw FC3 pollers at ``--rate`` Hz, as benchmarks/plc_load_real.py); the
OPC UA clients (``--opcua-clients`` asyncua sessions, each subscribed at 100 ms to the execute
machine's CurrentState, Pivotd.State, Progress and the result's Seq and TcpX/Y/Z; one of them
also reads 6 variables in one Read request and calls ``Cell.SetUnitMode(Produce)`` (a call
that changes nothing) alternately at ``--opcua-rate`` Hz). This process drives back-to-back
calibrations of tool 1 over Modbus (pivotd.plc.client.PlcClient) in the calibration phases.

Per phase (idle, then during calibrations) and round: p50/p95/p99/max of the Modbus round trip,
the OPC UA Read and the OPC UA Call (client side, request written -> answer read), the data
changes the subscriptions got, ratios against the targets (OPC UA read p99 <= 10 ms, Modbus
p99 <= 5 ms during a calibration) and against the idle phase (the baseline, same run).

Then a hostile phase (``--hostile-seconds``, default ``--seconds``): the Modbus PLCs poll while
OPC UA clients open sessions until the cap refuses one, ask for 10 000 monitored items in
requests of 500 and vanish in the middle of a StartJob call (their sessions end with the
session timeout, 10 s here); the Modbus p99 against its target and the PSS of the daemon and
its processes before, at the peak and after the timeout (the memory bound).

Run: .venv/bin/python benchmarks/opcua.py [--clients 20] [--rate 20] [--opcua-clients 10]
     [--opcua-rate 20] [--seconds 20] [--rounds 3] [--scene tests/e2e/scenes/small-frames.yaml]
Small run (what CI-sized machines should use): --seconds 3 --rounds 1
Exit status 1 when a target is missed during the calibrations.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from plc_load import TARGET_P99_S, _line, _stats  # noqa: E402
from plc_load_real import (  # noqa: E402
    DEFAULT_SCENE,
    Calibrations,
    clients_process,
    embedded_config,
)

from tests.e2e.e2e_support import DaemonProc  # noqa: E402

TARGET_OPCUA_READ_P99_S = 0.010
#: the server's cap on a session's timeout here (s): the vanished hostile sessions end then
SESSION_TIMEOUT_S = 10.0
PASSWORD = "bench-operator"
WATCHED = ("Cell.BaseStateMachine.MachineState.ExecuteState.CurrentState", "Pivotd.State",
           "Pivotd.Progress", "Pivotd.Result.Seq", "Pivotd.Result.TcpX", "Pivotd.Result.TcpY",
           "Pivotd.Result.TcpZ")
READ = ("Pivotd.State", "Pivotd.ErrorCode", "Pivotd.Progress", "Pivotd.Result.Seq",
        "Pivotd.Result.TcpX", "Pivotd.Result.Code")


class _Count:
    def __init__(self) -> None:
        self.changes = 0

    def datachange_notification(self, node: object, value: object, data: object) -> None:
        self.changes += 1


async def _opcua_phase(url: str, clients: int, rate: float, seconds: float
                       ) -> dict[str, Any]:
    from asyncua import Client, ua

    sessions: list[Client] = []
    counts = [_Count() for _ in range(clients)]
    for k in range(clients):
        client = Client(url, timeout=10)
        client.set_user("op")
        client.set_password(PASSWORD)
        await client.connect()
        sessions.append(client)
        subscription = await client.create_subscription(100, counts[k])
        await subscription.subscribe_data_change(
            [client.get_node(ua.NodeId(p, 3)) for p in WATCHED], sampling_interval=100)
    reads: list[float] = []
    calls: list[float] = []
    probe = sessions[0]
    nodes = [probe.get_node(ua.NodeId(p, 3)) for p in READ]
    cell = probe.get_node(ua.NodeId("Cell", 3))
    method = ua.NodeId("Cell.SetUnitMode", 3)
    mode = ua.Variant(1, ua.VariantType.Int32)
    until = time.monotonic() + seconds
    tick = 1.0 / rate
    k = 0
    changes0 = sum(c.changes for c in counts)
    while time.monotonic() < until:
        started = time.perf_counter()
        if k % 2 == 0:
            await probe.read_values(nodes)
            reads.append(time.perf_counter() - started)
        else:
            await cell.call_method(method, mode)
            calls.append(time.perf_counter() - started)
        k += 1
        await asyncio.sleep(max(0.0, tick - (time.perf_counter() - started)))
    changes = sum(c.changes for c in counts) - changes0
    for client in sessions:
        await client.disconnect()
    return {"reads": reads, "calls": calls, "changes": changes}


def _items(subscription_id: int, first: int, count: int) -> Any:
    from asyncua import ua

    params = ua.CreateMonitoredItemsParameters()
    params.SubscriptionId = subscription_id
    params.TimestampsToReturn = ua.TimestampsToReturn.Neither
    for k in range(first, first + count):
        request = ua.MonitoredItemCreateRequest()
        request.ItemToMonitor.NodeId = ua.NodeId(WATCHED[k % len(WATCHED)], 3)
        request.ItemToMonitor.AttributeId = ua.AttributeIds.Value
        request.MonitoringMode = ua.MonitoringMode.Reporting
        request.RequestedParameters.ClientHandle = k + 1
        request.RequestedParameters.SamplingInterval = 100
        request.RequestedParameters.QueueSize = 1
        params.ItemsToCreate.append(request)
    return params


async def _hostile_phase(url: str, seconds: float) -> dict[str, Any]:
    """The hostile clients of the issue's fault list, over and over for ``seconds``: sessions
    opened until the server refuses one (its cap), 10 000 monitored items asked for in
    requests of 500 on one of them, and a client that vanishes (socket dropped) in the middle
    of a StartJob call with a subscription open; the vanished sessions end with the session
    timeout. Returns what the server answered."""
    from asyncua import Client, ua

    out = {"rounds": 0, "sessions_opened": 0, "refused_at_cap": 0, "items_asked": 0,
           "items_taken": 0, "vanished": 0}
    until = time.monotonic() + seconds
    while time.monotonic() < until:
        out["rounds"] += 1
        sessions: list[Client] = []
        try:
            while time.monotonic() < until:
                client = Client(url, timeout=5)
                client.set_user("op")
                client.set_password(PASSWORD)
                try:
                    await client.connect()
                except ua.UaStatusCodeError:
                    out["refused_at_cap"] += 1
                    client.disconnect_socket()
                    break
                except (OSError, TimeoutError):
                    break
                sessions.append(client)
                out["sessions_opened"] += 1
            if sessions:
                flood = sessions[0]
                subscription = await flood.create_subscription(100, _Count())
                for start in range(0, 10_000, 500):
                    results = await flood.uaclient.create_monitored_items(
                        _items(subscription.subscription_id, start, 500))
                    out["items_asked"] += len(results)
                    out["items_taken"] += sum(r.StatusCode.is_good() for r in results)
                vanishing = sessions[-1]
                await vanishing.create_subscription(100, _Count())
                pending = asyncio.ensure_future(vanishing.get_node(ua.NodeId(
                    "Pivotd", 3)).call_method(ua.NodeId("Pivotd.StartJob", 3),
                                              ua.Variant(0, ua.VariantType.UInt16),
                                              ua.Variant(0, ua.VariantType.UInt16)))
                await asyncio.sleep(0)
                vanishing.disconnect_socket()
                out["vanished"] += 1
                try:
                    await asyncio.wait_for(pending, 2)
                except Exception:  # noqa: BLE001 - the answer has nowhere to go
                    pass
        finally:
            for client in sessions[:-1]:
                client.disconnect_socket()  # vanish too: the server's session timeout ends them
        await asyncio.sleep(0.5)
    return out


def opcua_process(conn: Any) -> None:
    """The OPC UA clients' process: ("run", url, clients, rate, seconds) -> figures;
    ("hostile", url, seconds) -> what the hostile clients got."""
    import logging

    logging.getLogger("asyncua").setLevel(logging.CRITICAL)  # passwords, dropped sockets
    while True:
        msg = conn.recv()
        if msg == "quit":
            return
        if msg[0] == "hostile":
            _, url, seconds = msg
            # the hostile clients would be elsewhere on the network, not on the cell PC's two
            # cores: niced, they take the CPU the daemon and the PLC clients leave, and the
            # figure is the daemon's, not the machine's
            os.nice(10)
            conn.send(asyncio.run(_hostile_phase(url, seconds)))
            continue
        _, url, clients, rate, seconds = msg
        conn.send(asyncio.run(_opcua_phase(url, clients, rate, seconds)))


def _tree_pss_mb(pid: int) -> float:
    """PSS of the daemon and every process it started (MB): benchmarks/daemon.py's figure."""
    from daemon import tree_memory

    return sum(row[3] for row in tree_memory(pid))


async def _calibrating(port: int, modbus: Any, opcua: Any, m_req: tuple, o_req: tuple
                       ) -> tuple[list[float], dict[str, Any], Calibrations]:
    jobs = Calibrations(port)
    task = asyncio.create_task(jobs.run())
    loop = asyncio.get_running_loop()
    try:
        await asyncio.wait_for(jobs.executing.wait(), 60)
        modbus.send(m_req)
        opcua.send(o_req)
        rtt, figures = await asyncio.gather(loop.run_in_executor(None, modbus.recv),
                                            loop.run_in_executor(None, opcua.recv))
        jobs.stop.set()
        await asyncio.wait_for(task, 300)
    finally:
        if not task.done():
            task.cancel()
    return rtt, figures, jobs


def _hostile(daemon: Any, url: str, modbus: Any, opcua: Any, args: Any, seconds: float
             ) -> dict[str, Any]:
    """The hostile phase: the Modbus PLCs poll while the OPC UA process runs
    _hostile_phase; the daemon's PSS sampled every 0.5 s (and once the vanished sessions
    have timed out, ``opcua.session_timeout_s`` later)."""
    import threading

    pid = daemon.proc.pid
    before = _tree_pss_mb(pid)
    peak = [before]
    done = threading.Event()

    def sample() -> None:
        while not done.wait(0.5):
            peak[0] = max(peak[0], _tree_pss_mb(pid))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    modbus.send(("run", daemon.plc_port, args.clients, args.rate, seconds))
    opcua.send(("hostile", url, seconds))
    rtt, got = modbus.recv(), opcua.recv()
    done.set()
    sampler.join()
    after_s = SESSION_TIMEOUT_S + 2.0
    time.sleep(after_s)
    print(f"hostile: Modbus p99 {_stats(rtt)['p99']:.2f} ms, load avg "
          f"{os.getloadavg()[0]:.2f}", flush=True)
    return {**got, "rtt": rtt, "pss_before": before, "pss_peak": peak[0],
            "pss_after": _tree_pss_mb(pid), "after_s": after_s}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=20, help="Modbus PLC clients")
    parser.add_argument("--rate", type=float, default=20.0, help="Modbus polls/s per client")
    parser.add_argument("--opcua-clients", type=int, default=10)
    parser.add_argument("--opcua-rate", type=float, default=20.0,
                        help="reads + calls per second of the probing OPC UA client")
    parser.add_argument("--seconds", type=float, default=20.0, help="per phase")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--scene", type=Path, default=DEFAULT_SCENE)
    parser.add_argument("--hostile-seconds", type=float, default=None,
                        help="the hostile clients' phase (default --seconds; 0: none)")
    parser.add_argument("--keep", action="store_true", help="keep the work folder")
    args = parser.parse_args()
    hostile_s = args.seconds if args.hostile_seconds is None else args.hostile_seconds

    from pivotd.opcua.users import hash_password

    folder = Path(tempfile.mkdtemp(prefix="pivotd-opcua-bench-"))
    ctx = mp.get_context("spawn")
    m_ours, m_theirs = ctx.Pipe()
    o_ours, o_theirs = ctx.Pipe()
    workers = [ctx.Process(target=clients_process, args=(m_theirs,), daemon=True),
               ctx.Process(target=opcua_process, args=(o_theirs,), daemon=True)]
    digest = hash_password(PASSWORD, log2_n=12)
    overrides = ["http=null", f"plc.max_connections={args.clients + 8}",
                 f"plc.max_connections_per_address={args.clients + 8}", "opcua.port=0",
                 f"opcua.max_sessions={args.opcua_clients + 4}",
                 f"opcua.session_timeout_s={SESSION_TIMEOUT_S:g}",
                 f"opcua.users={{op: {{role: operator, password_hash: '{digest}'}}}}"]
    figures: dict[str, dict[str, list[float]]] = {
        phase: {"modbus": [], "read": [], "call": []} for phase in ("idle", "jobs")}
    changes = {"idle": 0, "jobs": 0}
    calibrations = 0
    hostile: dict[str, Any] = {}
    load_before = os.getloadavg()
    daemon = None
    try:
        for worker in workers:
            worker.start()
        config = embedded_config(folder, args.scene, True)
        daemon = DaemonProc(folder, config, overrides=overrides, name="daemon-opcua")
        daemon.start()
        match = re.search(r"OPC UA (opc\.tcp://\S+/pivotd)", daemon.log())
        assert match, "the daemon did not log its OPC UA endpoint"
        url = match.group(1).rstrip(",")
        time.sleep(1.0)
        for k in range(1, args.rounds + 1):
            for phase in ("idle", "jobs"):
                m_req = ("run", daemon.plc_port, args.clients, args.rate, args.seconds)
                o_req = ("run", url, args.opcua_clients, args.opcua_rate, args.seconds)
                if phase == "idle":
                    m_ours.send(m_req)
                    o_ours.send(o_req)
                    rtt, opcua = m_ours.recv(), o_ours.recv()
                else:
                    rtt, opcua, jobs = asyncio.run(_calibrating(daemon.plc_port, m_ours,
                                                                o_ours, m_req, o_req))
                    calibrations += len(jobs.results)
                figures[phase]["modbus"] += rtt
                figures[phase]["read"] += opcua["reads"]
                figures[phase]["call"] += opcua["calls"]
                changes[phase] += opcua["changes"]
                print(f"round {k} {phase}: Modbus p99 {_stats(rtt)['p99']:.2f} ms, OPC UA read "
                      f"p99 {_stats(opcua['reads'])['p99']:.2f} ms, call p99 "
                      f"{_stats(opcua['calls'])['p99']:.2f} ms, {opcua['changes']} data "
                      f"changes, load avg {os.getloadavg()[0]:.2f}", flush=True)
        if hostile_s > 0:
            hostile = _hostile(daemon, url, m_ours, o_ours, args, hostile_s)
            figures["hostile"] = {"modbus": hostile.pop("rtt")}
        m_ours.send("quit")
        o_ours.send("quit")
    finally:
        if daemon is not None:
            daemon.stop()
        for worker in workers:
            worker.join(5)
            if worker.is_alive():
                worker.terminate()
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)
    load_after = os.getloadavg()
    print(f"OPC UA beside Modbus: {args.opcua_clients} OPC UA clients subscribed "
          f"({len(WATCHED)} items at 100 ms each), one reading {len(READ)} values / calling "
          f"SetUnitMode at {args.opcua_rate:g} Hz; {args.clients} Modbus clients x "
          f"{args.rate:g} Hz; {args.rounds} rounds of {args.seconds:g} s idle + "
          f"{args.seconds:g} s during calibrations ({calibrations} calibrations); scene "
          f"{args.scene.name}")
    print(f"  machine: {os.cpu_count()} CPUs, load average "
          f"{'/'.join(f'{v:.2f}' for v in load_before)} before, "
          f"{'/'.join(f'{v:.2f}' for v in load_after)} after")
    stats = {phase: {kind: _stats(samples) for kind, samples in kinds.items()}
             for phase, kinds in figures.items()}
    for phase, label in (("idle", "idle (baseline)"), ("jobs", "during calibrations")):
        for kind, name in (("modbus", "Modbus round trip"), ("read", "OPC UA Read"),
                           ("call", "OPC UA Call")):
            print(_line(f"{name}, {label}", stats[phase][kind]))
        print(f"  data changes seen by the subscriptions, {label}: {changes[phase]}")
    if hostile_s > 0:
        h = stats["hostile"]["modbus"]
        print(_line("Modbus round trip, hostile OPC UA clients", h))
        print(f"  hostile clients: {hostile['rounds']} rounds, {hostile['sessions_opened']} "
              f"sessions opened, {hostile['refused_at_cap']} refused at the cap, "
              f"{hostile['items_taken']} of {hostile['items_asked']} monitored items taken, "
              f"{hostile['vanished']} clients vanished mid-call")
        print(f"  daemon + its processes, PSS: {hostile['pss_before']:.0f} MB before, peak "
              f"{hostile['pss_peak']:.0f} MB during, {hostile['pss_after']:.0f} MB "
              f"{hostile['after_s']:.0f} s after")
        print(f"  ratio Modbus p99 with hostile clients / idle: "
              f"{h['p99'] / stats['idle']['modbus']['p99']:.2f}; / target "
              f"{TARGET_P99_S * 1e3:.0f} ms: {h['p99'] / (TARGET_P99_S * 1e3):.2f}")
    jobs = stats["jobs"]
    for kind, name in (("modbus", "Modbus"), ("read", "OPC UA read"), ("call", "OPC UA call")):
        print(f"  ratio p99 during calibrations / idle, {name}: "
              f"{jobs[kind]['p99'] / stats['idle'][kind]['p99']:.2f}")
    print(f"  ratio OPC UA read p99 during calibrations / target "
          f"{TARGET_OPCUA_READ_P99_S * 1e3:.0f} ms: "
          f"{jobs['read']['p99'] / (TARGET_OPCUA_READ_P99_S * 1e3):.2f}")
    print(f"  ratio Modbus p99 during calibrations / target {TARGET_P99_S * 1e3:.0f} ms: "
          f"{jobs['modbus']['p99'] / (TARGET_P99_S * 1e3):.2f}")
    met = (jobs["read"]["p99"] <= TARGET_OPCUA_READ_P99_S * 1e3
           and jobs["modbus"]["p99"] <= TARGET_P99_S * 1e3
           and (hostile_s <= 0 or stats["hostile"]["modbus"]["p99"] <= TARGET_P99_S * 1e3))
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
