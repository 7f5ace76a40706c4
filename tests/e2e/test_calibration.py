"""End to end over loopback, three processes: `pivotd sim-cell` (robot controller on Modbus TCP,
camera frames into a folder), `pivotd run` (modbus-tcp robot driver, folder cameras) and the
PLC: pivotd's PlcClient or mbpoll. A full pivot calibration each, checked against the scene's
true TCP; bad PLC writes; kill -9 of the daemon during a calibration and a restart.

The tests share one cell and daemon (conftest.cross_cell) and run in this file's order; each
brings the daemon to the state it needs first, so each also runs alone.
"""

from __future__ import annotations

import asyncio
import json
import math
import re
import time
from pathlib import Path

import pytest

from pivotd.plc import client as plc
from pivotd.plc.client import ModbusExceptionError, PlcClient

from .conftest import CrossCell
from .e2e_support import (
    DaemonProc,
    error_um,
    mbpoll_read,
    mbpoll_write,
    robot_status,
    run,
)

pytestmark = pytest.mark.slow

#: The pivot calibration must find the true TCP within this (um); the procedure's own target
#: is 2 um max on full frames (issue 6); these frames are 1024 x 1024.
MAX_ERROR_UM = 10.0
CALIBRATION_TIMEOUT_S = 90.0


def _history(cell: CrossCell) -> list[dict]:
    path = cell.folder / "state" / "results.jsonl"
    if not path.exists():
        return []
    text = path.read_text()
    assert text == "" or text.endswith("\n"), "the history's last line is torn"
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def _reports(cell: CrossCell) -> list[Path]:
    return [Path(p) for p in re.findall(r"; report (\S+)", cell.daemon.log())]


async def _calibrate(client: PlcClient, tool: int = 1) -> tuple[int, plc.PlcResult, list]:
    """Reset, Start the pivot calibration, follow it; (seq, result, status blocks seen)."""
    seen: list[plc.Status] = []
    await client.reset()
    seq = await client.start(plc.JOB_PIVOT, tool)
    result = await client.wait_done(seq, timeout_s=CALIBRATION_TIMEOUT_S,
                                    on_progress=seen.append)
    return seq, result, seen


def test_pivot_calibration_with_the_plc_client(cross_cell: CrossCell) -> None:
    async def body() -> None:
        async with cross_cell.daemon.client() as client:
            status = await client.check_map()  # MAP_VERSION 3, TEST_FLOAT 123456.0 (ABCD)
            assert status.state in (plc.STOPPED, plc.IDLE, plc.COMPLETE)
            # robot ok, camera x ok, camera y ok; no sim driver in this daemon: b5 clear
            assert (status.robot_ok, status.camera_x_ok, status.camera_y_ok) == (True,) * 3
            assert not status.simulated
            # HEARTBEAT_OUT: +1 every 100 ms
            beat0 = status.heartbeat
            await asyncio.sleep(1.0)
            beats = ((await client.read_status()).heartbeat - beat0) % 65536
            assert 7 <= beats <= 13, beats

            started = time.time()
            seq, result, seen = await _calibrate(client)
            final = await client.wait_state(plc.COMPLETE, timeout_s=5)
        # the handshake as the PLC saw it
        assert final.done_seq == seq and final.ack_seq == seq and final.error_code == 0
        assert final.done and final.result_valid and not final.busy and final.progress == 100
        execute = [s for s in seen if s.state == plc.EXECUTE]
        assert execute and all(s.busy and not s.ready for s in execute)
        assert all((s.active_job, s.active_tool) == (1, 1) for s in execute)
        progress = [s.progress for s in seen]
        assert progress == sorted(progress), "PROGRESS went backwards"
        poses = sorted({s.pose_index for s in execute})
        assert len(poses) >= 5 and poses[-1] >= 7, poses
        # the result block
        assert (result.seq, result.code, result.tool_id, result.job_id) == (seq, 0, 1, 1)
        assert 6 <= result.poses_used <= 8
        error = error_um(result.tcp_mm, cross_cell.truth)
        assert error <= MAX_ERROR_UM, (result.tcp_mm, cross_cell.truth, error)
        assert 0.0 < result.rms_mm <= 0.005 and result.rms_mm <= result.max_mm <= 0.01
        # the pivot (the tip in base) is where the cameras' views cross: within 1 mm of (0,0,0)
        assert all(abs(v) < 1.0 for v in result.pivot_mm)
        assert started - 2 <= result.time <= time.time() + 2
        # the history holds the same result (fsynced before RESULT_SEQ was written)
        record = _history(cross_cell)[-1]
        assert (record["seq"], record["code"], record["job_id"], record["tool_id"]) == \
            (seq, 0, 1, 1)
        for logged, served in zip(record["tcp_mm"], result.tcp_mm, strict=True):
            assert math.isclose(logged, served, rel_tol=1e-6, abs_tol=1e-6)
        assert record["image_pairs"] >= record["poses_used"]
        # each pose records the winning data-selection method and every method's fit value
        pose = record["details"]["poses"][1]
        assert pose["vision"]["x"]["method"] in pose["vision"]["x"]["methods"]
        assert len(pose["vision"]["x"]["methods"]) == 6
        report = _reports(cross_cell)[-1]
        assert (report / "summary.json").is_file()
        assert len(list(report.glob("*.png"))) >= 2 * result.poses_used
        cross_cell.results["plc_client"] = result

    run(body(), timeout=CALIBRATION_TIMEOUT_S + 30)


def _mbpoll_wait(port: int, address: int, value: int, timeout: float) -> list[float]:
    """Poll the status block with mbpoll until register ``address`` reads ``value``."""
    deadline = time.monotonic() + timeout
    while True:
        words = mbpoll_read(port, 0, 16)
        if words[address] == value:
            return words
        assert time.monotonic() < deadline, f"register {address} is {words[address]}: {words}"
        time.sleep(0.2)


def test_pivot_calibration_with_mbpoll_as_the_plc(cross_cell: CrossCell) -> None:
    port = cross_cell.daemon.plc_port
    status = mbpoll_read(port, 0, 16)
    assert status[0] == 3 and mbpoll_read(port, 14, 1, "4:float") == [123456.0]  # MAP_VERSION 3
    seq = int(mbpoll_read(port, plc.CMD_SEQ, 1)[0])
    if status[plc.STATE] != plc.IDLE:
        seq = plc.next_seq(seq)
        done = mbpoll_write(port, 17, [plc.CMD_RESET, seq, 0, 0])  # 17-20 in one FC16
        assert done.returncode == 0 and "Written 4 references" in done.stdout, done.stdout
        _mbpoll_wait(port, plc.STATE, plc.IDLE, 10)
    seq = plc.next_seq(seq)
    done = mbpoll_write(port, 17, [plc.CMD_START, seq, plc.JOB_PIVOT, 1])
    assert done.returncode == 0, done.stdout + done.stderr
    words = _mbpoll_wait(port, plc.ACK_SEQ, seq, 5)
    assert not int(words[plc.STATUS_BITS]) & (1 << plc.BIT_CMD_REJECTED)
    words = _mbpoll_wait(port, plc.DONE_SEQ, seq, CALIBRATION_TIMEOUT_S)
    assert words[plc.ERROR_CODE] == 0
    raw = [int(v) for v in mbpoll_read(port, *plc.RESULT_BLOCK)]  # 32-62
    assert raw[0] == seq and raw[1] == 0 and raw[2:4] == [1, 1]
    floats = mbpoll_read(port, plc.TCP_MM, 8, "4:float")  # -B: ABCD, as documented
    decoded = plc.PlcResult.from_words(raw)
    expected = [*decoded.tcp_mm, *decoded.pivot_mm, decoded.rms_mm, decoded.max_mm]
    for printed, value in zip(floats, expected, strict=True):
        # mbpoll prints 6 significant digits: within half a unit of the 6th
        assert math.isclose(printed, value, rel_tol=5e-6, abs_tol=1e-6), (floats, expected)
    error = error_um(decoded.tcp_mm, cross_cell.truth)
    assert error <= MAX_ERROR_UM, (decoded.tcp_mm, cross_cell.truth, error)
    assert 6 <= decoded.poses_used <= 8
    cross_cell.results["mbpoll"] = decoded


def _snapshot_without_heartbeat(words: list[int]) -> list[int]:
    return [w for i, w in enumerate(words) if i != plc.HEARTBEAT_OUT]


def test_bad_plc_writes_get_the_documented_exceptions_and_change_nothing(
        cross_cell: CrossCell) -> None:
    async def body() -> None:
        async with cross_cell.daemon.client() as client:
            await client.reset()
            held = (await client.read_words(plc.CMD_SEQ, 1))[0]
            new = plc.next_seq(held)
            cases: list[tuple[int, list[int], int]] = [
                (0, [7], 2),                      # MAP_VERSION is read-only
                (plc.STATE, [6], 2),              # so is STATE
                (15, [1], 2),                     # TEST_FLOAT low word
                (21, [1], 2),                     # reserved, past TOOL_ID
                (plc.RESULT_SEQ, [new], 2),       # the result block is read-only
                (54, [1], 2),                     # RESULT_TIME low word
                (62, [1], 2),                     # TCP_U95_MM low word
                (76, [1], 2),                     # LAST_GOOD_TIME low word, the last register
                (77, [1], 2),                     # past the map
                (plc.HEARTBEAT_IN, [1, 1, new, 1, 1, 1], 2),  # 16-21 crosses the end
                (plc.CMD_CODE, [6, new, 0, 0], 3),   # Suspend is not offered
                (plc.CMD_CODE, [99, new, 0, 0], 3),  # no such command
                (plc.CMD_CODE, [2, new, 5, 1], 3),   # no such job
                (plc.CMD_CODE, [2, new, 1, 99], 3),  # no such tool
                (plc.CMD_CODE, [2, new, 0, 1], 3),   # Start without a job
                (plc.JOB, [7], 3),
                (plc.TOOL_ID, [3], 3),               # the config has tools 1 and 2
            ]
            for address, values, code in cases:
                before = await client.read_words(0, 55)
                with pytest.raises(ModbusExceptionError) as info:
                    await client.write_words(address, values)
                assert info.value.exception_code == code, (address, values)
                after = await client.read_words(0, 55)
                assert _snapshot_without_heartbeat(after) == _snapshot_without_heartbeat(
                    before), (address, values)
            assert (await client.read_status()).state == plc.IDLE

            # the same CMD_SEQ again is a no-op (accepted, but no command)
            before = await client.read_status()
            await client.write_words(plc.CMD_CODE, [plc.CMD_STOP, held, 0, 0])
            after = await client.read_status()
            assert (after.state, after.ack_seq, after.error_code) == (
                plc.IDLE, before.ack_seq, 0)

            # a command not allowed in this state: acknowledged with b4 and error 602
            with pytest.raises(plc.CommandRejected) as rejected:
                await client.command(plc.CMD_CLEAR)  # Clear only leaves Aborted
            status = rejected.value.status
            assert (status.state, status.error_code) == (plc.IDLE, 602)
            assert status.cmd_rejected and status.error and status.ack_seq == client.last_seq
            # the next accepted command clears the protocol error and b4
            await client.stop()
            status = await client.reset()
            assert status.error_code == 0 and not status.cmd_rejected and status.ready

        # mbpoll sees the same exceptions, as a PLC programmer would
        port = cross_cell.daemon.plc_port
        done = mbpoll_write(port, 21, [1])
        assert done.returncode != 0 and "Illegal data address" in done.stdout + done.stderr
        seq = plc.next_seq(int(mbpoll_read(port, plc.CMD_SEQ, 1)[0]))
        done = mbpoll_write(port, 17, [plc.CMD_START, seq, 9, 1])
        assert done.returncode != 0 and "Illegal data value" in done.stdout + done.stderr

    run(body(), timeout=60)


def test_kill_9_during_a_calibration_then_restart(cross_cell: CrossCell) -> None:
    async def body() -> None:
        async with cross_cell.daemon.client() as client:
            if not any(r.get("code") == 0 for r in _history(cross_cell)):
                await _calibrate(client)  # this test alone: make a result to lose
            before_block = await client.read_words(*plc.RESULT_BLOCK)
            before_good = await client.read_words(*plc.LAST_GOOD_BLOCK)
            await client.reset()
            seq = await client.start(plc.JOB_PIVOT, 1)
            status = await client.read_status()
            deadline = time.monotonic() + 60
            while not (status.state == plc.EXECUTE and status.pose_index >= 2):
                assert status.done_seq != seq and time.monotonic() < deadline, str(status)
                await asyncio.sleep(0.02)
                status = await client.read_status()
        return before_block, before_good, seq

    history_before = _history(cross_cell)
    before_block, before_good, seq = run(body(), timeout=180)
    cross_cell.daemon.kill9()
    assert cross_cell.daemon.proc is not None and cross_cell.daemon.proc.returncode == -9

    # the history is intact: every line a whole record, none lost, nothing of the killed job
    history = _history(cross_cell)
    assert history == history_before
    assert all(r["seq"] != seq for r in history)

    # the simulated controller is still there (it is another process) and answers
    status, _ = run(robot_status(cross_cell.sim.robot_port), timeout=10)
    assert status.connected

    restarted = DaemonProc(cross_cell.folder, cross_cell.daemon.config)
    cross_cell.daemon = restarted  # the session fixture stops whichever daemon is current
    restarted.start()

    async def after_restart() -> None:
        async with restarted.client() as client:
            status = await client.read_status()
            assert status.state == plc.STOPPED and status.error_code == 0
            assert status.result_valid
            block = await client.read_words(*plc.RESULT_BLOCK)
            assert block == before_block  # the last result, served again word for word
            assert await client.read_words(*plc.LAST_GOOD_BLOCK) == before_good
            last_ok = [r for r in history if r["tool_id"] == 1][-1]
            result = plc.PlcResult.from_words(block)
            assert (result.seq, result.code, result.time) == (
                last_ok["seq"], last_ok["code"], last_ok["time"])
            status = await client.reset()
            assert status.state == plc.IDLE and status.ready

    run(after_restart(), timeout=30)
