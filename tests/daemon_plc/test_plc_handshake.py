"""The command/result handshake with fake jobs: Start to Complete, ordering of the result
block against RESULT_SEQ/DONE_SEQ, Stop/Abort/Hold, failures, restart, watchdog, shutdown."""

from __future__ import annotations

import asyncio
from typing import Any

from pivotd.daemon.core import DaemonCore
from pivotd.errors import PivotdError, QualityGateFailed, RobotFault
from pivotd.plc import registers as reg

from .plc_support import (
    MAX_MM,
    PIVOT_MM,
    POSES,
    RMS_MM,
    TCP_MM,
    FakeJob,
    FakeStore,
    JobFactory,
    cell,
    run,
)

BASE_BITS = (1 << 5) | (1 << 6) | (1 << 8)


def expected_result_floats() -> list[float]:
    """The fake job's figures as float32 (what the registers can hold)."""
    return [reg.words_to_float32(reg.float32_to_words(v))
            for v in (*TCP_MM, *PIVOT_MM, RMS_MM, MAX_MM)]


def result_floats(block: list[int]) -> list[float]:
    """Floats of the result block read from address 32 (TCP, PIVOT, RMS, MAX)."""
    return [reg.words_to_float32(block[i : i + 2]) for i in range(4, 20, 2)]


def test_start_to_complete_handshake() -> None:
    async def body() -> None:
        store = FakeStore()
        hooks: list[tuple[dict[str, Any], Any]] = []
        factory = JobFactory(step_s=0.08)
        async with cell(factory=factory, store=store,
                        on_result=lambda rec, res: hooks.append((rec, res))) as c:
            seq = await c.send(1)  # Reset
            await c.wait_state(4)
            assert (await c.reg(reg.STATUS_BITS)) & 1  # ready
            start_seq = await c.send(2, job=1, tool=2)
            assert (await c.reg(reg.ACK_SEQ)) == start_seq == seq + 1
            await c.wait_state(6)
            words = await c.read(0, 11)
            assert words[3] & (1 << 1) and not words[3] & 1  # busy, not ready
            assert words[9:11] == [1, 2]  # ACTIVE_JOB, ACTIVE_TOOL
            seen_poses = set()
            while (await c.reg(reg.DONE_SEQ)) != start_seq:
                seen_poses.add(await c.reg(reg.POSE_INDEX))
                await asyncio.sleep(0.02)
            assert {1, 2, 3} <= seen_poses
            await c.wait_state(17)
            words = await c.snapshot()
            assert words[3] == BASE_BITS | (1 << 2) | (1 << 9)  # done + result valid
            assert words[5] == start_seq and words[6] == 0 and words[7] == 100
            assert words[8] == POSES
            assert words[32:36] == [start_seq, 0, 2, 1]
            assert result_floats(words[32:]) == expected_result_floats()
            assert words[52] == POSES
            assert abs(reg.words_to_u32(words[53:55]) - __import__("time").time()) < 5
            # the record went to the store and the hook, with the job's figures
            assert len(store.records) == 1 and hooks[0][0] is not None
            record = store.records[0]
            assert (record["seq"], record["code"], record["tool_id"], record["job_id"]) == (
                start_seq, 0, 2, 1,
            )
            assert record["tcp_mm"] == list(TCP_MM) and record["rms_mm"] == RMS_MM
            assert hooks[0][1].tcp_mm == TCP_MM
            # Reset from Complete -> Idle; a second Start runs again
            await c.send(1)
            await c.wait_state(4)
            assert not (await c.reg(reg.STATUS_BITS)) & (1 << 2)
            second = await c.send(2, job=2, tool=1)
            await c.wait_reg(reg.DONE_SEQ, lambda v: v == second)
            assert (await c.read(32, 4)) == [second, 0, 1, 2]
            assert len(factory.jobs) == 2 and all(j.finished for j in factory.jobs)

    run(body())


def test_results_are_written_before_result_seq_and_done_seq() -> None:
    """Poll as a PLC does, status block then result block in separate requests: whenever
    DONE_SEQ (or RESULT_SEQ) shows the Start's seq, the result block already holds its result."""

    async def body() -> None:
        old = {"seq": 3, "code": 0, "job_id": 1, "tool_id": 1, "tcp_mm": [7.0, 7.0, 7.0],
               "pivot_mm": [1.0, 1.0, 1.0], "rms_mm": 1.0, "max_mm": 2.0, "poses_used": 1,
               "time": 1}
        async with cell(factory=JobFactory(step_s=0.03), store=FakeStore([old])) as c:
            await c.send(1)
            await c.wait_state(4)
            seq = await c.send(2, job=1, tool=1)
            polls = matched = 0
            while True:
                status = await c.read(0, 16)
                result = await c.read(32, 23)
                polls += 1
                if result[0] == seq:
                    assert result_floats(result) == expected_result_floats()
                    assert result[1:4] == [0, 1, 1]
                else:
                    assert result[0] == 3 and result_floats(result)[0] == 7.0
                if status[5] == seq:
                    assert result[0] == seq
                    matched += 1
                    if matched > 3:
                        break
            assert polls > 5

    run(body())


def test_stop_and_abort_cancel_the_job() -> None:
    async def body() -> None:
        factory = JobFactory(step_s=0.2)
        stops: list[str] = []

        async def safe_stop() -> None:
            stops.append("stop")

        async with cell(factory=factory, safe_stop=safe_stop) as c:
            await c.send(1)
            await c.wait_state(4)
            start = await c.send(2, job=1, tool=1)
            await c.wait_state(6)
            await c.send(3)  # Stop
            await c.wait_state(2)
            assert factory.jobs[0].cancelled and not factory.jobs[0].finished
            assert stops == ["stop"]
            words = await c.read(0, 8)
            assert words[5] == 0 and words[6] == 0  # no DONE_SEQ, no error
            assert start != 0
            # Abort during a job -> Aborted; Clear -> Stopped; Reset -> Idle
            await c.send(1)
            await c.wait_state(4)
            await c.send(2, job=1, tool=1)
            await c.wait_state(6)
            await c.send(8)
            await c.wait_state(9)
            assert factory.jobs[1].cancelled
            await c.send(9)
            await c.wait_state(2)
            await c.send(1)
            await c.wait_state(4)
            assert (await c.reg(reg.DONE_SEQ)) == 0

    run(body())


def test_failed_job_aborts_with_its_code_then_clear_and_reset() -> None:
    async def body() -> None:
        store = FakeStore()
        factory = JobFactory(step_s=0.03, error=RobotFault("robot: controller fault 17",
                                                           details={"fault_code": 17}))
        async with cell(factory=factory, store=store) as c:
            await c.send(1)
            await c.wait_state(4)
            seq = await c.send(2, job=1, tool=3)
            await c.wait_state(9)
            words = await c.snapshot()
            assert words[6] == 203  # ERROR_CODE = RobotFault.code
            assert words[3] == BASE_BITS | (1 << 3)  # error; no result valid
            assert words[5] == seq  # the job ended: DONE_SEQ
            assert words[32:36] == [seq, 203, 3, 1]  # RESULT_SEQ, RESULT_CODE, tool, job
            assert all(v != v for v in result_floats(words[32:]))  # NaN: nothing measured
            assert store.records[-1]["code"] == 203
            assert store.records[-1]["details"] == {"fault_code": 17}  # the figures are kept
            # Start in Aborted is rejected (b4), but the job's code stays latched: the PLC
            # still reads why the job failed. Clear + Reset bring it back to Idle.
            rejected = await c.send(2, job=1, tool=3)
            assert (await c.reg(reg.ACK_SEQ)) == rejected
            assert (await c.reg(reg.ERROR_CODE)) == 203
            assert (await c.reg(reg.STATUS_BITS)) & (1 << 4)
            await c.send(9)
            await c.wait_state(2)
            assert (await c.reg(reg.ERROR_CODE)) == 0
            await c.send(1)
            await c.wait_state(4)
            assert (await c.reg(reg.STATUS_BITS)) == BASE_BITS | 1

    run(body())


def test_job_factory_error_and_internal_error_codes() -> None:
    async def body() -> None:
        def bad_factory(job_id: int, tool_id: int) -> Any:
            raise RuntimeError("no such driver")

        async with cell(factory=bad_factory) as c:  # type: ignore[arg-type]
            await c.send(1)
            await c.wait_state(4)
            await c.send(2, job=4, tool=1)
            await c.wait_state(9)
            assert (await c.reg(reg.ERROR_CODE)) == 1  # not a PivotdError: internal error

    run(body())


def test_last_result_per_tool_served_after_restart() -> None:
    async def body() -> None:
        store = FakeStore()
        async with cell(factory=JobFactory(step_s=0.01), store=store) as c:
            await c.send(1)
            await c.wait_state(4)
            seq = await c.send(2, job=1, tool=2)
            await c.wait_state(17)
            before = await c.read(32, 23)
        # a new core on the same store: the same result block before any PLC write
        async with cell(store=store) as c2:
            assert (await c2.read(32, 23)) == before
            assert before[0] == seq
            assert (await c2.reg(reg.STATUS_BITS)) & (1 << 9)
            assert (await c2.reg(reg.DONE_SEQ)) == 0  # nothing finished in this run

    run(body())


def test_watchdog_holds_then_unhold_finishes() -> None:
    async def body() -> None:
        factory = JobFactory(step_s=0.25, poses=8)  # 2 s: longer than the watchdog's reaction
        async with cell(factory=factory, watchdog_s=0.4) as c:
            beat = 0

            async def heartbeat(n: int) -> None:
                nonlocal beat
                for _ in range(n):
                    beat += 1
                    assert await c.write(reg.HEARTBEAT_IN, [beat]) == 0
                    await asyncio.sleep(0.05)

            await heartbeat(2)
            await c.send(1)
            await c.wait_state(4)
            await c.send(2, job=1, tool=1)
            await heartbeat(4)  # 0.2 s with a live heartbeat: still executing
            assert c.core.state == 6
            # the PLC heartbeat stops: Hold within watchdog_s + a tick
            await c.wait_state(11, timeout=2.0)
            words = await c.read(0, 8)
            assert words[6] == 601 and words[3] & (1 << 3)
            assert factory.jobs[0].cancelled
            # Unhold while the heartbeat is still missing: rejected with 601
            await c.send(5)
            assert c.core.state == 11 and (await c.reg(reg.STATUS_BITS)) & (1 << 4)
            # heartbeat back, Unhold: the job runs again from its start and completes
            await heartbeat(1)
            await c.send(5)
            await c.wait_state(6)
            assert (await c.reg(reg.ERROR_CODE)) == 0
            task = asyncio.ensure_future(heartbeat(400))
            await c.wait_state(17, timeout=10.0)
            task.cancel()
            assert len(factory.jobs) == 2 and factory.jobs[1].finished

    run(body())


def test_watchdog_off_by_default() -> None:
    async def body() -> None:
        async with cell(factory=JobFactory(step_s=0.01)) as c:
            await asyncio.sleep(0.3)
            await c.send(1)
            await c.wait_state(4)
            await c.send(2, job=1, tool=1)
            await c.wait_state(17)
            assert (await c.reg(reg.ERROR_CODE)) == 0

    run(body())


def test_shutdown_stops_the_job_and_rejects_commands() -> None:
    async def body() -> None:
        factory = JobFactory(step_s=0.3)
        async with cell(factory=factory) as c:
            await c.send(1)
            await c.wait_state(4)
            await c.send(2, job=1, tool=1)
            await c.wait_state(6)
            await c.core.shutdown()
            assert c.core.state == 2 and factory.jobs[0].cancelled
            seq = await c.send(1)  # the server still answers, the core refuses
            words = await c.read(0, 8)
            assert words[4] == seq and words[6] == 603 and words[3] & (1 << 4)
            assert words[2] == 2

    run(body())


def test_core_without_server_wait_state() -> None:
    """The core is usable on its own (the service loop drives it directly too)."""

    async def body() -> None:
        core = DaemonCore(JobFactory(step_s=0.01), tool_ids=[1], result_store=FakeStore())
        await core.start()
        assert await core.write_registers(17, [1, 1, 0, 0]) == 0
        assert await core.wait_state(4, timeout=2) == 4
        assert core.command(2, 2, 1, 1)  # type: ignore[arg-type]
        assert await core.wait_state(17, timeout=2) == 17
        assert core.image[reg.DONE_SEQ] == 2
        await core.shutdown()

    run(body())


def test_plc_hold_and_unhold_rerun_the_job_under_the_start_seq() -> None:
    async def body() -> None:
        factory = JobFactory(step_s=0.2, poses=6)
        async with cell(factory=factory) as c:
            await c.send(1)
            await c.wait_state(4)
            start = await c.send(2, job=1, tool=2)
            await c.wait_reg(reg.POSE_INDEX, lambda v: v >= 1)
            await c.send(4)  # Hold
            await c.wait_state(11)
            assert factory.jobs[0].cancelled
            words = await c.read(0, 8)
            assert words[3] & 0b111 == 0  # Held: not ready, not busy, not done
            assert words[5] == 0 and words[6] == 0
            await c.send(5)  # Unhold: the job runs again, from pose 1
            await c.wait_reg(reg.DONE_SEQ, lambda v: v == start)
            assert len(factory.jobs) == 2 and factory.jobs[1].finished
            assert (await c.read(32, 4)) == [start, 0, 2, 1]
            assert c.core.state == 17

    run(body())


def test_stop_during_completing_still_publishes_the_stored_result() -> None:
    async def body() -> None:
        store = FakeStore()
        release = asyncio.Event()

        async def slow_hook(record: dict[str, Any], result: Any) -> None:
            await release.wait()  # e.g. a report being written

        async with cell(factory=JobFactory(step_s=0.01), store=store, on_result=slow_hook) as c:
            await c.send(1)
            await c.wait_state(4)
            start = await c.send(2, job=1, tool=1)
            await c.wait_state(16)  # Completing, waiting for the hook
            assert (await c.reg(reg.STATUS_BITS)) & (1 << 1)  # busy
            await c.send(3)  # Stop
            release.set()
            await c.wait_state(2)
            await c.wait_reg(reg.DONE_SEQ, lambda v: v == start)
            assert (await c.read(32, 2)) == [start, 0]
            assert len(store.records) == 1

    run(body())


def test_on_result_failure_aborts_with_its_code() -> None:
    async def body() -> None:
        def failing_hook(record: dict[str, Any], result: Any) -> None:
            if result is not None:
                raise PivotdError("state_dir: disk full", code=102)

        async with cell(factory=JobFactory(step_s=0.01), on_result=failing_hook) as c:
            await c.send(1)
            await c.wait_state(4)
            start = await c.send(2, job=3, tool=1)
            await c.wait_state(9)
            words = await c.snapshot()
            assert words[6] == 102 and words[33] == 102 and words[32] == start
            assert words[5] == start
            assert not words[3] & (1 << 9)

    run(body())


class _CountingJob(FakeJob):
    """A fake job that says how far it got (as CalibrationJob.work_done does)."""

    def work_done(self) -> dict[str, int]:
        return {"poses_used": self.fail_at - 1, "image_pairs": 3, "robot_moves": 5}


def test_a_failure_record_keeps_the_work_done_and_the_gates_uncertainty() -> None:
    """A job failing at its 4th pose (403, the quality gate's figures in its details): the
    record says what it did (poses, pairs, moves: not 0) and has the u95 it was refused on at
    the top level, where a success has it (not only inside the message)."""
    gate = {"tcp_u95_mm": 0.0812, "tcp_sigma_mm": [0.02, 0.03, 0.04], "poses_used": 3}

    def factory(job_id: int, tool_id: int) -> FakeJob:
        return _CountingJob(job_id, tool_id, step_s=0.02, fail_at=4, error=QualityGateFailed(
            "quality gate: 95 % bound on the TCP error 81.2 um is above quality.max_u95_mm "
            "50 um", details={"quality_gate": gate}))

    async def body() -> None:
        store = FakeStore()
        async with cell(factory=factory, store=store) as c:  # type: ignore[arg-type]
            await c.send(1)
            await c.wait_state(4)
            await c.send(2, job=1, tool=1)
            await c.wait_state(9)
            record = store.records[-1]
            assert record["code"] == 403
            assert (record["poses_used"], record["image_pairs"], record["robot_moves"]) == (
                3, 3, 5)
            assert record["tcp_u95_mm"] == 0.0812
            assert record["tcp_sigma_mm"] == [0.02, 0.03, 0.04]
            assert record["tcp_mm"] is None  # a refused TCP is never a result
            assert record["details"] == {"quality_gate": gate}

    run(body())
