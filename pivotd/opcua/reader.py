"""Reading the daemon's status over OPC UA (``pivotd status --opcua``): the same fields the
Modbus reading gives (pivotd.commands.status), from the node table's variables, by
NodeId, in one Read request."""

from __future__ import annotations

import datetime as dt
import math
from pathlib import Path
from typing import Any

from pivotd.opcua import model
from pivotd.opcua.objects import LAST_GOOD_FIELDS, RESULT_FIELDS
from pivotd.plc import registers as reg

_STATUS = ("State", "StateName", "StatusBits", "ErrorCode", "AckSeq", "DoneSeq", "Progress",
           "PoseIndex", "ActiveJob", "ActiveTool", "HeartbeatOut")
_HEALTH = ("RobotOk", "CameraXOk", "CameraYOk", "Simulated")


class OpcuaReadError(Exception):
    """The daemon's OPC UA server could not be read (not running, refused, timeout)."""


def _plain(value: Any) -> Any:
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dt.datetime):
        return int(value.timestamp()) if value.year > 1601 else 0
    return value


def _block(values: dict[str, Any], fields: tuple[str, ...] | None = None) -> dict[str, Any]:
    """A result / last-good dict with the record keys of the register map."""
    out: dict[str, Any] = {}
    for name, key, index, *_ in RESULT_FIELDS:
        if fields is not None and name not in fields or name not in values:
            continue
        value = _plain(values[name])
        if index < 0:
            out[key] = value
        else:
            out.setdefault(key, [None, None, None])[index] = value
    return out


async def read(url: str, *, user: str | None = None, password: str | None = None,
               certificate: Path | None = None, private_key: Path | None = None,
               server_certificate: Path | None = None, timeout: float = 3.0
               ) -> dict[str, Any]:
    """The status report (the keys of ``pivotd status --json``'s Modbus reading). Anonymous
    or a user name and password; with ``certificate``/``private_key`` (a trusted client
    application certificate) over Basic256Sha256 SignAndEncrypt."""
    from asyncua import Client, ua
    from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

    client = Client(url, timeout=timeout)
    if certificate is not None and private_key is not None:
        await client.set_security(SecurityPolicyBasic256Sha256, str(certificate),
                                  str(private_key), server_certificate=str(server_certificate)
                                  if server_certificate else None,
                                  mode=ua.MessageSecurityMode.SignAndEncrypt)
    if user is not None:
        client.set_user(user)
        client.set_password(password or "")
    paths = [f"Pivotd.{n}" for n in _STATUS] + [f"Pivotd.Health.{n}" for n in _HEALTH] \
        + [f"Pivotd.Result.{name}" for name, *_ in RESULT_FIELDS]
    try:
        async with client:
            nodes = [client.get_node(ua.NodeId(p, model.PIVOTD)) for p in paths]
            values = dict(zip(paths, await client.read_values(nodes), strict=True))
            tool = int(values["Pivotd.Result.ToolId"] or values["Pivotd.ActiveTool"] or 0)
            last_good: dict[str, Any] = {}
            if tool:
                names = [f"Pivotd.Tools.Tool{tool}.LastGood.{n}" for n in LAST_GOOD_FIELDS]
                try:
                    got = await client.read_values(
                        [client.get_node(ua.NodeId(p, model.PIVOTD)) for p in names])
                    last_good = {n: v for n, v in zip(LAST_GOOD_FIELDS, got, strict=True)}
                except ua.UaStatusCodeError:  # a tool no longer in the table
                    last_good = {}
    except (OSError, TimeoutError, ua.UaError, ConnectionError) as exc:
        raise OpcuaReadError(str(exc) or type(exc).__name__) from exc
    status = {name: values[f"Pivotd.{name}"] for name in _STATUS}
    bits = int(status["StatusBits"])
    result = _block({name: values[f"Pivotd.Result.{name}"] for name, *_ in RESULT_FIELDS})
    good = _block(last_good, LAST_GOOD_FIELDS) if last_good.get("Seq") else None
    if good is not None:
        good["tool_id"] = tool
    return {
        "address": url, "tls": certificate is not None, "transport": "opcua",
        "map_version": reg.MAP_VERSION_VALUE, "heartbeat": status["HeartbeatOut"],
        "state": status["State"], "state_name": status["StateName"],
        "error_code": status["ErrorCode"], "progress_percent": status["Progress"],
        "pose_index": status["PoseIndex"], "active_job": status["ActiveJob"],
        "active_tool": status["ActiveTool"], "ack_seq": status["AckSeq"],
        "done_seq": status["DoneSeq"], "status_bits": bits,
        "status_bit_names": [name for bit, name, _ in reg.STATUS_BIT_TABLE if bits >> bit & 1],
        "devices": {"robot_ok": values["Pivotd.Health.RobotOk"],
                    "camera_x_ok": values["Pivotd.Health.CameraXOk"],
                    "camera_y_ok": values["Pivotd.Health.CameraYOk"],
                    "simulated": values["Pivotd.Health.Simulated"]},
        "result": result, "last_good": good,
    }
