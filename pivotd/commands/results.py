"""`pivotd results [--tool N] [--since DATE] [--json|--csv] [--budget SEQ]`: the results history
as a table, or one record's uncertainty budget.

Reads ``state_dir/results.jsonl`` (the state dir of ``--config``, default the embedded
config, or ``--state-dir DIR``) without changing it: a torn last line (a crash during a write)
is skipped here and repaired by the daemon at its next start. Columns: time (UTC), id (the
record's unique id; seq is the PLC's CMD_SEQ, which starts again after a restart), seq, job,
tool, TCP x/y/z (mm), u95 (the 95 % bound on the TCP error, um; "n/a" where the record has
none: older records and jobs that measure no TCP), RMS (um), result code and message. Then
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
``last_good`` = 1). ``--budget SEQ``: the uncertainty budget of record SEQ (each contribution
to its 95 % bound in um, how they combine, what the bound assumes; pivotd/daemon/
report_budget.py), with ``--json`` as ``{"seq", "uncertainty_budget"}``; exit 1 when that
record has none. Exit 0; 2 for bad input (an unreadable state dir, a bad date, no record SEQ).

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

CSV_COLUMNS = ("time_utc", "time", "id", "seq", "job", "tool_id", "tcp_x_mm", "tcp_y_mm",
               "tcp_z_mm", "tcp_u95_mm", "rms_mm", "code", "message", "last_good",
               "health_code", "tip_radius_um", "out_of_roundness_um", "ball_offset_um",
               "stem_angle_deg")
#: the tool-health figures of the table's summary lines: (key, label, unit, digits)
HEALTH_FIGURES = (("tip_radius_um", "tip radius", "um", 2),
                  ("out_of_roundness_um", "out-of-roundness", "um", 2),
                  ("ball_offset_um", "ball offset", "um", 2),
                  ("stem_angle_deg", "stem angle", "deg", 4))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="daemon config whose state_dir is read (default: the embedded "
                             "config/pivotd.yaml)")
    parser.add_argument("--state-dir", metavar="DIR", default=None,
                        help="read this state dir instead of the config's")
    parser.add_argument("--tool", type=int, metavar="ID", default=None,
                        help="only tool N")
    parser.add_argument("--last", type=int, metavar="COUNT", default=None,
                        help="only the last COUNT records (after --tool / --since)")
    parser.add_argument("--since", metavar="DATE", default=None,
                        help="only records at or after DATE (YYYY-MM-DD[THH:MM[:SS]] UTC, or "
                             "a Unix time)")
    parser.add_argument("--budget", type=int, metavar="SEQ", default=None,
                        help="print the uncertainty budget of the record with sequence number "
                             "SEQ (each contribution to its 95 %% bound, um)")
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


def _um(value: Any) -> str:
    """A length in mm shown in micrometres (2 decimals: 0.065 um is 0.07, not 0.0001 mm)."""
    v = _number(value)
    return "n/a" if v is None else f"{v * 1000:.2f}"


def _row(record: dict[str, Any]) -> list[str]:
    tcp = _tcp(record)
    tcp_text = "n/a" if tcp is None else "(" + ", ".join(f"{v:9.4f}" for v in tcp) + ")"
    message = str(record.get("message", ""))
    return [_utc(record.get("time")), str(record.get("id") or "-"), str(record.get("seq", "")),
            str(record.get("job", "")), str(record.get("tool_id", "")), tcp_text,
            _um(record.get("tcp_u95_mm")), _um(record.get("rms_mm")),
            str(record.get("code", "")),
            message if len(message) <= 60 else message[:57] + "...", _health_cell(record)]


HEADER = ["time (UTC)", "id", "seq", "job", "tool", "TCP x, y, z (mm)", "u95 um", "RMS um",
          "code", "message", "tool health"]


def _verdict(record: dict[str, Any]) -> dict[str, Any] | None:
    health = record.get("health")
    verdict = health.get("verdict") if isinstance(health, dict) else None
    return verdict if isinstance(verdict, dict) else None


def _health_cell(record: dict[str, Any]) -> str:
    """"in spec", "OUT 420 (figures)", "figures" (no limits) or "" (no figures)."""
    if not isinstance(record.get("health"), dict):
        return ""
    verdict = _verdict(record)
    if verdict is None:
        return "figures"
    if verdict.get("in_spec"):
        return "in spec"
    figures = ", ".join(str(o.get("figure", "")).rsplit("_", 1)[0]
                        for o in verdict.get("out") or [] if isinstance(o, dict))
    return f"OUT {verdict.get('code')} ({figures})"


def health_lines(records: list[dict[str, Any]]) -> list[str]:
    """Per tool its newest record with tool-health figures: each figure with its 95 % bound
    and change since the first calibration, and the verdict naming the figure that is out
    and its limit."""
    newest: dict[int, dict[str, Any]] = {}
    for r in records:
        if isinstance(r.get("health"), dict) and isinstance(r.get("tool_id"), int):
            newest[r["tool_id"]] = r
    lines = ["", "tool health per tool (newest record with figures):"]
    if not newest:
        return lines + ["  none"]
    for tool in sorted(newest):
        r = newest[tool]
        h = r["health"]
        change = h.get("change_since_first") if isinstance(h.get("change_since_first"),
                                                            dict) else {}
        parts = []
        for key, label, unit, digits in HEALTH_FIGURES:
            u_key = key.replace("_um", "_u95_um").replace("_deg", "_u95_deg")
            text = f"{label} {_fmt(h.get(key), digits)} +- {_fmt(h.get(u_key), digits)} {unit}"
            c = change.get(key) if isinstance(change.get(key), dict) else None
            if c is not None:
                text += f" (change {_fmt(c.get('change'), digits)})"
            parts.append(text)
        verdict = _verdict(r)
        state = ("no limits" if verdict is None else
                 "in specification" if verdict.get("in_spec") else str(verdict.get("message")))
        lines.append(f"  tool {tool}: {'; '.join(parts)}; {r.get('job')} seq {r.get('seq')} "
                     f"at {_utc(r.get('time'))} UTC: {state}")
    return lines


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
            f"{'n/a' if u95 is None else f'{u95 * 1000:.2f} um'}, {r.get('job')} "
            f"{'id ' + str(r['id']) + ', ' if r.get('id') else ''}seq {r.get('seq')} "
            f"at {_utc(r.get('time'))} UTC")
    lines += health_lines(records)
    return "\n".join(lines)


def _csv_row(record: dict[str, Any], good: bool) -> list[Any]:
    tcp = _tcp(record) or [None, None, None]
    return [_utc(record.get("time")), record.get("time"), record.get("id"), record.get("seq"),
            record.get("job"),
            record.get("tool_id"), *tcp, _number(record.get("tcp_u95_mm")),
            _number(record.get("rms_mm")), record.get("code"), record.get("message", ""),
            1 if good else 0, *_csv_health(record)]


def _csv_health(record: dict[str, Any]) -> list[Any]:
    health = record.get("health")
    if not isinstance(health, dict):
        return [None] * 5
    verdict = _verdict(record)
    return [0 if verdict is None else verdict.get("code"),
            *(_number(health.get(key)) for key, *_ in HEALTH_FIGURES)]


def _print_budget(records: list[dict[str, Any]], seq: int, as_json: bool) -> int:
    """``--budget SEQ``: the budget table of that record; exit 2 when there is no such
    record, 1 when it has no budget (a job without a TCP bound, an older record)."""
    from pivotd.daemon.report_budget import budget_of, format_budget

    matches = [r for r in records if r.get("seq") == seq]
    if not matches:
        raise CliError(f"--budget {seq}: no record with seq {seq} in the history")
    record = matches[-1]
    table = budget_of(record)
    if as_json:
        print(json.dumps({"seq": seq, "uncertainty_budget": table}))
    elif table is None:
        print(f"record {seq} ({record.get('job')}, code {record.get('code')}) has no "
              "uncertainty budget (no TCP bound was computed)")
    else:
        print(format_budget(table, f"uncertainty budget of record {seq} ({record.get('job')}, "
                                   f"tool {record.get('tool_id')}, code {record.get('code')}, "
                                   f"{_utc(record.get('time'))} UTC)"))
    sys.stdout.flush()
    return 0 if table is not None else 1


def state_dir_of(args: argparse.Namespace) -> Path:
    if args.state_dir:
        return Path(args.state_dir).expanduser()
    from pivotd.config import default_config_path, load_config

    return Path(load_config(args.config or default_config_path()).state_dir)


def _demo_hint(args: argparse.Namespace, shown: list[dict[str, Any]]) -> str:
    """An empty default history beside demo runs: where the newest demo's history is (a
    demo keeps its own state dir, which ``pivotd results`` does not read by itself)."""
    if shown or args.state_dir or args.config:
        return ""
    from pivotd.commands.demo import default_demo_root

    root = default_demo_root()
    try:
        runs = [p for p in root.iterdir() if (p / "state").is_dir()]
    except OSError:
        return ""
    if not runs:
        return ""
    newest = max(runs, key=lambda p: (p.stat().st_mtime, p.name))
    return (f"(pivotd demo keeps its own history; the newest: pivotd results --state-dir "
            f"{newest / 'state'})")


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
    if args.budget is not None:
        return _print_budget(list(read_records(path)), args.budget, args.json)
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
        hint = _demo_hint(args, records or list(last_good.values()))
        if hint:
            print(hint)
    sys.stdout.flush()
    return 0
