"""The OPC UA address space as data: the rows of the node table (pivotd.opcua.table puts
them together with pivotd's own objects) from which the server, docs/opcua.md and the tests
are generated. This module: the row type and the PackML part.

Two namespaces beside the standard ones (0: OPC UA, 1: the server's own): ``PACKML``
(index 2, ``http://opcfoundation.org/UA/PackML/``, OPC 30050 v1.01)
holds the specification's types with its numeric NodeIds and BrowseNames (Tables 3-10 of the
specification: PackMLBaseObjectType i=6, PackMLStatusObjectType i=4,
PackMLAdminObjectType i=5, PackMLBaseStateMachineType i=3, PackMLMachineStateMachineType i=2,
PackMLExecuteStateMachineType i=1, their states, transitions and methods) and the
PackMLObjects folder (i=72); ``PIVOTD`` (index 3) holds the cell's instance of
PackMLBaseObjectType and pivotd's own objects, with string NodeIds that are their browse
paths (``ns=3;s=Cell.BaseStateMachine.CurrentState``).

A row is one node. ``node_id`` and ``parent`` are NodeId strings (``ns=2;i=88``, ``i=85`` for
the standard Objects folder); ``browse_name`` is ``<namespace index>:<name>``; ``reference``
is the reference type from the parent (HasComponent, HasProperty, HasSubtype, Organizes,
HasSubStateMachine); ``type_definition`` the TypeDefinition of an Object/Variable (a standard
one as ``i=...``). ``source`` names what the server serves in an instance Variable (see
:mod:`pivotd.opcua.server`); ``method`` what a Method does; ``unit`` the engineering unit
(:data:`UNITS`, UNECE codes). State rows carry their StateNumber (``value``), which in OPC
30050 is the PackTags number pivotd already serves in the STATE register; transition rows
their FromState/ToState/HasCause targets.

Suspend, Unsuspend and ToComplete are in the types (the specification declares them, optional)
but not on the instance: pivotd has no starved/blocked line to wait for and its jobs complete
themselves, which OPC 30050 allows (a state machine may restrict its transitions).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from pivotd.daemon.packml import Command, State

PACKML_URI = "http://opcfoundation.org/UA/PackML/"
PIVOTD_URI = "urn:pivotd:opcua"
PACKML = 2
PIVOTD = 3
PK = f"{PACKML}:"  # the BrowseName prefix of the PackML namespace

# standard NodeIds (OPC 10000-3/-5/-8/-16) used below
OBJECTS_FOLDER = "i=85"
BASE_OBJECT_TYPE = "i=58"
FOLDER_TYPE = "i=61"
BASE_DATA_VARIABLE = "i=63"
PROPERTY_TYPE = "i=68"
FINITE_STATE_MACHINE_TYPE = "i=2771"
FINITE_STATE_VARIABLE_TYPE = "i=2760"
STATE_TYPE = "i=2307"
TRANSITION_TYPE = "i=2310"
ANALOG_ITEM_TYPE = "i=2368"
BASE_ANALOG_TYPE = "i=15318"
STRUCTURE = "i=22"
ENUMERATION = "i=29"


@dataclass(frozen=True)
class Unit:
    """An EUInformation: UNECE Recommendation 20 code, its UnitId (OPC 10000-8 5.6.3) and
    display name."""

    code: str
    display: str
    description: str

    @property
    def unit_id(self) -> int:
        """The UNECE code packed into an Int32 as OPC 10000-8 defines it."""
        value = 0
        for char in self.code.encode("ascii"):
            value = (value << 8) | char
        return value


UNECE_NAMESPACE = "http://www.opcfoundation.org/UA/units/un/cefact"
UNITS: dict[str, Unit] = {
    "mm": Unit("MMT", "mm", "millimetre"),
    "um": Unit("4H", "\u00b5m", "micrometre"),
    "%": Unit("P1", "%", "percent"),
    "s": Unit("SEC", "s", "second"),
}


@dataclass(frozen=True)
class Node:
    """One node of the address space (see the module docstring)."""

    node_id: str
    browse_name: str
    node_class: str  # ObjectType, Object, Variable, Method, DataType
    parent: str
    reference: str
    type_definition: str = ""
    data_type: str = ""
    value_rank: int = -1  # -1 scalar, 1 one-dimensional array
    rule: str = ""  # modelling rule of a type's declaration: Mandatory / Optional
    value: Any = None  # a constant value (StateNumber, PackMLVersion, a type's constants)
    source: str = ""  # what an instance Variable serves (pivotd.opcua.server.SOURCES)
    writable: bool = False  # an operator may write it (the write goes through DaemonCore)
    method: str = ""  # what an instance Method does (pivotd.opcua.server)
    inputs: tuple[tuple[str, str, str], ...] = ()  # (name, data type, description)
    outputs: tuple[tuple[str, str, str], ...] = ()
    unit: str = ""
    links: tuple[tuple[str, str], ...] = ()  # further references (type, target NodeId)
    doc: str = ""
    abstract: bool = False

    @property
    def name(self) -> str:
        return self.browse_name.split(":", 1)[1]

    @property
    def namespace(self) -> int:
        return int(self.browse_name.split(":", 1)[0])


def _p(i: int) -> str:
    return f"ns={PACKML};i={i}"


def _s(path: str) -> str:
    return f"ns={PIVOTD};s={path}"


# --- the PackML types (OPC 30050 6.3) -----------------------------------------------------------
#: (NodeId, BrowseName, StateNumber, StateNumber property NodeId, owning type) of every state.
STATES: tuple[tuple[int, str, int, int, int], ...] = (
    (61, "Aborting", 8, 168, 3), (62, "Aborted", 9, 169, 3), (71, "Cleared", 19, 178, 3),
    (53, "Stopped", 2, 155, 2), (54, "Stopping", 7, 156, 2), (55, "Clearing", 1, 157, 2),
    (75, "Running", 18, 171, 2),
    (27, "Resetting", 15, 127, 1), (28, "Idle", 4, 128, 1), (29, "Starting", 3, 129, 1),
    (30, "Suspending", 13, 130, 1), (31, "Suspended", 5, 131, 1),
    (32, "Unsuspending", 14, 132, 1), (33, "Holding", 10, 133, 1), (34, "Held", 11, 134, 1),
    (35, "Unholding", 12, 135, 1), (36, "Execute", 6, 136, 1), (37, "Completing", 16, 137, 1),
    (38, "Complete", 17, 138, 1),
)
#: (NodeId, BrowseName, from state, to state, causing method or 0, owning type).
TRANSITIONS: tuple[tuple[int, str, int, int, int, int], ...] = (
    (65, "AbortedToCleared", 62, 71, 363, 3), (66, "AbortingToAborted", 61, 62, 0, 3),
    (67, "ClearedToAborting", 71, 61, 364, 3),
    (57, "StoppingToStopped", 54, 53, 0, 2), (58, "ClearingToStopped", 55, 53, 0, 2),
    (59, "StoppedToRunning", 53, 75, 376, 2), (60, "RunningToStopping", 75, 54, 375, 2),
    (39, "ResettingToIdle", 27, 28, 0, 1), (40, "IdleToStarting", 28, 29, 369, 1),
    (41, "StartingToExecute", 29, 36, 0, 1), (42, "ExecuteToSuspending", 36, 30, 367, 1),
    (43, "SuspendingToSuspended", 30, 31, 0, 1), (44, "UnsuspendingToExecute", 32, 36, 0, 1),
    (45, "ExecuteToHolding", 36, 33, 366, 1), (46, "HoldingToHeld", 33, 34, 0, 1),
    (47, "HeldToUnholding", 34, 35, 368, 1), (48, "UnholdingToExecute", 35, 36, 0, 1),
    (49, "ExecuteToCompleting", 36, 37, 365, 1), (50, "CompletingToComplete", 37, 38, 0, 1),
    (51, "CompleteToResetting", 38, 27, 361, 1), (52, "SuspendedToUnsuspending", 31, 32, 372, 1),
    (99, "StartingToHolding", 29, 33, 366, 1), (100, "UnsuspendingToHolding", 32, 33, 366, 1),
    (101, "SuspendedToHolding", 31, 33, 366, 1), (102, "SuspendingToHolding", 30, 33, 366, 1),
    (103, "UnholdingToHolding", 35, 33, 366, 1),
)
#: (NodeId, BrowseName, owning type, pivotd command or None: not on the instance).
METHODS: tuple[tuple[int, str, int, Command | None], ...] = (
    (364, "Abort", 3, Command.ABORT), (363, "Clear", 3, Command.CLEAR),
    (375, "Stop", 2, Command.STOP), (376, "Reset", 2, Command.RESET),
    (361, "Reset", 1, Command.RESET), (369, "Start", 1, Command.START),
    (366, "Hold", 1, Command.HOLD), (368, "Unhold", 1, Command.UNHOLD),
    (367, "Suspend", 1, None), (372, "Unsuspend", 1, None), (365, "ToComplete", 1, None),
)
#: The three state machines: (type NodeId, declaration under PackMLBaseObjectType, its
#: AvailableStates, AvailableTransitions, CurrentState, CurrentState.Id, instance path).
MACHINES: tuple[tuple[int, int, int, int, int, int, str], ...] = (
    (3, 88, 259, 202, 272, 273, "Cell.BaseStateMachine"),
    (2, 89, 214, 213, 262, 263, "Cell.BaseStateMachine.MachineState"),
    (1, 90, 223, 222, 266, 227, "Cell.BaseStateMachine.MachineState.ExecuteState"),
)
#: AvailableStates/AvailableTransitions declared directly on each state machine type.
_TYPE_LISTS = {3: (167, 158), 2: (153, 154), 1: (125, 126)}
#: the sub-state machine each machine type declares (MachineState in Cleared, ExecuteState in
#: Running): (type, declaration, its type, parent state, AvailableStates, AvailableTransitions,
#: CurrentState, CurrentState.Id)
_SUB_MACHINES = ((3, 64, 2, 71, 212, 204, 172, 173), (2, 56, 1, 75, 177, 160, 161, 162))

PACKML_VERSION = "TR88.00.02-2015"
#: ProductionMaintenanceModeEnum (PackML i=11): pivotd runs in Produce (1) only.
UNIT_MODES = {0: "Invalid", 1: "Produce", 2: "Maintenance", 3: "Manual"}
PRODUCE = 1

def state_nodes(state: State) -> tuple[int, int, int]:
    """Where a pivotd state is in the three machines: the current state's PackML NodeId in
    the base, machine and execute state machine (0: that machine is not active)."""
    base = {State.ABORTING: 61, State.ABORTED: 62}.get(state, 71)
    if base != 71:
        return base, 0, 0
    machine = {State.CLEARING: 55, State.STOPPED: 53, State.STOPPING: 54,
               State.UNDEFINED: 53}.get(state, 75)
    if machine != 75:
        return base, machine, 0
    execute = {State.RESETTING: 27, State.IDLE: 28, State.STARTING: 29, State.SUSPENDING: 30,
               State.SUSPENDED: 31, State.UNSUSPENDING: 32, State.HOLDING: 33, State.HELD: 34,
               State.UNHOLDING: 35, State.EXECUTE: 36, State.COMPLETING: 37,
               State.COMPLETE: 38}[state]
    return base, machine, execute


def state_name(node: int) -> str:
    return next(name for nid, name, *_ in STATES if nid == node)


def state_number(node: int) -> int:
    return next(number for nid, _, number, *_ in STATES if nid == node)


def _type_rows() -> Iterator[Node]:
    yield Node(_p(11), f"{PK}ProductionMaintenanceModeEnum", "DataType", ENUMERATION, "HasSubtype",
               value=UNIT_MODES, doc="Invalid 0, Produce 1, Maintenance 2, Manual 3")
    yield Node(_p(16), f"{PK}PackMLDescriptorDataType", "DataType", STRUCTURE, "HasSubtype",
               doc="ID, Name, Unit, Value: a parameter")
    yield Node(_p(18), f"{PK}PackMLProductDataType", "DataType", STRUCTURE, "HasSubtype",
               doc="ProductID, ProcessVariables, Ingredients")
    for nid, name, doc in ((3, "PackMLBaseStateMachineType", "the top-level state machine"),
                           (2, "PackMLMachineStateMachineType", "the sub-states of Cleared"),
                           (1, "PackMLExecuteStateMachineType", "the sub-states of Running")):
        yield Node(_p(nid), f"{PK}{name}", "ObjectType", FINITE_STATE_MACHINE_TYPE, "HasSubtype",
                   doc=doc)
        states_id, transitions_id = _TYPE_LISTS[nid]
        yield from _fsm_lists(nid, states_id, transitions_id)
    for nid, name, number, number_id, owner in STATES:
        yield Node(_p(nid), f"{PK}{name}", "Object", _p(owner), "HasComponent", STATE_TYPE,
                   doc=f"StateNumber {number}")
        yield Node(_p(number_id), "0:StateNumber", "Variable", _p(nid), "HasProperty",
                   PROPERTY_TYPE, "i=7", rule="Mandatory", value=number)
    for owner, decl, sub_type, parent_state, avs, avt, cur, cur_id in _SUB_MACHINES:
        sub = "MachineState" if sub_type == 2 else "ExecuteState"
        yield Node(_p(decl), f"{PK}{sub}", "Object", _p(owner), "HasComponent", _p(sub_type),
                   rule="Mandatory", links=(("HasSubStateMachine<", _p(parent_state)),),
                   doc=f"the sub-state machine of {state_name(parent_state)}")
        yield from _fsm_children(decl, avs, avt, cur, cur_id)
    for nid, name, source, target, cause, owner in TRANSITIONS:
        links = [("FromState", _p(source)), ("ToState", _p(target))]
        if cause:
            links.append(("HasCause", _p(cause)))
        yield Node(_p(nid), f"{PK}{name}", "Object", _p(owner), "HasComponent", TRANSITION_TYPE,
                   links=tuple(links))
    for nid, name, owner, _command in METHODS:
        inputs = (("Parameter", _p(16) + "[]", "parameters of the Start (pivotd: none; the "
                   "job and tool are Pivotd.Job / Pivotd.ToolId)"),) if name == "Start" else ()
        yield Node(_p(nid), f"{PK}{name}", "Method", _p(owner), "HasComponent", rule="Optional",
                   inputs=inputs)
    # PackMLStatusObjectType (Table 4): the mandatory variables
    yield Node(_p(4), f"{PK}PackMLStatusObjectType", "ObjectType", BASE_OBJECT_TYPE, "HasSubtype",
               doc="the status information")
    yield from _status_children(4, (232, 233, 211, 224, 219, 220, 200, 193))
    # PackMLAdminObjectType (Table 5): every member is optional; pivotd serves none of them
    yield Node(_p(5), f"{PK}PackMLAdminObjectType", "ObjectType", BASE_OBJECT_TYPE, "HasSubtype",
               doc="the admin information (all members optional; pivotd's figures are in "
                   "Pivotd)")
    # PackMLBaseObjectType (Table 3)
    yield Node(_p(6), f"{PK}PackMLBaseObjectType", "ObjectType", BASE_OBJECT_TYPE, "HasSubtype",
               doc="one PackML machine")
    yield Node(_p(73), f"{PK}Admin", "Object", _p(6), "HasComponent", _p(5), rule="Mandatory")
    yield Node(_p(87), f"{PK}Status", "Object", _p(6), "HasComponent", _p(4), rule="Mandatory")
    yield from _status_children(87, (255, 256, 274, 275, 257, 258, 225, 290))
    yield Node(_p(88), f"{PK}BaseStateMachine", "Object", _p(6), "HasComponent", _p(3),
               rule="Mandatory")
    yield from _fsm_children(88, 259, 202, 272, 273)
    yield Node(_p(89), f"{PK}MachineState", "Object", _p(88), "HasComponent", _p(2),
               rule="Mandatory")
    yield from _fsm_children(89, 214, 213, 262, 263)
    yield Node(_p(90), f"{PK}ExecuteState", "Object", _p(89), "HasComponent", _p(1),
               rule="Mandatory")
    yield from _fsm_children(90, 223, 222, 266, 227)
    yield Node(_p(221), f"{PK}PackMLVersion", "Variable", _p(6), "HasProperty", PROPERTY_TYPE,
               "i=12", rule="Optional")
    yield Node(_p(218), f"{PK}TagID", "Variable", _p(6), "HasProperty", PROPERTY_TYPE, "i=12",
               rule="Optional")
    for nid, name, inputs in _BASE_METHODS:
        yield Node(_p(nid), f"{PK}{name}", "Method", _p(6), "HasComponent", rule="Mandatory",
                   inputs=inputs)
    yield Node(_p(72), f"{PK}PackMLObjects", "Object", OBJECTS_FOLDER, "Organizes", FOLDER_TYPE,
               doc="the folder of the PackML machines")


#: the mandatory methods of PackMLBaseObjectType: (NodeId, BrowseName, input arguments)
_BASE_METHODS = (
    (400, "SetMachSpeed", (("RequestedMachineSpeed", "i=10", "the target machine speed"),)),
    (401, "SetProduct", (("Product", _p(18) + "[]", "product definitions"),)),
    (402, "SetParameter", (("Parameter", _p(16) + "[]", "parameters"),)),
    (362, "SetUnitMode", (("RequestedMode", "i=6", "the requested unit mode"),)),
)


def _fsm_lists(parent: int, states: int, transitions: int) -> Iterator[Node]:
    yield Node(_p(states), "0:AvailableStates", "Variable", _p(parent), "HasComponent",
               BASE_DATA_VARIABLE, "i=17", 1, "Mandatory")
    yield Node(_p(transitions), "0:AvailableTransitions", "Variable", _p(parent),
               "HasComponent", BASE_DATA_VARIABLE, "i=17", 1, "Mandatory")


def _fsm_children(parent: int, states: int, transitions: int, current: int,
                  current_id: int) -> Iterator[Node]:
    yield from _fsm_lists(parent, states, transitions)
    yield Node(_p(current), "0:CurrentState", "Variable", _p(parent), "HasComponent",
               FINITE_STATE_VARIABLE_TYPE, "i=21", rule="Mandatory")
    yield Node(_p(current_id), "0:Id", "Variable", _p(current), "HasProperty", PROPERTY_TYPE,
               "i=17", rule="Mandatory")


def _status_children(parent: int, ids: tuple[int, ...]) -> Iterator[Node]:
    cur, cur_range, blocked, starved, speed, speed_range, mode, modes = ids
    yield Node(_p(cur), f"{PK}CurMachSpeed", "Variable", _p(parent), "HasComponent",
               ANALOG_ITEM_TYPE, "i=10", rule="Mandatory")
    yield Node(_p(cur_range), "0:EURange", "Variable", _p(cur), "HasProperty", PROPERTY_TYPE,
               "i=884", rule="Mandatory")
    yield Node(_p(blocked), f"{PK}EquipmentBlocked", "Variable", _p(parent), "HasComponent",
               BASE_DATA_VARIABLE, "i=1", rule="Mandatory")
    yield Node(_p(starved), f"{PK}EquipmentStarved", "Variable", _p(parent), "HasComponent",
               BASE_DATA_VARIABLE, "i=1", rule="Mandatory")
    yield Node(_p(speed), f"{PK}MachSpeed", "Variable", _p(parent), "HasComponent",
               ANALOG_ITEM_TYPE, "i=10", rule="Mandatory")
    yield Node(_p(speed_range), "0:EURange", "Variable", _p(speed), "HasProperty",
               PROPERTY_TYPE, "i=884", rule="Mandatory")
    yield Node(_p(mode), f"{PK}UnitModeCurrent", "Variable", _p(parent), "HasComponent",
               BASE_DATA_VARIABLE, _p(11), rule="Mandatory")
    yield Node(_p(modes), f"{PK}UnitSupportedModes", "Variable", _p(parent), "HasProperty",
               PROPERTY_TYPE, "i=17", rule="Mandatory")


# --- the cell's instance (PIVOTD namespace) -----------------------------------------------------
def _instance_rows() -> Iterator[Node]:
    cell = "Cell"
    yield Node(_s(cell), f"{PIVOTD}:Cell", "Object", _p(72), "Organizes", _p(6),
               doc="the cell: one PackMLBaseObjectType")
    yield Node(_s("Cell.PackMLVersion"), f"{PK}PackMLVersion", "Variable", _s(cell),
               "HasProperty", PROPERTY_TYPE, "i=12", value=PACKML_VERSION)
    yield Node(_s("Cell.TagID"), f"{PK}TagID", "Variable", _s(cell), "HasProperty", PROPERTY_TYPE,
               "i=12", source="cell_name", doc="cell.name (else the host name)")
    yield Node(_s("Cell.Admin"), f"{PK}Admin", "Object", _s(cell), "HasComponent", _p(5))
    status = "Cell.Status"
    yield Node(_s(status), f"{PK}Status", "Object", _s(cell), "HasComponent", _p(4))
    for name, source, doc in (("CurMachSpeed", "speed", "1 while a job runs, else 0 (jobs)"),
                              ("MachSpeed", "speed_setpoint", f"{PK} one job at a time")):
        yield Node(_s(f"{status}.{name}"), f"{PK}{name}", "Variable", _s(status), "HasComponent",
                   ANALOG_ITEM_TYPE, "i=10", source=source, doc=doc)
        yield Node(_s(f"{status}.{name}.EURange"), "0:EURange", "Variable",
                   _s(f"{status}.{name}"), "HasProperty", PROPERTY_TYPE, "i=884",
                   value=(0.0, 1.0))
    yield Node(_s(f"{status}.EquipmentBlocked"), f"{PK}EquipmentBlocked", "Variable", _s(status),
               "HasComponent", BASE_DATA_VARIABLE, "i=1", value=False,
               doc="always false: no downstream equipment")
    yield Node(_s(f"{status}.EquipmentStarved"), f"{PK}EquipmentStarved", "Variable", _s(status),
               "HasComponent", BASE_DATA_VARIABLE, "i=1", value=False,
               doc="always false: no upstream equipment")
    yield Node(_s(f"{status}.UnitModeCurrent"), f"{PK}UnitModeCurrent", "Variable", _s(status),
               "HasComponent", BASE_DATA_VARIABLE, _p(11), value=PRODUCE, doc="1 Produce")
    yield Node(_s(f"{status}.UnitSupportedModes"), f"{PK}UnitSupportedModes", "Variable",
               _s(status), "HasProperty", PROPERTY_TYPE, "i=17", value=_p(11),
               doc="PackML i=11: ProductionMaintenanceModeEnum (pivotd: Produce only)")
    for type_id, _decl, *_ids, path in MACHINES:
        parent = path.rsplit(".", 1)[0]
        yield Node(_s(path), f"{PK}{path.rsplit('.', 1)[1]}", "Object", _s(parent),
                   "HasComponent", _p(type_id))
        yield Node(_s(f"{path}.AvailableStates"), "0:AvailableStates", "Variable", _s(path),
                   "HasComponent", BASE_DATA_VARIABLE, "i=17", 1, source=f"states:{type_id}",
                   doc="the states pivotd uses in this machine")
        yield Node(_s(f"{path}.AvailableTransitions"), "0:AvailableTransitions", "Variable",
                   _s(path), "HasComponent", BASE_DATA_VARIABLE, "i=17", 1,
                   source=f"transitions:{type_id}",
                   doc="the transitions pivotd takes from the current state")
        yield Node(_s(f"{path}.CurrentState"), "0:CurrentState", "Variable", _s(path),
                   "HasComponent", FINITE_STATE_VARIABLE_TYPE, "i=21",
                   source=f"current:{type_id}",
                   doc="the state's name (BadStateNotActive while the machine is inactive)")
        yield Node(_s(f"{path}.CurrentState.Id"), "0:Id", "Variable", _s(f"{path}.CurrentState"),
                   "HasProperty", PROPERTY_TYPE, "i=17", source=f"current_id:{type_id}",
                   doc="the state's NodeId (a PackML state)")
        yield Node(_s(f"{path}.CurrentState.Number"), "0:Number", "Variable",
                   _s(f"{path}.CurrentState"), "HasProperty", PROPERTY_TYPE, "i=7",
                   source=f"current_number:{type_id}",
                   doc="the state's StateNumber (= the PackTags number of STATE)")
        for _nid, name, owner, command in METHODS:
            if owner == type_id and command is not None:
                yield Node(_s(f"{path}.{name}"), f"{PK}{name}", "Method", _s(path),
                           "HasComponent", method=f"command:{command.name}",
                           inputs=_p_inputs(name),
                           doc=f"PackML {command.name.capitalize()} (CMD_CODE "
                               f"{command.value})")
    for _nid, name, inputs in _BASE_METHODS:
        yield Node(_s(f"Cell.{name}"), f"{PK}{name}", "Method", _s(cell), "HasComponent",
                   method=name, inputs=inputs)


def _p_inputs(name: str) -> tuple[tuple[str, str, str], ...]:
    if name != "Start":
        return ()
    return (("Parameter", _p(16) + "[]", "empty (pivotd takes the job and tool from "
             "Pivotd.Job and Pivotd.ToolId)"),)


#: the rows of the PackML namespace and of the cell's instance (pivotd.opcua.table adds
#: pivotd's own objects)
PACKML_ROWS: tuple[Node, ...] = (*_type_rows(), *_instance_rows())
