"""The OPC UA server with asyncua's client: the PackML model as OPC 30050 defines it, one state
behind two doors (OPC UA and Modbus), refusals that change nothing, the watchdog, the limits."""

from __future__ import annotations

import asyncio
import math

import pytest
from asyncua import ua

from pivotd.daemon.packml import State
from pivotd.opcua.config import OpcuaConfig
from pivotd.opcua.door import UPDATE_PERIOD_S
from pivotd.plc import registers as reg
from tests.daemon_plc.plc_support import POSES, TCP_MM, JobFactory, run
from tests.opcua.opcua_support import (
    BSM,
    ESM,
    MSM,
    NS,
    PACKML_NS,
    USERS,
    both,
    call,
    nid,
    status_of,
    u16,
)

pytestmark = pytest.mark.slow  # each starts an OPC UA server (~3 s of address space)

# OPC 30050 v1.01 Tables 3-10, written down here independently of pivotd.opcua.model:
# type BrowseName -> numeric NodeId in the PackML namespace
SPEC_TYPES = {"PackMLExecuteStateMachineType": 1, "PackMLMachineStateMachineType": 2,
              "PackMLBaseStateMachineType": 3, "PackMLStatusObjectType": 4,
              "PackMLAdminObjectType": 5, "PackMLBaseObjectType": 6}
# state BrowseName -> (NodeId, StateNumber)
SPEC_STATES = {"Clearing": (55, 1), "Stopped": (53, 2), "Starting": (29, 3), "Idle": (28, 4),
               "Suspended": (31, 5), "Execute": (36, 6), "Stopping": (54, 7),
               "Aborting": (61, 8), "Aborted": (62, 9), "Holding": (33, 10), "Held": (34, 11),
               "Unholding": (35, 12), "Suspending": (30, 13), "Unsuspending": (32, 14),
               "Resetting": (27, 15), "Completing": (37, 16), "Complete": (38, 17),
               "Running": (75, 18), "Cleared": (71, 19)}
MANDATORY = {
    "Cell": {"Status": "i=4", "Admin": "i=5", "BaseStateMachine": "i=3"},
    "Cell.Status": {"CurMachSpeed": "i=2368", "MachSpeed": "i=2368",
                    "EquipmentBlocked": "i=63", "EquipmentStarved": "i=63",
                    "UnitModeCurrent": "i=63", "UnitSupportedModes": "i=68"},
    BSM: {"CurrentState": "i=2760", "AvailableStates": "i=63",
          "AvailableTransitions": "i=63", "MachineState": "i=2"},
    MSM: {"CurrentState": "i=2760", "AvailableStates": "i=63",
          "AvailableTransitions": "i=63", "ExecuteState": "i=1"},
    ESM: {"CurrentState": "i=2760", "AvailableStates": "i=63",
          "AvailableTransitions": "i=63"},
}
MANDATORY_METHODS = {"Cell": {"SetMachSpeed", "SetParameter", "SetProduct", "SetUnitMode"},
                     BSM: {"Abort", "Clear"}, MSM: {"Stop", "Reset"},
                     ESM: {"Reset", "Start", "Hold", "Unhold"}}


def _type_id(node_id: ua.NodeId) -> str:
    """A TypeDefinition as "i=N" (PackML types) or "i=N" of namespace 0 alike."""
    return f"i={node_id.Identifier}"


def test_packml_model_as_opc_30050_defines_it() -> None:
    async def body() -> None:
        async with both() as cell, cell.client() as client:
            namespaces = await client.get_namespace_array()
            assert namespaces[PACKML_NS] == "http://opcfoundation.org/UA/PackML/"
            # browse from the Objects folder to the machine
            objects = client.nodes.objects
            folder = await objects.get_child([f"{PACKML_NS}:PackMLObjects"])
            assert folder.nodeid == ua.NodeId(72, PACKML_NS)
            machine = await folder.get_child([f"{NS}:Cell"])
            assert await machine.read_type_definition() == ua.NodeId(6, PACKML_NS)
            for path, children in MANDATORY.items():
                node = client.get_node(nid(path))
                found = {}
                for ref in await node.get_references(refs=ua.ObjectIds.HierarchicalReferences):
                    found[ref.BrowseName.Name] = _type_id(ref.TypeDefinition)
                for name, type_id in children.items():
                    assert found.get(name) == type_id, (path, name, found.get(name))
                methods = {ref.BrowseName.Name for ref in await node.get_references(
                    refs=ua.ObjectIds.HasComponent) if ref.NodeClass == ua.NodeClass.Method}
                assert MANDATORY_METHODS[path] <= methods if path in MANDATORY_METHODS \
                    else True
            execute_methods = {ref.BrowseName.Name for ref in await client.get_node(
                nid(ESM)).get_references(refs=ua.ObjectIds.HasComponent)}
            assert not execute_methods & {"Suspend", "Unsuspend", "ToComplete"}
            # the types: NodeIds and BrowseNames of the specification, states' numbers
            for name, number in SPEC_TYPES.items():
                type_node = client.get_node(ua.NodeId(number, PACKML_NS))
                assert (await type_node.read_browse_name()).Name == name
            for name, (number, state_number) in SPEC_STATES.items():
                state = client.get_node(ua.NodeId(number, PACKML_NS))
                assert (await state.read_browse_name()).Name == name
                assert await (await state.get_child(["0:StateNumber"])).read_value() == \
                    state_number
            # the instance's current states: Stopped in Cleared, execute machine inactive
            assert (await client.get_node(nid(f"{BSM}.CurrentState")).read_value()).Text == \
                "Cleared"
            assert await client.get_node(nid(f"{MSM}.CurrentState.Id")).read_value() == \
                ua.NodeId(53, PACKML_NS)
            assert await client.get_node(nid(f"{BSM}.AvailableTransitions")).read_value() == \
                [ua.NodeId(67, PACKML_NS)]  # ClearedToAborting
            assert await client.get_node(nid(f"{MSM}.AvailableTransitions")).read_value() == \
                [ua.NodeId(59, PACKML_NS)]  # StoppedToRunning (Reset)
            assert await client.get_node(nid(f"{ESM}.AvailableTransitions")).read_value() == []
            assert len(await client.get_node(nid(f"{ESM}.AvailableStates")).read_value()) == 9
            inactive = await client.get_node(nid(f"{ESM}.CurrentState")).read_data_value(
                raise_on_bad_status=False)
            assert inactive.StatusCode.value == ua.StatusCodes.BadStateNotActive
            # the result's units: UNECE mm (MMT = 0x4D4D54)
            eu = await client.get_node(nid("Pivotd.Result.TcpX.EngineeringUnits")).read_value()
            assert (eu.UnitId, eu.DisplayName.Text) == (0x4D4D54, "mm")
            progress_eu = await client.get_node(
                nid("Pivotd.Progress.EngineeringUnits")).read_value()
            assert progress_eu.UnitId == 0x5031  # P1 percent
            # the tool table, read-only
            assert await client.get_node(nid("Pivotd.Tools.Tool2.NominalTcpZ")).read_value() \
                == -150.0
            assert await client.get_node(nid("Pivotd.Tools.Tool3.Name")).read_value() == \
                "stylus 3"

    run(body(), timeout=60)


class _Changes:
    """A subscription handler keeping every data change per node."""

    def __init__(self) -> None:
        self.values: dict[str, list[object]] = {}
        self.changed = asyncio.Event()

    def datachange_notification(self, node: object, value: object, data: object) -> None:
        key = str(node.nodeid.Identifier)  # type: ignore[attr-defined]
        self.values.setdefault(key, []).append(value)
        self.changed.set()

    async def wait(self, key: str, predicate: object, timeout: float = 5.0) -> None:
        async def _until() -> None:
            while not any(predicate(v) for v in self.values.get(key, [])):  # type: ignore
                self.changed.clear()
                await self.changed.wait()
        await asyncio.wait_for(_until(), timeout)


def test_one_state_two_doors() -> None:
    """A command from either door is seen at once by the other; results are the same."""

    async def body() -> None:
        async with both(factory=JobFactory(step_s=0.05)) as cell, cell.client() as client:
            changes = _Changes()
            subscription = await client.create_subscription(50, changes)
            await subscription.subscribe_data_change(
                [client.get_node(nid(p)) for p in (
                    f"{ESM}.CurrentState", "Pivotd.Result.Seq", "Pivotd.Result.TcpX",
                    "Pivotd.State")], sampling_interval=50)
            # Reset over OPC UA: the Modbus registers show it when the call returns
            await call(client, f"{MSM}.Reset")
            ack = cell.core.image[reg.ACK_SEQ]
            assert ack == 1
            words = await cell.plc.read(0, 8)
            assert words[reg.STATE] in (State.RESETTING, State.IDLE) and words[reg.ACK_SEQ] == 1
            await cell.plc.wait_state(State.IDLE)
            # Start over Modbus: the OPC UA subscription sees Execute, then the result
            seq = await cell.plc.send(2, job=1, tool=2, seq=7)
            await changes.wait(f"{ESM}.CurrentState",
                               lambda v: v is not None and v.Text == "Execute")
            await changes.wait("Pivotd.Result.Seq", lambda v: v == seq)
            await changes.wait("Pivotd.Result.TcpX", lambda v: v == TCP_MM[0])
            await cell.plc.wait_state(State.COMPLETE)
            # Reset + StartJob over OPC UA: the sequence number comes back and is the one the
            # Modbus side's DONE_SEQ / RESULT_SEQ show with the same TCP (float32 there)
            await call(client, f"{ESM}.Reset")
            await cell.plc.wait_state(State.IDLE)
            seq2 = await call(client, "Pivotd.StartJob", u16(1), u16(3))
            assert seq2 == cell.core.image[reg.ACK_SEQ] and seq2 not in (0, seq)
            assert cell.core.image[reg.ACTIVE_TOOL] == 3
            await cell.plc.wait_reg(reg.DONE_SEQ, lambda v: v == seq2)
            await asyncio.sleep(2.5 * UPDATE_PERIOD_S)  # the OPC UA side samples every 100 ms
            block = reg.decode_block("result", await cell.plc.read(*reg.RESULT_BLOCK),
                                     reg.RESULT_BLOCK[0])
            tcp = [await client.get_node(nid(f"Pivotd.Result.Tcp{a}")).read_value()
                   for a in "XYZ"]
            assert block["seq"] == seq2 and block["tool_id"] == 3
            assert all(math.isclose(m, o, abs_tol=1e-4) for m, o in zip(block["tcp_mm"], tcp,
                                                                       strict=True))
            assert tcp == list(TCP_MM)
            assert await client.get_node(nid("Pivotd.Result.PosesUsed")).read_value() == POSES
            last_good = await client.get_node(nid("Pivotd.Tools.Tool3.LastGood.Seq")).read_value()
            assert last_good == seq2
            assert await client.get_node(nid("Pivotd.Tools.Tool1.LastGood.Seq")).read_value() \
                == 0
            assert math.isnan(await client.get_node(
                nid("Pivotd.Tools.Tool1.LastGood.TcpX")).read_value())

    run(body(), timeout=60)


def test_refused_calls_answer_their_status_and_change_nothing() -> None:
    async def body() -> None:
        async with both(factory=JobFactory(step_s=0.05)) as cell:
            async with cell.client("op") as op, cell.client("mon") as mon, \
                    cell.client(None) as anonymous:
                before = cell.core.image.read(2, reg.REGISTER_COUNT - 2)  # all but HEARTBEAT

                def unchanged() -> bool:
                    return cell.core.image.read(2, reg.REGISTER_COUNT - 2) == before

                # Start in Stopped: PackML does not allow it
                assert await status_of(op, f"{ESM}.Start") == "BadInvalidState"
                assert await status_of(op, "Pivotd.StartJob", u16(1), u16(1)) == \
                    "BadInvalidState"
                assert await status_of(op, f"{BSM}.Clear") == "BadInvalidState"
                # rights: a monitor and an anonymous session may only read
                assert await status_of(mon, f"{MSM}.Reset") == "BadUserAccessDenied"
                assert await status_of(anonymous, f"{MSM}.Reset") == "BadUserAccessDenied"
                assert await status_of(mon, "Pivotd.StartJob", u16(1), u16(1)) == \
                    "BadUserAccessDenied"
                for client in (mon, anonymous):
                    with pytest.raises(ua.UaStatusCodeError) as refused:
                        await client.get_node(nid("Pivotd.ToolId")).write_value(u16(2))
                    assert refused.value.code == ua.StatusCodes.BadUserAccessDenied
                # out of range: an unknown job or tool
                with pytest.raises(ua.UaStatusCodeError) as refused:
                    await op.get_node(nid("Pivotd.ToolId")).write_value(u16(99))
                assert refused.value.code == ua.StatusCodes.BadOutOfRange
                with pytest.raises(ua.UaStatusCodeError) as refused:
                    await op.get_node(nid("Pivotd.State")).write_value(u16(6))
                assert refused.value.code == ua.StatusCodes.BadNotWritable
                assert await status_of(op, "Pivotd.SetMachSpeed"
                                       if False else "Cell.SetMachSpeed",
                                       ua.Variant(2.0, ua.VariantType.Float)) == \
                    "BadNotSupported"
                assert unchanged()
                # Idle: StartJob of a job or tool not in the tables -> BadInvalidArgument
                # with the argument's BadOutOfRange; Start without a selected job likewise
                await call(op, f"{MSM}.Reset")
                await cell.core.wait_state(State.IDLE, timeout=5)
                before = cell.core.image.read(2, reg.REGISTER_COUNT - 2)
                assert await status_of(op, "Pivotd.StartJob", u16(9), u16(1)) == \
                    "BadInvalidArgument"
                assert await status_of(op, "Pivotd.StartJob", u16(1), u16(4)) == \
                    "BadInvalidArgument"
                assert await status_of(op, f"{ESM}.Start") == "BadOutOfRange"  # JOB is 0
                assert unchanged() and cell.core.state == State.IDLE
                # a selection by writes (the same words as JOB / TOOL_ID), then Start
                await op.get_node(nid("Pivotd.Job")).write_value(u16(1))
                await op.get_node(nid("Pivotd.ToolId")).write_value(u16(2))
                assert cell.core.image[reg.JOB] == 1 and cell.core.image[reg.TOOL_ID] == 2
                assert await status_of(op, f"{ESM}.Start") == "Good"
                assert cell.core.state in (State.STARTING, State.EXECUTE)
                assert await status_of(op, f"{ESM}.Start") == "BadInvalidState"
                assert cell.server.calls["Start BadInvalidState"] == 2
                await cell.core.wait_state(State.COMPLETE, timeout=10)

    run(body(), timeout=60)


def test_watchdog_refuses_start_until_the_heartbeat_comes_over_opc_ua() -> None:
    async def body() -> None:
        async with both(watchdog_s=0.2) as cell, cell.client("op") as op:
            await call(op, f"{MSM}.Reset")
            await cell.core.wait_state(State.IDLE, timeout=5)
            await asyncio.sleep(0.4)
            assert cell.core.watchdog_tripped
            assert await status_of(op, "Pivotd.StartJob", u16(1), u16(1)) == "BadInvalidState"
            assert await op.get_node(nid("Pivotd.Health.WatchdogTripped")).read_value()
            await op.get_node(nid("Pivotd.HeartbeatIn")).write_value(u16(1))
            assert not cell.core.watchdog_tripped
            assert cell.core.image[reg.HEARTBEAT_IN] == 1
            assert await status_of(op, "Pivotd.StartJob", u16(1), u16(1)) == "Good"

    run(body(), timeout=60)


def test_sessions_subscriptions_and_monitored_items_are_bounded() -> None:
    config = OpcuaConfig(port=0, users=USERS, max_sessions=2, max_subscriptions_per_session=1,
                         max_monitored_items_per_session=5)

    async def body() -> None:
        async with both(config) as cell:
            async with cell.client("mon") as first, cell.client("mon"):
                third = cell.client("mon")
                with pytest.raises(ua.UaStatusCodeError) as refused:
                    await third.connect()
                assert refused.value.code == ua.StatusCodes.BadTooManySessions
                third.disconnect_socket()
                handler = _Changes()
                subscription = await first.create_subscription(100, handler)
                nodes = [first.get_node(nid(f"Pivotd.Result.{n}")) for n in (
                    "Seq", "Code", "Message", "JobId", "ToolId", "TcpX", "TcpY", "TcpZ")]
                results = await subscription.subscribe_data_change(nodes)
                good = [r for r in results if isinstance(r, int)]
                bad = [r for r in results if not isinstance(r, int)]
                assert len(good) == 5 and len(bad) == 3
                assert all(r.value == ua.StatusCodes.BadTooManyMonitoredItems for r in bad)
                with pytest.raises(ua.UaStatusCodeError) as refused:
                    await first.create_subscription(100, handler)
                assert refused.value.code == ua.StatusCodes.BadTooManySubscriptions
                assert cell.server.stats()["sessions"] == 2
            await asyncio.sleep(0.2)
            assert cell.server.stats()["sessions"] == 0
            assert cell.server.stats()["refused"]["monitored_items"] == 3

    run(body(), timeout=60)
