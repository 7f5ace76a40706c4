"""Cross-check with an independent Modbus client: a Start over OPC UA watched with mbpoll, a
Start written with mbpoll watched in an OPC UA subscription."""

from __future__ import annotations

import asyncio
import re

import pytest

from pivotd.daemon.packml import State
from tests.daemon_plc.plc_support import TCP_MM, JobFactory, run
from tests.needs import require_binary
from tests.opcua.opcua_support import ESM, MSM, both, call, nid, u16

pytestmark = pytest.mark.slow


async def _mbpoll(binary: str, *args: str) -> dict[int, float]:
    process = await asyncio.create_subprocess_exec(
        binary, *args, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    out, err = await asyncio.wait_for(process.communicate(), 10)
    assert process.returncode == 0, err.decode()
    return {int(a): float(v) for a, v in re.findall(r"^\[(\d+)\]:\s+(\S+)", out.decode(), re.M)}


class _Seen:
    def __init__(self) -> None:
        self.values: list[object] = []

    def datachange_notification(self, node: object, value: object, data: object) -> None:
        self.values.append(value)


def test_mbpoll_and_opc_ua_see_each_others_commands() -> None:
    mbpoll = require_binary("mbpoll")

    async def body() -> None:
        async with both(factory=JobFactory(step_s=0.05)) as cell, cell.client() as client:
            common = ["-m", "tcp", "-p", str(cell.plc.server.port), "-a", "1", "-0", "-1"]

            async def status() -> dict[int, float]:
                return await _mbpoll(mbpoll, *common, "-t", "4", "-r", "0", "-c", "16",
                                     "127.0.0.1")

            # OPC UA Reset + StartJob: mbpoll reads the state, ACK_SEQ, then DONE_SEQ
            await call(client, f"{MSM}.Reset")
            assert (await status())[2] in (State.RESETTING, State.IDLE)
            await cell.core.wait_state(State.IDLE, timeout=5)
            seq = await call(client, "Pivotd.StartJob", u16(1), u16(2))
            words = await status()
            assert words[4] == seq and words[10] == 2  # ACK_SEQ, ACTIVE_TOOL
            for _ in range(100):
                words = await status()
                if words[5] == seq:
                    break
                await asyncio.sleep(0.05)
            assert (words[2], words[5]) == (State.COMPLETE, seq)
            tcp = await _mbpoll(mbpoll, *common, "-t", "4:float", "-B", "-r", "36", "-c", "3",
                                "127.0.0.1")
            assert tcp == {36: TCP_MM[0], 38: TCP_MM[1], 40: TCP_MM[2]}
            # mbpoll's Reset and Start (17-20 in one write): the subscription sees them
            seen = _Seen()
            subscription = await client.create_subscription(50, seen)
            await subscription.subscribe_data_change(
                [client.get_node(nid(f"{ESM}.CurrentState"))], sampling_interval=50,
                queuesize=20)  # every state, also those shorter than a publishing interval
            await _mbpoll(mbpoll, *common, "-t", "4", "-r", "17", "127.0.0.1",
                          "1", "40", "0", "0")
            await cell.core.wait_state(State.IDLE, timeout=5)
            await _mbpoll(mbpoll, *common, "-t", "4", "-r", "17", "127.0.0.1",
                          "2", "41", "1", "1")
            await cell.core.wait_state(State.COMPLETE, timeout=10)
            await asyncio.sleep(0.3)
            texts = [v.Text for v in seen.values if v is not None]
            assert texts == ["Complete", "Resetting", "Idle", "Starting", "Execute",
                             "Completing", "Complete"], texts
            assert await client.get_node(nid("Pivotd.Result.Seq")).read_value() == 41

    run(body(), timeout=60)
