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


def opcua_process(conn: Any) -> None:
    """The OPC UA clients' process: ("run", url, clients, rate, seconds) -> figures."""
    import logging

    logging.getLogger("asyncua").setLevel(logging.ERROR)  # "plain-text password" per session
    while True:
        msg = conn.recv()
        if msg == "quit":
            return
        _, url, clients, rate, seconds = msg
        conn.send(asyncio.run(_opcua_phase(url, clients, rate, seconds)))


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
    parser.add_argument("--keep", action="store_true", help="keep the work folder")
    args = parser.parse_args()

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
                 f"opcua.users={{op: {{role: operator, password_hash: '{digest}'}}}}"]
    figures: dict[str, dict[str, list[float]]] = {
        phase: {"modbus": [], "read": [], "call": []} for phase in ("idle", "jobs")}
    changes = {"idle": 0, "jobs": 0}
    calibrations = 0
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
           and jobs["modbus"]["p99"] <= TARGET_P99_S * 1e3)
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
