"""`pivotd run` as a subprocess: READY=1 on our NOTIFY_SOCKET, the PLC registers, a job over
Modbus, the report folder, SIGTERM -> exit 0 within 15 s, kill -9 + restart, SIGHUP reload.

The jobs here are the fake ones of tests/daemon_service/fake_jobs.py (real drivers: the
in-process simulated cell of config/scenes/fast.yaml); test_run_real_jobs.py runs the real
calibration.
"""

from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from tests.daemon_service.daemon_proc import FAST_SCENE, REPO, Daemon

pytestmark = pytest.mark.slow

IDLE, EXECUTE, COMPLETE, ABORTED, STOPPED = 4, 6, 17, 9, 2
RESET, START = 1, 2
B_SIMULATED, B_ROBOT_OK, B_CAM_X_OK, B_CAM_Y_OK, B_RESULT_VALID = 5, 6, 7, 8, 9


@pytest.fixture
def daemons(tmp_path: Path):
    started: list[Daemon] = []

    def start(**kwargs) -> Daemon:
        d = Daemon(tmp_path, **kwargs)
        started.append(d)
        return d

    yield start
    for d in started:
        d.close()


def _run_job(d: Daemon, seq: int, job: int, tool: int, end: int = COMPLETE) -> None:
    d.command(START, seq, job, tool)
    assert d.wait_state(end, ABORTED, timeout=30) == end, d.log()


def test_ready_job_report_and_sigterm(daemons, tmp_path: Path) -> None:
    d = daemons(watchdog_usec=600_000)
    d.wait_ready()
    ready = next(m for m in d.messages if "READY=1" in m)
    assert f"STATUS=Stopped; PLC 127.0.0.1:{d.port}" in ready
    assert d.read(0) == [3]  # MAP_VERSION
    assert d.floats(14, 1) == [123456.0]
    assert d.read(2) == [STOPPED]
    d.wait_message("WATCHDOG=1", timeout=3)
    bits = d.read(3)[0]
    for b in (B_SIMULATED, B_ROBOT_OK, B_CAM_X_OK, B_CAM_Y_OK):
        assert bits >> b & 1, f"status bit {b} not set in {bits:#x}"
    assert not bits >> B_RESULT_VALID & 1
    assert d.read(32, 4) == [0, 0, 0, 0]  # no result yet: zeros and NaN floats
    assert all(math.isnan(v) for v in d.floats(36, 3))

    d.command(RESET, 1)
    d.wait_state(IDLE)
    _run_job(d, 2, 1, 1)
    assert d.read(32, 4) == [2, 0, 1, 1]  # RESULT_SEQ, RESULT_CODE, RESULT_TOOL, RESULT_JOB
    tcp = d.floats(36, 3)
    assert tcp == pytest.approx([0.1, 0.01, -120.5], abs=1e-5)
    assert d.floats(48, 2) == pytest.approx([0.0011, 0.0021], abs=1e-7)
    assert d.read(5) == [2]  # DONE_SEQ
    assert d.read(3)[0] >> B_RESULT_VALID & 1

    history = (tmp_path / "state" / "results.jsonl").read_text().splitlines()
    assert len(history) == 1 and json.loads(history[0])["tcp_mm"] == pytest.approx(tcp, abs=1e-5)
    reports = list((tmp_path / "state" / "reports").iterdir())
    assert len(reports) == 1 and reports[0].name.endswith("-pivot-calibration-tool1")
    files = sorted(p.name for p in reports[0].iterdir())
    assert files == ["index.html", "pose01_x.png", "pose01_y.png", "residuals.png",
                     "summary.json"]
    summary = json.loads((reports[0] / "summary.json").read_text())
    assert summary["seq"] == 2 and summary["code"] == 0
    # the journal's one final line of the job: its result and where the report is
    final = [line for line in d.log().splitlines() if "(seq 2) ok:" in line]
    assert final == ["<6>pivotd.service: job pivot-calibration tool 1 (seq 2) ok: TCP (0.1000, "
                     "0.0100, -120.5000) mm, u95 n/a, RMS 1.10 um, max 2.10 um, 4 poses, "
                     f"{summary['duration_s']:.1f} s; report {reports[0]}"]

    rc, took = d.terminate()
    assert rc == 0, d.log()
    assert took < 15.0
    assert d.wait_message("STOPPING=1", 2).startswith("STOPPING=1")


def test_kill_9_then_restart_keeps_history_and_serves_the_last_result(daemons,
                                                                       tmp_path: Path) -> None:
    d = daemons(env={"PIVOTD_FAKE_JOB4_S": "60"})
    d.wait_ready()
    d.command(RESET, 1)
    d.wait_state(IDLE)
    _run_job(d, 2, 1, 1)
    d.command(RESET, 3)
    d.wait_state(IDLE)
    d.command(START, 4, 4, 1)  # a long job
    d.wait_state(EXECUTE)
    assert not any("WATCHDOG=1" in m for m in d.messages)  # no WATCHDOG_USEC: no pings
    d.kill()
    history = tmp_path / "state" / "results.jsonl"
    intact = history.read_bytes()
    with open(history, "ab") as f:  # as if the kill had hit in the middle of an append
        f.write(b'{"seq":4,"code":0,"job_id":4,"tool_id":1,"tcp_m')

    d2 = daemons()
    d2.wait_ready()
    assert d2.read(2) == [STOPPED]
    assert d2.read(32, 4) == [2, 0, 1, 1]
    assert d2.floats(36, 3) == pytest.approx([0.1, 0.01, -120.5], abs=1e-5)
    assert d2.read(3)[0] >> B_RESULT_VALID & 1
    assert history.read_bytes() == intact
    assert "torn last line" in d2.log()
    # the repaired history takes new records
    d2.command(RESET, 10)
    d2.wait_state(IDLE)
    _run_job(d2, 11, 2, 1)
    lines = [json.loads(line) for line in history.read_text().splitlines()]
    assert [(r["seq"], r["job_id"]) for r in lines] == [(2, 1), (11, 2)]
    assert d2.terminate()[0] == 0


def _config_file(tmp_path: Path, tools: dict) -> Path:
    data = yaml.safe_load((REPO / "config" / "pivotd.yaml").read_text())
    data["sim"]["scene"] = str(FAST_SCENE)
    data["tools"] = tools
    path = tmp_path / "pivotd.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_sighup_reload_and_sigterm_during_a_job(daemons, tmp_path: Path) -> None:
    tool1 = {"name": "a", "nominal_tcp_mm": [0, 0, -120], "tip_radius_mm": 0.5}
    cfg = _config_file(tmp_path, {1: tool1})
    d = daemons(config=cfg, env={"PIVOTD_FAKE_JOB1_S": "60"})
    d.wait_ready()
    assert d.write(20, [2]).exception_code == 3  # tool 2 is not in the table

    cfg2 = _config_file(tmp_path, {1: tool1, 2: {**tool1, "nominal_tcp_mm": [0, 0, -90]}})
    assert cfg2 == cfg
    d.signal(signal.SIGHUP)
    d.wait_message("RELOADING=1", 10)
    d.wait_message("READY=1", 10)
    assert not d.write(20, [2]).isError()
    d.command(RESET, 1)
    d.wait_state(IDLE)
    _run_job(d, 2, 2, 2)  # fake job 2 is quick
    assert d.floats(36, 3) == pytest.approx([0.2, 0.02, -90.5], abs=1e-5)

    cfg.write_text("tools: [broken\n")
    d.signal(signal.SIGHUP)
    d.wait_message("READY=1", 10)
    assert "reload failed, keeping the running config" in d.log()
    assert not d.write(20, [2]).isError()

    _config_file(tmp_path, {1: tool1})
    d.command(RESET, 3)
    d.wait_state(IDLE)
    d.command(START, 4, 1, 1)
    d.wait_state(EXECUTE)
    d.signal(signal.SIGHUP)
    deadline = time.monotonic() + 5
    while "reload refused in EXECUTE" not in d.log() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert "reload refused in EXECUTE" in d.log()
    assert d.read(2) == [EXECUTE]
    # SIGTERM during a job: the job is stopped, no result for it, exit 0 in time
    rc, took = d.terminate()
    assert rc == 0, d.log()
    assert took < 15.0
    records = [json.loads(line) for line in
               (tmp_path / "state" / "results.jsonl").read_text().splitlines()]
    assert [r["seq"] for r in records] == [2]


def test_bad_config_exits_2_and_busy_port_exits_1(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "pivotd", "run", "--set", "plc.port=-1"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "pivotd run: plc.port: -1 is below the minimum 0"]

    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    port = busy.getsockname()[1]
    try:
        proc = subprocess.run(
            cmd[:4] + ["--set", f"plc.port={port}", "--set", f"sim.scene={FAST_SCENE}",
                       "--set", f"state_dir={tmp_path / 'st'}"],
            cwd=REPO, capture_output=True, text=True, timeout=60)
    finally:
        busy.close()
    assert proc.returncode == 1, proc.stderr
    assert (f"start failed (error 604): plc.port: 127.0.0.1:{port} is already in use by "
            "another program") in proc.stderr


def test_sigterm_while_a_device_is_still_connecting(daemons, tmp_path: Path) -> None:
    # a "controller" that accepts the TCP connection and never answers a request
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen()
    port = silent.getsockname()[1]
    try:
        d = daemons(extra=["--set", f"robot={{driver: modbus-tcp, host: 127.0.0.1, port: {port},"
                                    " timeout_s: 30}"])
        d.wait_message("STATUS=connecting devices", 30)
        time.sleep(0.5)
        rc, took = d.terminate()
    finally:
        silent.close()
    assert rc == 0, d.log()
    assert took < 5.0
    assert "stop requested during start-up" in d.log()
    assert not any("READY=1" in m for m in d.messages)
