"""`pivotd status [--json]`: the running daemon's state, read over its PLC port.

    pivotd status [--config FILE] [--host H] [--port P] [--json]
    pivotd status --tls --cert monitor.pem --key monitor.key [--ca ca.pem]
    pivotd status --opcua [--url opc.tcp://H:4840/pivotd] [--user NAME] [--cert C --key K]

Reads, as a PLC does (pivotd.plc.client, reads only, so a ``monitor`` certificate suffices on
the Modbus/TCP Security port): the status block (state, error code and its meaning from
pivotd.errors, progress, pose, job, tool, device bits), the result block and the last-good
block. Each tool's last result and last good result come from the results history in the
config's ``state_dir`` when this user can read it (the PLC registers show one tool at a time,
and selecting another would change what the PLC sees). Host and port default to the config's
``plc`` section (a wildcard bind address is reached on loopback); with only a TLS listener,
``--tls`` is implied. With ``--opcua`` the same fields are read over the daemon's OPC UA
server (pivotd.opcua.reader; URL from the config's ``opcua`` section): anonymously, or as
``--user`` with the password in ``$PIVOTD_OPCUA_PASSWORD``; ``--cert``/``--key`` (a client
application certificate in the server's trust list) use Basic256Sha256 SignAndEncrypt.
Exit 0; 1 when the daemon cannot be reached; 2 for bad arguments.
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
    from pivotd.commands import plcport

    plcport.add_arguments(parser, role="monitor")
    parser.add_argument("--opcua", action="store_true",
                        help="read over the OPC UA server instead of the PLC port")
    parser.add_argument("--url", default=None, metavar="URL",
                        help="OPC UA endpoint (default: from the config's opcua section)")
    parser.add_argument("--user", default=None, metavar="NAME",
                        help="OPC UA user (password in $PIVOTD_OPCUA_PASSWORD)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def error_meaning(code: int) -> str:
    """The one-line meaning of an error code (pivotd.errors' table, as the status page and
    MQTT show it); an unknown code names its family."""
    from pivotd.web.errortable import error_table

    if code == 0:
        return "no error"
    known = error_table().get(code)
    if known is not None:
        return known[1]
    family = {1: "configuration", 2: "robot", 3: "camera", 4: "calibration", 5: "safety",
              6: "protocol", 7: "observability"}.get(code // 100)
    return f"unknown code ({family} error)" if family else "unknown code"


def job_message(code: int, tool: int, history: dict[int, dict[str, Any]],
                seq: int | None = None) -> str | None:
    """The failed job's own message (what exactly went wrong) from the results history: the
    shown tool's last record when it carries this code (and this ``seq`` if given)."""
    record = history.get(tool)
    if code and record is not None and record.get("code") == code and (
            seq is None or record.get("seq") == seq):
        return str(record.get("message") or "") or None
    return None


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
        health = await client.read_health()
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
        "health": health.as_dict() if health.present else None,
    }


def run(args: argparse.Namespace) -> int:
    from pivotd.commands import plcport
    from pivotd.config import default_config_path, load_config

    config = load_config(args.config or default_config_path(), args.overrides)
    if args.opcua:
        return _run_opcua(args, config)
    point = plcport.endpoint(args, config, role="monitor")
    from pivotd.plc.client import PlcClientError

    try:
        report = asyncio.run(_read(point.host, point.port, point.tls, args.timeout))
    except PlcClientError as exc:
        print(f"pivotd status: cannot read the daemon's PLC port {point.address}: {exc}"
              f"{plcport.unreachable_hint(point)}", file=sys.stderr)
        return 1
    return _report(args, config, report)


def _run_opcua(args: argparse.Namespace, config: Any) -> int:
    import os

    from pivotd.errors import CliError
    from pivotd.opcua.config import endpoint_url
    from pivotd.opcua.reader import OpcuaReadError, read

    opcua = config.opcua
    url = args.url
    if url is None:
        if opcua is None:
            raise CliError("--opcua: the config's opcua section is null (no OPC UA server); "
                           "give --url")
        host = {"0.0.0.0": "127.0.0.1", "::": "::1", "": "127.0.0.1"}.get(opcua.host,
                                                                          opcua.host)
        if opcua.port == 0:
            raise CliError("opcua.port is 0 (a free port): give the endpoint with --url")
        url = endpoint_url(host, opcua.port)
    server_cert = None
    if opcua is not None and opcua.certificate is not None:
        cert = opcua.certificate
        server_cert = cert if cert.is_absolute() else config.config_dir / cert
    try:
        report = asyncio.run(read(url, user=args.user,
                                  password=os.environ.get("PIVOTD_OPCUA_PASSWORD"),
                                  certificate=args.cert, private_key=args.key,
                                  server_certificate=server_cert, timeout=args.timeout))
    except OpcuaReadError as exc:
        print(f"pivotd status: cannot read the daemon's OPC UA server {url}: {exc} (is the "
              "daemon running with opcua on?)", file=sys.stderr)
        return 1
    report["error"] = error_meaning(report["error_code"])
    code = report["result"].get("code")
    report["result"]["error"] = error_meaning(code) if code else None
    return _report(args, config, report)


def _report(args: argparse.Namespace, config: Any, report: dict[str, Any]) -> int:
    last, good, why = read_history(config.state_dir)
    tools = {}
    for tool in sorted(set(config.tools) | set(last)):
        tools[str(tool)] = {"last": last.get(tool), "last_good": good.get(tool)}
    report["history"] = {"state_dir": str(config.state_dir), "error": why, "tools": tools}
    report["error_message"] = job_message(report["error_code"], report["active_tool"], last)
    res = report["result"]
    res["message"] = job_message(res["code"], res["tool_id"], last, res["seq"])
    if args.json:
        print(json.dumps(report, indent=2, default=str))
        return 0
    _print(report)
    return 0


def _print(r: dict[str, Any]) -> None:
    tls = " (Modbus/TCP Security)" if r["tls"] else ""
    if r.get("transport") == "opcua":
        tls = " (OPC UA, SignAndEncrypt)" if r["tls"] else " (OPC UA)"
    print(f"pivotd at {r['address']}{tls}, register map version {r['map_version']}")
    print(f"  state:    {r['state_name']} ({r['state']})")
    print(f"  error:    {r['error_code']} - {r['error']}")
    if r.get("error_message"):
        print(f"            {r['error_message']}")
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
        why = res["message"] or res["error"]
        verdict = "ok" if res["code"] == 0 else f"failed {res['code']} ({why})"
        print(f"  result:   tool {res['tool_id']}, job {res['job_id']}, seq {res['seq']}: "
              f"{verdict}, TCP {_mm(res['tcp_mm'])}, u95 {_mm(res['tcp_u95_mm'])}, "
              f"{_when(res['time'])}")
    else:
        print("  result:   none")
    th = r.get("health")
    if th:
        verdict = ("OUT OF SPECIFICATION (420)" if th["code"] else "in specification or no "
                   "limits")
        print(f"  tool health: {verdict}; tip radius {_mm([th['tip_radius_mm']])}, "
              f"out-of-roundness {_mm([th['roundness_mm']])}, ball offset "
              f"{_mm([th['ball_offset_mm']])}, stem angle {th['stem_angle_deg']:.4f} deg")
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
