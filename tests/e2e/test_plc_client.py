"""pivotd.plc.client against the daemon's real PLC server and DaemonCore (in process, fake
jobs): every helper and every typed error, with the register contents behind them, over plain
Modbus TCP and over Modbus/TCP Security (operator certificate)."""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import pytest

from pivotd.daemon.core import DaemonCore
from pivotd.errors import RobotFault
from pivotd.plc import client as plc
from pivotd.plc import tls
from pivotd.plc.server import PlcServer, TlsListener
from tests.daemon_plc.plc_support import PIVOT_MM, TCP_MM, FakeStore, JobFactory

from .e2e_support import run

pytestmark = pytest.mark.slow


_PKI: dict[str, tls.CertFiles] = {}


def _pki() -> dict[str, tls.CertFiles]:
    if not _PKI:
        import tempfile
        from pathlib import Path

        _PKI.update(tls.make_certs(Path(tempfile.mkdtemp(prefix="pivotd-e2e-pki-"))))
    return _PKI


@asynccontextmanager
async def daemon(factory: JobFactory, store: FakeStore | None = None, transport: str = "tcp",
                 ) -> AsyncIterator[plc.PlcClient]:
    core = DaemonCore(factory, tool_ids=[1, 2], result_store=store or FakeStore(),
                      simulated=True)
    await core.start()
    listener = None
    if transport == "tls":
        pki = _pki()
        context = tls.server_context(pki["server"].cert, pki["server"].key, pki["ca"].cert)
        listener = TlsListener(context, "127.0.0.1", 0, tls.rights_from_names(
            tls.DEFAULT_ROLES))
    server = PlcServer(core, host="127.0.0.1", port=0, tls=listener)
    await server.start()
    if transport == "tls":
        pki = _pki()
        client = plc.PlcClient("127.0.0.1", server.tls_port, poll_s=0.01,
                               tls=tls.client_context(pki["ca"].cert, pki["operator"].cert,
                                                      pki["operator"].key))
    else:
        client = plc.PlcClient("127.0.0.1", server.port, poll_s=0.01)
    try:
        await client.connect()
        yield client
    finally:
        client.close()
        await core.shutdown()
        await server.stop()


def test_words_and_sequence_numbers() -> None:
    assert plc.f32_to_words(123456.0) == [0x47F1, 0x2000]  # what TEST_FLOAT holds (ABCD)
    assert plc.words_to_f32([0x47F1, 0x2000]) == 123456.0
    assert plc.words_to_u32([0x6765, 0x4321]) == 0x67654321
    assert [plc.next_seq(s) for s in (0, 1, 65534, 65535)] == [1, 2, 65535, 1]
    words = [7, 0, 1, 2, *plc.f32_to_words(1.5), *plc.f32_to_words(-2.0),
             *plc.f32_to_words(3.25), *([0] * 6), *plc.f32_to_words(0.5),
             *plc.f32_to_words(math.nan), 5, 0x6765, 0x4321,
             # 55-62 (MAP_VERSION 2): TCP_SIGMA_MM x y z, TCP_U95_MM
             0x3C23, 0xD70A, 0x3CA3, 0xD70A, 0x7FC0, 0x0000, 0x3D4C, 0xCCCD]
    result = plc.PlcResult.from_words(words)
    assert result.tcp_sigma_mm[:2] == (plc.words_to_f32([0x3C23, 0xD70A]),
                                       plc.words_to_f32([0x3CA3, 0xD70A]))
    assert abs(result.tcp_sigma_mm[0] - 0.01) < 1e-9 and math.isnan(result.tcp_sigma_mm[2])
    assert abs(result.tcp_u95_mm - 0.05) < 1e-8
    assert (result.seq, result.code, result.tool_id, result.job_id) == (7, 0, 1, 2)
    assert result.tcp_mm == (1.5, -2.0, 3.25) and result.pivot_mm == (0.0, 0.0, 0.0)
    assert result.rms_mm == 0.5 and math.isnan(result.max_mm) and result.poses_used == 5
    assert result.time == 0x67654321 and result.ok
    assert result.as_dict()["max_mm"] is None


@pytest.mark.parametrize("transport", ["tcp", "tls"])
def test_calibrate_reads_the_result_of_its_own_start(transport: str) -> None:
    async def body() -> None:
        store = FakeStore()
        async with daemon(JobFactory(step_s=0.03), store, transport) as client:
            status = await client.check_map()
            assert (status.state, status.map_version, status.test_float) == (2, 3, 123456.0)
            assert status.simulated and not status.ready
            seen: list[plc.Status] = []
            result = await client.calibrate(2, on_progress=seen.append)
            assert (result.seq, result.code, result.tool_id, result.job_id) == (
                client.last_seq, 0, 2, 1)
            f32 = [plc.words_to_f32(plc.f32_to_words(v)) for v in (*TCP_MM, *PIVOT_MM)]
            assert [*result.tcp_mm, *result.pivot_mm] == f32
            assert store.records[-1]["seq"] == result.seq
            assert {s.state for s in seen} >= {plc.EXECUTE}
            assert max(s.pose_index for s in seen) >= 3
            # Reset from Complete sends one command; from Idle none
            status = await client.reset()
            assert status.state == plc.IDLE
            seq = client.last_seq
            await client.reset()
            assert client.last_seq == seq
            # read_result with the wrong seq refuses the block
            with pytest.raises(plc.PlcClientError, match="RESULT_SEQ"):
                await client.read_result(result.seq + 1)

    run(body(), timeout=30)


@pytest.mark.parametrize("transport", ["tcp", "tls"])
def test_typed_errors(transport: str) -> None:
    async def body() -> None:
        factory = JobFactory(step_s=0.05)
        async with daemon(factory, transport=transport) as client:
            with pytest.raises(plc.CommandRejected) as rejected:
                await client.start(plc.JOB_PIVOT, 1)  # Stopped: Start is not allowed
            assert rejected.value.error_code == 602 and rejected.value.status.cmd_rejected
            with pytest.raises(plc.ModbusExceptionError) as exc:
                await client.command(plc.CMD_START, 9, 1)  # no job 9
            assert exc.value.exception_code == 3
            with pytest.raises(plc.ModbusExceptionError) as exc:
                await client.write_words(plc.RESULT_SEQ, [1])
            assert exc.value.exception_code == 2

            factory.job_kwargs["error"] = RobotFault("simulated fault")
            with pytest.raises(plc.JobFailed) as failed:
                await client.run_job(plc.JOB_PIVOT, 1)
            assert failed.value.error_code == 203 == failed.value.result.code
            assert failed.value.status.done_seq == failed.value.result.seq
            assert math.isnan(failed.value.result.tcp_mm[0])
            assert (await client.wait_state(plc.ABORTED, timeout_s=5)).error_code == 203
            assert (await client.clear()).state == plc.STOPPED

            del factory.job_kwargs["error"]
            factory.job_kwargs["step_s"] = 0.3
            await client.reset()
            seq = await client.start(plc.JOB_PIVOT, 1)
            waiting = asyncio.create_task(client.wait_done(seq))
            await asyncio.sleep(0.1)
            status = await client.abort()
            assert status.state == plc.ABORTED and status.done_seq != seq
            with pytest.raises(plc.JobEnded):
                await waiting
            with pytest.raises(plc.PlcTimeout):
                await client.wait_state(plc.EXECUTE, timeout_s=0.2)

    run(body(), timeout=30)


def test_no_server() -> None:
    async def body() -> None:
        client = plc.PlcClient("127.0.0.1", 1, timeout_s=0.5)
        with pytest.raises(plc.PlcConnectionError):
            await client.connect()
        client.close()

    run(body(), timeout=10)
