"""Report retention: the report folders stay within their limits and the disk never fills.

A cell writes a report folder per job for months; :class:`ReportRetention` keeps them within
``reports.keep`` (count, age, total size; :class:`pivotd.config.ReportsConfig`) and above the
free-space floor ``reports.min_free_mb`` on the report and state volumes:

* the oldest folders go first (by the job's end time);
* never deleted: the newest successful and the newest failed report of each tool, and every
  pinned one (a ``.pinned`` file in the folder: ``pivotd results --pin SEQ``);
* each deletion is logged once, naming the folder and the limit that made it go;
* :meth:`before_write` prunes down to the floor before a report is written; when that is not
  enough it says so (no room for pictures) and :attr:`disk_low` is set: the status page,
  ``/metrics`` and PLC STATUS_BITS b11 show it, the job's result stands.

The folders are scanned once at start-up (each ``summary.json``: tool, code, time) and then
kept in memory, so a prune costs O(folders deleted), not a walk of the report dir.
Thread-safe (one lock): the daemon calls it from executor threads.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from pivotd.config import ReportsConfig

log = logging.getLogger("pivotd.retention")

#: the marker file of a pinned report folder (its content: who pinned it, when)
PIN_FILE = ".pinned"
MB = 1_000_000
DAY_S = 86400.0


class DiskUsage(NamedTuple):
    total: int
    used: int
    free: int


@dataclass
class ReportEntry:
    """One report folder: ``time`` the job's end (unix s), ``ok`` code 0, ``size_bytes`` the
    sum of its files' sizes."""

    name: str
    time: float
    tool_id: int
    ok: bool
    size_bytes: int


@dataclass(frozen=True)
class Deletion:
    """One deleted folder and why (the limit, in words)."""

    name: str
    size_bytes: int
    reason: str


def folder_size(folder: Path) -> int:
    """Bytes of the files directly in ``folder`` (a report folder has no sub-folders)."""
    total = 0
    try:
        with os.scandir(folder) as it:
            for entry in it:
                try:
                    if entry.is_file(follow_symlinks=False):
                        total += entry.stat(follow_symlinks=False).st_size
                except OSError:
                    continue
    except OSError:
        return 0
    return total


def _stamp_time(name: str) -> float | None:
    """The UTC time in a folder name ``YYYYmmdd-HHMMSS-...`` (unix s), or None."""
    try:
        import calendar

        return float(calendar.timegm(time.strptime(name[:15], "%Y%m%d-%H%M%S")))
    except ValueError:
        return None


def read_entry(folder: Path) -> ReportEntry:
    """The entry of one folder from its ``summary.json`` (time, tool, code); a folder without
    a readable summary counts as failed, timed by its name (else its modification time)."""
    summary: dict[str, Any] = {}
    try:
        loaded = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
        if isinstance(loaded, dict):
            summary = loaded
    except (OSError, ValueError):
        pass
    when = summary.get("time")
    if not isinstance(when, (int, float)) or isinstance(when, bool):
        when = _stamp_time(folder.name)
    if when is None:
        try:
            when = folder.stat().st_mtime
        except OSError:
            when = 0.0
    tool = summary.get("tool_id")
    if not isinstance(tool, int) or isinstance(tool, bool):
        tail = folder.name.rsplit("-tool", 1)[-1].split("-")[0]
        tool = int(tail) if tail.isdigit() else 0
    return ReportEntry(folder.name, float(when), tool, summary.get("code") == 0,
                       folder_size(folder))


def is_pinned(folder: Path) -> bool:
    return (folder / PIN_FILE).exists()


def protected_names(entries: Iterable[ReportEntry]) -> set[str]:
    """The newest successful and the newest failed report of each tool (newest by time, then
    name)."""
    newest: dict[tuple[int, bool], ReportEntry] = {}
    for e in entries:
        key = (e.tool_id, e.ok)
        old = newest.get(key)
        if old is None or (e.time, e.name) >= (old.time, old.name):
            newest[key] = e
    return {e.name for e in newest.values()}


class ReportRetention:
    """Keeps ``report_dir`` within ``config.keep`` and the volumes above the floor.

    ``state_dir``: the history's directory, whose volume's free space counts too (None: only
    the report volume's). ``clock`` (unix s) and ``disk_usage`` (``shutil.disk_usage``'s
    signature) are injectable for tests and the soak benchmark.
    """

    def __init__(self, report_dir: str | Path, config: ReportsConfig,
                 state_dir: str | Path | None = None, *,
                 clock: Callable[[], float] = time.time,
                 disk_usage: Callable[[str], Any] = shutil.disk_usage) -> None:
        self.report_dir = Path(report_dir)
        self.state_dir = None if state_dir is None else Path(state_dir)
        self.config = config
        self.clock = clock
        self.disk_usage = disk_usage
        self._lock = threading.Lock()
        self._entries: dict[str, ReportEntry] = {}
        self._failed_deletes: set[str] = set()
        self.disk_low = False
        self.free_bytes: int | None = None
        self.deleted_total = 0
        self.deleted_bytes_total = 0
        self.last_deletion: Deletion | None = None
        self.scanned = False

    # --- the folders --------------------------------------------------------------------
    def scan(self) -> None:
        """Read every report folder once (start-up; a second call re-reads them)."""
        entries: dict[str, ReportEntry] = {}
        try:
            folders = [p for p in self.report_dir.iterdir() if p.is_dir()]
        except OSError:
            folders = []
        for folder in folders:
            entries[folder.name] = read_entry(folder)
        with self._lock:
            self._entries = entries
            self.scanned = True
        self.refresh_disk()

    def entries(self) -> list[ReportEntry]:
        """The folders known, oldest first."""
        with self._lock:
            return sorted(self._entries.values(), key=lambda e: (e.time, e.name))

    @property
    def count(self) -> int:
        with self._lock:
            return len(self._entries)

    @property
    def total_bytes(self) -> int:
        with self._lock:
            return sum(e.size_bytes for e in self._entries.values())

    def added(self, folder: Path) -> list[Deletion]:
        """A report folder was written: remember it and prune to the limits."""
        entry = read_entry(Path(folder))
        with self._lock:
            self._entries[entry.name] = entry
        return self.prune()

    # --- disk ---------------------------------------------------------------------------
    def _volumes(self) -> list[Path]:
        paths = [self.report_dir]
        if self.state_dir is not None:
            paths.append(self.state_dir)
        return paths

    def measure_free(self) -> int | None:
        """The smallest free space (bytes) of the report and state volumes; None when
        neither can be measured (a missing folder: its nearest existing parent is measured)."""
        free: int | None = None
        for path in self._volumes():
            probe = path
            while not probe.exists() and probe.parent != probe:
                probe = probe.parent
            try:
                usage = self.disk_usage(str(probe))
            except OSError:
                continue
            free = usage.free if free is None else min(free, usage.free)
        return free

    def refresh_disk(self) -> bool:
        """Measure the free space now and set :attr:`disk_low`; returns it."""
        free = self.measure_free()
        floor = self.config.min_free_mb * MB
        low = free is not None and free < floor
        with self._lock:
            self.free_bytes = free
            if low != self.disk_low:
                if low:
                    log.warning("disk low: %.0f MB free on the report/state volume, below the "
                                "floor reports.min_free_mb %g MB: old reports are deleted "
                                "first; while that is not enough, reports are written without "
                                "pictures (results are stored as always)",
                                (free or 0) / MB, self.config.min_free_mb)
                else:
                    log.info("disk space back above the floor: %.0f MB free", (free or 0) / MB)
            self.disk_low = low
        return low

    def before_write(self) -> bool:
        """Before a report is written: prune below the floor if needed; True when there is
        room for its pictures (free space at or above the floor)."""
        self.prune()
        return not self.disk_low

    # --- pruning ------------------------------------------------------------------------
    def _reason(self, entry: ReportEntry, count: int, total: int, free: int | None,
                now: float) -> str | None:
        keep = self.config.keep
        if keep.count is not None and count > keep.count:
            return f"{count} reports, more than reports.keep.count {keep.count}"
        if keep.age_days is not None and now - entry.time > keep.age_days * DAY_S:
            return (f"{(now - entry.time) / DAY_S:.1f} days old, older than "
                    f"reports.keep.age_days {keep.age_days:g}")
        if keep.total_mb is not None and total > keep.total_mb * MB:
            return (f"reports take {total / MB:.1f} MB, more than reports.keep.total_mb "
                    f"{keep.total_mb:g}")
        floor = self.config.min_free_mb * MB
        if free is not None and free < floor:
            return (f"{free / MB:.0f} MB free on the report/state volume, below "
                    f"reports.min_free_mb {self.config.min_free_mb:g}")
        return None

    def prune(self) -> list[Deletion]:
        """Delete the oldest unprotected folders while a limit is exceeded; returns what was
        deleted (each deletion logged once). Sets :attr:`disk_low` from the free space left."""
        deleted: list[Deletion] = []
        with self._lock:
            ordered = sorted(self._entries.values(), key=lambda e: (e.time, e.name))
            protected = protected_names(ordered)
            count = len(ordered)
            total = sum(e.size_bytes for e in ordered)
        free = self.measure_free()
        now = self.clock()
        for entry in ordered:
            reason = self._reason(entry, count, total, free, now)
            if reason is None:
                break  # the rest are newer, and count, size and free space only got better
            folder = self.report_dir / entry.name
            if (entry.name in protected or entry.name in self._failed_deletes
                    or is_pinned(folder)):
                continue
            try:
                shutil.rmtree(folder)
            except FileNotFoundError:
                pass  # gone already (deleted by hand): just forget it
            except OSError as exc:
                self._failed_deletes.add(entry.name)  # logged once, not retried every job
                log.error("report %s: cannot delete it (%s); it is skipped from now on",
                          entry.name, exc.strerror or exc)
                continue
            else:
                gone = Deletion(entry.name, entry.size_bytes, reason)
                deleted.append(gone)
                log.info("report %s deleted (%.1f MB): %s", entry.name,
                         entry.size_bytes / MB, reason)
            with self._lock:
                self._entries.pop(entry.name, None)
            count -= 1
            total -= entry.size_bytes
            if free is not None:
                free = self.measure_free()
        with self._lock:
            self.deleted_total += len(deleted)
            self.deleted_bytes_total += sum(d.size_bytes for d in deleted)
            if deleted:
                self.last_deletion = deleted[-1]
        self.refresh_disk()
        return deleted

    # --- what the page and /metrics show ----------------------------------------------
    def status(self) -> dict[str, Any]:
        """JSON-ready: the folders' count and size, the limits, the free space, disk low,
        the deletions since start."""
        keep = self.config.keep
        with self._lock:
            count = len(self._entries)
            total = sum(e.size_bytes for e in self._entries.values())
            last = self.last_deletion
            return {
                "report_dir": str(self.report_dir),
                "reports": count,
                "reports_bytes": total,
                "free_bytes": self.free_bytes,
                "min_free_bytes": int(self.config.min_free_mb * MB),
                "disk_low": self.disk_low,
                "keep": {"count": keep.count, "age_days": keep.age_days,
                         "total_bytes": None if keep.total_mb is None
                         else int(keep.total_mb * MB)},
                "images": self.config.images,
                "deleted_total": self.deleted_total,
                "deleted_bytes_total": self.deleted_bytes_total,
                "last_deleted": None if last is None else
                {"report": last.name, "reason": last.reason},
            }


# --- pins (the results command) ------------------------------------------------------------
def find_report_of_seq(report_dir: Path, seq: int) -> Path | None:
    """The newest report folder whose summary has ``seq`` (None: none has)."""
    best: tuple[float, str] | None = None
    found: Path | None = None
    try:
        folders = [p for p in report_dir.iterdir() if p.is_dir()]
    except OSError:
        return None
    for folder in folders:
        try:
            summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if not isinstance(summary, dict) or summary.get("seq") != seq:
            continue
        when = summary.get("time") if isinstance(summary.get("time"), (int, float)) else 0.0
        key = (float(when), folder.name)
        if best is None or key > best:
            best, found = key, folder
    return found


def pin(folder: Path, by: str = "") -> None:
    """Pin a report folder: retention never deletes it."""
    document = {"pinned_at": time.time(), "by": by or os.environ.get("USER", "")}
    (folder / PIN_FILE).write_text(json.dumps(document) + "\n", encoding="utf-8")


def unpin(folder: Path) -> bool:
    """Unpin; False when it was not pinned."""
    try:
        (folder / PIN_FILE).unlink()
    except FileNotFoundError:
        return False
    return True
