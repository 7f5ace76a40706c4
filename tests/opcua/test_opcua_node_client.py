"""An independent client, node-opcua, against the daemon's OPC UA server: it browses from the
Objects folder to the PackML machine, checks the mandatory nodes and their types, calls Reset
and StartJob, subscribes to CurrentState and the result, and reads the TCP with its unit."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.daemon_plc.plc_support import TCP_MM, JobFactory, run
from tests.opcua.node_client import require_node_opcua, run_client
from tests.opcua.opcua_support import PASSWORDS, both

pytestmark = pytest.mark.slow

# OPC 30050 Tables 3-10 (written here from the specification, not from pivotd's table):
# the members a client of the "PackML Base Functionality" facet relies on, with their types
MANDATORY = {
    "Cell": {"Status": "ns=2;i=4", "Admin": "ns=2;i=5", "BaseStateMachine": "ns=2;i=3",
             "SetMachSpeed": None, "SetParameter": None, "SetProduct": None,
             "SetUnitMode": None},
    "Status": {"CurMachSpeed": "ns=0;i=2368", "MachSpeed": "ns=0;i=2368",
               "EquipmentBlocked": "ns=0;i=63", "EquipmentStarved": "ns=0;i=63",
               "UnitModeCurrent": "ns=0;i=63", "UnitSupportedModes": "ns=0;i=68"},
    "BaseStateMachine": {"CurrentState": "ns=0;i=2760", "AvailableStates": "ns=0;i=63",
                         "AvailableTransitions": "ns=0;i=63", "MachineState": "ns=2;i=2",
                         "Abort": None, "Clear": None},
    "MachineState": {"CurrentState": "ns=0;i=2760", "ExecuteState": "ns=2;i=1",
                     "AvailableStates": "ns=0;i=63", "AvailableTransitions": "ns=0;i=63",
                     "Stop": None, "Reset": None},
    "ExecuteState": {"CurrentState": "ns=0;i=2760", "AvailableStates": "ns=0;i=63",
                     "AvailableTransitions": "ns=0;i=63", "Reset": None, "Start": None,
                     "Hold": None, "Unhold": None},
}
TYPES = {"1": "PackMLExecuteStateMachineType", "2": "PackMLMachineStateMachineType",
         "3": "PackMLBaseStateMachineType", "4": "PackMLStatusObjectType",
         "5": "PackMLAdminObjectType", "6": "PackMLBaseObjectType"}


def _check_model(answer: dict) -> None:
    assert answer["connect"] == "Good", answer
    assert answer["namespaces"] == {"packml": 2, "pivotd": 3}
    assert answer["cellName"] == "Cell" and answer["typeNames"] == TYPES
    for parent, members in MANDATORY.items():
        found = answer["tree"][parent]
        for name, type_id in members.items():
            assert name in found, (parent, name, sorted(found))
            if type_id is None:
                assert found[name]["nodeClass"] == "Method", (parent, name)
            else:
                assert found[name]["typeDefinition"] == type_id, (parent, name, found[name])


def test_node_opcua_drives_a_job(tmp_path: Path) -> None:
    require_node_opcua()

    async def body() -> None:
        async with both(factory=JobFactory(step_s=0.05)) as cell:
            answer = await run_client({
                "url": cell.url, "mode": "None", "policy": "None", "user": "op",
                "password": PASSWORDS["op"], "pki": str(tmp_path / "pki"),
                "steps": ["reset", "start"], "tool": 2})
            assert not answer["errors"], answer["errors"]
            _check_model(answer)
            assert answer["calls"] == {"reset": "Good", "startJob": "Good"}
            assert answer["idle"] and answer["done"], answer
            assert answer["seq"] == cell.core.image[4]  # ACK_SEQ of the Start
            assert answer["tcp"] == list(TCP_MM) and answer["code"] == 0
            assert answer["unit"] == {"unitId": 0x4D4D54, "display": "mm", "namespaceUri":
                                      "http://www.opcfoundation.org/UA/units/un/cefact"}
            assert "Idle" in answer["states"] and "Complete" in answer["states"]
            # a monitor browses the same tree but its Start is refused
            monitor = await run_client({
                "url": cell.url, "mode": "None", "policy": "None", "user": "mon",
                "password": PASSWORDS["mon"], "pki": str(tmp_path / "pki"),
                "steps": ["start"]})
            _check_model(monitor)
            assert monitor["calls"] == {"startJob": "BadUserAccessDenied"}

    run(body(), timeout=120)
