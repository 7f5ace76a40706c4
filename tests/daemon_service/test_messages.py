"""messages name the cause and the fix.

A refused PLC write is logged (INFO) with its reason; a command PackML does not allow says what
is allowed; a taken PLC port names host:port and says it is in use; a closed pipe ends any
command without a traceback.
"""

from __future__ import annotations

import logging
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from pivotd.daemon.core import DaemonCore
from pivotd.errors import PlcServerError
from pivotd.plc import registers as reg
from pivotd.preflight import check_listen_address
from tests.daemon_plc.plc_support import FakeStore, JobFactory, run

REPO = Path(__file__).resolve().parents[2]


def _core() -> DaemonCore:
    return DaemonCore(JobFactory(), tool_ids=[1, 2], result_store=FakeStore(), simulated=True)


def _refusals(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records
            if r.name == "pivotd.daemon.core" and "refused" in r.getMessage()]


@pytest.mark.parametrize(
    ("address", "values", "code", "reason"),
    [
        # Start of an unconfigured tool: which tool, what is configured
        (reg.CMD_CODE, [2, 7, 1, 5], 3,
         "TOOL_ID 5 is not configured (configured tools: 1, 2; add it under tools: in the "
         "config)"),
        (reg.CMD_CODE, [2, 7, 0, 1], 3,
         "Start (CMD_SEQ 7) of JOB 0 TOOL_ID 1: Start needs a job (known: 1 pivot-calibration, "
         "2 verify, 3 camera-to-robot-calibration, 4 repeatability, 5 verify-health) and a "
         "configured tool "
         "(configured tools: 1, 2)"),
        (reg.JOB, [9], 3, "JOB 9 is not a job (known: 1 pivot-calibration, 2 verify, "
         "3 camera-to-robot-calibration, 4 repeatability, 5 verify-health)"),
        (reg.CMD_CODE, [6], 3, "CMD_CODE 6 is not a command (valid: 1 Reset, 2 Start, 3 Stop, "
         "4 Hold, 5 Unhold, 8 Abort, 9 Clear)"),
        (0, [1], 2, "write to registers 0-0: only 16-20 are writable"),
    ],
)
def test_refused_plc_write_is_logged_with_its_reason(caplog, address, values, code,
                                                     reason) -> None:
    caplog.set_level(logging.INFO, logger="pivotd")
    core = _core()

    async def body() -> int:
        return await core.write_registers(address, values)

    assert run(body()) == code
    assert _refusals(caplog) == [f"PLC write refused with Modbus exception {code:02d}: {reason}"]
    assert [r.levelno for r in caplog.records if "refused" in r.getMessage()] == [logging.INFO]


def test_a_plc_retrying_in_a_loop_does_not_flood_the_journal(caplog) -> None:
    caplog.set_level(logging.INFO, logger="pivotd")
    core = _core()

    async def body() -> list[int]:
        return [await core.write_registers(reg.TOOL_ID, [9]) for _ in range(50)]

    assert run(body()) == [3] * 50
    assert len(_refusals(caplog)) == 1


def test_command_not_allowed_says_what_is_allowed(caplog) -> None:
    caplog.set_level(logging.INFO, logger="pivotd")
    core = _core()

    async def body() -> None:
        await core.start()
        try:
            core.command(2, 5, 1, 1)  # Start in Stopped
        finally:
            await core.shutdown()

    run(body())
    lines = [r.getMessage() for r in caplog.records if "rejected" in r.getMessage()]
    assert lines == ["PLC command START (seq 5) rejected in STOPPED: error 602 (allowed in this "
                     "state: Reset, Abort)"]


def test_taken_plc_port_names_host_port_and_says_in_use() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(PlcServerError) as info:
            check_listen_address("127.0.0.1", port)
    assert str(info.value) == (
        f"plc.port: 127.0.0.1:{port} is already in use by another program (another pivotd? "
        f"`ss -ltnp 'sport = :{port}'` shows which): stop it or set plc.port to a free port")
    check_listen_address("127.0.0.1", port)  # free again: no error


def test_plc_host_not_on_this_machine() -> None:
    with pytest.raises(PlcServerError) as info:
        check_listen_address("192.0.2.77", 5020)  # TEST-NET-1: never a local address
    assert str(info.value) == ("plc.host: 192.0.2.77 is not an address of this machine "
                               "(yet?): use one of its addresses, or 0.0.0.0 for every interface")


@pytest.mark.parametrize("argv", [["check-config"], ["--version"], ["check-config", "--help"],
                                  ["locate", "--help"]])
def test_closed_pipe_is_no_traceback(argv: list[str]) -> None:
    """``pivotd ... | head -0``: the reader is gone before we write."""
    reader_gone = subprocess.run(
        f"{sys.executable} -m pivotd {' '.join(argv)} | true", shell=True,
        capture_output=True, text=True, timeout=60, executable="/bin/bash")
    assert reader_gone.stderr == ""
    assert "Traceback" not in reader_gone.stdout


def test_closed_pipe_exit_status_is_sigpipe_like() -> None:
    proc = subprocess.run(
        f"{sys.executable} -m pivotd check-config | true; echo ${{PIPESTATUS[0]}}", shell=True,
        capture_output=True, text=True, timeout=60, executable="/bin/bash")
    assert proc.stderr == ""
    assert proc.stdout.strip() == "141"
