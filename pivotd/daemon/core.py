"""DaemonCore: the PackML state machine, the PLC register image and job execution.

The core is transport-free: :class:`pivotd.plc.server.PlcServer` calls
:meth:`DaemonCore.read_registers` / :meth:`DaemonCore.write_registers` from its Modbus hook,
and everything runs on one asyncio event loop, so each register update below is atomic with
respect to PLC reads (a read copies the image between two awaits of the core).

Behaviour (docs/plc-register-map.md is the PLC programmer's version):

- Commands: a PLC write whose CMD_SEQ (18) differs from the value held there is a new command,
  taken with the CMD_CODE/JOB/TOOL_ID of the same write (or the values already held). The same
  CMD_SEQ again is a no-op. Validation (Modbus exception 03, nothing stored): CMD_CODE must be
  1-5, 8, 9 when a command is triggered (0 may be written otherwise); JOB 0 or 1-4; TOOL_ID 0 or
  a tool of the config's table; Start needs a real job and tool. Writes outside 16-20 -> 02.
- A valid command that PackML does not allow in the current state is acknowledged (ACK_SEQ)
  with STATUS b4 "cmd rejected" and ERROR_CODE 602 (601 when the PLC watchdog has tripped and
  the command is Start/Unhold, 603 while shutting down). An accepted command clears b4.
- ERROR_CODE latching: a failed job's code (1xx-5xx) stays until Reset or Clear; 6xx protocol
  codes are also cleared by the next accepted command (the PLC has reacted to them).
- Start (Idle): Starting builds the job (``job_factory(job, tool)``), Execute runs it as an
  asyncio task; PROGRESS/POSE_INDEX follow its progress. Success: Completing stores the record
  (``result_store.append``), awaits ``on_result``, writes the result block, then RESULT_SEQ,
  then DONE_SEQ = the Start's CMD_SEQ, then Complete. Failure (an exception; PivotdError gives
  its ``code``, anything else code 1): Aborting, the safe stop, a result record with
  RESULT_CODE = code (floats NaN), RESULT_SEQ and DONE_SEQ, ERROR_CODE = code, Aborted.
- Stop / Abort / Hold cancel the job task (a job stops the robot when cancelled), await it and
  the optional ``safe_stop`` hook, then Stopped / Aborted / Held. A cancelled job produces no
  result and no DONE_SEQ. Unhold runs the held job again from its start (jobs cannot pause
  mid-pose), under the original Start's CMD_SEQ.
- Result block: at start-up it shows the newest stored record of any tool (by its ``time``);
  any accepted write of a non-zero TOOL_ID selects that tool and the block shows that tool's
  last result (empty: all 0, floats NaN, b9 off, if it has none); a finished job always shows
  its own result. So after a restart the PLC gets each tool's last result by writing TOOL_ID.
  The last-good block always shows the newest code-0 record of the tool the result block
  shows (after a failed job: that tool's last success), packed by the same table rows.
- Watchdog (``watchdog_s``, off when None): when HEARTBEAT_IN has not changed for that long,
  ERROR_CODE 601 and, in Execute, Hold. While it is tripped, Start and Unhold are rejected.
- :meth:`shutdown`: later commands are rejected with 603, a running job is stopped
  (Stopping -> Stopped), the background tasks end.

The result record (a JSON-ready dict, also given to ``on_result``): ``id`` (the history's
line number, given by the result store: unique over restarts, unlike ``seq``), ``seq, code,
message,
job_id, job, tool_id, tcp_mm, pivot_mm, rms_mm, max_mm, poses_used, image_pairs, robot_moves,
time`` (unix s), ``duration_s, simulated, details``; lengths in mm, ``None`` where a job does
not measure a value. A failed job's record keeps what it did until it failed (``poses_used``
measured, ``image_pairs``, ``robot_moves``) and, refused by the quality gate (403), the
``tcp_u95_mm`` / ``tcp_sigma_mm`` it was judged on.
"""

from __future__ import annotations

import asyncio
import inspect
import logging
import math
import time
from collections.abc import Awaitable, Callable, Collection
from typing import Any, Protocol

from pivotd.calibration.tool_health import ToolHealth, change_since
from pivotd.daemon import packml
from pivotd.daemon.packml import Command, State
from pivotd.errors import (
    CommandNotAllowed,
    PivotdError,
    PlcWatchdogExpired,
    ShuttingDown,
    ToolOutOfSpecification,
)
from pivotd.plc import registers as reg
from pivotd.procedure.base import Job, JobResult, Progress
from pivotd.procedure.jobs import JOB_NAMES

log = logging.getLogger(__name__)

#: A refused PLC write's reason is logged at most once per this many seconds (s).
REFUSAL_LOG_INTERVAL_S = 10.0
_COMMANDS = "valid: " + ", ".join(f"{c.value} {c.name.capitalize()}" for c in Command)
_JOBS = "known: " + ", ".join(f"{k} {v}" for k, v in sorted(JOB_NAMES.items()))

#: ERROR_CODE / RESULT_CODE for an exception that is not a PivotdError (a bug in a job).
INTERNAL_ERROR_CODE = 1

#: How long Stopping/Aborting/Holding wait for a cancelled job to end before moving on (s).
CANCEL_TIMEOUT_S = 10.0


class _FailureImages:
    """What a failed job leaves for its report: only ``report_images`` (no result)."""

    camera_to_robot = None

    def __init__(self, images: dict[str, Any]) -> None:
        self.report_images = images


class ResultStore(Protocol):
    def last_results(self) -> dict[int, dict[str, Any]]: ...

    def append(self, record: dict[str, Any]) -> Any: ...


HealthCheck = Callable[[], bool]
JobFactory = Callable[[int, int], Job]
ResultHook = Callable[[dict[str, Any], JobResult | None], Awaitable[None] | None]
StateHook = Callable[[State, State], None]


def _always_ok() -> bool:
    return True


class DaemonCore:
    """State machine + register image + job runner, driven by PLC register writes.

    Args:
        job_factory: ``job_factory(job_id, tool_id) -> Job`` (job ids of ``JOB_NAMES``).
        tool_ids: the tool ids of the config's tool table (1..65535).
        result_store: ``last_results() -> {tool_id: record}``, ``append(record)``.
        robot_ok, camera_x_ok, camera_y_ok: cheap health checks, polled every heartbeat tick
            (STATUS b6-b8); an exception counts as not ok.
        simulated: STATUS b5.
        disk_low: STATUS b10 (free space below the floor; polled like the health checks).
        watchdog_s: PLC HEARTBEAT_IN watchdog in seconds; None (default) disables it.
        on_result: called with (record, JobResult or None for a failure) in Completing /
            Aborting, after the record is stored and before RESULT_SEQ/DONE_SEQ; awaited if it
            returns an awaitable. An exception from it on success aborts the job with its code.
        on_state: called with (old, new) on every state change.
        safe_stop: awaited after a job task ended in Stopping/Aborting/Holding (robot stop).
        clearing: awaited in Clearing before Stopped (the service resets a latched robot
            controller fault there), so that Stopped means the clearing is done and a Reset /
            Start right after it cannot race it; an exception is logged and Clearing still
            completes (the next job's ready check reports what is left).
        heartbeat_period_s: HEARTBEAT_OUT period (0.1 s per the register map).
    """

    def __init__(
        self,
        job_factory: JobFactory,
        tool_ids: Collection[int],
        result_store: ResultStore,
        *,
        robot_ok: HealthCheck = _always_ok,
        camera_x_ok: HealthCheck = _always_ok,
        camera_y_ok: HealthCheck = _always_ok,
        simulated: bool = False,
        disk_low: HealthCheck | None = None,
        watchdog_s: float | None = None,
        on_result: ResultHook | None = None,
        on_state: StateHook | None = None,
        safe_stop: Callable[[], Awaitable[None]] | None = None,
        clearing: Callable[[], Awaitable[None]] | None = None,
        heartbeat_period_s: float = 0.1,
    ) -> None:
        self.job_factory = job_factory
        self.tool_ids: frozenset[int] = frozenset(int(t) for t in tool_ids)
        self.result_store = result_store
        self.health: tuple[HealthCheck, HealthCheck, HealthCheck] = (
            robot_ok,
            camera_x_ok,
            camera_y_ok,
        )
        self.simulated = simulated
        self.disk_low = disk_low
        if watchdog_s is not None and watchdog_s <= 0:
            raise ValueError("watchdog_s must be > 0 or None")
        self.watchdog_s = watchdog_s
        self.on_result = on_result
        self.on_state = on_state
        self.safe_stop = safe_stop
        self.clearing = clearing
        self.heartbeat_period_s = heartbeat_period_s

        self.image = reg.RegisterImage()
        self._machine = packml.StateMachine()
        self._generation = 0  # bumped by every state change a command causes
        self._rejected = False
        self._refusals_logged: dict[str, float] = {}
        self._shutting_down = False
        self._watchdog_tripped = False
        self._last_heartbeat_in_change = time.monotonic()
        self._health_bits = 0
        self._last_by_tool: dict[int, dict[str, Any]] = {}
        self._last_good_by_tool: dict[int, dict[str, Any]] = {}
        self._shown: dict[str, Any] | None = None  # the record in the result block

        # the job being run (set by Start, kept for Unhold)
        self._job_seq = 0
        self._job_id = 0
        self._tool_id = 0
        self._job_task: asyncio.Task[None] | None = None
        self._job_started = 0.0
        self._tasks: set[asyncio.Task[Any]] = set()
        self._background: list[asyncio.Task[None]] = []
        self._state_changed = asyncio.Event()
        # read-only observers (pivotd.web): the running job (its overlays), a progress hook,
        # the number of watchdog trips since start
        self.job: Job | None = None
        self.on_progress: Callable[[Progress], None] | None = None
        self.watchdog_trips = 0
        self.image.set_u16(reg.STATE, self._machine.state)
        self._refresh_status()

    # --- properties ---------------------------------------------------------------------
    @property
    def state(self) -> State:
        return self._machine.state

    @property
    def shutting_down(self) -> bool:
        return self._shutting_down

    @property
    def error_code(self) -> int:
        return self.image[reg.ERROR_CODE]

    @property
    def watchdog_tripped(self) -> bool:
        return self._watchdog_tripped

    @property
    def last_by_tool(self) -> dict[int, dict[str, Any]]:
        """Each tool's newest record (a copy of the mapping; records are not copied)."""
        return dict(self._last_by_tool)

    def status_bits(self) -> int:
        return self.image[reg.STATUS_BITS]

    @property
    def shown_result(self) -> dict[str, Any] | None:
        """The record the result block shows (None: empty block)."""
        return self._shown

    @property
    def last_good_by_tool(self) -> dict[int, dict[str, Any]]:
        """Each tool's newest code-0 record (a copy of the mapping)."""
        return dict(self._last_good_by_tool)

    # --- lifecycle ----------------------------------------------------------------------
    async def start(self) -> None:
        """Load the stored last results, start HEARTBEAT_OUT and the watchdog."""
        self._load_results()
        self._poll_health()
        self._last_heartbeat_in_change = time.monotonic()
        loop = asyncio.get_running_loop()
        self._background.append(loop.create_task(self._heartbeat_loop(), name="plc-heartbeat"))
        if self.watchdog_s is not None:
            self._background.append(loop.create_task(self._watchdog_loop(), name="plc-watchdog"))

    async def shutdown(self) -> None:
        """Reject every later command (603), stop a running job, end the background tasks."""
        self._shutting_down = True
        self._refresh_status()
        job_active = self._job_task is not None and not self._job_task.done()
        if packml.allowed(self.state, Command.STOP) and (
            job_active or self.state in packml.ACTING_STATES
        ):
            self._transition(State.STOPPING)
        pending = [t for t in self._tasks if not t.done()]
        if self._job_task is not None:
            pending.append(self._job_task)
        if pending:
            await asyncio.wait(pending, timeout=CANCEL_TIMEOUT_S + 5.0)
        for task in self._background:
            task.cancel()
        for task in self._background:
            try:
                await task
            except asyncio.CancelledError:
                pass
        self._background.clear()

    async def wait_state(self, *states: State, timeout: float | None = None) -> State:
        """Wait until the state is one of ``states``; returns it (TimeoutError on timeout)."""

        async def _wait() -> State:
            while self.state not in states:
                self._state_changed.clear()
                await self._state_changed.wait()
            return self.state

        return await asyncio.wait_for(_wait(), timeout)

    # --- register access (called by PlcServer) --------------------------------------------
    def read_registers(self, address: int, count: int) -> list[int]:
        return self.image.read(address, count)

    async def write_registers(self, address: int, values: list[int]) -> int:
        """Validate and apply a PLC write to 16-20; 0, or exception code 2 / 3 (no change)."""
        end = address + len(values)
        if not values or address < reg.HEARTBEAT_IN or end > reg.TOOL_ID + 1:
            return self._refuse(2, f"write to registers {address}-{end - 1}: only "
                                f"{reg.HEARTBEAT_IN}-{reg.TOOL_ID} are writable")
        block = self.image.read(reg.HEARTBEAT_IN, len(reg.WRITABLE))
        written = range(address, end)
        for i, value in enumerate(values):
            if not 0 <= value <= 0xFFFF:
                return self._refuse(3, f"register {address + i}: {value} is not a 16-bit value")
            block[address + i - reg.HEARTBEAT_IN] = value
        heartbeat, code, seq, job_id, tool_id = block
        if reg.CMD_CODE in written and code != 0 and not packml.is_command(code):
            return self._refuse(3, f"CMD_CODE {code} is not a command ({_COMMANDS})")
        if reg.JOB in written and job_id != 0 and job_id not in JOB_NAMES:
            return self._refuse(3, f"JOB {job_id} is not a job ({_JOBS})")
        if reg.TOOL_ID in written and tool_id != 0 and tool_id not in self.tool_ids:
            return self._refuse(3, f"TOOL_ID {tool_id} is not configured (configured tools: "
                                f"{self._tools_text()}; add it under tools: in the config)")
        new_command = reg.CMD_SEQ in written and seq != self.image[reg.CMD_SEQ]
        if new_command:
            if not packml.is_command(code):
                return self._refuse(3, f"CMD_SEQ {seq} with CMD_CODE {code}, which is not a "
                                    f"command ({_COMMANDS})")
            if code == Command.START and (job_id not in JOB_NAMES or tool_id not in self.tool_ids):
                return self._refuse(3, f"Start (CMD_SEQ {seq}) of JOB {job_id} TOOL_ID {tool_id}:"
                                    f" Start needs a job ({_JOBS}) and a configured tool "
                                    f"(configured tools: {self._tools_text()})")
        # accepted: store the words, then act on them
        if heartbeat != self.image[reg.HEARTBEAT_IN]:
            self._heartbeat_in_changed()
        for i, value in enumerate(block):
            self.image.set_u16(reg.HEARTBEAT_IN + i, value)
        if reg.TOOL_ID in written and tool_id != 0:
            self._show_result(self._last_by_tool.get(tool_id), tool_id)
        if new_command:
            self.command(Command(code), seq, job_id, tool_id)
        return 0

    def _tools_text(self) -> str:
        return ", ".join(str(t) for t in sorted(self.tool_ids)) or "none"

    def _refuse(self, exception_code: int, reason: str) -> int:
        """Log why a PLC write gets a Modbus exception (the PLC only sees the number); the
        same reason again within REFUSAL_LOG_INTERVAL_S is not repeated (a PLC retrying in a
        tight loop must not flood the journal)."""
        now = time.monotonic()
        last = self._refusals_logged.get(reason)
        if last is None or now - last >= REFUSAL_LOG_INTERVAL_S:
            self._refusals_logged[reason] = now
            if len(self._refusals_logged) > 64:
                self._refusals_logged = {reason: now}
            log.info("PLC write refused with Modbus exception %02d: %s", exception_code, reason)
        return exception_code

    # --- commands -----------------------------------------------------------------------
    def refusal(self, command: int) -> int:
        """The error code a command would be rejected with now (603 shutting down, 601 Start
        or Unhold with the PLC watchdog tripped, 602 not allowed in this state), 0 if it
        would be accepted. Changes nothing."""
        command = Command(command)
        if self._shutting_down:
            return ShuttingDown.code
        if self._watchdog_tripped and command in (Command.START, Command.UNHOLD):
            return PlcWatchdogExpired.code
        if not packml.allowed(self.state, command):
            return CommandNotAllowed.code
        return 0

    def next_command_seq(self) -> int:
        """A sequence number for a command that does not come through CMD_SEQ (OPC UA): one
        past the larger of ACK_SEQ and CMD_SEQ, 1..65535 (0 is skipped: it means "none")."""
        return max(self.image[reg.ACK_SEQ], self.image[reg.CMD_SEQ]) % 0xFFFF + 1

    def heartbeat_in(self, value: int) -> None:
        """The PLC's heartbeat counter through another door than HEARTBEAT_IN (OPC UA): a
        changed value feeds the same watchdog; the register shows the value."""
        value &= 0xFFFF
        if value != self.image[reg.HEARTBEAT_IN]:
            self._heartbeat_in_changed()
            self.image.set_u16(reg.HEARTBEAT_IN, value)

    def command(self, command: int, seq: int, job_id: int = 0, tool_id: int = 0) -> bool:
        """Handle one command; True if accepted. Acknowledges ACK_SEQ either way.

        ``command`` must be a :class:`Command` value, and for Start ``job_id``/``tool_id`` a
        known job and tool (write_registers checks both and answers 03 otherwise).
        """
        command = Command(command)
        reject_code = self.refusal(command)
        if reject_code:
            allowed_here = [c.name.capitalize() for c in Command
                            if packml.allowed(self.state, c)]
            log.warning(
                "PLC command %s (seq %d) rejected in %s: error %d (%s)",
                command.name,
                seq,
                self.state.name,
                reject_code,
                "shutting down" if reject_code == ShuttingDown.code
                else "the PLC heartbeat watchdog has expired: change HEARTBEAT_IN"
                if reject_code == PlcWatchdogExpired.code
                else "allowed in this state: " + (", ".join(allowed_here) or "none"),
            )
            self._rejected = True
            # A latched job error (1xx-5xx) outranks the rejection: the PLC must still read why
            # the job failed; b4 (cmd rejected) and ACK_SEQ already say this command was refused.
            if not 100 <= self.error_code < 600:
                self.image.set_u16(reg.ERROR_CODE, reject_code)
            self.image.set_u16(reg.ACK_SEQ, seq)
            self._refresh_status()
            return False

        log.info("PLC command %s (seq %d) in %s", command.name, seq, self.state.name)
        self._rejected = False
        protocol_error = 600 <= self.error_code < 700 and not (
            self._watchdog_tripped and self.error_code == PlcWatchdogExpired.code
        )
        if command in (Command.RESET, Command.CLEAR) or protocol_error:
            self.image.set_u16(reg.ERROR_CODE, 0)
        if command == Command.START:
            self._job_seq, self._job_id, self._tool_id = seq, job_id, tool_id
            # from Starting on, ACTIVE_JOB / ACTIVE_TOOL (and the page, MQTT) name the job
            self.image.set_u16(reg.ACTIVE_JOB, job_id)
            self.image.set_u16(reg.ACTIVE_TOOL, tool_id)
        self.image.set_u16(reg.ACK_SEQ, seq)
        self._transition(packml.next_state(self.state, command))
        return True

    # --- state changes ------------------------------------------------------------------
    def _set_state(self, new: State) -> None:
        old = self._machine.state
        self._machine.state = new
        self.image.set_u16(reg.STATE, new)
        self._refresh_status()
        self._state_changed.set()
        if old != new:
            log.info("state %s -> %s", old.name, new.name)
            if self.on_state is not None:
                try:
                    self.on_state(old, new)
                except Exception:
                    log.exception("on_state hook failed")

    def _transition(self, acting: State) -> None:
        """Enter an acting state and run its work in a task (newer transitions supersede it)."""
        self._generation += 1
        self._set_state(acting)
        self._spawn(self._act(acting, self._generation))

    def _spawn(self, coro: Awaitable[None]) -> None:
        task = asyncio.get_running_loop().create_task(coro)  # type: ignore[arg-type]
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _current(self, generation: int) -> bool:
        return generation == self._generation

    async def _act(self, acting: State, generation: int) -> None:
        if not self._current(generation):
            return  # a later command superseded this state before its work began
        try:
            if acting in (State.RESETTING, State.CLEARING):
                self.image.set_u16(reg.PROGRESS, 0)
                self.image.set_u16(reg.POSE_INDEX, 0)
                if acting == State.CLEARING and self.clearing is not None:
                    try:
                        await self.clearing()
                    except Exception:
                        log.exception("clearing failed")
                self._complete(generation)
            elif acting in (State.STARTING, State.UNHOLDING):
                self._begin_job(generation)
            elif acting in (State.STOPPING, State.ABORTING, State.HOLDING):
                await self._end_job()
                if self._current(generation):
                    self._complete(generation)
        except Exception:
            # A bug in the core itself must not leave the machine in an acting state.
            log.exception("transition %s failed", acting.name)
            if self._current(generation) and self.state != State.ABORTING:
                self._fail(INTERNAL_ERROR_CODE, f"transition {acting.name} failed")

    def _complete(self, generation: int) -> None:
        if self._current(generation):
            self._set_state(packml.completed_state(self.state))

    async def _end_job(self) -> None:
        task = self._job_task
        if task is not None and not task.done():
            task.cancel()
            done, _ = await asyncio.wait({task}, timeout=CANCEL_TIMEOUT_S)
            if not done:
                log.error("job did not end within %.0f s of its cancellation", CANCEL_TIMEOUT_S)
        if self.safe_stop is not None:
            try:
                await self.safe_stop()
            except Exception:
                log.exception("safe stop failed")

    # --- the job ------------------------------------------------------------------------
    def _begin_job(self, generation: int) -> None:
        """Starting/Unholding: build the job, enter Execute and run it as a task."""
        self.image.set_u16(reg.ACTIVE_JOB, self._job_id)
        self.image.set_u16(reg.ACTIVE_TOOL, self._tool_id)
        self.image.set_u16(reg.PROGRESS, 0)
        self.image.set_u16(reg.POSE_INDEX, 0)
        self._job_started = time.time()
        self.job = None  # a job that cannot be built leaves no counts of the one before
        try:
            job = self.job_factory(self._job_id, self._tool_id)
        except Exception as exc:
            self._job_failed(generation, exc)
            return
        if not self._current(generation):
            return
        self.job = job
        self._complete(generation)  # Starting/Unholding -> Execute
        self._job_task = asyncio.get_running_loop().create_task(
            self._run_job(job, generation), name=f"job-{self._job_id}-tool-{self._tool_id}"
        )

    async def _run_job(self, job: Job, generation: int) -> None:
        try:
            # the result must be storable before the robot moves (error 103)
            check = getattr(self.result_store, "check_writable", None)
            if check is not None:
                await asyncio.get_running_loop().run_in_executor(None, check)
            result = await job.run(self._on_progress)
        except asyncio.CancelledError:
            log.info("job %s cancelled", JOB_NAMES.get(self._job_id, self._job_id))
            raise
        except Exception as exc:
            if self._current(generation):
                self._job_failed(generation, exc)
            return
        if self._current(generation):
            self._generation += 1
            self._set_state(State.COMPLETING)
            self._spawn(self._completing(result, self._generation))

    def _on_progress(self, progress: Progress) -> None:
        self.image.set_u16(reg.PROGRESS, max(0, min(100, int(progress.percent))))
        self.image.set_u16(reg.POSE_INDEX, max(0, int(progress.pose_index)))
        if self.on_progress is not None:
            try:
                self.on_progress(progress)
            except Exception:
                log.exception("on_progress hook failed")

    def _record(self, code: int, message: str, result: JobResult | None) -> dict[str, Any]:
        now = time.time()
        record: dict[str, Any] = {
            "seq": self._job_seq,
            "code": code,
            "message": message,
            "job_id": self._job_id,
            "job": JOB_NAMES.get(self._job_id, str(self._job_id)),
            "tool_id": self._tool_id,
            "tcp_mm": None,
            "tcp_sigma_mm": None,
            "tcp_u95_mm": None,
            "pivot_mm": None,
            "rms_mm": None,
            "max_mm": None,
            "poses_used": 0,
            "image_pairs": 0,
            "robot_moves": 0,
            "time": round(now, 3),  # unix s to the ms (the registers hold whole seconds)
            "duration_s": round(now - self._job_started, 3),
            "simulated": self.simulated,
            "details": {},
        }
        if result is not None:
            record.update(
                tcp_mm=list(result.tcp_mm) if result.tcp_mm is not None else None,
                tcp_sigma_mm=(list(result.tcp_sigma_mm) if result.tcp_sigma_mm is not None
                              else None),
                tcp_u95_mm=result.tcp_u95_mm,
                pivot_mm=list(result.pivot_mm) if result.pivot_mm is not None else None,
                rms_mm=result.rms_mm,
                max_mm=result.max_mm,
                poses_used=result.poses_used,
                image_pairs=result.image_pairs,
                robot_moves=result.robot_moves,
                details=result.details,
            )
            if result.health is not None:
                record["health"] = self._health_record(result)
        return record

    def _change_since_first(self, health: dict[str, Any]) -> dict[str, Any] | None:
        """The change of a failure's figures since the tool's first calibration (None: no
        first one, or unreadable figures)."""
        first_of = getattr(self.result_store, "first_health", None)
        first = first_of(self._tool_id) if first_of is not None else None
        if first is None:
            return None
        try:
            return change_since(ToolHealth.from_json_dict(first["health"]),
                                ToolHealth.from_json_dict(health))
        except (KeyError, TypeError, ValueError):
            return None

    def _health_record(self, result: JobResult) -> dict[str, Any]:
        """The record's ``health``: the figures, their change since the tool's first
        calibration with figures (``change_since_first``; None for that first one) and the
        verdict against the tool table's limits (``verdict``)."""
        health = result.health
        out: dict[str, Any] = health.to_json_dict()
        first_of = getattr(self.result_store, "first_health", None)
        first = first_of(self._tool_id) if first_of is not None else None
        out["change_since_first"] = None
        if first is not None:
            try:
                baseline = ToolHealth.from_json_dict(first["health"])
            except (KeyError, TypeError, ValueError):
                log.warning("tool %s: the first health record (seq %s) is unreadable",
                            self._tool_id, first.get("seq"))
            else:
                out["change_since_first"] = change_since(baseline, health)
                out["first_seq"] = first.get("seq")
                out["first_time"] = first.get("time")
        verdict = result.health_verdict
        out["verdict"] = None if verdict is None else verdict.to_json_dict()
        return out

    async def _store(self, record: dict[str, Any], result: JobResult | None) -> None:
        """Append to the history (in a worker thread: it fsyncs), then the on_result hook."""
        stored = await asyncio.get_running_loop().run_in_executor(
            None, self.result_store.append, record)
        # the history's id (the record's line, unique over restarts, seq is not): what a
        # person, the status page and MQTT name a result by
        if isinstance(stored, dict) and stored.get("id") is not None:
            record["id"] = stored["id"]
        if self.on_result is not None:
            outcome = self.on_result(record, result)
            if inspect.isawaitable(outcome):
                await outcome

    async def _completing(self, result: JobResult, generation: int) -> None:
        record = self._record(0, "ok", result)
        try:
            await self._store(record, result)
        except Exception as exc:
            log.exception("storing the result failed")
            if self._current(generation):
                self._job_failed(generation, exc)
            return
        # The result exists and is stored: publish it even if a Stop/Abort arrived meanwhile.
        self._publish(record)
        if self._current(generation):
            self.image.set_u16(reg.PROGRESS, 100)
            self._set_state(State.COMPLETE)

    def _job_failed(self, generation: int, exc: BaseException) -> None:
        code = exc.code if isinstance(exc, PivotdError) else INTERNAL_ERROR_CODE
        if not isinstance(exc, PivotdError):
            log.error("job raised %r", exc, exc_info=exc)
        else:
            log.error("job failed with error %d: %s", code, exc)
        if self._current(generation):
            details = exc.details if isinstance(exc, PivotdError) else None
            # a failure's images (305: the offending pair) go into its report
            self._fail(code, str(exc), details, getattr(exc, "report_images", None))

    def _fail(self, code: int, message: str, details: dict[str, Any] | None = None,
              images: dict[str, Any] | None = None) -> None:
        """Abort after a failure: Aborting, safe stop, failure record, ERROR_CODE, Aborted.
        ``details``: the figures behind the failure (a failed verify's offsets, ...), kept in
        the history record."""
        self._generation += 1
        generation = self._generation
        self.image.set_u16(reg.ERROR_CODE, code)
        self._set_state(State.ABORTING)
        self._spawn(self._aborting_after_failure(code, message, generation, details, images))

    async def _aborting_after_failure(self, code: int, message: str, generation: int,
                                      details: dict[str, Any] | None = None,
                                      images: dict[str, Any] | None = None) -> None:
        await self._end_job()
        record = self._record(code, message, None)
        work = getattr(self.job, "work_done", None)
        if callable(work):  # how far the job got: poses measured, pairs grabbed, moves sent
            try:
                record.update({k: int(v) for k, v in work().items()
                               if k in ("poses_used", "image_pairs", "robot_moves")})
            except Exception:  # noqa: BLE001 - the failure record is written regardless
                log.exception("the failed job's counts are not readable")
        if details:
            record["details"] = details
            # the uncertainty the quality gate judged (403): at the top level, as a success's
            gate = details.get("quality_gate")
            if isinstance(gate, dict):
                for key in ("tcp_u95_mm", "tcp_sigma_mm"):
                    if gate.get(key) is not None:
                        record[key] = gate[key]
            health = details.get("health")
            if isinstance(health, dict):  # a failed health check's figures (job 5, 420)
                record["health"] = {**health, "change_since_first": self._change_since_first(
                    health)}
        try:
            # the report writer reads report_images of the result it is given
            await self._store(record, _FailureImages(images) if images else None)
        except Exception:
            log.exception("storing the failure record failed")
        self._publish(record)
        if self._current(generation):
            self._set_state(State.ABORTED)

    # --- result block -------------------------------------------------------------------
    def _publish(self, record: dict[str, Any]) -> None:
        """A job's record: remember it for its tool, write the block, then the sequences."""
        self._last_by_tool[int(record["tool_id"])] = record
        if _int(record.get("code")) == 0:
            self._last_good_by_tool[int(record["tool_id"])] = record
        self._show_result(record)  # values first, RESULT_SEQ last (inside _show_result)
        self.image.set_u16(reg.DONE_SEQ, record["seq"])
        self._refresh_status()

    def _show_result(self, record: dict[str, Any] | None, tool_id: int | None = None) -> None:
        """Write the result block from a record (or clear it) and the last-good block of its
        tool; RESULT_SEQ is written last. Missing keys (a record from an older version) are
        served as NaN / 0 (see pivotd.plc.registers)."""
        self._shown = record
        # the tool-health block belongs to the result: written before it (RESULT_SEQ last)
        self.image.show_record("health", record)
        self.image.show_record("result", record, last="seq")
        tool = _int(record.get("tool_id")) if record else (tool_id or 0)
        self.image.show_record("last_good", self._last_good_by_tool.get(tool), last="seq")
        self.image.set_u16(reg.LAST_GOOD_TOOL, tool)
        self._refresh_status()

    def _load_results(self) -> None:
        try:
            last = self.result_store.last_results()
        except Exception:
            log.exception("loading the last results failed; serving none")
            last = {}
        self._last_by_tool = {int(tool): rec for tool, rec in last.items()}
        self._last_good_by_tool = self._load_last_good(last)
        if self._last_by_tool:
            newest = max(self._last_by_tool.values(), key=lambda rec: _int(rec.get("time")))
            self._show_result(newest)
        else:
            self._show_result(None)

    def _load_last_good(self, last: dict[int, dict[str, Any]]) -> dict[int, dict[str, Any]]:
        """The newest code-0 record per tool: from the store's index when it has one
        (``last_ok_results()``), else its whole history (``records()``), else the last
        results."""
        good: dict[int, dict[str, Any]] = {}
        indexed = getattr(self.result_store, "last_ok_results", None)
        if callable(indexed):
            try:
                return {int(tool): rec for tool, rec in indexed().items()}
            except Exception:
                log.exception("reading the results index failed; reading the history")
        records = getattr(self.result_store, "records", None)
        try:
            if callable(records):
                source = list(records())
            elif isinstance(records, list):  # an in-memory store's list of records
                source = list(records)
            else:
                source = list(last.values())
        except Exception:
            log.exception("reading the results history failed; last good from last results")
            source = list(last.values())
        for rec in source:
            if not isinstance(rec, dict) or _int(rec.get("code")) != 0 or "tool_id" not in rec:
                continue
            tool = _int(rec.get("tool_id"))
            held = good.get(tool)
            if held is None or _int(rec.get("time")) >= _int(held.get("time")):
                good[tool] = rec
        return good

    # --- status, heartbeat, watchdog ----------------------------------------------------
    def _refresh_status(self) -> None:
        state = self.state
        bits = self._health_bits
        if state == State.IDLE and not self._shutting_down and not self._watchdog_tripped:
            bits |= 1 << reg.Bit.READY
        if state in packml.ACTING_STATES:
            bits |= 1 << reg.Bit.BUSY
        if state == State.COMPLETE:
            bits |= 1 << reg.Bit.DONE
        if self.image[reg.ERROR_CODE] != 0:
            bits |= 1 << reg.Bit.ERROR
        if self._rejected:
            bits |= 1 << reg.Bit.CMD_REJECTED
        if self.simulated:
            bits |= 1 << reg.Bit.SIMULATED
        if self._shown is not None and _int(self._shown.get("code")) == 0:
            bits |= 1 << reg.Bit.RESULT_VALID
        if self._shown is not None and _int(reg.record_value(
                self._shown, "health.verdict.code")) == ToolOutOfSpecification.code:
            bits |= 1 << reg.Bit.TOOL_OUT_OF_SPEC
        self.image.set_u16(reg.STATUS_BITS, bits)

    def _poll_health(self) -> None:
        bits = 0
        for bit, check in zip(
            (reg.Bit.ROBOT_OK, reg.Bit.CAMERA_X_OK, reg.Bit.CAMERA_Y_OK), self.health, strict=True
        ):
            try:
                ok = bool(check())
            except Exception:
                ok = False
            if ok:
                bits |= 1 << bit
        if self.disk_low is not None:
            try:
                low = bool(self.disk_low())
            except Exception:
                low = False
            if low:
                bits |= 1 << reg.Bit.DISK_LOW
        if bits != self._health_bits:
            self._health_bits = bits
            self._refresh_status()

    async def _heartbeat_loop(self) -> None:
        loop = asyncio.get_running_loop()
        next_tick = loop.time()
        while True:
            next_tick += self.heartbeat_period_s
            await asyncio.sleep(max(0.0, next_tick - loop.time()))
            self.image.set_u16(reg.HEARTBEAT_OUT, self.image[reg.HEARTBEAT_OUT] + 1)
            self._poll_health()

    def _heartbeat_in_changed(self) -> None:
        self._last_heartbeat_in_change = time.monotonic()
        if self._watchdog_tripped:
            log.info("PLC heartbeat is back")
            self._watchdog_tripped = False
            self._refresh_status()

    async def _watchdog_loop(self) -> None:
        assert self.watchdog_s is not None
        period = min(0.1, self.watchdog_s / 4)
        while True:
            await asyncio.sleep(period)
            stale = time.monotonic() - self._last_heartbeat_in_change
            if self._watchdog_tripped or stale < self.watchdog_s:
                continue
            log.error("PLC heartbeat unchanged for %.2f s: watchdog expired", stale)
            self._watchdog_tripped = True
            self.watchdog_trips += 1
            self.image.set_u16(reg.ERROR_CODE, PlcWatchdogExpired.code)
            if packml.allowed(self.state, Command.HOLD):
                self._transition(packml.next_state(self.state, Command.HOLD))
            self._refresh_status()


def _int(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return 0
    if isinstance(value, float) and not math.isfinite(value):
        return 0
    return int(value)
