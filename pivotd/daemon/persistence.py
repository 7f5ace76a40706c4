"""The daemon's state on disk: the results history and the camera-to-robot transform.

``results.jsonl``: one JSON object per finished job, appended, flushed and fsynced before the
result is published on the PLC registers, so a result the PLC has seen survives a power cut.
A crash during an append can leave a torn last line (no newline, or a partial object): at
start-up it is logged, moved aside to ``results.jsonl.torn`` and cut off, so later appends stay
one object per line. Every earlier line is intact by construction (appends are sequential).

``results.index.json``: the index of the history (pivotd.daemon.history): each tool's last,
last code-0 and last good record per job and where it ends, so that start-up and the
commands read only the records after it, however long the history. Every record has a
unique ``id``, its line number (written into new records, given to older ones when read).

``camera_to_robot.json``: written atomically (temp file in the same directory, fsync, rename,
fsync of the directory), so a reader sees the old or the new transform, never half of one.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from pivotd.daemon import history as hist
from pivotd.errors import HistoryWriteFailed, StateDirNotWritable, StateError

log = logging.getLogger("pivotd.persistence")

RESULTS_FILE = "results.jsonl"
TRANSFORM_FILE = "camera_to_robot.json"


def _jsonable(value: Any) -> Any:
    """Any value as plain JSON: numpy arrays and scalars, tuples, paths; every non-finite
    number (float or numpy NaN / inf) becomes None, an unknown object its str(). So a record
    can always be written with ``allow_nan=False``: a NaN in a good job's figures must never
    turn the job into error 1."""
    if isinstance(value, np.ndarray):
        return [_jsonable(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    to_json = getattr(value, "to_json_dict", None)
    if callable(to_json):
        return _jsonable(to_json())
    try:
        number = float(value)  # Decimal, Fraction, ...
    except (TypeError, ValueError):
        return str(value)
    return number if math.isfinite(number) else None


def fsync_dir(path: Path) -> None:
    """fsync a directory so a rename or a new file in it is durable."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_text(path: Path, text: str) -> None:
    """Replace ``path`` with ``text`` atomically: temp + fsync + rename + fsync of the folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    fsync_dir(path.parent)


class ResultStore:
    """Results history and stored transform in ``state_dir`` (created if missing).

    Records are JSON objects; each needs an integer ``tool_id``. ``last_results()`` gives the
    last record per tool, which the daemon serves on the PLC registers after a restart.
    Thread-safe (one lock around appends), because a job's result may be stored from the
    event loop while a report is being written in a worker thread.
    """

    def __init__(self, state_dir: str | Path) -> None:
        self.state_dir = Path(state_dir)
        try:
            self.state_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StateError(f"state_dir {self.state_dir}: cannot create ({exc.strerror})") from exc
        self.results_path = self.state_dir / RESULTS_FILE
        self.transform_path = self.state_dir / TRANSFORM_FILE
        self._lock = threading.Lock()
        self._last: dict[int, dict[str, Any]] = {}
        self.index = hist.HistoryIndex()
        self.records_read = 0
        self.torn_lines = 0
        self._load()

    # --- history ----------------------------------------------------------------------------
    def _load(self) -> None:
        """Take the index (pivotd.daemon.history) when it matches the file, read the lines
        after it one by one (all of them the first time: memory stays small however long the
        history is), and cut off a torn last line."""
        index = hist.load_index(self.state_dir, self.results_path)
        if not self.results_path.exists():
            return
        rebuilt = index is None
        if index is None:
            index = hist.HistoryIndex()
            log.info("%s: reading the whole history once to index it", self.results_path)
        self.index = index
        torn_at: int | None = None
        pending_bad: int | None = None  # a bad complete line; torn only if nothing follows
        offset = index.size
        read_from = offset
        with open(self.results_path, "rb") as f:
            f.seek(offset)
            for line in f:
                hist.READ_STATS["bytes"] += len(line)
                start, offset = offset, offset + len(line)
                if pending_bad is not None:
                    # something follows it, so it is not a torn append: keep it, skip it
                    log.error("%s: line at byte %d is not a JSON object; skipped",
                              self.results_path, pending_bad)
                    index.lines += 1
                    index.size = start
                    pending_bad = None
                if not line.endswith(b"\n"):
                    torn_at = start  # a last line without its newline: torn
                    break
                if not line.strip():
                    index.lines += 1
                    index.size = offset
                    continue
                record = hist.parse_line(line, index.lines + 1)
                if record is None:
                    pending_bad = start
                    continue
                index.lines += 1
                index.size = offset
                index.note(record)
            if torn_at is None:
                torn_at = pending_bad
            torn = b""
            if torn_at is not None:
                f.seek(torn_at)
                torn = f.read()
            index.tail_crc = hist.tail_crc(f, index.size)
        self.records_read = index.count
        self._last = index.last_per_tool()
        if torn_at is not None:
            self.torn_lines = 1
            log.warning("%s: torn last line (%d bytes) moved to %s.torn",
                        self.results_path, len(torn), self.results_path.name)
            with open(self.results_path.with_suffix(".jsonl.torn"), "ab") as f:
                f.write(torn.rstrip(b"\n") + b"\n")
                f.flush()
                os.fsync(f.fileno())
            with open(self.results_path, "r+b") as f:
                f.truncate(torn_at)
                f.flush()
                os.fsync(f.fileno())
        if index.size != read_from or rebuilt and index.count:
            hist.save_index(self.state_dir, index)

    # the write and fsync calls of append, looked up at call time (tests inject faults: a
    # full disk after part of a line, EIO, a failed fsync)
    def _write(self, fd: int, data: bytes) -> int:
        return os.write(fd, data)

    def _fsync(self, fd: int) -> None:
        os.fsync(fd)

    def append(self, record: dict[str, Any]) -> dict[str, Any]:
        """Append one record (made JSON-ready), flushed and fsynced; returns what was written.

        A failed write (a full disk: ENOSPC after part of the line, EIO, a failed fsync)
        truncates the file back to its size before the append, so no fragment is left for
        the next record to be glued to (which the next start-up would then cut off as torn,
        losing a result the PLC had seen); raises HistoryWriteFailed (104)."""
        clean = _jsonable(record)
        if not isinstance(clean, dict) or not isinstance(clean.get("tool_id"), int):
            raise ValueError("a result record is a mapping with an integer tool_id")
        with self._lock:
            # its id: its line number (unique: lines are only appended)
            clean = {"id": self.index.lines + 1,
                     **{k: v for k, v in clean.items() if k != "id"}}
            line = json.dumps(clean, separators=(",", ":"), allow_nan=False) + "\n"
            new = not self.results_path.exists()
            # O_APPEND: each write lands at the end even if another process appended meanwhile
            try:
                fd = os.open(self.results_path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o640)
            except OSError as exc:
                raise HistoryWriteFailed(
                    f"{self.results_path}: cannot open for appending ({exc.strerror})") from exc
            try:
                size = self._cut_fragment(fd)
                try:
                    payload = line.encode("utf-8")
                    written = 0
                    while written < len(payload):
                        n = self._write(fd, payload[written:])
                        if n <= 0:
                            raise OSError(errno.EIO, "write returned 0")
                        written += n
                    self._fsync(fd)
                except OSError as exc:
                    self._trim(fd, size)
                    raise HistoryWriteFailed(
                        f"{self.results_path}: the result of job {clean.get('job')!r} (seq "
                        f"{clean.get('seq')}) could not be stored ({exc.strerror or exc}); the "
                        "history was trimmed back to its last complete record") from exc
            finally:
                os.close(fd)
            if new:
                fsync_dir(self.state_dir)
            self._last[clean["tool_id"]] = clean
            self.records_read += 1
            self._advance_index(size, len(payload), clean)
        return clean

    def _advance_index(self, size: int, length: int, record: dict[str, Any]) -> None:
        """The index after an append of ``length`` bytes at ``size`` (saved, not fsynced)."""
        index = self.index
        if index.size != size:  # the file changed under us (a cut fragment, another
            # writer): count it again from the file
            self.index = hist.catch_up(self.results_path, index if index.size < size
                                       else hist.HistoryIndex())
        else:
            index.lines += 1
            index.size += length
            index.note(record)
            try:
                with open(self.results_path, "rb") as f:
                    index.tail_crc = hist.tail_crc(f, index.size)
            except OSError:
                return
        hist.save_index(self.state_dir, self.index)

    def _cut_fragment(self, fd: int) -> int:
        """The file's size once a last line without its newline (a fragment a failed trim or
        a crash left; never acknowledged) is moved to results.jsonl.torn and cut off."""
        size = os.fstat(fd).st_size
        if size == 0 or os.pread(fd, 1, size - 1) == b"\n":
            return size
        tail_start = max(size - (1 << 20), 0)
        tail = os.pread(fd, size - tail_start, tail_start)
        cut = tail_start + tail.rfind(b"\n") + 1 if b"\n" in tail else tail_start
        fragment = os.pread(fd, size - cut, cut)
        log.warning("%s: a %d-byte fragment without newline at the end moved to %s.torn",
                    self.results_path, len(fragment), self.results_path.name)
        with open(self.results_path.with_suffix(".jsonl.torn"), "ab") as f:
            f.write(fragment + b"\n")
        os.ftruncate(fd, cut)
        self.torn_lines += 1
        return cut

    def _trim(self, fd: int, size: int) -> None:
        """Cut the file back to ``size`` bytes after a failed append (truncation frees space,
        so it works on a full disk too)."""
        try:
            os.ftruncate(fd, size)
            os.fsync(fd)
        except OSError:
            log.exception("%s: could not trim back to %d bytes after a failed append; the "
                          "fragment is cut off at the next start", self.results_path, size)

    def check_writable(self) -> None:
        """Prove the state directory can be written now (a probe file created, written,
        fsynced and removed): at start-up and before every job, so a read-only or full
        state dir is found before the robot moves. Raises StateDirNotWritable (103)."""
        probe = self.state_dir / f".pivotd-write-probe-{os.getpid()}"
        try:
            fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o640)
            try:
                os.write(fd, b"probe\n")
                os.fsync(fd)
            finally:
                os.close(fd)
            os.unlink(probe)
        except OSError as exc:
            try:
                probe.unlink()
            except OSError:
                pass
            raise StateDirNotWritable(
                f"state_dir {self.state_dir}: not writable ({exc.strerror or exc}); results "
                "could not be stored, so no job is started") from exc

    def last_results(self) -> dict[int, dict[str, Any]]:
        """The last record per tool id (a copy)."""
        with self._lock:
            return dict(self._last)

    def first_health(self, tool_id: int) -> dict[str, Any] | None:
        """The tool's first successful record with tool-health figures (``health``), or
        None."""
        with self._lock:
            return self.index.first_health_per_tool().get(tool_id)

    def records(self) -> Iterator[dict[str, Any]]:
        """Every record in the file, oldest first, read one line at a time (the history of a
        long-lived cell can be large: nothing is kept in memory); each with its ``id``."""
        try:
            f = open(self.results_path, "rb")  # noqa: SIM115 - a generator, closed below
        except FileNotFoundError:
            return
        with f:
            for line_no, line in enumerate(f, 1):
                if not line.endswith(b"\n"):
                    break
                record = hist.parse_line(line, line_no) if line.strip() else None
                if record is not None:
                    yield record

    def history(self) -> list[dict[str, Any]]:
        """Every record in the file, oldest first, as a list."""
        return list(self.records())

    def newest_first(self) -> Iterator[dict[str, Any]]:
        """The records newest first, read backwards from the end (the last N cost N)."""
        with self._lock:
            size, lines = self.index.size, self.index.lines
        return hist.newest_first(self.results_path, size, lines)

    def last(self, n: int) -> list[dict[str, Any]]:
        """The last ``n`` records, oldest first."""
        out = []
        for record in self.newest_first():
            if len(out) >= n:
                break
            out.append(record)
        return out[::-1]

    def last_ok_results(self) -> dict[int, dict[str, Any]]:
        """Each tool's newest code-0 record (any job; by time, then id)."""
        with self._lock:
            return self.index.ok_per_tool()

    def last_good_results(self) -> dict[int, dict[str, Any]]:
        """Each tool's newest good record: code 0 with a TCP (by time, then id)."""
        with self._lock:
            return self.index.good_per_tool()

    def kept_records(self) -> list[dict[str, Any]]:
        """The index's records (per tool and job: the last, last code-0 and last good),
        oldest first: enough to rebuild every per-tool summary without the history."""
        with self._lock:
            return self.index.kept_records()

    def recent(self, n: int) -> list[dict[str, Any]]:
        """The last ``n`` records and the index's records, oldest first, each once: what
        the status page starts from (its drift plot and every tool's last and last good)."""
        recent = {r["id"]: r for r in self.last(n)}
        for record in self.kept_records():
            recent.setdefault(record["id"], record)
        return [recent[i] for i in sorted(recent)]

    # --- camera-to-robot transform ----------------------------------------------------------
    def save_transform(self, transform: Any, meta: dict[str, Any] | None = None) -> None:
        """Store the camera-to-robot transform atomically.

        ``transform``: an array-like (e.g. the 3x4 matrix of thesis Eq. 95) or an object with
        ``to_json_dict()``; ``meta``: extra JSON-ready fields (time, tool, residuals).
        """
        to_json = getattr(transform, "to_json_dict", None)
        value = to_json() if callable(to_json) else _jsonable(transform)
        document = {"transform": _jsonable(value), **(_jsonable(meta or {}))}
        atomic_write_text(self.transform_path, json.dumps(document, indent=1) + "\n")

    def load_transform(self) -> Any:
        """The stored transform value (as saved, JSON types), or None if none is stored."""
        document = self.load_transform_document()
        return None if document is None else document.get("transform")

    def load_transform_document(self) -> dict[str, Any] | None:
        """The whole stored document (transform plus meta), or None."""
        try:
            text = self.transform_path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None
        try:
            document = json.loads(text)
        except json.JSONDecodeError as exc:
            # cannot happen through save_transform (atomic); a hand-edited file can
            raise StateError(f"{self.transform_path}: not valid JSON ({exc.msg})") from exc
        if not isinstance(document, dict):
            raise StateError(f"{self.transform_path}: expected a JSON object")
        return document
