"""`pivotd job start|reset|stop|clear|abort` against a core + PLC server in another thread:
the handshake of a PLC, plain and over Modbus/TCP Security with an operator certificate."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from pivotd.cli import main
from pivotd.errors import RobotTimeout
from pivotd.plc import tls

from .plc_support import PIVOT_MM, TCP_MM, JobFactory
from .test_status_command import TOOL_2, Daemon


def job(capsys: pytest.CaptureFixture[str], daemon: Daemon, *args: str,
        port: int | None = None) -> tuple[int, str, str]:
    assert daemon.server is not None
    rc = main(["job", *args, "--set", TOOL_2, "--port", str(port or daemon.server.port)])
    out, err = capsys.readouterr()
    return rc, out, err


def state_of(daemon: Daemon) -> int:
    return int(daemon.core.state)


def test_start_waits_for_the_result_and_prints_it(capsys: pytest.CaptureFixture[str]) -> None:
    daemon = Daemon().start()  # a fresh daemon is Stopped: start resets it first
    try:
        rc, out, err = job(capsys, daemon, "start", "--job", "1", "--tool", "1")
        assert rc == 0, err
        lines = out.strip().splitlines()
        assert lines[0].startswith("Start job 1 tool 1 (CMD_SEQ ")
        assert any("Execute" in line and "pose 2" in line for line in lines)
        assert lines[-1].startswith(
            "job 1 tool 1 (seq 2) ok: TCP (1.5000, -2.2500, 180.1250) mm, u95 ")
        assert lines[-1].endswith("4 poses; state Complete")
        assert [j.tool_id for j in daemon.factory.jobs] == [1]
        # by name, for tool 2, from Complete (Reset first), as JSON
        rc, out, _ = job(capsys, daemon, "start", "--job", "verify", "--tool", "2", "--json")
        assert rc == 0
        answer = json.loads(out)
        assert (answer["ok"], answer["job_id"], answer["tool_id"]) == (True, 2, 2)
        assert answer["result"]["tcp_mm"] == list(TCP_MM)
        assert answer["result"]["pivot_mm"] == list(PIVOT_MM)
        assert answer["state_name"] == "Complete"
        rc, out, _ = job(capsys, daemon, "reset")
        assert (rc, out.strip(), state_of(daemon)) == (0, "reset: state Idle", 4)
    finally:
        daemon.stop()


def test_a_failed_job_then_clear_and_reset(capsys: pytest.CaptureFixture[str]) -> None:
    daemon = Daemon(factory=JobFactory(error=RobotTimeout("move 2 not in position"))).start()
    try:
        rc, out, _ = job(capsys, daemon, "start", "--job", "pivot-calibration", "--tool", "1")
        assert rc == 1
        assert out.strip().splitlines()[-1].startswith(
            "job 1 tool 1 (seq 2) FAILED with error 202: ")
        assert "state Aborted" in out
        # Start in Aborted: refused, with what to do
        rc, _, err = job(capsys, daemon, "start", "--job", "1", "--tool", "1")
        assert rc == 1
        assert err.startswith("pivotd job start: the daemon refused it in state Aborted "
                              "(error 202: ")
        assert err.strip().endswith("needs `pivotd job clear` first")
        rc, out, _ = job(capsys, daemon, "clear")
        assert (rc, out.strip(), state_of(daemon)) == (0, "clear: state Stopped", 2)
        rc, out, _ = job(capsys, daemon, "reset", "--json")
        assert rc == 0 and json.loads(out)["state_name"] == "Idle"
    finally:
        daemon.stop()


def test_no_wait_stop_and_abort(capsys: pytest.CaptureFixture[str]) -> None:
    daemon = Daemon(factory=JobFactory(step_s=2.0)).start()
    try:
        rc, out, _ = job(capsys, daemon, "start", "--job", "1", "--tool", "1", "--no-wait",
                         "--json")
        answer: dict[str, Any] = json.loads(out)
        assert rc == 0 and answer["seq"] == 2 and answer["state_name"] in ("Starting", "Execute")
        import time

        deadline = time.monotonic() + 10
        while state_of(daemon) != 6:  # Execute: the job runs (2 s per pose)
            assert time.monotonic() < deadline
            time.sleep(0.02)
        rc, out, _ = job(capsys, daemon, "stop")
        assert (rc, out.strip(), state_of(daemon)) == (0, "stop: state Stopped", 2)
        assert daemon.factory.jobs[-1].cancelled
        rc, out, _ = job(capsys, daemon, "abort")
        assert (rc, out.strip()) == (0, "abort: state Aborted")
    finally:
        daemon.stop()


def test_bad_arguments_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["job", "start", "--tool", "1"]) == 2
    assert capsys.readouterr().err.strip() == (
        "pivotd job: start: give --job N (or its name) and --tool ID")
    assert main(["job", "start", "--job", "pivot", "--tool", "1"]) == 2
    assert capsys.readouterr().err.strip() == (
        "pivotd job: --job pivot: not a job (known: 1 pivot-calibration, 2 verify, "
        "3 camera-to-robot-calibration, 4 repeatability, 5 verify-health)")
    assert main(["job", "reset", "--tool", "1"]) == 2
    assert "--tool: only with start" in capsys.readouterr().err


def test_job_over_tls_needs_an_operator(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    files = tls.make_certs(tmp_path / "pki")
    pki = {"server": files["server"].cert, "server_key": files["server"].key,
           "ca": files["ca"].cert}
    daemon = Daemon(pki).start()
    try:
        assert daemon.server is not None
        port = daemon.server.tls_port

        def with_cert(role: str, *args: str) -> tuple[int, str, str]:
            return job(capsys, daemon, *args, "--tls", "--cert", str(files[role].cert),
                       "--key", str(files[role].key), "--ca", str(files["ca"].cert), port=port)

        rc, out, err = with_cert("operator", "start", "--job", "1", "--tool", "1")
        assert rc == 0, err
        assert out.strip().splitlines()[-1].startswith("job 1 tool 1 (seq 2) ok: TCP (1.5000")
        rc, _, err = with_cert("monitor", "reset")
        assert rc == 1 and state_of(daemon) == 17  # refused: Complete stays
        assert err.startswith(f"pivotd job reset: daemon at 127.0.0.1:{port}: ")
        assert "Modbus exception 01" in err
    finally:
        daemon.stop()
