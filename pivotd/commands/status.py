"""`pivotd status [--json]`: the running daemon's state, read over its PLC port.

    pivotd status [--config FILE] [--host H] [--port P] [--json]
    pivotd status --tls --cert monitor.pem --key monitor.key [--ca ca.pem]

Reads, as a PLC does (pivotd.plc.client, reads only, so a ``monitor`` certificate suffices on
the Modbus/TCP Security port): the status block (state, error code and its meaning from
pivotd.errors, progress, pose, job, tool, device bits), the result block and the last-good
block. Each tool's last result and last good result come from the results history in the
config's ``state_dir`` when this user can read it (the PLC registers show one tool at a time,
and selecting another would change what the PLC sees). Host and port default to the config's
``plc`` section (a wildcard bind address is reached on loopback); with only a TLS listener,
``--tls`` is implied. Exit 0; 1 when the daemon cannot be reached; 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import math
import sys
from pathlib import Path
from typing import Any

HELP = "show the running daemon's state, error, progress, devices and last results"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="daemon config (default: the embedded config/pivotd.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY.PATH=VALUE", help="override a config key")
    parser.add_argument("--host", default=None, help="PLC port address (default: plc.host)")
    parser.add_argument("--port", type=int, default=None,
                        help="PLC port (default: plc.port, or plc.tls.port with --tls)")
    parser.add_argument("--tls", action="store_true",
                        help="use the Modbus/TCP Security listener (needs --cert/--key)")
    parser.add_argument("--cert", type=Path, default=None, help="client certificate (PEM)")
    parser.add_argument("--key", type=Path, default=None, help="its key (PEM)")
    parser.add_argument("--ca", type=Path, default=None,
                        help="CA of the daemon's certificate (default: plc.tls.ca)")
    parser.add_argument("--timeout", type=float, default=3.0, help="per request (s)")
    parser.add_argument("--json", action="store_true", help="one JSON object")


def error_meaning(code: int) -> str:
    """The meaning of an error code, from pivotd.errors' classes (docstring or name)."""
    from pivotd import errors

    if code == 0:
        return "no error"
    found: dict[int, type] = {}
    stack: list[type] = [errors.PivotdError]
    while stack:
        cls = stack.pop()
        stack.extend(cls.__subclasses__())
        if cls.__module__ == errors.__name__:
            found.setdefault(int(getattr(cls, "code", -1)), cls)
    table = getattr(errors, "ERROR_CODES", None)  # a table of code -> text, where one exists
    if isinstance(table, dict) and code in table:
        return str(table[code])
    cls = found.get(code)
    if cls is None:
        family = {1: "configuration", 2: "robot", 3: "camera", 4: "calibration", 5: "safety",
                  6: "protocol"}.get(code // 100)
        return f"unknown code ({family} error)" if family else "unknown code"
    doc = (cls.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
    name = "".join(" " + c.lower() if c.isupper() else c for c in cls.__name__).strip()
    return f"{name}: {doc}" if doc and not doc.startswith(cls.__name__) else name


def _nan_none(value: Any) -> Any:
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, (list, tuple)):
        return [_nan_none(v) for v in value]
    return value


def read_history(state_dir: Path) -> tuple[dict[int, dict[str, Any]], dict[int, dict[str, Any]],
                                           str | None]:
    """(last record per tool, last code-0 record per tool, why not) from results.jsonl
    through its index (pivotd.daemon.history: a few kB however long the history), read-only
    (a torn or bad line is skipped, never repaired here: the daemon owns the file)."""
    from pivotd.daemon.history import HistoryReader

    path = state_dir / "results.jsonl"
    try:
        index = HistoryReader(state_dir, path).index
    except OSError as exc:
        return {}, {}, f"{path}: {exc.strerror or exc}"
    return index.last_per_tool(), index.ok_per_tool(), None


def _when(unix: Any) -> str:
    if not isinstance(unix, (int, float)) or unix <= 0:
        return "-"
    return dt.datetime.fromtimestamp(unix, dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _mm(values: Any) -> str:
    if values is None:
        return "n/a"
    if isinstance(values, (list, tuple)):
        if all(v is None for v in values):
            return "n/a"
        return "(" + ", ".join("n/a" if v is None else f"{v:.4f}" for v in values) + ") mm"
    return f"{values:.4f} mm"


async def _read(host: str, port: int, tls: Any, timeout: float) -> dict[str, Any]:
    from pivotd.plc import client as plc
    from pivotd.plc import registers as reg

    client = plc.PlcClient(host, port, tls=tls, timeout_s=timeout)
    try:
        await client.connect()
        status = await client.read_status()
        result = await client.read_result()
        last_good = await client.read_last_good()
    finally:
        client.close()
    bits = [name for bit, name, _ in reg.STATUS_BIT_TABLE if status.bit(bit)]
    return {
        "address": f"{host}:{port}", "tls": tls is not None,
        "map_version": status.map_version, "heartbeat": status.heartbeat,
        "state": status.state, "state_name": status.state_name,
        "error_code": status.error_code, "error": error_meaning(status.error_code),
        "progress_percent": status.progress, "pose_index": status.pose_index,
        "active_job": status.active_job, "active_tool": status.active_tool,
        "ack_seq": status.ack_seq, "done_seq": status.done_seq,
        "status_bits": status.bits, "status_bit_names": bits,
        "devices": {"robot_ok": status.robot_ok, "camera_x_ok": status.camera_x_ok,
                    "camera_y_ok": status.camera_y_ok, "simulated": status.simulated},
        "result": dict(_nan_none(result.as_dict()),
                       error=error_meaning(result.code) if result.code else None),
        "last_good": last_good.as_dict() if last_good.present else None,
    }


def run(args: argparse.Namespace) -> int:
    from pivotd.config import default_config_path, load_config
    from pivotd.errors import CliError
    from pivotd.plc import tls as plc_tls

    config = load_config(args.config or default_config_path(), args.overrides)
    plc_cfg = config.plc
    use_tls = args.tls or not plc_cfg.plain_tcp
    host = args.host or (plc_cfg.tls.host if use_tls and plc_cfg.tls and plc_cfg.tls.host
                         else plc_cfg.host)
    if host in ("0.0.0.0", ""):
        host = "127.0.0.1"
    elif host == "::":
        host = "::1"
    context = None
    if use_tls:
        if args.cert is None or args.key is None:
            raise CliError("--tls: give a client certificate with --cert and --key (a monitor "
                           "certificate is enough: status only reads)")
        ca = args.ca or (plc_cfg.tls.ca if plc_cfg.tls else None)
        if ca is None:
            raise CliError("--ca: the CA of the daemon's certificate is needed")
        context = plc_tls.client_context(ca, args.cert, args.key)
        port = args.port or (plc_cfg.tls.port if plc_cfg.tls else 802)
    else:
        port = args.port or plc_cfg.port
    if port == 0:
        raise CliError("plc.port is 0 (a free port): give the daemon's port with --port")
    from pivotd.plc.client import PlcClientError

    try:
        report = asyncio.run(_read(host, port, context, args.timeout))
    except PlcClientError as exc:
        hint = "" if use_tls else f" (is the daemon running? is {host} in plc.allow?)"
        print(f"pivotd status: cannot read the daemon's PLC port {host}:{port}: {exc}{hint}",
              file=sys.stderr)
        return 1
    last, good, why = read_history(config.state_dir)
    tools = {}
    for tool in sorted(set(config.tools) | set(last)):
        tools[str(tool)] = {"last": last.get(tool), "last_good": good.get(tool)}
    report["history"] = {"state_dir": str(config.state_dir), "error": why, "tools": tools}
    if args.json:
        print(json.dumps(report, indent=2, default=str))
        return 0
    _print(report)
    return 0


def _print(r: dict[str, Any]) -> None:
    tls = " (Modbus/TCP Security)" if r["tls"] else ""
    print(f"pivotd at {r['address']}{tls}, register map version {r['map_version']}")
    print(f"  state:    {r['state_name']} ({r['state']})")
    print(f"  error:    {r['error_code']} - {r['error']}")
    print(f"  progress: {r['progress_percent']} %, pose {r['pose_index']}, job "
          f"{r['active_job']}, tool {r['active_tool']}")
    d = r["devices"]
    devices = ", ".join(f"{name} {'ok' if d[key] else 'NOT ok'}" for key, name in
                        (("robot_ok", "robot"), ("camera_x_ok", "camera x"),
                         ("camera_y_ok", "camera y")))
    print(f"  devices:  {devices}{', simulated cell' if d['simulated'] else ''}")
    print(f"  status:   0x{r['status_bits']:04x} {', '.join(r['status_bit_names']) or '-'}")
    res = r["result"]
    if res["seq"] or res["time"]:
        verdict = "ok" if res["code"] == 0 else f"failed {res['code']} ({res['error']})"
        print(f"  result:   tool {res['tool_id']}, job {res['job_id']}, seq {res['seq']}: "
              f"{verdict}, TCP {_mm(res['tcp_mm'])}, u95 {_mm(res['tcp_u95_mm'])}, "
              f"{_when(res['time'])}")
    else:
        print("  result:   none")
    lg = r["last_good"]
    if lg:
        print(f"  last good: tool {lg['tool_id']}, seq {lg['seq']}: TCP {_mm(lg['tcp_mm'])}, "
              f"u95 {_mm(lg['tcp_u95_mm'])}, {_when(lg['time'])}")
    else:
        print("  last good: none")
    h = r["history"]
    if h["error"]:
        print(f"  history:  not readable ({h['error']})")
        return
    print(f"  per tool (history in {h['state_dir']}):")
    for tool, entry in h["tools"].items():
        last, good = entry["last"], entry["last_good"]
        if last is None:
            print(f"    tool {tool}: no result yet")
            continue
        verdict = "ok" if last.get("code") == 0 else f"failed {last.get('code')}"
        text = f"    tool {tool}: last {last.get('job', last.get('job_id'))} {verdict} " \
               f"{_when(last.get('time'))}"
        if good is not None:
            text += f"; last good TCP {_mm(good.get('tcp_mm'))}, u95 " \
                    f"{_mm(good.get('tcp_u95_mm'))}, {_when(good.get('time'))}"
        else:
            text += "; no good result"
        print(text)
