"""Benchmark: the PLC port of a real `pivotd run` (default config, simulated cell) on the byte
stream and under a connection flood.

Part 1, frames (>= 100 000): raw-socket clients on several connections (each from its own
loopback address) send random batches of requests, pipelined in one write, in random fragments
or byte by byte: FC3/FC4 reads of the constant words (MAP_VERSION 2, TEST_FLOAT 0x47F1 0x2000,
the reserved 0s), FC23 writes of HEARTBEAT_IN with the read-back in the same transaction,
FC6 to HEARTBEAT_IN, unknown function codes (FC | 0x80, 01), bad quantities (03), reads past
the end (02). Every so often a connection ends a batch with a malformed header (protocol id,
impossible length): its earlier frames must still be answered, then the connection closes.
Each answer is checked: its transaction id is the next one expected (else lost, duplicated or
out of order), its contents are the expected ones (else wrong). Prints frames sent, answers
checked, lost, duplicated, wrong: all must be 0 but sent and checked.

Part 2, connection flood: the daemon runs with LimitNOFILE 1024 (setrlimit in its child process,
as the systemd unit's LimitNOFILE would) and the default limits (16 connections, 4 per address).
A flooder (a process of its own) opens 1100 idle connections from 127.0.0.2 and re-opens every
one the daemon closes 1 s later, for ``--flood-seconds``; meanwhile new clients from 127.0.0.1
connect and read the status block, one after another. Figures: the new clients' connect +
first answer time (p50/p99 ms) against the same measurement before the flood (baseline, same
run), answers lost, the daemon's log bytes written and CPU seconds used during the flood.

Part 3, out of file descriptors: the same flood against a daemon whose caps are above its
descriptors (plc.max_connections 5000), so accept() meets EMFILE: an existing connection keeps
polling (p99 ms, lost answers) and the log must stay under one line per second.

Run: .venv/bin/python benchmarks/plc_fuzz.py [--frames 100000] [--flood-seconds 20]
Exit status 1 when anything is lost, duplicated or wrong, or the log grew by more than one line
per second of flood.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import random
import re
import resource
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

NOFILE = 1024


def start_daemon(folder: Path, name: str, extra: list[str]) -> tuple[subprocess.Popen[bytes],
                                                                     int, Path]:
    """`pivotd run` (default config) with RLIMIT_NOFILE 1024; (process, PLC port, its log)."""
    log_path = folder / f"{name}.err"

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (NOFILE, NOFILE))
        os.setsid()

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("NOTIFY_SOCKET", None)
    args = [sys.executable, "-m", "pivotd", "run", "--set", "plc.port=0",
            "--set", f"state_dir={folder / name}", "--set", "logging.level=INFO", *extra]
    with open(log_path, "wb") as err, open(folder / f"{name}.out", "wb") as out:
        proc = subprocess.Popen(args, stdout=out, stderr=err, cwd=REPO, env=env,
                                preexec_fn=limit)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        text = log_path.read_text(errors="replace")
        match = re.search(r"ready: PLC server on 127\.0\.0\.1:(\d+)", text)
        if match:
            return proc, int(match.group(1)), log_path
        if proc.poll() is not None:
            raise RuntimeError(f"daemon exited: {text[-2000:]}")
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError("daemon did not get ready")


def stop_daemon(proc: subprocess.Popen[bytes]) -> None:
    proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def adu(tid: int, pdu: bytes, protocol: int = 0, length: int | None = None) -> bytes:
    return struct.pack(">HHHB", tid, protocol, len(pdu) + 1 if length is None else length,
                       1) + pdu


# --- part 1: frames -----------------------------------------------------------------------------
CONSTANT = {0: 2, 11: 0, 12: 0, 13: 0, 14: 0x47F1, 15: 0x2000, 21: 0, 31: 0, 63: 0}


def request(rng: random.Random) -> tuple[bytes, bytes | None]:
    """(request PDU, expected answer PDU or None when only the function byte is checked)."""
    kind = rng.random()
    if kind < 0.35:
        address = rng.choice([0, 11, 14, 21, 31, 63])
        count = rng.randint(1, 2) if address == 14 else 1  # 1 is HEARTBEAT_OUT: not constant
        fc = rng.choice([3, 4])
        words = [CONSTANT.get(address + i, 0) for i in range(count)]
        return (struct.pack(">BHH", fc, address, count),
                bytes([fc, 2 * count]) + struct.pack(f">{count}H", *words))
    if kind < 0.55:
        value = rng.randint(0, 0xFFFF)
        return (struct.pack(">BHHHHBH", 23, 16, 1, 16, 1, 2, value),
                bytes([23, 2]) + struct.pack(">H", value))
    if kind < 0.65:
        pdu = struct.pack(">BHH", 6, 16, rng.randint(0, 0xFFFF))
        return pdu, pdu
    if kind < 0.80:
        fc = rng.choice([1, 2, 5, 7, 8, 11, 12, 15, 17, 20, 21, 22, 24, 43, 65, 100, 127])
        return bytes([fc]) + bytes(rng.randint(0, 8)), bytes([fc | 0x80, 1])
    if kind < 0.90:
        return struct.pack(">BHH", 3, 0, rng.choice([0, 126, 2000])), bytes([0x83, 3])
    return struct.pack(">BHH", 3, rng.randint(77, 0xFFF0), 1), bytes([0x83, 2])


MALFORMED = [bytes.fromhex(h) for h in ("00010001000601", "00010000000001", "00010000000101",
                                        "000100000100ff", "0001000000ff01", "0001ffff000601")]


class Counts:
    def __init__(self) -> None:
        self.sent = self.checked = self.lost = self.duplicated = self.wrong = 0


async def connection_worker(port: int, source: str, frames: int, rng: random.Random,
                            counts: Counts, timeout: float) -> None:
    tid = 0
    reader = writer = None
    done = 0
    while done < frames:
        if writer is None:
            reader, writer = await asyncio.open_connection("127.0.0.1", port,
                                                          local_addr=(source, 0))
        assert reader is not None
        batch = [request(rng) for _ in range(rng.randint(1, 24))]
        tids = []
        data = b""
        for pdu, _ in batch:
            tid = (tid + 1) & 0xFFFF
            tids.append(tid)
            data += adu(tid, pdu)
        malformed = rng.random() < 0.03
        if malformed:
            data += rng.choice(MALFORMED) + bytes(8)
        mode = rng.random()
        if mode < 0.6:
            chunks = [data]
        elif mode < 0.9:
            chunks, i = [], 0
            while i < len(data):
                size = rng.randint(1, 64)
                chunks.append(data[i:i + size])
                i += size
        else:
            chunks = [data[i:i + 1] for i in range(len(data))]
        for chunk in chunks:
            writer.write(chunk)
            if len(chunks) > 1:
                await writer.drain()
        await writer.drain()
        counts.sent += len(batch)
        answered: set[int] = set()
        for expected_tid, (_pdu, expected) in zip(tids, batch, strict=True):
            try:
                header = await asyncio.wait_for(reader.readexactly(7), timeout)
                got_tid, _, length, _ = struct.unpack(">HHHB", header)
                body = await asyncio.wait_for(reader.readexactly(length - 1), timeout)
            except (asyncio.IncompleteReadError, TimeoutError, ConnectionError):
                counts.lost += len(tids) - len(answered)
                writer.close()  # out of step: a fresh connection for the next batch
                writer = reader = None
                break
            if got_tid != expected_tid:
                if got_tid in answered:
                    counts.duplicated += 1
                else:
                    counts.wrong += 1
                continue
            answered.add(got_tid)
            counts.checked += 1
            if expected is not None and body != expected:
                counts.wrong += 1
        if malformed and reader is not None:
            try:
                rest = await asyncio.wait_for(reader.read(100), 5.0)
            except (TimeoutError, ConnectionError):
                rest = b"?"
            if rest:
                counts.wrong += 1  # an answer to junk, or no close
            writer.close()
            writer = reader = None
        done += len(batch)
    if writer is not None:
        writer.close()


async def frames_part(port: int, total: int, connections: int, seed: int,
                      timeout: float = 5.0) -> Counts:
    counts = Counts()
    per = total // connections + 1
    await asyncio.gather(*(connection_worker(port, f"127.0.1.{k + 1}", per,
                                             random.Random(seed + k), counts, timeout)
                           for k in range(connections)))
    return counts


def pymodbus_server(conn: Any) -> None:
    """Baseline: pymodbus 3.16.1's own ModbusTcpServer with the same constant words (a
    SimDevice of 77 registers, 16-20 writable), in a child process; sends its port."""
    import logging

    from pymodbus.server import ModbusTcpServer
    from pymodbus.simulator import DataType, SimData, SimDevice

    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    values = [0] * 77
    values[0], values[14], values[15] = 2, 0x47F1, 0x2000

    async def run() -> None:
        device = SimDevice(id=0, simdata=[SimData(0, count=77, values=values,
                                                  datatype=DataType.REGISTERS)])
        server = ModbusTcpServer(device, address=("127.0.0.1", 0))
        await server.serve_forever(background=True)
        conn.send(server.transport.sockets[0].getsockname()[1])
        while not conn.poll():
            await asyncio.sleep(0.1)
        await server.shutdown()

    asyncio.run(run())


# --- parts 2 and 3: the flood -------------------------------------------------------------------
STATUS_READ = adu(1, struct.pack(">BHH", 3, 0, 16))


async def new_client_times(port: int, n: int, timeout: float = 2.0) -> tuple[list[float], int]:
    """Connect + status-block read for ``n`` new clients from 127.0.0.1, one after another."""
    times, lost = [], 0
    for _ in range(n):
        t0 = time.perf_counter()
        try:
            reader, writer = await asyncio.wait_for(
                asyncio.open_connection("127.0.0.1", port), timeout)
            writer.write(STATUS_READ)
            await asyncio.wait_for(reader.readexactly(7 + 2 + 32), timeout)
            times.append(time.perf_counter() - t0)
            writer.close()
        except (TimeoutError, ConnectionError, asyncio.IncompleteReadError, OSError):
            lost += 1
        await asyncio.sleep(0.01)
    return times, lost


async def flooder(port: int, count: int, stop: asyncio.Event, opened: list[int]) -> None:
    """Hold ``count`` idle connections from 127.0.0.2; a connection the daemon closes is
    opened again after 1 s (a client retrying at 1 Hz)."""

    async def one() -> None:
        while not stop.is_set():
            try:
                reader, writer = await asyncio.wait_for(asyncio.open_connection(
                    "127.0.0.1", port, local_addr=("127.0.0.2", 0)), 1.0)
            except (OSError, TimeoutError):
                await asyncio.sleep(0.2)
                continue
            opened[0] += 1
            try:
                waiter = asyncio.ensure_future(reader.read(1))
                stopper = asyncio.ensure_future(stop.wait())
                await asyncio.wait({waiter, stopper}, return_when=asyncio.FIRST_COMPLETED)
                waiter.cancel()
                stopper.cancel()
            finally:
                writer.close()
            await asyncio.sleep(1.0)

    await asyncio.gather(*(one() for _ in range(count)))


def flood_process(port: int, count: int, seconds: float, conn: Any) -> None:
    """The flooder in a process of its own (its event loop must not delay the measuring
    client's); sends back the number of connections it opened."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 8192), hard))

    async def run() -> int:
        stop = asyncio.Event()
        opened = [0]
        asyncio.get_running_loop().call_later(seconds, stop.set)
        await flooder(port, count, stop, opened)
        return opened[0]

    conn.send(asyncio.run(run()))


async def poller(port: int, stop: asyncio.Event, times: list[float], lost: list[int]) -> None:
    """An existing client (connected before the flood) polling the status block at 20 Hz."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port,
                                                   local_addr=("127.0.0.3", 0))
    try:
        while not stop.is_set():
            t0 = time.perf_counter()
            writer.write(STATUS_READ)
            try:
                await asyncio.wait_for(reader.readexactly(7 + 2 + 32), 2.0)
                times.append(time.perf_counter() - t0)
            except (TimeoutError, asyncio.IncompleteReadError, ConnectionError):
                lost[0] += 1
                return
            await asyncio.sleep(0.05)
    finally:
        writer.close()


def pct(values: list[float], q: int) -> float:
    if not values:
        return float("nan")
    if len(values) < 2:
        return values[0] * 1e3
    return statistics.quantiles(values, n=100)[q - 1] * 1e3


async def flood_part(port: int, pid: int, log_path: Path, seconds: float,
                     clients: int) -> dict[str, float]:
    base, base_lost = await new_client_times(port, clients)
    stop = asyncio.Event()
    opened = [0]
    poll_times: list[float] = []
    poll_lost = [0]
    poll_task = asyncio.create_task(poller(port, stop, poll_times, poll_lost))
    await asyncio.sleep(0.5)
    log0, cpu0 = log_path.stat().st_size, cpu_s(pid)
    lines0 = log_path.read_text(errors="replace").count("\n")
    parent, child = mp.Pipe()
    flood = mp.Process(target=flood_process, args=(port, 1100, seconds, child))
    flood.start()
    await asyncio.sleep(2.0)  # the flood is established
    t_end = time.monotonic() + seconds - 2.0
    loaded: list[float] = []
    loaded_lost = 0
    while time.monotonic() < t_end:
        t, lost = await new_client_times(port, 10)
        loaded += t
        loaded_lost += lost
    while flood.is_alive():
        await asyncio.sleep(0.1)
    opened[0] = parent.recv() if parent.poll(5) else -1
    flood.join()
    stop.set()
    await poll_task
    log1, cpu1 = log_path.stat().st_size, cpu_s(pid)
    lines1 = log_path.read_text(errors="replace").count("\n")
    return {"base_p50": pct(base, 50), "base_p99": pct(base, 99), "base_lost": base_lost,
            "p50": pct(loaded, 50), "p99": pct(loaded, 99), "n": len(loaded),
            "lost": loaded_lost, "opened": opened[0], "log_bytes": log1 - log0,
            "log_lines": lines1 - lines0, "cpu_s": cpu1 - cpu0, "seconds": seconds,
            "poll_p99": pct(poll_times, 99), "poll_n": len(poll_times),
            "poll_lost": poll_lost[0]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--connections", type=int, default=8)
    parser.add_argument("--flood-seconds", type=float, default=20.0)
    parser.add_argument("--clients", type=int, default=100,
                        help="new clients measured before the flood (baseline)")
    parser.add_argument("--seed", type=int, default=12)
    parser.add_argument("--baseline-frames", type=int, default=5_000,
                        help="frames against pymodbus 3.16.1's own server (0: skip)")
    args = parser.parse_args()
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 8192), hard))  # the flooder's own
    failed = False
    with tempfile.TemporaryDirectory(prefix="pivotd-plc-fuzz-") as tmp:
        folder = Path(tmp)
        limits = ["--set", "plc.max_connections_per_address=4",
                  "--set", f"plc.max_connections={max(16, args.connections + 4)}"]
        proc, port, log_path = start_daemon(folder, "frames", limits)
        try:
            t0 = time.perf_counter()
            counts = asyncio.run(frames_part(port, args.frames, args.connections, args.seed))
            elapsed = time.perf_counter() - t0
        finally:
            stop_daemon(proc)
        print(f"frames: {counts.sent} sent over {args.connections} connections in "
              f"{elapsed:.1f} s ({counts.sent / elapsed:.0f}/s), answers checked "
              f"{counts.checked}, lost {counts.lost}, duplicated {counts.duplicated}, "
              f"wrong {counts.wrong}")
        failed |= bool(counts.lost or counts.duplicated or counts.wrong)
        failed |= counts.sent < args.frames or counts.checked != counts.sent
        if args.baseline_frames:
            parent, child = mp.Pipe()
            server = mp.Process(target=pymodbus_server, args=(child,), daemon=True)
            server.start()
            port = parent.recv()
            try:
                base = asyncio.run(frames_part(port, args.baseline_frames, args.connections,
                                               args.seed, timeout=0.5))
            finally:
                parent.send("stop")
                server.join(10)
                if server.is_alive():
                    server.kill()
            print(f"baseline, the same clients against pymodbus 3.16.1's ModbusTcpServer "
                  f"(answer timeout 0.5 s, a fresh connection after a loss): "
                  f"{base.sent} sent, answers checked {base.checked}, lost {base.lost}, "
                  f"duplicated {base.duplicated}, wrong {base.wrong}")

        for name, extra in (("flood", []),
                            ("emfile", ["--set", "plc.max_connections=5000", "--set",
                                        "plc.max_connections_per_address=5000"])):
            proc, port, log_path = start_daemon(folder, name, extra)
            try:
                r = asyncio.run(flood_part(port, proc.pid, log_path, args.flood_seconds,
                                           args.clients))
            finally:
                stop_daemon(proc)
            caps = "default caps (16, 4 per address)" if name == "flood" else \
                "caps above the descriptors (5000): accept() meets EMFILE"
            print(f"{name}: LimitNOFILE {NOFILE}, {caps}; 1100 idle connections from "
                  f"127.0.0.2, {r['opened']} opened in {r['seconds']:.0f} s")
            print(f"  new client from 127.0.0.1 (connect + status read): baseline p50 "
                  f"{r['base_p50']:.2f} ms p99 {r['base_p99']:.2f} ms; during the flood p50 "
                  f"{r['p50']:.2f} ms p99 {r['p99']:.2f} ms ({r['n']} answered, "
                  f"{r['lost']} not answered); ratio p99 {r['p99'] / r['base_p99']:.2f}")
            print(f"  existing client polling at 20 Hz: p99 {r['poll_p99']:.2f} ms, "
                  f"{r['poll_n']} answers, {r['poll_lost']} lost")
            print(f"  daemon log during the flood: {r['log_bytes']:.0f} bytes, "
                  f"{r['log_lines']:.0f} lines; CPU {r['cpu_s']:.2f} s of {r['seconds']:.0f} s")
            failed |= r["log_lines"] > r["seconds"] or bool(r["poll_lost"])
            if name == "flood":
                failed |= bool(r["lost"])
    print("FAILED" if failed else "ok")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
