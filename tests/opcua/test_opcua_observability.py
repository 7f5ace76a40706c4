"""OPC UA on the status page's JSON and /metrics (sessions, calls by status), and
`pivotd status --opcua` reading the same fields as the Modbus reading."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path

import pytest

from pivotd.cli import main
from pivotd.daemon.packml import State
from pivotd.web.hub import StatusHub
from pivotd.web.metrics import Metrics
from tests.daemon_plc.plc_support import TCP_MM, JobFactory, run
from tests.opcua.opcua_support import ESM, MSM, both, call, status_of, u16

pytestmark = pytest.mark.slow


def _metric(text: str, name: str) -> float:
    for line in text.splitlines():
        if line.startswith(name + " ") or line.startswith(name + "{") and " " in line:
            head, value = line.rsplit(" ", 1)
            if head == name:
                return float(value)
    raise AssertionError(f"{name} not in /metrics")


def test_status_page_metrics_and_status_command(tmp_path: Path, capsys) -> None:
    async def body() -> None:
        async with both(factory=JobFactory(step_s=0.02)) as cell:
            hub = StatusHub(cell.core, None, [], report_dir=tmp_path)
            hub.opcua = cell.server
            metrics = Metrics(hub)
            async with cell.client("op") as op:
                await call(op, f"{MSM}.Reset")
                assert await status_of(op, f"{ESM}.Hold") == "BadInvalidState"
                await cell.core.wait_state(State.IDLE, timeout=5)
                await call(op, "Pivotd.StartJob", u16(1), u16(3))
                await cell.core.wait_state(State.COMPLETE, timeout=10)
                snapshot = hub.snapshot()["opcua"]
                assert snapshot["url"] == cell.url and snapshot["sessions"] == 1
                assert snapshot["calls"] == 3 and snapshot["refused_calls"] == 1
                text = metrics.generate().decode()
                assert _metric(text, "pivotd_opcua_sessions") == 1
                assert _metric(text, 'pivotd_opcua_calls_total{method="Reset",status="Good"}') \
                    == 1
                assert _metric(text, 'pivotd_opcua_calls_total{method="Hold",'
                                     'status="BadInvalidState"}') == 1
                assert _metric(text, 'pivotd_opcua_refused_total{what="monitored_items"}') == 0
            await asyncio.sleep(0.3)
            state_dir = f"state_dir={tmp_path / 'state'}"
            over_opcua = await asyncio.to_thread(
                main, ["status", "--opcua", "--url", cell.url, "--json", "--set", state_dir])
            opcua_out = json.loads(capsys.readouterr().out)
            over_modbus = await asyncio.to_thread(
                main, ["status", "--port", str(cell.plc.server.port), "--json", "--set",
                       state_dir])
            modbus_out = json.loads(capsys.readouterr().out)
            assert over_opcua == over_modbus == 0
            for key in ("state", "state_name", "error_code", "error", "progress_percent",
                        "pose_index", "active_job", "active_tool", "ack_seq", "done_seq",
                        "status_bits", "status_bit_names", "devices"):
                assert opcua_out[key] == modbus_out[key], key
            assert opcua_out["state_name"] == "Complete" and opcua_out["active_tool"] == 3
            for key in ("seq", "code", "tool_id", "job_id", "poses_used", "time"):
                assert opcua_out["result"][key] == modbus_out["result"][key], key
            assert opcua_out["result"]["tcp_mm"] == list(TCP_MM)  # full precision
            assert all(math.isclose(a, b, abs_tol=1e-4) for a, b in zip(
                opcua_out["result"]["tcp_mm"], modbus_out["result"]["tcp_mm"], strict=True))
            assert opcua_out["last_good"]["seq"] == modbus_out["last_good"]["seq"]
            assert opcua_out["last_good"]["tool_id"] == 3
            # the text form names the door
            assert await asyncio.to_thread(
                main, ["status", "--opcua", "--url", cell.url, "--set", state_dir]) == 0
            assert "(OPC UA)" in capsys.readouterr().out.splitlines()[0]
        # nothing listening: exit 1, one line
        assert await asyncio.to_thread(
            main, ["status", "--opcua", "--url", cell.url, "--timeout", "1"]) == 1
        assert "cannot read the daemon's OPC UA server" in capsys.readouterr().err

    run(body(), timeout=90)
