"""The OPC UA server in the daemon: up before READY, a real calibration on the simulated cell
driven only over OPC UA (the TCP it reads is the one of the Modbus registers, the history and
the scene's truth), stopped with the daemon; a port that cannot be bound is error 605 when the
config asks for the server, a logged line when it is the default one."""

from __future__ import annotations

import asyncio
import dataclasses
import socket
from pathlib import Path

import numpy as np
import pytest
import yaml
from asyncua import Client, ua

from pivotd.config import load_config
from pivotd.daemon.packml import State
from pivotd.daemon.sdnotify import Notifier
from pivotd.daemon.service import Service
from pivotd.errors import OpcuaServerError
from pivotd.opcua.users import hash_password
from pivotd.plc import registers as reg
from tests.daemon_service import fake_jobs

REPO = Path(__file__).resolve().parents[2]
FAST = REPO / "config" / "scenes" / "fast.yaml"
ESM = "Cell.BaseStateMachine.MachineState.ExecuteState"


def _config(tmp_path: Path, *sets: str):
    digest = hash_password("op-secret", log2_n=10)
    return load_config(REPO / "config" / "pivotd.yaml", [
        f"sim.scene={FAST}", f"state_dir={tmp_path / 'state'}", "plc.port=0",
        "http=null", "worker_processes=false", "opcua.port=0",
        f"opcua.users={{op: {{role: operator, password_hash: '{digest}'}}}}", *sets])


def _node(client: Client, path: str):
    return client.get_node(ua.NodeId(path, 3))


@pytest.mark.slow
def test_calibration_driven_only_over_opc_ua(tmp_path: Path) -> None:
    config = _config(tmp_path)
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(str(tmp_path / "notify"))
    service = Service(config, notifier=Notifier(str(tmp_path / "notify")))
    true_tcp = np.array(yaml.safe_load(FAST.read_text())["tool"]["true_tcp_mm"])

    async def scenario() -> None:
        await service.start()
        assert service.opcua is not None and service.core is not None
        ready = rx.recv(4096).decode()
        while not ready.startswith("READY=1"):
            ready = rx.recv(4096).decode()
        assert f"OPC UA {service.opcua.url}" in ready  # serving when READY is sent
        client = Client(service.opcua.url, timeout=5)
        client.set_user("op")
        client.set_password("op-secret")
        async with client:
            machine = _node(client, "Cell.BaseStateMachine.MachineState")
            await machine.call_method(ua.NodeId("Cell.BaseStateMachine.MachineState.Reset", 3))
            await service.core.wait_state(State.IDLE, timeout=10)
            seq = await _node(client, "Pivotd").call_method(
                ua.NodeId("Pivotd.StartJob", 3), ua.Variant(1, ua.VariantType.UInt16),
                ua.Variant(1, ua.VariantType.UInt16))
            assert await service.core.wait_state(State.COMPLETE, State.ABORTED,
                                                 timeout=240) == State.COMPLETE
            await asyncio.sleep(0.3)
            assert (await _node(client, f"{ESM}.CurrentState").read_value()).Text == "Complete"
            assert await _node(client, "Pivotd.Result.Seq").read_value() == seq
            assert await _node(client, "Pivotd.Result.Code").read_value() == 0
            tcp = np.array([await _node(client, f"Pivotd.Result.Tcp{a}").read_value()
                            for a in "XYZ"])
        words = service.core.image.read(*reg.RESULT_BLOCK)
        block = reg.decode_block("result", words, reg.RESULT_BLOCK[0])
        record = list(service.store.records())[-1] if service.store is not None else {}
        assert block["seq"] == seq == record["seq"]
        assert np.allclose(tcp, record["tcp_mm"], atol=0)  # full precision over OPC UA
        assert np.allclose(tcp, block["tcp_mm"], atol=1e-4)  # float32 over Modbus
        assert np.linalg.norm(tcp - true_tcp) < 0.05  # mm, the scene's truth
        port = service.opcua.port
        await service.stop()
        with socket.socket() as probe:  # the port is free again: the server is gone
            # as a restarted daemon binds (asyncio: SO_REUSEADDR): the server's side of a
            # connection it closed may sit in TIME_WAIT, a listening socket still fails
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind(("127.0.0.1", port))

    asyncio.run(asyncio.wait_for(scenario(), 300))
    rx.close()


def test_a_port_in_use(tmp_path: Path, caplog) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        required = _config(tmp_path, f"opcua.port={port}")
        service = Service(required, job_maker=fake_jobs.make_job, notifier=Notifier(""))

        async def refused() -> None:
            with pytest.raises(OpcuaServerError, match=f"opcua.host/opcua.port: cannot listen "
                                                       f"on 127.0.0.1:{port}"):
                await service.start()
            await service.stop()

        asyncio.run(refused())
        assert required.opcua is not None
        best_effort = dataclasses.replace(
            required, opcua=dataclasses.replace(required.opcua, required=False))
        service = Service(best_effort, job_maker=fake_jobs.make_job, notifier=Notifier(""))

        async def logged() -> None:
            await service.start()
            assert service.opcua is None and service.plc is not None
            await service.stop()

        asyncio.run(logged())
        assert any("error 605" in r.getMessage() for r in caplog.records)


def test_a_dead_server_process_is_started_again(tmp_path: Path, caplog) -> None:
    """The OPC UA server runs in a process of its own: killed, it is started again, serves
    the same core (a Reset over OPC UA reaches it) and the restart is logged and counted."""
    import os
    import signal

    service = Service(_config(tmp_path), job_maker=fake_jobs.make_job, notifier=Notifier(""))

    async def scenario() -> None:
        await service.start()
        try:
            server = service.opcua
            assert server is not None and service.core is not None
            pid = server.pid
            assert pid is not None and pid != os.getpid()
            os.kill(pid, signal.SIGKILL)
            for _ in range(200):  # the restart waits 1 s, the new process ~2-3 s to listen
                await asyncio.sleep(0.05)
                if server.running and server.pid != pid:
                    break
            else:
                raise AssertionError("the OPC UA server process was not started again")
            assert server.stats()["restarts"] == 1
            client = Client(server.url, timeout=5)
            client.set_user("op")
            client.set_password("op-secret")
            async with client:
                await _node(client, "Cell.BaseStateMachine.MachineState").call_method(
                    ua.NodeId("Cell.BaseStateMachine.MachineState.Reset", 3))
                await service.core.wait_state(State.IDLE, timeout=10)
                await asyncio.sleep(0.3)  # the next snapshot
                assert (await _node(client, f"{ESM}.CurrentState").read_value()).Text == "Idle"
        finally:
            await service.stop()

    asyncio.run(asyncio.wait_for(scenario(), 120))
    assert any(r.levelname == "ERROR" and "OPC UA server process ended" in r.getMessage()
               for r in caplog.records)


@pytest.mark.slow
def test_the_server_process_ends_with_a_killed_daemon(tmp_path: Path) -> None:
    import os
    import signal
    import time

    from tests.daemon_service.daemon_proc import Daemon
    from tests.opcua.test_opcua_memory import _opcua_process

    daemon = Daemon(tmp_path, extra=["--set", "opcua.port=0"])
    try:
        daemon.wait_ready(60)
        server_pid = _opcua_process(daemon.proc.pid)
        daemon.proc.send_signal(signal.SIGKILL)
        daemon.proc.wait(10)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                os.kill(server_pid, 0)
            except ProcessLookupError:
                break
            try:  # our grandchild now: reap it if it was re-parented to us
                os.waitpid(server_pid, os.WNOHANG)
            except ChildProcessError:
                pass
            time.sleep(0.05)
        else:
            raise AssertionError("the OPC UA server process outlived the daemon")
    finally:
        daemon.terminate()
