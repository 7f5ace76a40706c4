"""`pivotd results [--tool N] [--since DATE] [--json|--csv]`: the results history as a table.

Reads ``state_dir/results.jsonl`` (the state dir of ``--config``, default the embedded
config, or ``--state-dir DIR``) without changing it: a torn last line (a crash during a write)
is skipped here and repaired by the daemon at its next start. Columns: time (UTC), seq, job,
tool, TCP x/y/z (mm), u95 (the 95 % bound on the TCP error, mm; "n/a" where the record has
none: older records and jobs that measure no TCP), RMS (mm), result code and message. Then
the last good TCP per tool: the newest record of that tool with code 0 and a TCP (the
contract in PLAN.md; what the PLC's last-good block shows).

``--since DATE``: records at or after DATE (``YYYY-MM-DD``, ``YYYY-MM-DDTHH:MM[:SS]`` UTC, or
a Unix time), read backwards from the end (records are appended in time order).
``--last N``: the last N records (of ``--tool``), read backwards from the end. The last good
TCP per tool comes from the history's index (pivotd.daemon.history), so ``--last`` and
``--since`` cost what they show, not the history's length. Every record has its unique
``id`` (its line number in results.jsonl). ``--json``: one object
``{"records": [...], "last_good": {tool: record}}``.
``--csv``: the table as CSV (header row; the last-good records are the rows with
``last_good`` = 1). Exit 0; 2 for bad input (an unreadable state dir, a bad date).

``--pin SEQ`` / ``--unpin SEQ``: keep the report of job SEQ (the newest report folder whose
summary has that seq) whatever the retention limits (``reports.keep``), or let it go again;
the report dir is the config's ``report_dir``, ``--report-dir DIR``, or
``<--state-dir>/reports``. Exit 2 when no report of that seq is left.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pivotd.errors import CliError

HELP = "print the results history (time, job, tool, TCP, u95, RMS, code) and the last good TCP"

CSV_COLUMNS = ("time_utc", "time", "seq", "job", "tool_id", "tcp_x_mm", "tcp_y_mm",
               "tcp_z_mm", "tcp_u95_mm", "rms_mm", "code", "message", "last_good")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="F", default=None,
                        help="daemon config whose state_dir is read (default: the embedded "
                             "config/pivotd.yaml)")
    parser.add_argument("--state-dir", metavar="DIR", default=None,
                        help="read this state dir instead of the config's")
    parser.add_argument("--tool", type=int, metavar="N", default=None,
                        help="only tool N")
    parser.add_argument("--last", type=int, metavar="N", default=None,
                        help="only the last N records (after --tool / --since)")
    parser.add_argument("--since", metavar="DATE", default=None,
                        help="only records at or after DATE (YYYY-MM-DD[THH:MM[:SS]] UTC, or "
                             "a Unix time)")
    parser.add_argument("--report-dir", metavar="DIR", default=None,
                        help="report folders for --pin/--unpin (default: the config's "
                             "report_dir, or <state dir>/reports with --state-dir)")
    pins = parser.add_mutually_exclusive_group()
    pins.add_argument("--pin", type=int, metavar="SEQ", default=None,
                      help="keep the report of job SEQ whatever the retention limits")
    pins.add_argument("--unpin", type=int, metavar="SEQ", default=None,
                      help="let retention delete the report of job SEQ again")
    fmt = parser.add_mutually_exclusive_group()
    fmt.add_argument("--json", action="store_true", help="one JSON object")
    fmt.add_argument("--csv", action="store_true", help="CSV with a header row")


def parse_since(text: str) -> float:
    """``--since`` as a Unix time (s); UTC for dates without a zone."""
    try:
        return float(text)
    except ValueError:
        pass
    try:
        when = datetime.fromisoformat(text)
    except ValueError as exc:
        raise CliError(f"--since {text!r}: not a date (YYYY-MM-DD, YYYY-MM-DDTHH:MM[:SS] UTC) "
                       "or a Unix time") from exc
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    return when.timestamp()


def read_records(path: Path) -> Iterator[dict[str, Any]]:
    """Every complete JSON-object line of the history, oldest first (read-only), each with
    its ``id``."""
    from pivotd.daemon.history import parse_line

    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below, streamed line by line
    except FileNotFoundError:
        return
    except OSError as exc:
        raise CliError(f"{path}: cannot read ({exc.strerror})") from exc
    with f:
        for line_no, line in enumerate(f, 1):
            if not line.endswith(b"\n"):
                break  # a torn last line: the daemon repairs it at its next start
            record = parse_line(line, line_no) if line.strip() else None
            if record is not None:
                yield record


def _number(value: Any) -> float | None:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return None


def _tcp(record: dict[str, Any]) -> list[float] | None:
    tcp = record.get("tcp_mm")
    if isinstance(tcp, list) and len(tcp) == 3:
        values = [_number(v) for v in tcp]
        if all(v is not None for v in values):
            return values  # type: ignore[return-value]
    return None


def is_good(record: dict[str, Any]) -> bool:
    """A good TCP result: code 0 with a TCP (a verify or repeatability job measures none)."""
    return record.get("code") == 0 and _tcp(record) is not None


def last_good_per_tool(records: list[dict[str, Any]]) -> dict[int, dict[str, Any]]:
    """The newest code-0 record with a TCP of each tool (newest by ``time``, then order)."""
    out: dict[int, dict[str, Any]] = {}
    for record in records:
        tool = record.get("tool_id")
        if not isinstance(tool, int) or not is_good(record):
            continue
        old = out.get(tool)
        if old is None or (_number(record.get("time")) or 0) >= (_number(old.get("time")) or 0):
            out[tool] = record
    return out


def _utc(value: Any) -> str:
    t = _number(value)
    if t is None:
        return "n/a"
    return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(t))


def _fmt(value: Any, digits: int = 4) -> str:
    v = _number(value)
    return "n/a" if v is None else f"{v:.{digits}f}"


def _row(record: dict[str, Any]) -> list[str]:
    tcp = _tcp(record)
    tcp_text = "n/a" if tcp is None else "(" + ", ".join(f"{v:9.4f}" for v in tcp) + ")"
    message = str(record.get("message", ""))
    return [_utc(record.get("time")), str(record.get("seq", "")), str(record.get("job", "")),
            str(record.get("tool_id", "")), tcp_text, _fmt(record.get("tcp_u95_mm")),
            _fmt(record.get("rms_mm")), str(record.get("code", "")),
            message if len(message) <= 60 else message[:57] + "..."]


HEADER = ["time (UTC)", "seq", "job", "tool", "TCP x, y, z (mm)", "u95 mm", "RMS mm", "code",
          "message"]


def format_table(records: list[dict[str, Any]], last_good: dict[int, dict[str, Any]]) -> str:
    rows = [HEADER] + [_row(r) for r in records]
    widths = [max(len(row[i]) for row in rows) for i in range(len(HEADER))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip()
             for row in rows]
    if not records:
        lines.append("(no records)")
    lines.append("")
    lines.append("last good TCP per tool (newest code-0 record):")
    if not last_good:
        lines.append("  none")
    for tool in sorted(last_good):
        r = last_good[tool]
        tcp = _tcp(r) or []
        u95 = _number(r.get("tcp_u95_mm"))
        lines.append(
            f"  tool {tool}: ({', '.join(f'{v:.4f}' for v in tcp)}) mm, u95 "
            f"{'n/a' if u95 is None else f'{u95:.4f} mm'}, {r.get('job')} seq {r.get('seq')} "
            f"at {_utc(r.get('time'))} UTC")
    return "\n".join(lines)


def _csv_row(record: dict[str, Any], good: bool) -> list[Any]:
    tcp = _tcp(record) or [None, None, None]
    return [_utc(record.get("time")), record.get("time"), record.get("seq"), record.get("job"),
            record.get("tool_id"), *tcp, _number(record.get("tcp_u95_mm")),
            _number(record.get("rms_mm")), record.get("code"), record.get("message", ""),
            1 if good else 0]


def state_dir_of(args: argparse.Namespace) -> Path:
    if args.state_dir:
        return Path(args.state_dir).expanduser()
    from pivotd.config import default_config_path, load_config

    return Path(load_config(args.config or default_config_path()).state_dir)


def report_dir_of(args: argparse.Namespace) -> Path:
    if args.report_dir:
        return Path(args.report_dir).expanduser()
    if args.state_dir:
        return Path(args.state_dir).expanduser() / "reports"
    from pivotd.config import default_config_path, load_config

    return Path(load_config(args.config or default_config_path()).report_dir)


def pin_command(args: argparse.Namespace) -> int:
    """``--pin SEQ`` / ``--unpin SEQ``: mark or unmark the newest report folder of SEQ."""
    from pivotd.daemon.retention import find_report_of_seq, pin, unpin

    seq = args.pin if args.pin is not None else args.unpin
    report_dir = report_dir_of(args)
    if not report_dir.is_dir():
        raise CliError(f"report dir {report_dir}: does not exist (--report-dir or --config?)")
    folder = find_report_of_seq(report_dir, seq)
    if folder is None:
        raise CliError(f"seq {seq}: no report of that job in {report_dir} (never written, or "
                       "deleted by retention)")
    try:
        if args.pin is not None:
            pin(folder)
            print(f"pinned {folder}: kept whatever reports.keep says, until --unpin {seq}")
        elif unpin(folder):
            print(f"unpinned {folder}: retention may delete it again")
        else:
            print(f"{folder} was not pinned")
    except OSError as exc:
        raise CliError(f"{folder}: cannot change its pin ({exc.strerror or exc}); run as the "
                       "daemon's user (sudo -u pivotd ...)") from exc
    return 0


def run(args: argparse.Namespace) -> int:
    from pivotd.daemon.persistence import RESULTS_FILE

    if args.pin is not None or args.unpin is not None:
        return pin_command(args)
    state_dir = state_dir_of(args)
    if not state_dir.exists():
        raise CliError(f"state dir {state_dir}: does not exist (no daemon has run with it; "
                       "--state-dir or --config?)")
    since = parse_since(args.since) if args.since else None
    if args.last is not None and args.last < 0:
        raise CliError(f"--last {args.last}: must be 0 or more")
    from pivotd.daemon.history import HistoryReader

    path = state_dir / RESULTS_FILE
    try:
        reader = HistoryReader(state_dir, path)
    except OSError as exc:
        raise CliError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    # the last good TCP is the newest of the whole history, not only of the shown period
    last_good = reader.index.good_per_tool()

    def wanted(r: dict[str, Any]) -> bool:
        return ((args.tool is None or r.get("tool_id") == args.tool)
                and (since is None or (_number(r.get("time")) or 0) >= since))

    if args.last is not None or since is not None:
        records = []
        for r in reader.newest_first():
            if since is not None and (_number(r.get("time")) or 0) < since:
                break
            if wanted(r):
                records.append(r)
                if args.last is not None and len(records) >= args.last:
                    break
        records.reverse()
    else:
        records = [r for r in read_records(path) if wanted(r)]
    if args.tool is not None:
        last_good = {t: r for t, r in last_good.items() if t == args.tool}
    good_ids = {r.get("id") for r in last_good.values()}
    if args.json:
        print(json.dumps({"state_dir": str(state_dir), "records": records,
                          "last_good": {str(t): r for t, r in sorted(last_good.items())}}))
    elif args.csv:
        writer = csv.writer(sys.stdout)
        writer.writerow(CSV_COLUMNS)
        shown = set()
        for r in records:
            writer.writerow(_csv_row(r, r.get("id") in good_ids))
            shown.add(r.get("id"))
        for r in last_good.values():  # a last good record older than --since
            if r.get("id") not in shown:
                writer.writerow(_csv_row(r, True))
    else:
        print(f"results history: {state_dir / RESULTS_FILE}")
        print(format_table(records, last_good))
    sys.stdout.flush()
    return 0
