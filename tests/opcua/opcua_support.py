"""A DaemonCore with its Modbus server (tests/daemon_plc/plc_support) and the OPC UA server on
free loopback ports, with users of both roles; asyncua clients for them."""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

from asyncua import Client, ua

from pivotd.config import ToolConfig
from pivotd.opcua.config import OpcuaConfig, OpcuaUser
from pivotd.opcua.inprocess import InProcessServer
from pivotd.opcua.users import hash_password
from tests.daemon_plc.plc_support import Cell, cell

# cheap hashes for tests (log2 N = 10); the daemon's default is 14
PASSWORDS = {"op": "operator-secret", "mon": "monitor-secret"}
USERS = {"op": OpcuaUser(role="operator", password_hash=hash_password("operator-secret",
                                                                      log2_n=10)),
         "mon": OpcuaUser(role="monitor", password_hash=hash_password("monitor-secret",
                                                                      log2_n=10))}
TOOLS = {1: ToolConfig(name="stylus 1", nominal_tcp_mm=(0.0, 0.0, -120.0), tip_radius_mm=0.5),
         2: ToolConfig(name="stylus 2", nominal_tcp_mm=(1.0, 2.0, -150.0), tip_radius_mm=0.75),
         3: ToolConfig(name="stylus 3", nominal_tcp_mm=(0.0, 0.0, -90.0), tip_radius_mm=1.0)}

NS = 3  # pivotd's namespace index
PACKML_NS = 2


def nid(path: str) -> ua.NodeId:
    return ua.NodeId(path, NS)


class Both:
    """The cell's two doors: ``plc`` (Modbus, tests/daemon_plc) and ``opcua`` (the server)."""

    def __init__(self, plc: Cell, server: InProcessServer) -> None:
        self.plc = plc
        self.server = server
        self.core = plc.core

    @property
    def url(self) -> str:
        return self.server.url

    def client(self, user: str | None = "op") -> Client:
        client = Client(self.url, timeout=5)
        if user is not None:
            client.set_user(user)
            client.set_password(PASSWORDS[user])
        return client


@contextlib.asynccontextmanager
async def both(config: OpcuaConfig | None = None, **core_kwargs: Any
               ) -> AsyncIterator[Both]:
    config = config or OpcuaConfig(port=0, users=USERS)
    async with cell(**core_kwargs) as plc:
        server = InProcessServer(config, plc.core, TOOLS, "cell-a", Path("."))
        await server.start()
        try:
            yield Both(plc, server)
        finally:
            await server.stop()


async def call(client: Client, method_path: str, *args: ua.Variant) -> Any:
    """Call a method of the instance by its path (the parent is the path's prefix)."""
    parent = method_path.rsplit(".", 1)[0]
    return await client.get_node(nid(parent)).call_method(nid(method_path), *args)


async def status_of(client: Client, method_path: str, *args: ua.Variant) -> str:
    """The call's status name (Good or the Bad... name)."""
    try:
        await call(client, method_path, *args)
    except ua.UaStatusCodeError as exc:
        return ua.StatusCode(exc.code).name
    return "Good"


def u16(value: int) -> ua.Variant:
    return ua.Variant(value, ua.VariantType.UInt16)


BSM = "Cell.BaseStateMachine"
MSM = f"{BSM}.MachineState"
ESM = f"{MSM}.ExecuteState"
