"""What each instance Variable of the node table serves: its ``source`` evaluated on the
daemon's state (DaemonCore's register image and records, the tool table). Pure functions of a
snapshot; the server writes the ones that changed (pivotd.opcua.server)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from pivotd.daemon import packml
from pivotd.daemon.packml import Command, State
from pivotd.opcua import model, objects
from pivotd.plc import registers as reg

#: OPC UA built-in type of each data type NodeId the table uses (asyncua VariantType names)
VARIANT_OF: dict[str, str] = {
    "i=1": "Boolean", "i=5": "UInt16", "i=6": "Int32", "i=7": "UInt32", "i=10": "Float",
    "i=11": "Double", "i=12": "String", "i=13": "DateTime", "i=17": "NodeId",
    "i=21": "LocalizedText", f"ns={model.PACKML};i=11": "Int32",
}

#: NotActive: a sub-state machine whose parent state is not current
NOT_ACTIVE = object()


@dataclass(frozen=True)
class Snapshot:
    """What the values are computed from (read on the event loop in one go)."""

    words: tuple[int, ...]
    state: State
    watchdog_tripped: bool
    shown: Mapping[str, Any] | None
    last_good: Mapping[int, Mapping[str, Any]]
    tools: Mapping[int, Any]
    cell_name: str


def snapshot(core: Any, tools: Mapping[int, Any], cell_name: str) -> Snapshot:
    return Snapshot(tuple(core.image.words), core.state, core.watchdog_tripped,
                    core.shown_result, core.last_good_by_tool, tools, cell_name)


def _number(value: Any, index: int) -> Any:
    if index >= 0:
        if not isinstance(value, (list, tuple)) or len(value) <= index:
            return None
        value = value[index]
    return value


def _field(record: Mapping[str, Any] | None, key: str, index: int, data_type: str) -> Any:
    value = _number(record.get(key) if record else None, index)
    if data_type == objects.F64:
        return float(value) if isinstance(value, (int, float)) and not isinstance(
            value, bool) else math.nan
    if data_type == objects.U16:
        return int(value) & 0xFFFF if isinstance(value, (int, float)) and not isinstance(
            value, bool) and math.isfinite(value) else 0
    if data_type == objects.TEXT:
        return "" if value is None else str(value)
    if data_type == objects.TIME:
        if isinstance(value, (int, float)) and math.isfinite(value) and value > 0:
            return datetime.fromtimestamp(float(value), UTC)
        return datetime(1601, 1, 1, tzinfo=UTC)  # the OPC UA "no time" (MinDateTime)
    return value


def _machine_current(type_id: int, state: State) -> int:
    base, machine, execute = model.state_nodes(state)
    return {3: base, 2: machine, 1: execute}[type_id]


def available_states(type_id: int) -> list[str]:
    """The states pivotd uses in one machine (Suspend states: never)."""
    unused = {30, 31, 32}
    return [f"ns={model.PACKML};i={nid}" for nid, _name, _n, _p, owner in model.STATES
            if owner == type_id and nid not in unused]


def available_transitions(type_id: int, state: State, refused: set[Command]) -> list[str]:
    """The transitions of one machine that pivotd takes from ``state``: the automatic ones
    (state complete) and those of the commands allowed now (``refused``: commands the core
    refuses at the moment, the watchdog's Start/Unhold)."""
    current = set(model.state_nodes(state))
    out = []
    for nid, _name, source, target, cause, owner in model.TRANSITIONS:
        if owner != type_id or source not in current:
            continue
        command = next((c for m, _n, _o, c in model.METHODS if m == cause), None) if cause \
            else None
        by_command = (command is not None and command not in refused
                      and packml.allowed(state, command)
                      and target in model.state_nodes(packml.next_state(state, command)))
        # pivotd's own "state complete" (a job completing takes ExecuteToCompleting, whose
        # method ToComplete pivotd does not offer)
        if by_command or _automatic(state, source, target):
            out.append(f"ns={model.PACKML};i={nid}")
    return out


def _automatic(state: State, source: int, target: int) -> bool:
    """A transition without a cause is available when pivotd's own "state complete" takes
    it from the current state."""
    try:
        after = packml.completed_state(state)
    except packml.TransitionError:
        return False
    return target in model.state_nodes(after) and source in model.state_nodes(state)


def value_of(node: model.Node, snap: Snapshot) -> Any:
    """The value a Variable row serves now (NOT_ACTIVE for an inactive machine's state)."""
    source = node.source
    kind, _, arg = source.partition(":")
    words = snap.words
    if kind == "reg":
        return words[reg.ADDRESS[arg]]
    if kind == "bit":
        return bool(words[reg.STATUS_BITS] >> getattr(reg.Bit, arg) & 1)
    if kind == "watchdog":
        return snap.watchdog_tripped
    if kind == "state_name":
        return snap.state.name.capitalize()
    if kind == "error_text":
        return error_text(words[reg.ERROR_CODE])
    if kind == "cell_name":
        return snap.cell_name
    if kind in ("speed", "speed_setpoint"):
        if kind == "speed_setpoint":
            return 1.0
        return 1.0 if snap.state in (State.EXECUTE, State.STARTING, State.COMPLETING) else 0.0
    if kind == "states":
        return available_states(int(arg))
    if kind == "transitions":
        refused = {Command.START, Command.UNHOLD} if snap.watchdog_tripped else set()
        return available_transitions(int(arg), snap.state, refused)
    if kind.startswith("current"):
        nid = _machine_current(int(arg), snap.state)
        if nid == 0:
            return NOT_ACTIVE
        if kind == "current":
            return model.state_name(nid)
        if kind == "current_id":
            return f"ns={model.PACKML};i={nid}"
        return model.state_number(nid)
    if kind == "result":
        key, index = arg.rsplit(":", 1)
        return _field(snap.shown, key, int(index), node.data_type)
    if kind == "last_good":
        tool, key, index = arg.split(":")
        return _field(snap.last_good.get(int(tool)), key, int(index), node.data_type)
    if kind == "tool":
        tool, key, index = arg.split(":")
        entry = snap.tools.get(int(tool))
        if key == "id":
            return int(tool)
        return _field({key: getattr(entry, key, None)}, key, int(index), node.data_type)
    raise ValueError(f"node {node.node_id}: unknown source {source!r}")


def error_text(code: int) -> str:
    """The meaning of an error code (the class's first docstring line), "" for 0."""
    if code == 0:
        return ""
    from pivotd.web.errortable import error_info

    return error_info(code)["meaning"]
