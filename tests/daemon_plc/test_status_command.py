"""`pivotd status [--json]` against a core + PLC server running in another thread (plain and
Modbus/TCP Security), with a results history in the state dir."""

from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from pivotd.cli import main
from pivotd.commands.status import error_meaning
from pivotd.daemon.core import DaemonCore
from pivotd.plc import tls
from pivotd.plc.server import PlcServer, TlsListener

from .plc_support import FakeStore, JobFactory

RECORDS = [
    {"seq": 3, "code": 0, "job_id": 1, "job": "pivot-calibration", "tool_id": 1,
     "tcp_mm": [0.5, -0.25, -120.0], "pivot_mm": [1, 2, 3], "rms_mm": 0.001, "max_mm": 0.002,
     "poses_used": 9, "time": 1_765_000_000, "tcp_sigma_mm": [0.001, 0.001, 0.002],
     "tcp_u95_mm": 0.004},
    {"seq": 4, "code": 403, "job_id": 1, "job": "pivot-calibration", "tool_id": 1,
     "tcp_mm": None, "pivot_mm": None, "rms_mm": None, "max_mm": None, "poses_used": 0,
     "time": 1_765_000_100},
]


class Daemon:
    """A core + server on their own event loop thread."""

    def __init__(self, pki: dict[str, Path] | None = None) -> None:
        self.loop = asyncio.new_event_loop()
        self.ready = threading.Event()
        self.pki = pki
        self.server: PlcServer | None = None
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)

    def start(self) -> Daemon:
        self.thread.start()
        asyncio.run_coroutine_threadsafe(self._start(), self.loop).result(10)
        return self

    async def _start(self) -> None:
        self.core = DaemonCore(JobFactory(), tool_ids=[1, 2], result_store=FakeStore(RECORDS),
                               simulated=True, camera_x_ok=lambda: False)
        await self.core.start()
        listener = None
        if self.pki is not None:
            ctx = tls.server_context(self.pki["server"], self.pki["server_key"],
                                     self.pki["ca"])
            listener = TlsListener(ctx, "127.0.0.1", 0, tls.rights_from_names(
                tls.DEFAULT_ROLES))
        self.server = PlcServer(self.core, port=0, tls=listener)
        await self.server.start()

    def stop(self) -> None:
        async def _stop() -> None:
            assert self.server is not None
            await self.server.stop()
            await self.core.shutdown()

        asyncio.run_coroutine_threadsafe(_stop(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


@pytest.fixture
def state_dir(tmp_path: Path) -> Path:
    d = tmp_path / "state"
    d.mkdir()
    lines = [json.dumps(r) for r in RECORDS] + ['{"torn": ']
    (d / "results.jsonl").write_text("\n".join(lines))
    return d


@pytest.fixture
def daemon() -> Iterator[Daemon]:
    d = Daemon().start()
    yield d
    d.stop()


TOOL_2 = "tools.2={name: spare, nominal_tcp_mm: [0, 0, -150], tip_radius_mm: 0.5}"


def status(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, Any, str]:
    rc = main(["status", "--set", TOOL_2, *args])
    out, err = capsys.readouterr()
    return rc, out, err


def test_status_json(daemon: Daemon, state_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert daemon.server is not None
    rc, out, _ = status(capsys, "--port", str(daemon.server.port), "--set",
                        f"state_dir={state_dir}", "--json")
    assert rc == 0
    r = json.loads(out)
    assert (r["state"], r["state_name"], r["map_version"]) == (2, "Stopped", 3)
    assert r["error_code"] == 0 and r["error"] == "no error"
    assert r["devices"] == {"robot_ok": True, "camera_x_ok": False, "camera_y_ok": True,
                            "simulated": True}
    assert r["result"]["seq"] == 4 and r["result"]["code"] == 403
    assert "quality gate" in r["result"]["error"]
    assert r["result"]["tcp_mm"] == [None, None, None]
    assert r["last_good"]["seq"] == 3 and r["last_good"]["tcp_mm"][2] == -120.0
    assert abs(r["last_good"]["tcp_u95_mm"] - 0.004) < 1e-6
    tools = r["history"]["tools"]
    assert tools["1"]["last"]["seq"] == 4 and tools["1"]["last_good"]["seq"] == 3
    assert tools["2"] == {"last": None, "last_good": None}


def test_status_text_and_error_meaning(daemon: Daemon, state_dir: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    assert daemon.server is not None
    daemon.loop.call_soon_threadsafe(daemon.core.image.set_u16, 6, 602)
    rc, out, _ = status(capsys, "--port", str(daemon.server.port), "--set",
                        f"state_dir={state_dir}")
    assert rc == 0
    assert "state:    Stopped (2)" in out
    assert "error:    602 - command not allowed" in out
    assert "camera x NOT ok" in out
    assert "last good: tool 1, seq 3: TCP (0.5000, -0.2500, -120.0000) mm" in out
    assert "tool 2: no result yet" in out
    assert error_meaning(601).startswith("plc watchdog expired")
    assert error_meaning(999) == "unknown code"


def test_status_when_the_daemon_is_not_running(capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc, _, err = status(capsys, "--port", str(port), "--timeout", "0.5")
    assert rc == 1
    assert err.startswith(f"pivotd status: cannot read the daemon's PLC port 127.0.0.1:{port}")
    assert "is the daemon running?" in err


def test_status_over_tls_with_a_monitor_certificate(tmp_path: Path, state_dir: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    files = tls.make_certs(tmp_path / "pki")
    pki = {"server": files["server"].cert, "server_key": files["server"].key,
           "ca": files["ca"].cert}
    d = Daemon(pki).start()
    try:
        assert d.server is not None
        rc, out, _ = status(capsys, "--tls", "--port", str(d.server.tls_port), "--cert",
                            str(files["monitor"].cert), "--key", str(files["monitor"].key),
                            "--ca", str(files["ca"].cert), "--set", f"state_dir={state_dir}",
                            "--json")
        assert rc == 0
        r = json.loads(out)
        assert r["tls"] is True and r["state"] == 2 and r["last_good"]["seq"] == 3
        rc, _, err = status(capsys, "--tls", "--port", str(d.server.tls_port))
        assert rc == 2 and "--cert and --key" in err
    finally:
        d.stop()
