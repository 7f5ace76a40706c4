"""Raw-socket fuzz of the PLC server against a reference model (hypothesis).

Random sequences of batches; a batch is valid, invalid and unknown-function requests, sent
pipelined in one write, in random fragments or byte by byte, over one of several connections,
optionally ending with a malformed header (which must close only that connection) while junk
arrives on other connections. The invariant, checked after every batch:

- every complete request gets exactly one answer, with its transaction id, in order;
- the answer is the one the model predicts (register words, exception codes);
- writes are applied exactly once, refused writes change nothing, and the whole register image
  (but HEARTBEAT_OUT) equals the model's, so the state changes only through valid commands.

The model is independent of pivotd's code: the map's addresses and the PackML table are written
out from docs/plc-register-map.md. Commands that start a job are turned into refused writes
(a job's timing is not a register-level property) and a second command in one batch into a
no-op write, so between batches the model's state is the quiescent state PackML reaches.
"""

from __future__ import annotations

import asyncio
import copy
import math
import os
import struct
from dataclasses import dataclass, field
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pivotd.plc.server import ServerLimits

from .plc_support import FakeStore, cell, run
from .raw import RawClient, adu

COUNT = 100
TOOLS = (1, 2, 3)
COMMANDS = {1, 2, 3, 4, 5, 8, 9}
JOBS = {0, 1, 2, 3, 4, 5}
STOPPED, IDLE, ABORTED = 2, 4, 9
# PackML, quiescent states only (docs/plc-register-map.md "commands" table)
TRANSITIONS = {
    (STOPPED, 1): IDLE, (STOPPED, 8): ABORTED,
    (IDLE, 3): STOPPED, (IDLE, 8): ABORTED,
    (ABORTED, 9): STOPPED,
}
# cell(): simulated (b5), robot ok (b6), camera x not ok, camera y ok (b8)
HEALTH_BITS = (1 << 5) | (1 << 6) | (1 << 8)


def f32(v: float | None) -> list[int]:
    return list(struct.unpack(">HH", struct.pack(">f", math.nan if v is None else v)))


def u32(v: int) -> list[int]:
    return [v >> 16 & 0xFFFF, v & 0xFFFF]


RECORDS = [
    {"seq": 3, "code": 0, "job_id": 1, "tool_id": 1, "tcp_mm": [0.5, -0.25, -120.0],
     "pivot_mm": [1.0, 2.0, 3.0], "rms_mm": 0.001, "max_mm": 0.002, "poses_used": 9,
     "time": 1_700_000_000, "tcp_sigma_mm": [0.001, 0.001, 0.002], "tcp_u95_mm": 0.004},
    {"seq": 4, "code": 403, "job_id": 1, "tool_id": 1, "tcp_mm": None, "pivot_mm": None,
     "rms_mm": None, "max_mm": None, "poses_used": 0, "time": 1_700_000_100},
    {"seq": 9, "code": 0, "job_id": 2, "tool_id": 2, "tcp_mm": [0.0, 0.0, -150.0],
     "pivot_mm": [4.0, 5.0, 6.0], "rms_mm": 0.003, "max_mm": 0.005, "poses_used": 6,
     "time": 1_700_000_050},
]


def result_words(rec: dict[str, Any] | None) -> list[int]:
    """32-62 as documented."""
    r = rec or {}
    words = [r.get("seq", 0), r.get("code", 0), r.get("tool_id", 0), r.get("job_id", 0)]
    for key in ("tcp_mm", "pivot_mm"):
        for v in (r.get(key) or [None] * 3):
            words += f32(v)
    words += f32(r.get("rms_mm")) + f32(r.get("max_mm")) + [r.get("poses_used", 0)]
    words += u32(r.get("time", 0))
    for v in (r.get("tcp_sigma_mm") or [None] * 3):
        words += f32(v)
    return words + f32(r.get("tcp_u95_mm"))


def last_good_words(rec: dict[str, Any] | None, tool: int) -> list[int]:
    """64-76 as documented."""
    r = rec or {}
    words = [r.get("seq", 0), tool, r.get("job_id", 0)]
    for v in (r.get("tcp_mm") or [None] * 3):
        words += f32(v)
    return words + f32(r.get("tcp_u95_mm")) + u32(r.get("time", 0))


@dataclass
class Model:
    """The register image and the PackML state as the docs describe them."""

    state: int = STOPPED
    ack: int = 0
    error: int = 0
    rejected: bool = False
    block: list[int] = field(default_factory=lambda: [0] * 5)  # 16-20
    shown: dict[str, Any] | None = None
    shown_tool: int = 0

    def __post_init__(self) -> None:
        self.shown = max(RECORDS, key=lambda r: r["time"])  # newest record of any tool
        self.shown_tool = self.shown["tool_id"]

    def image(self) -> list[int]:
        words = [0] * COUNT
        words[0] = 3  # MAP_VERSION
        words[2] = self.state
        bits = HEALTH_BITS
        if self.state == IDLE:
            bits |= 1
        if self.error:
            bits |= 1 << 3
        if self.rejected:
            bits |= 1 << 4
        if self.shown is not None and self.shown["code"] == 0:
            bits |= 1 << 9
        words[3] = bits
        words[4], words[6] = self.ack, self.error
        words[14:16] = [0x47F1, 0x2000]
        words[16:21] = self.block
        words[32:63] = result_words(self.shown)
        good = [r for r in RECORDS if r["tool_id"] == self.shown_tool and r["code"] == 0]
        best = max(good, key=lambda r: r["time"]) if good else None
        words[64:77] = last_good_words(best, self.shown_tool)
        # the tool-health block: these records carry no figures (0, 0, then NaN)
        words[80:100] = [0, 0] + f32(None) * 9
        return words

    # --- one request: (answer PDU, command triggered) ---------------------------------
    def write(self, address: int, values: list[int]) -> tuple[int, bool]:
        """0 or the exception code, and whether a command was triggered."""
        end = address + len(values)
        if address < 16 or end > 21:
            return 2, False
        block = list(self.block)
        for i, v in enumerate(values):
            block[address - 16 + i] = v
        written = range(address, end)
        _, code, seq, job, tool = block
        if 17 in written and code != 0 and code not in COMMANDS:
            return 3, False
        if 19 in written and job not in JOBS:
            return 3, False
        if 20 in written and tool != 0 and tool not in TOOLS:
            return 3, False
        new = 18 in written and seq != self.block[2]
        if new and code not in COMMANDS:
            return 3, False
        if new and code == 2 and (job == 0 or tool not in TOOLS):
            return 3, False
        self.block = block
        if 20 in written and tool != 0:
            matches = [r for r in RECORDS if r["tool_id"] == tool]
            self.shown = max(matches, key=lambda r: r["time"]) if matches else None
            self.shown_tool = tool
        if new:
            self.command(code, seq)
        return 0, new

    def command(self, code: int, seq: int) -> None:
        self.ack = seq
        target = TRANSITIONS.get((self.state, code))
        if target is None:
            self.rejected, self.error = True, 602
        else:
            self.rejected, self.error, self.state = False, 0, target

    def answer(self, pdu: bytes) -> bytes:
        """The answer PDU the docs promise (applies writes)."""
        fc = pdu[0]
        words = self.image()

        def exc(code: int) -> bytes:
            return bytes([fc | 0x80, code])

        def reads(address: int, count: int) -> bytes | None:
            if not 1 <= count <= 125:
                return exc(3)
            if address + count > COUNT:
                return exc(2)
            return None

        if fc in (3, 4):
            if len(pdu) != 5:
                return exc(3)
            address, count = struct.unpack(">HH", pdu[1:])
            bad = reads(address, count)
            if bad:
                return bad
            return bytes([fc, 2 * count]) + struct.pack(f">{count}H",
                                                       *words[address:address + count])
        if fc == 6:
            if len(pdu) != 5:
                return exc(3)
            address, value = struct.unpack(">HH", pdu[1:])
            code, _ = self.write(address, [value])
            return exc(code) if code else pdu
        if fc == 16:
            if len(pdu) < 6:
                return exc(3)
            address, count, bc = struct.unpack(">HHB", pdu[1:6])
            if not 1 <= count <= 123 or bc != 2 * count or len(pdu) != 6 + bc:
                return exc(3)
            code, _ = self.write(address, list(struct.unpack(f">{count}H", pdu[6:])))
            return exc(code) if code else pdu[:5]
        if fc == 23:
            if len(pdu) < 10:
                return exc(3)
            ra, rc, wa, wc, bc = struct.unpack(">HHHHB", pdu[1:10])
            if not 1 <= wc <= 121 or bc != 2 * wc or len(pdu) != 10 + bc:
                return exc(3)
            bad = reads(ra, rc)
            if bad:
                return bad
            code, _ = self.write(wa, list(struct.unpack(f">{wc}H", pdu[10:])))
            if code:
                return exc(code)
            after = self.image()
            return bytes([23, 2 * rc]) + struct.pack(f">{rc}H", *after[ra:ra + rc])
        return exc(1)


# --- strategies -----------------------------------------------------------------------------
addresses = st.one_of(st.integers(0, 80), st.integers(0, 0xFFFF))
values = st.one_of(st.integers(0, 12), st.sampled_from([0, 1, 2, 3, 4, 9, 77, 0xFFFF]),
                   st.integers(0, 0xFFFF))
writable = st.integers(14, 22)


@st.composite
def requests(draw: st.DrawFn) -> bytes:
    kind = draw(st.sampled_from(["read", "read", "fc6", "fc16", "fc16", "fc23", "odd",
                                 "short"]))
    if kind == "read":
        return struct.pack(">BHH", draw(st.sampled_from([3, 4])), draw(addresses),
                           draw(st.one_of(st.integers(1, 20), st.integers(0, 130))))
    if kind == "fc6":
        return struct.pack(">BHH", 6, draw(writable), draw(values))
    if kind == "fc16":
        vals = draw(st.lists(values, min_size=1, max_size=6))
        return struct.pack(f">BHHB{len(vals)}H", 16, draw(writable), len(vals), 2 * len(vals),
                           *vals)
    if kind == "fc23":
        vals = draw(st.lists(values, min_size=1, max_size=5))
        return struct.pack(f">BHHHHB{len(vals)}H", 23, draw(addresses), draw(st.integers(0, 30)),
                           draw(writable), len(vals), 2 * len(vals), *vals)
    if kind == "odd":  # any other function code, with a plausible body
        fc = draw(st.integers(0, 255).filter(lambda f: f not in (3, 4, 6, 16, 23)))
        return bytes([fc]) + draw(st.binary(max_size=12))
    # a served function code with a truncated or padded body
    fc = draw(st.sampled_from([3, 4, 6, 16, 23]))
    return bytes([fc]) + draw(st.binary(max_size=14))


MALFORMED = st.sampled_from([
    "0001 0001 0006 01", "0001 0000 0000 01", "0001 0000 0001 01", "0001 0000 00ff 01",
    "0001 0000 ffff 01", "0001 abcd 0006 01",
])


@dataclass
class Batch:
    connection: int
    frames: list[tuple[int, bytes]]  # (transaction id, PDU)
    chunking: str
    chunk_sizes: list[int]
    malformed: str | None
    junk_on_others: bool


@st.composite
def batches(draw: st.DrawFn) -> Batch:
    frames = draw(st.lists(st.tuples(st.integers(0, 0xFFFF), requests()), min_size=1,
                           max_size=12))
    return Batch(
        connection=draw(st.integers(0, 2)),
        frames=frames,
        chunking=draw(st.sampled_from(["one", "one", "random", "bytes"])),
        chunk_sizes=draw(st.lists(st.integers(1, 40), min_size=1, max_size=8)),
        malformed=draw(st.one_of(st.none(), st.none(), st.none(), MALFORMED)),
        junk_on_others=draw(st.booleans()),
    )


def _chunks(data: bytes, batch: Batch) -> list[bytes]:
    if batch.chunking == "one":
        return [data]
    if batch.chunking == "bytes":
        return [data[i:i + 1] for i in range(len(data))]
    out, i, k = [], 0, 0
    while i < len(data):
        size = batch.chunk_sizes[k % len(batch.chunk_sizes)]
        out.append(data[i:i + size])
        i += size
        k += 1
    return out


def plan(model: Model, batch: Batch) -> list[tuple[int, bytes, bytes, bool]]:
    """(tid, request PDU, expected answer) in order; the model applies the batch. A second
    command in a batch, and a Start that would be accepted, become the same write with the
    CMD_SEQ held (no command)."""
    out = []
    commanded = False
    for tid, pdu in batch.frames:
        pdu = _tame(model, pdu, commanded)
        before = (model.block[2], model.ack)
        answer = model.answer(pdu)
        now = model.block[2] != before[0]
        commanded = commanded or now
        out.append((tid, pdu, answer, now))
    return out


def _tame(model: Model, pdu: bytes, commanded: bool) -> bytes:
    """Rewrite a write that would start a job, or a second command, so the model stays in
    quiescent states."""
    fc = pdu[0]
    if fc not in (6, 16, 23):
        return pdu
    probe = copy.deepcopy(model)
    saved = probe.block[2]
    trial = probe.answer(pdu)
    if trial[0] & 0x80 or probe.block[2] == saved:
        return pdu  # refused or no command: harmless
    starts = probe.block[1] == 2 and model.state == IDLE
    if not commanded and not starts:
        return pdu
    # replace the CMD_SEQ value by the one held (no command), via the same kind of write
    head, vals = _split_write(pdu)
    address = head[1]
    vals = [model.block[2] if address + i == 18 else v for i, v in enumerate(vals)]
    return _join_write(head, vals)


def _split_write(pdu: bytes) -> tuple[tuple[int, ...], list[int]]:
    fc = pdu[0]
    if fc == 6:
        return (6, struct.unpack(">H", pdu[1:3])[0]), [struct.unpack(">H", pdu[3:5])[0]]
    if fc == 16:
        address, count, _ = struct.unpack(">HHB", pdu[1:6])
        return (16, address), list(struct.unpack(f">{count}H", pdu[6:]))
    ra, rc, wa, wc, _ = struct.unpack(">HHHHB", pdu[1:10])
    return (23, wa, ra, rc), list(struct.unpack(f">{wc}H", pdu[10:]))


def _join_write(head: tuple[int, ...], vals: list[int]) -> bytes:
    if head[0] == 6:
        return struct.pack(">BHH", 6, head[1], vals[0])
    if head[0] == 16:
        return struct.pack(f">BHHB{len(vals)}H", 16, head[1], len(vals), 2 * len(vals), *vals)
    return struct.pack(f">BHHHHB{len(vals)}H", 23, head[2], head[3], head[1], len(vals),
                       2 * len(vals), *vals)


async def _quiescent(core: Any) -> None:
    for _ in range(400):
        if int(core.state) in (STOPPED, IDLE, ABORTED) and not any(
                not t.done() for t in core._tasks):
            return
        await asyncio.sleep(0.005)
    raise AssertionError(f"core stuck in {core.state}")


async def _exercise(sequence: list[Batch]) -> dict[str, int]:
    counts = {"sent": 0, "checked": 0}
    limits = ServerLimits(max_connections=16, max_connections_per_address=16)
    async with cell(store=FakeStore([dict(r) for r in RECORDS]), limits=limits) as c:
        model = Model()
        conns: list[RawClient | None] = [None, None, None]
        for batch in sequence:
            k = batch.connection
            if conns[k] is None:
                conns[k] = await RawClient.connect(c.server.port)
            raw = conns[k]
            assert raw is not None
            expected = plan(model, batch)
            data = b"".join(adu(tid, pdu) for tid, pdu, _, _ in expected)
            if batch.malformed:
                data += bytes.fromhex(batch.malformed.replace(" ", "")) + bytes(12)
            junk = []
            if batch.junk_on_others:
                for j in range(len(conns)):
                    if j != k:
                        other = await RawClient.connect(c.server.port)
                        await other.send(b"\x00\x01\x12\x34\x00\x06\x01\x03\x00\x00\x00\x01")
                        junk.append(other)
            for chunk in _chunks(data, batch):
                await raw.send(chunk)
            counts["sent"] += len(expected)
            transient: set[int] = set()
            for tid, pdu, answer, commands in expected:
                got_tid, unit, got = await raw.answer()
                assert (got_tid, unit) == (tid, 1), (tid, pdu.hex())
                assert got[0] == answer[0], (pdu.hex(), got.hex(), answer.hex())
                if pdu[0] in (3, 4, 23) and got[0] == pdu[0]:
                    # reads: every word but HEARTBEAT_OUT (1) must be the model's (the read
                    # address is the first field of FC3, FC4 and FC23)
                    address = struct.unpack(">H", pdu[1:3])[0]
                    gw = list(struct.unpack(f">{got[1] // 2}H", got[2:]))
                    ew = list(struct.unpack(f">{answer[1] // 2}H", answer[2:]))
                    assert len(gw) == len(ew), pdu.hex()
                    for i, (g, e) in enumerate(zip(gw, ew, strict=True)):
                        if address + i != 1 and address + i not in transient:
                            assert g == e, (pdu.hex(), address + i, g, e)
                else:
                    assert got == answer, (pdu.hex(), got.hex(), answer.hex())
                if commands:
                    # after a command, STATE / STATUS_BITS / PROGRESS / POSE_INDEX pass
                    # through an acting state (Resetting ...) until PackML completes it;
                    # they are compared with the model once the core is quiescent
                    transient = {2, 3, 7, 8}
                counts["checked"] += 1
            if batch.malformed:
                assert await raw.closed()
                raw.close()
                conns[k] = None
            for other in junk:
                assert await other.closed()
                other.close()
            await _quiescent(c.core)
            image = c.core.image.read(0, COUNT)
            want = model.image()
            image[1] = want[1] = 0
            assert image == want, [(a, image[a], want[a]) for a in range(COUNT)
                                   if image[a] != want[a]]
        for raw in conns:
            if raw is not None:
                raw.close()
    return counts


# PIVOTD_FUZZ_EXAMPLES=500 for a deeper local run; 40 keeps CI at ~10 s
@settings(max_examples=int(os.environ.get("PIVOTD_FUZZ_EXAMPLES", "40")), deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(st.lists(batches(), min_size=1, max_size=8))
def test_fuzzed_byte_streams_match_the_reference_model(sequence: list[Batch]) -> None:
    counts = run(_exercise(sequence), timeout=60)
    assert counts["checked"] == counts["sent"]
