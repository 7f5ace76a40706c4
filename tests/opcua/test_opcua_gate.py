"""Property: every OPC UA state method, from every state, for every role, answers what an
independent reading of PackML and pivotd's rules says, and a refused call changes nothing.

The oracle below is written from the PackML state model (ISA-TR88.00.02 / OPC 30050 Figure 15)
and docs/opcua.md, not from pivotd.daemon.packml's table. The calls go through the server's
own method callbacks (the code a Call runs), without a network: thousands of cases a second.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

from asyncua import ua
from asyncua.crypto.permission_rules import User, UserRole
from hypothesis import given, settings
from hypothesis import strategies as st

from pivotd.daemon.core import DaemonCore
from pivotd.daemon.packml import Command, State
from pivotd.opcua.config import OpcuaConfig
from pivotd.opcua.inprocess import InProcessServer
from pivotd.opcua.session import CURRENT_USER
from pivotd.plc import registers as reg
from tests.daemon_plc.plc_support import FakeStore, JobFactory
from tests.opcua.opcua_support import TOOLS, USERS

ALL = set(State) - {State.UNDEFINED}
NO_STOP = {State.STOPPED, State.STOPPING, State.ABORTING, State.ABORTED, State.CLEARING}
ORACLE: dict[str, set[State]] = {
    "Reset": {State.STOPPED, State.COMPLETE},
    "Start": {State.IDLE},
    "Stop": ALL - NO_STOP,
    "Hold": {State.EXECUTE},
    "Unhold": {State.HELD},
    "Abort": ALL - {State.ABORTING, State.ABORTED},
    "Clear": {State.ABORTED},
}
COMMANDS = {"Reset": Command.RESET, "Start": Command.START, "Stop": Command.STOP,
            "Hold": Command.HOLD, "Unhold": Command.UNHOLD, "Abort": Command.ABORT,
            "Clear": Command.CLEAR}
ROLES = {"operator": User(role=UserRole.User, name="op"),
         "monitor": User(role=UserRole.User, name="mon"),
         "anonymous": User(role=UserRole.Anonymous, name=None),
         "stranger": User(role=UserRole.User, name="nobody")}


def expected(method: str, state: State, role: str, tripped: bool, stopping: bool,
             job: int, tool: int) -> str:
    if role != "operator":
        return "BadUserAccessDenied"
    if stopping or state not in ORACLE[method] or (tripped and method in ("Start", "Unhold")):
        return "BadInvalidState"
    if method == "Start" and (job not in (1, 2, 3, 4) or tool not in TOOLS):
        return "BadOutOfRange"
    return "Good"


@settings(max_examples=400, deadline=None)
@given(method=st.sampled_from(sorted(ORACLE)), state=st.sampled_from(sorted(ALL)),
       role=st.sampled_from(sorted(ROLES)), tripped=st.booleans(),
       stopping=st.booleans(), job=st.sampled_from([0, 1, 4, 5]),
       tool=st.sampled_from([0, 1, 3, 9]), ack=st.integers(0, 0xFFFF),
       held_seq=st.integers(0, 0xFFFF))
def test_state_methods_follow_the_oracle(method: str, state: State, role: str, tripped: bool,
                                         stopping: bool, job: int, tool: int, ack: int,
                                         held_seq: int) -> None:
    async def body() -> None:
        core = DaemonCore(JobFactory(step_s=10.0), TOOLS.keys(), FakeStore())
        server = InProcessServer(OpcuaConfig(port=0, users=USERS), core, TOOLS, "cell",
                             Path("."))
        core._machine.state = state  # the state under test, as if reached
        core.image.set_u16(reg.STATE, state)
        core._watchdog_tripped = tripped
        core._shutting_down = stopping
        for address, value in ((reg.JOB, job), (reg.TOOL_ID, tool), (reg.ACK_SEQ, ack),
                               (reg.CMD_SEQ, held_seq)):
            core.image.set_u16(address, value)
        before = list(core.image.words)
        callback = server._command_callback(method, COMMANDS[method])
        token = CURRENT_USER.set(ROLES[role])
        try:
            answer = await callback(ua.NodeId(1, 3))
        finally:
            CURRENT_USER.reset(token)
        status = answer.name if isinstance(answer, ua.StatusCode) else "Good"
        assert status == expected(method, state, role, tripped, stopping, job, tool)
        if status != "Good":
            assert core.image.words == before and core.state == state
        else:
            seq = max(ack, held_seq) % 0xFFFF + 1
            assert core.image[reg.ACK_SEQ] == seq and 1 <= seq <= 0xFFFF
            assert core.state != state or method == "Abort" and state == State.ABORTING
            if method == "Start":
                assert core.image[reg.ACTIVE_JOB] in (0, job)
        for task in list(core._tasks) + ([core._job_task] if core._job_task else []):
            task.cancel()
        await asyncio.gather(*core._tasks, return_exceptions=True)

    asyncio.run(body())


# where each state goes by itself ("state complete"), from the PackML state model
AUTOMATIC = {State.RESETTING: State.IDLE, State.STARTING: State.EXECUTE,
             State.EXECUTE: State.COMPLETING, State.COMPLETING: State.COMPLETE,
             State.HOLDING: State.HELD, State.UNHOLDING: State.EXECUTE,
             State.STOPPING: State.STOPPED, State.ABORTING: State.ABORTED,
             State.CLEARING: State.STOPPED}
# OPC 30050 transitions (BrowseName: from, to, the pivotd command causing it or None),
# written from the specification's Tables 6, 8 and 10
SPEC_TRANSITIONS = {
    "ClearedToAborting": ("Cleared", State.ABORTING, "Abort"),
    "AbortingToAborted": (State.ABORTING, State.ABORTED, None),
    "AbortedToCleared": (State.ABORTED, State.CLEARING, "Clear"),
    "RunningToStopping": ("Running", State.STOPPING, "Stop"),
    "StoppingToStopped": (State.STOPPING, State.STOPPED, None),
    "ClearingToStopped": (State.CLEARING, State.STOPPED, None),
    "StoppedToRunning": (State.STOPPED, State.RESETTING, "Reset"),
    "ResettingToIdle": (State.RESETTING, State.IDLE, None),
    "IdleToStarting": (State.IDLE, State.STARTING, "Start"),
    "StartingToExecute": (State.STARTING, State.EXECUTE, None),
    "ExecuteToHolding": (State.EXECUTE, State.HOLDING, "Hold"),
    "HoldingToHeld": (State.HOLDING, State.HELD, None),
    "HeldToUnholding": (State.HELD, State.UNHOLDING, "Unhold"),
    "UnholdingToExecute": (State.UNHOLDING, State.EXECUTE, None),
    "ExecuteToCompleting": (State.EXECUTE, State.COMPLETING, None),
    "CompletingToComplete": (State.COMPLETING, State.COMPLETE, None),
    "CompleteToResetting": (State.COMPLETE, State.RESETTING, "Reset"),
}
CLEARED = ALL - {State.ABORTING, State.ABORTED}
RUNNING = CLEARED - {State.STOPPED, State.STOPPING, State.CLEARING}


def test_available_transitions_follow_the_oracle() -> None:
    from pivotd.opcua import model
    from pivotd.opcua.values import available_transitions

    names = {f"ns=2;i={nid}": name for nid, name, *_ in model.TRANSITIONS}
    for state in sorted(ALL - {State.SUSPENDING, State.SUSPENDED, State.UNSUSPENDING}):
        for tripped in (False, True):
            refused = {Command.START, Command.UNHOLD} if tripped else set()
            got = {names[n] for machine in (3, 2, 1)
                   for n in available_transitions(machine, state, refused)}
            expected = set()
            for name, (source, target, method) in SPEC_TRANSITIONS.items():
                here = (state in CLEARED if source == "Cleared" else
                        state in RUNNING if source == "Running" else state == source)
                if not here:
                    continue
                if method is None:
                    if AUTOMATIC.get(state) == target:
                        expected.add(name)
                elif state in ORACLE[method] and not (tripped and method in ("Start",
                                                                             "Unhold")):
                    expected.add(name)
            assert got == expected, (state, tripped, got ^ expected)
