"""The results history's index: what a long history is asked for, at a cost that does not grow.

``results.jsonl`` stays the one durable record (appended and fsynced, pivotd.daemon.persistence);
``results.index.json`` beside it is a cache of what is asked for all the time, so that after
100 000 jobs the daemon's start-up, ``pivotd status``, ``pivotd results --last N`` and the
status page read a few kB, not the whole file:

* per tool and job: the last record, the last code-0 record and the last good one (code 0
  with a TCP), each stored once (by id);
* the history's byte size and line count it covers, and a CRC of its last 4 kB.

At start-up the index is checked against the file (size not beyond it, ends on a line, same
last 4 kB); only the records after it are read (a crash after an append and before the
index write costs one record's read). A missing, unreadable or mismatching index is rebuilt
by one full read: the first start on an existing history is that migration; the file itself
is never rewritten.

**Record ids**: a record's id is its 1-based line number in ``results.jsonl`` (lines are only
ever appended; a torn, never acknowledged fragment is cut before the next append). New
records carry it as ``"id"``; records written before ids existed get it when read, from
their position, so every record has one. The last N records are read backwards from the end
(:func:`newest_first`), the id of each line counted down from the index's line count.

The index is written (temp file + rename, no fsync: it is a cache, checked at every load)
after every append.
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

log = logging.getLogger("pivotd.history")

INDEX_FILE = "results.index.json"
INDEX_VERSION = 1
#: bytes at the end of the covered part whose CRC the index keeps
TAIL_CHECK_BYTES = 4096
#: block size of the backward reader (bytes)
BLOCK = 1 << 16
#: bytes of results.jsonl read by this process (the tests and benchmarks/history.py check that
#: a long history costs what a short one does)
READ_STATS = {"bytes": 0}


def _finite(value: Any) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


def has_tcp(record: dict[str, Any]) -> bool:
    tcp = record.get("tcp_mm")
    return isinstance(tcp, list) and len(tcp) == 3 and all(_finite(v) for v in tcp)


def is_good(record: dict[str, Any]) -> bool:
    """A good TCP result: code 0 with a TCP (a verify or repeatability job measures none)."""
    return record.get("code") == 0 and has_tcp(record)


def _int(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _order(record: dict[str, Any]) -> tuple[float, int]:
    """Newest = latest ``time``, then the later line."""
    t = record.get("time")
    return (float(t) if _finite(t) else 0.0, _int(record.get("id")) or 0)


@dataclass
class HistoryIndex:
    """What the index holds (see the module doc). ``size``/``lines``: the bytes and lines of
    results.jsonl it covers; ``count``: the records (JSON-object lines) among them; ``kept``:
    per (tool, job) the ids of its ``last``, ``ok``, ``good`` and ``first_health`` records;
    ``records``: those records by id."""

    size: int = 0
    lines: int = 0
    count: int = 0
    tail_crc: int = 0
    kept: dict[tuple[int, int], dict[str, int]] = field(default_factory=dict)
    records: dict[int, dict[str, Any]] = field(default_factory=dict)

    def note(self, record: dict[str, Any]) -> None:
        """Count one record (with its ``id``) appended after the covered part."""
        self.count += 1
        tool = _int(record.get("tool_id"))
        rid = _int(record.get("id"))
        if tool is None or rid is None:
            return
        slot = self.kept.setdefault((tool, _int(record.get("job_id")) or 0), {})
        slot["last"] = rid
        if record.get("code") == 0:
            slot["ok"] = rid
            if has_tcp(record):
                slot["good"] = rid
            if "first_health" not in slot and isinstance(record.get("health"), dict):
                # the baseline of the tool-health figures' change (docs/tool-health.md)
                slot["first_health"] = rid
        self.records[rid] = record
        used = {i for s in self.kept.values() for i in s.values()}
        if len(self.records) > len(used):
            for gone in set(self.records) - used:
                del self.records[gone]

    def _per_tool(self, kind: str) -> dict[int, dict[str, Any]]:
        out: dict[int, dict[str, Any]] = {}
        for (tool, _job), slot in self.kept.items():
            rid = slot.get(kind)
            if rid is None:
                continue
            record = self.records[rid]
            if tool not in out or _order(record) >= _order(out[tool]):
                out[tool] = record
        return out

    def first_health_per_tool(self) -> dict[int, dict[str, Any]]:
        """Each tool's first code-0 record with tool-health figures (by time, then id)."""
        out: dict[int, dict[str, Any]] = {}
        for (tool, _job), slot in self.kept.items():
            rid = slot.get("first_health")
            if rid is None:
                continue
            record = self.records[rid]
            if tool not in out or _order(record) < _order(out[tool]):
                out[tool] = record
        return out

    def last_per_tool(self) -> dict[int, dict[str, Any]]:
        """Each tool's newest record (by id: the last appended)."""
        out: dict[int, dict[str, Any]] = {}
        for (tool, _job), slot in self.kept.items():
            record = self.records[slot["last"]]
            if tool not in out or record["id"] > out[tool]["id"]:
                out[tool] = record
        return out

    def ok_per_tool(self) -> dict[int, dict[str, Any]]:
        """Each tool's newest code-0 record of any job (by time, then id)."""
        return self._per_tool("ok")

    def good_per_tool(self) -> dict[int, dict[str, Any]]:
        """Each tool's newest good record: code 0 with a TCP (by time, then id)."""
        return self._per_tool("good")

    def kept_records(self) -> list[dict[str, Any]]:
        """Every record the index holds, oldest first (by id)."""
        return [self.records[i] for i in sorted(self.records)]

    def to_json(self) -> dict[str, Any]:
        return {"version": INDEX_VERSION, "size": self.size, "lines": self.lines,
                "count": self.count, "tail_crc": self.tail_crc,
                "kept": [[tool, job, slot] for (tool, job), slot in sorted(self.kept.items())],
                "records": [self.records[i] for i in sorted(self.records)]}

    @classmethod
    def from_json(cls, doc: Any) -> HistoryIndex | None:
        try:
            if doc.get("version") != INDEX_VERSION:
                return None
            index = cls(size=int(doc["size"]), lines=int(doc["lines"]), count=int(doc["count"]),
                        tail_crc=int(doc["tail_crc"]))
            for tool, job, slot in doc["kept"]:
                index.kept[(int(tool), int(job))] = {str(k): int(v) for k, v in slot.items()}
            for record in doc["records"]:
                index.records[int(record["id"])] = record
            if any(i not in index.records for s in index.kept.values() for i in s.values()):
                return None
            return index
        except (AttributeError, KeyError, TypeError, ValueError):
            return None


def tail_crc(f: BinaryIO, size: int) -> int:
    start = max(0, size - TAIL_CHECK_BYTES)
    f.seek(start)
    return zlib.crc32(f.read(size - start))


def load_index(state_dir: Path, results_path: Path) -> HistoryIndex | None:
    """The index if it describes the start of ``results_path`` as it is now, else None."""
    try:
        doc = json.loads((state_dir / INDEX_FILE).read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        log.warning("%s: unreadable (%s); the history is read once to rebuild it",
                    state_dir / INDEX_FILE, exc)
        return None
    index = HistoryIndex.from_json(doc)
    if index is None:
        log.warning("%s: not an index of this version; rebuilt", state_dir / INDEX_FILE)
        return None
    try:
        with open(results_path, "rb") as f:
            end = os.fstat(f.fileno()).st_size
            if index.size > end:
                raise ValueError(f"it covers {index.size} bytes, the history has {end}")
            if index.size:
                f.seek(index.size - 1)
                if f.read(1) != b"\n":
                    raise ValueError("it does not end on a line")
            if tail_crc(f, index.size) != index.tail_crc:
                raise ValueError("the history's bytes differ from what it indexed")
    except FileNotFoundError:
        return None if index.size else index
    except (OSError, ValueError) as exc:
        log.warning("%s does not match %s (%s); rebuilt", state_dir / INDEX_FILE,
                    results_path.name, exc)
        return None
    return index


def save_index(state_dir: Path, index: HistoryIndex) -> None:
    """Replace the index (temp + rename; no fsync: a cache checked at every load). A failure
    is logged: the next start reads the records after the older index."""
    text = json.dumps(index.to_json(), separators=(",", ":"), allow_nan=False)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{INDEX_FILE}.", suffix=".tmp", dir=state_dir)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
            os.replace(tmp, state_dir / INDEX_FILE)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise
    except OSError as exc:
        log.warning("%s: not written (%s); the next start reads more of the history",
                    state_dir / INDEX_FILE, exc.strerror or exc)


def parse_line(line: bytes, line_no: int) -> dict[str, Any] | None:
    """The record of one complete line (its ``id`` set from ``line_no`` when missing), or
    None when it is not a JSON object."""
    try:
        record = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    if not isinstance(record, dict):
        return None
    if "id" not in record:
        record = {"id": line_no, **record}
    return record


def newest_first(path: Path, end: int, lines: int) -> Iterator[dict[str, Any]]:
    """The records of ``path``'s first ``end`` bytes (``lines`` lines, the last ending at
    ``end``), newest first, read backwards in blocks: the last N cost N records' bytes."""
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed in finally, a generator
    except FileNotFoundError:
        return
    try:
        pos = end
        carry = b""  # the end of a line whose start is in the next block back
        line_no = lines
        first = True
        while pos > 0:
            start = max(0, pos - BLOCK)
            f.seek(start)
            block = f.read(pos - start)
            READ_STATS["bytes"] += len(block)
            buf = block + carry
            pos = start
            if first:  # the covered part ends on a newline: drop it
                buf = buf[:-1] if buf.endswith(b"\n") else buf
                first = False
            parts = buf.split(b"\n")
            if start > 0:
                carry, complete = parts[0], parts[1:]
            else:
                carry, complete = b"", parts
            for line in reversed(complete):
                record = parse_line(line, line_no) if line.strip() else None
                line_no -= 1
                if record is not None:
                    yield record
    finally:
        f.close()


def catch_up(path: Path, index: HistoryIndex) -> HistoryIndex:
    """``index`` advanced over the complete lines after it (read-only: a torn last line is
    left where it is, for the daemon to repair)."""
    try:
        f = open(path, "rb")  # noqa: SIM115
    except FileNotFoundError:
        return index
    with f:
        f.seek(index.size)
        for line in f:
            READ_STATS["bytes"] += len(line)
            if not line.endswith(b"\n"):
                break
            index.lines += 1
            index.size += len(line)
            record = parse_line(line, index.lines) if line.strip() else None
            if record is not None:
                index.note(record)
        index.tail_crc = tail_crc(f, index.size)
    return index


class HistoryReader:
    """Read-only view of a state dir's history for the commands (``pivotd results``,
    ``pivotd status``): the index (or one full read when it is missing or stale, not saved:
    the daemon owns the files) plus the records after it."""

    def __init__(self, state_dir: Path, results_path: Path) -> None:
        self.state_dir = state_dir
        self.results_path = results_path
        index = load_index(state_dir, results_path) or HistoryIndex()
        self.index = catch_up(results_path, index)

    def newest_first(self) -> Iterator[dict[str, Any]]:
        return newest_first(self.results_path, self.index.size, self.index.lines)

    def last(self, n: int) -> list[dict[str, Any]]:
        """The last ``n`` records, oldest first."""
        out: list[dict[str, Any]] = []
        if n <= 0:
            return out
        for record in self.newest_first():
            out.append(record)
            if len(out) >= n:
                break
        return out[::-1]
