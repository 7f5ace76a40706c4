"""The PackML state machine of the daemon, as a pure function of (state, command).

Numbering follows PackTags v3 (ISA-TR88.00.02; Beckhoff Tc3_PackML ``E_PMLState`` /
``E_PMLCommand``), which is what the PLC reads in the STATE register and writes to CMD_CODE.
OPC 30050 (OPC UA for PackML) gives its states these same numbers as StateNumber
(pivotd.opcua.model); OPC UA for TMC's StateEnumeration numbers them differently, which pivotd
never uses.

Acting states (Resetting, Starting, Execute, Completing, Stopping, Aborting, Clearing, Holding,
Unholding, Suspending, Unsuspending) end on "state complete" (SC), which :func:`completed_state`
maps to the following wait state. Commands move from a state to an acting state; the table is
PackML's base model:

- Stopped -Reset-> Resetting -SC-> Idle -Start-> Starting -SC-> Execute -SC-> Completing -SC->
  Complete -Reset-> Resetting
- Execute -Hold-> Holding -SC-> Held -Unhold-> Unholding -SC-> Execute
- Stop from every state except Stopped, Stopping, Aborting, Aborted and Clearing -> Stopping
  -SC-> Stopped
- Abort from every state except Aborting and Aborted -> Aborting -SC-> Aborted -Clear->
  Clearing -SC-> Stopped

Suspend (6) and Unsuspend (7) are not offered to the PLC: pivotd has no upstream/downstream
starvation to wait for, so Suspending/Suspended/Unsuspending are numbered but unreachable.
"""

from __future__ import annotations

from enum import IntEnum


class State(IntEnum):
    """PackTags ``StateCurrent`` numbers (register STATE)."""

    UNDEFINED = 0
    CLEARING = 1
    STOPPED = 2
    STARTING = 3
    IDLE = 4
    SUSPENDED = 5
    EXECUTE = 6
    STOPPING = 7
    ABORTING = 8
    ABORTED = 9
    HOLDING = 10
    HELD = 11
    UNHOLDING = 12
    SUSPENDING = 13
    UNSUSPENDING = 14
    RESETTING = 15
    COMPLETING = 16
    COMPLETE = 17


class Command(IntEnum):
    """PackTags ``CntrlCmd`` numbers the PLC may write to CMD_CODE (6/7 Suspend are not offered)."""

    RESET = 1
    START = 2
    STOP = 3
    HOLD = 4
    UNHOLD = 5
    ABORT = 8
    CLEAR = 9


#: The state the daemon is in after start-up.
INITIAL_STATE = State.STOPPED

#: Acting state -> the state it ends in when its work is done (PackML "state complete").
_STATE_COMPLETE: dict[State, State] = {
    State.CLEARING: State.STOPPED,
    State.STARTING: State.EXECUTE,
    State.EXECUTE: State.COMPLETING,
    State.STOPPING: State.STOPPED,
    State.ABORTING: State.ABORTED,
    State.HOLDING: State.HELD,
    State.UNHOLDING: State.EXECUTE,
    State.SUSPENDING: State.SUSPENDED,
    State.UNSUSPENDING: State.EXECUTE,
    State.RESETTING: State.IDLE,
    State.COMPLETING: State.COMPLETE,
}

ACTING_STATES: frozenset[State] = frozenset(_STATE_COMPLETE)
WAIT_STATES: frozenset[State] = frozenset(State) - ACTING_STATES

_NO_STOP: frozenset[State] = frozenset(
    {State.STOPPED, State.STOPPING, State.ABORTING, State.ABORTED, State.CLEARING}
)
_NO_ABORT: frozenset[State] = frozenset({State.ABORTING, State.ABORTED})

#: (state, command) -> target state, for every allowed pair.
TRANSITIONS: dict[tuple[State, Command], State] = {
    (State.STOPPED, Command.RESET): State.RESETTING,
    (State.COMPLETE, Command.RESET): State.RESETTING,
    (State.IDLE, Command.START): State.STARTING,
    (State.EXECUTE, Command.HOLD): State.HOLDING,
    (State.HELD, Command.UNHOLD): State.UNHOLDING,
    (State.ABORTED, Command.CLEAR): State.CLEARING,
}
for _state in State:
    if _state not in _NO_STOP:
        TRANSITIONS[(_state, Command.STOP)] = State.STOPPING
    if _state not in _NO_ABORT:
        TRANSITIONS[(_state, Command.ABORT)] = State.ABORTING
del _state


class TransitionError(ValueError):
    """A command that PackML does not allow in the current state, or SC of a wait state."""


def is_command(code: int) -> bool:
    """True if ``code`` is one of the CMD_CODE values pivotd accepts (1-5, 8, 9)."""
    return code in Command._value2member_map_


def allowed(state: int, command: int) -> bool:
    """True if PackML allows ``command`` in ``state`` (both given as their numbers)."""
    try:
        return (State(state), Command(command)) in TRANSITIONS
    except ValueError:
        return False


def next_state(state: int, command: int) -> State:
    """The acting state ``command`` leads to from ``state``; TransitionError if not allowed."""
    try:
        key = (State(state), Command(command))
    except ValueError as exc:
        raise TransitionError(f"unknown state {state} or command {command}") from exc
    try:
        return TRANSITIONS[key]
    except KeyError:
        raise TransitionError(
            f"command {key[1].name} is not allowed in state {key[0].name}"
        ) from None


def completed_state(state: int) -> State:
    """The wait (or next acting) state an acting state ends in; TransitionError otherwise."""
    try:
        return _STATE_COMPLETE[State(state)]
    except (KeyError, ValueError):
        raise TransitionError(f"state {state} is not an acting state") from None


class StateMachine:
    """A PackML state holder: starts in Stopped, moves by commands and by state complete."""

    def __init__(self, state: State = INITIAL_STATE) -> None:
        self.state: State = State(state)

    def allowed(self, command: int) -> bool:
        return allowed(self.state, command)

    def command(self, command: int) -> State:
        """Apply a command; returns the new (acting) state, TransitionError if not allowed."""
        self.state = next_state(self.state, command)
        return self.state

    def complete(self) -> State:
        """The current acting state is done: move to its successor and return it."""
        self.state = completed_state(self.state)
        return self.state
