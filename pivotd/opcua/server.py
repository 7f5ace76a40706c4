"""The OPC UA server of the daemon: the second door to the same DaemonCore (docs/opcua.md).

Built from the node table (pivotd.opcua.table) by pivotd.opcua.build. Every 100 ms, at every
state change of the core and after a call or a write, the Variables whose value changed are
written, so a subscription sees each change; the values come from the core's register image
and records (pivotd.opcua.values), the same words the PLC reads over Modbus.

Commands: the PackML state methods and ``Pivotd.StartJob`` go through
:meth:`DaemonCore.refusal` first (PackML transition table, PLC watchdog, shutting down) and
answer ``BadInvalidState`` without changing anything when the core would reject them; an
accepted one is :meth:`DaemonCore.command` with a sequence number from
:meth:`DaemonCore.next_command_seq` (ACK_SEQ shows it at once, DONE_SEQ and RESULT_SEQ when its
job ends). Rights: only an ``operator`` user calls and writes (``BadUserAccessDenied``
otherwise). A job or tool that is not in the tables: ``BadOutOfRange``. Suspend, Unsuspend,
ToComplete are not on the instance; SetMachSpeed/SetProduct/SetParameter answer
``BadNotSupported`` (the job and tool are Pivotd.Job/Pivotd.ToolId or StartJob's arguments);
SetUnitMode takes Produce (1) only.
"""

from __future__ import annotations

import asyncio
import logging
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from asyncua import Server, ua
from asyncua.common.connection import TransportLimits
from asyncua.crypto.permission_rules import UserRole

from pivotd.daemon.packml import Command
from pivotd.errors import (
    CommandNotAllowed,
    OpcuaServerError,
    PlcWatchdogExpired,
    ShuttingDown,
)
from pivotd.opcua import model, table
from pivotd.opcua.build import build, data_value, nan_safe, node_id
from pivotd.opcua.session import CURRENT_USER, PivotdRuleset, SessionLimits, session_factory
from pivotd.opcua.users import PivotdUserManager
from pivotd.opcua.values import snapshot, value_of
from pivotd.plc import registers as reg
from pivotd.procedure.jobs import JOB_NAMES

log = logging.getLogger("pivotd.opcua")

#: how often the Variables are brought up to date (s); 100 ms sampling
UPDATE_PERIOD_S = 0.1
#: the largest OPC UA message either way (bytes): 1000 monitored items or a read of a few
#: thousand values fit; a bigger request is refused at the transport before it is decoded,
#: so one request cannot hold the event loop (and the PLC's Modbus answers) for long
MAX_MESSAGE_BYTES = 256 * 1024

_POLICIES = {
    "None": ua.SecurityPolicyType.NoSecurity,
    "Basic256Sha256": ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
    "Aes256_Sha256_RsaPss": ua.SecurityPolicyType.Aes256Sha256RsaPss_SignAndEncrypt,
}
_REFUSAL_NAMES = {CommandNotAllowed.code: "not allowed in this state",
                  PlcWatchdogExpired.code: "the PLC heartbeat watchdog has expired",
                  ShuttingDown.code: "shutting down"}


def _status(code: int) -> ua.StatusCode:
    return ua.StatusCode(code)


class OpcuaServer:
    """The OPC UA server for one DaemonCore.

    Args:
        config: the ``opcua`` section (pivotd.opcua.config.OpcuaConfig).
        core: the daemon's DaemonCore (or None until :meth:`start` gets it).
        tools: the tool table {id: ToolConfig} (read-only on the server).
        cell_name: the PackML TagID.
        base: the folder relative certificate paths resolve against (the config's).

    :meth:`prepare` loads asyncua's standard address space (~2 s of CPU in a worker thread):
    the daemon calls it early, beside its warm-up; :meth:`start` builds pivotd's nodes and
    listens.
    """

    def __init__(self, config: Any, core: Any, tools: Mapping[int, Any], cell_name: str,
                 base: Path) -> None:
        self.config = config
        self.core = core
        self._prepared: Server | None = None
        self.tools = dict(tools)
        self.cell_name = cell_name
        self.base = base
        self.model = table.model(tuple(self.tools))
        self._rows = self.model.by_id()
        self._variables = [r for r in self.model.nodes
                           if r.node_class == "Variable" and r.source]
        self._writable = {node_id(r.node_id): r for r in self.model.nodes if r.writable}
        self._written: dict[str, Any] = {}
        self.server: Server | None = None
        self.users = PivotdUserManager(config.users, config.anonymous, base)
        self.limits = SessionLimits(config.max_sessions, config.max_subscriptions_per_session,
                                    config.max_monitored_items_per_session, self._write)
        self.calls: Counter[str] = Counter()  # "<method> <status name>" -> count
        self._task: asyncio.Task[None] | None = None
        self._port: int | None = None
        self._chained_on_state: Any = None

    # --- lifecycle ----------------------------------------------------------------------
    @property
    def port(self) -> int:
        if self._port is None:
            raise RuntimeError("the OPC UA server is not running")
        return self._port

    @property
    def url(self) -> str:
        return f"opc.tcp://{self.config.host}:{self.port}/pivotd"

    @property
    def sessions(self) -> int:
        return len(self.limits.sessions)

    def _path(self, value: Path) -> Path:
        return value if value.is_absolute() else self.base / value

    async def prepare(self) -> None:
        """The standard address space (asyncua loads it in a worker thread)."""
        if self._prepared is None:
            server = Server(user_manager=self.users)  # type: ignore[arg-type]
            await server.init()
            self._prepared = server

    async def start(self, core: Any = None) -> None:
        """Build the address space and listen (OpcuaServerError when it cannot)."""
        if core is not None:
            self.core = core
        config = self.config
        await self.prepare()
        server = self._prepared
        assert server is not None and self.core is not None
        iserver = server.iserver
        iserver.create_session = session_factory(self.limits).__get__(iserver)  # type: ignore
        iserver.max_connections = config.max_sessions + 4  # room to answer "too many"
        iserver.max_session_timeout_ms = config.session_timeout_s * 1000.0
        iserver.max_subscriptions = config.max_sessions * config.max_subscriptions_per_session
        iserver.max_monitored_item_queue_size = 100
        iserver.max_pending_messages_per_connection = 64
        server.limits = TransportLimits(max_recv_buffer=65535, max_send_buffer=65535,
                                        max_chunk_count=MAX_MESSAGE_BYTES // 65535 + 4,
                                        max_message_size=MAX_MESSAGE_BYTES)
        server.set_server_name(f"pivotd {self.cell_name}")
        await server.set_application_uri(self._application_uri())
        server.product_uri = "urn:pivotd"
        server.manufacturer_name = "pivotd"
        server.set_endpoint(f"opc.tcp://{config.host}:{config.port}/pivotd")
        server.set_security_policy([_POLICIES[p] for p in config.security],
                                   permission_ruleset=PivotdRuleset())  # type: ignore[arg-type]
        tokens: list[type] = []
        if config.anonymous == "read":
            tokens.append(ua.AnonymousIdentityToken)
        if any(u.password_hash for u in config.users.values()):
            tokens.append(ua.UserNameIdentityToken)
        if any(u.certificate for u in config.users.values()):
            tokens.append(ua.X509IdentityToken)
        server.set_identity_tokens(tokens or [ua.AnonymousIdentityToken])
        if config.secure:
            await self._load_pki(server)
        for uri, index in ((model.PACKML_URI, model.PACKML), (model.PIVOTD_URI, model.PIVOTD)):
            got = await server.register_namespace(uri)
            if got != index:
                raise OpcuaServerError(f"OPC UA namespace {uri} got index {got}, not {index}")
        snap = self._snapshot()
        build(iserver.node_mgt_service, self.model.nodes, lambda row: value_of(row, snap))
        self._link_methods(iserver)
        try:
            await server.start()
        except OSError as exc:
            await self._stop_server(server)
            raise OpcuaServerError(
                f"opcua.host/opcua.port: cannot listen on {config.host}:{config.port} "
                f"({exc.strerror or exc}); another process on the port?") from exc
        self.server = server
        sockets = server.bserver._server.sockets if server.bserver else []  # type: ignore
        self._port = sockets[0].getsockname()[1] if sockets else config.port
        self._publish()
        # every state change is published when it happens (a subscription with a queue sees
        # each one, also a state shorter than the 100 ms update period); the rest is sampled
        self._chained_on_state = self.core.on_state
        self.core.on_state = self._on_state
        self._task = asyncio.get_running_loop().create_task(self._update_loop(),
                                                            name="opcua-update")
        log.info("OPC UA server on %s (%s)", self.url, ", ".join(config.security))

    def _application_uri(self) -> str:
        """The URI of the server's certificate (clients compare the two), else one of the
        cell's name."""
        if self.config.certificate is not None:
            from pivotd.opcua.pki import application_uri

            try:
                uri = application_uri(self._path(self.config.certificate))
            except (OSError, ValueError) as exc:
                raise OpcuaServerError(f"opcua.certificate: {exc}") from exc
            if uri:
                return uri
        return f"urn:pivotd:{self.cell_name}"

    async def _load_pki(self, server: Server) -> None:
        from asyncua.crypto.truststore import TrustStore
        from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions

        config = self.config
        try:
            await server.load_certificate(str(self._path(config.certificate)))
            await server.load_private_key(str(self._path(config.private_key)))
            store = TrustStore([self._path(config.trust_dir)], [])
            await store.load()
        except (OSError, ValueError) as exc:
            raise OpcuaServerError(f"opcua.certificate/private_key/trust_dir: {exc}") from exc
        options = (CertificateValidatorOptions.TIME_RANGE | CertificateValidatorOptions.TRUSTED
                   | CertificateValidatorOptions.PEER_CLIENT)
        server.set_certificate_validator(CertificateValidator(options, store))

    def _on_state(self, old: Any, new: Any) -> None:
        if self._chained_on_state is not None:
            self._chained_on_state(old, new)
        try:
            self._publish()
        except Exception:
            log.exception("OPC UA value update failed")

    async def stop(self) -> None:
        if self.core is not None and self.core.on_state == self._on_state:
            self.core.on_state = self._chained_on_state
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        if self.server is not None:
            await self._stop_server(self.server)
            self.server = None

    @staticmethod
    async def _stop_server(server: Server) -> None:
        # asyncua's stop waits for its clock task to see a flag between sleeps of 1 s: most
        # of the daemon's 1.5 s shutdown budget for the server. Cancelled here, the stop
        # takes milliseconds.
        iserver = server.iserver
        clock = getattr(iserver, "time_task", None)
        if clock is not None:
            clock.cancel()
            await asyncio.gather(clock, return_exceptions=True)
            iserver.time_task = None
        try:
            await server.stop()
        except Exception as exc:  # closing goes on regardless
            log.warning("OPC UA server stop: %s", exc)

    # --- values -------------------------------------------------------------------------
    def _snapshot(self) -> Any:
        return snapshot(self.core, self.tools, self.cell_name)

    def _publish(self) -> None:
        """Write every Variable whose value changed since the last time."""
        if self.server is None:
            return
        snap = self._snapshot()
        aspace = self.server.iserver.aspace
        for row in self._variables:
            value = value_of(row, snap)
            key = nan_safe(value) if not isinstance(value, list) else tuple(value)
            if self._written.get(row.node_id, ()) == key:
                continue
            self._written[row.node_id] = key
            dv = data_value(row, value)
            nid = node_id(row.node_id)
            # the address space's own write: data change callbacks, no type re-check cost
            task = aspace.write_attribute_value(nid, ua.AttributeIds.Value, dv)
            asyncio.get_running_loop().create_task(task)

    async def _update_loop(self) -> None:
        while True:
            await asyncio.sleep(UPDATE_PERIOD_S)
            try:
                self._publish()
            except Exception:
                log.exception("OPC UA value update failed")

    # --- methods ------------------------------------------------------------------------
    def _link_methods(self, iserver: Any) -> None:
        for row in self.model.nodes:
            if row.node_class != "Method" or not row.method:
                continue
            if row.method.startswith("command:"):
                command = Command[row.method.split(":", 1)[1]]
                callback = self._command_callback(row.name, command)
            elif row.method == "start_job":
                callback = self._start_job
            else:
                callback = self._base_method_callback(row.name)
            iserver.aspace.add_method_callback(node_id(row.node_id), callback)

    def _operator(self) -> bool:
        user = CURRENT_USER.get()
        return (user is not None and user.role != UserRole.Anonymous
                and self.users.role_of(user.name) == "operator")

    def _count(self, name: str, status: int) -> ua.StatusCode:
        result = _status(status)
        self.calls[f"{name} {result.name}"] += 1
        return result

    def _refused_state(self, name: str, command: Command) -> ua.StatusCode | None:
        code = self.core.refusal(command)
        if not code:
            return None
        log.info("OPC UA %s refused in %s: error %d (%s)", name, self.core.state.name, code,
                 _REFUSAL_NAMES.get(code, ""))
        return self._count(name, ua.StatusCodes.BadInvalidState)

    def _command_callback(self, name: str, command: Command) -> Any:
        async def call(parent: ua.NodeId, *args: ua.Variant) -> Any:
            if not self._operator():
                return self._count(name, ua.StatusCodes.BadUserAccessDenied)
            refused = self._refused_state(name, command)
            if refused is not None:
                return refused
            job = tool = 0
            if command == Command.START:
                if args and args[0].Value:
                    return self._count(name, ua.StatusCodes.BadNotSupported)
                job, tool = self.core.image[reg.JOB], self.core.image[reg.TOOL_ID]
                if job not in JOB_NAMES or tool not in self.core.tool_ids:
                    log.info("OPC UA Start refused: Pivotd.Job %d / Pivotd.ToolId %d is not a "
                             "job and a configured tool", job, tool)
                    return self._count(name, ua.StatusCodes.BadOutOfRange)
            seq = self.core.next_command_seq()
            self.core.command(command, seq, job, tool)
            self._publish()
            self._count(name, ua.StatusCodes.Good)
            return []

        return call

    async def _start_job(self, parent: ua.NodeId, *args: ua.Variant) -> Any:
        name = "StartJob"
        if not self._operator():
            return self._count(name, ua.StatusCodes.BadUserAccessDenied)
        values = [a.Value for a in args]
        if len(values) != 2 or not all(isinstance(v, int) for v in values):
            return self._count(name, ua.StatusCodes.BadArgumentsMissing)
        job, tool = values
        if job not in JOB_NAMES or tool not in self.core.tool_ids:
            result = ua.CallMethodResult()
            result.StatusCode = self._count(name, ua.StatusCodes.BadInvalidArgument)
            result.InputArgumentResults = [
                _status(ua.StatusCodes.Good if job in JOB_NAMES else ua.StatusCodes.BadOutOfRange),
                _status(ua.StatusCodes.Good if tool in self.core.tool_ids
                        else ua.StatusCodes.BadOutOfRange)]
            return result
        refused = self._refused_state(name, Command.START)
        if refused is not None:
            return refused
        seq = self.core.next_command_seq()
        self.core.command(Command.START, seq, job, tool)
        self._publish()
        self._count(name, ua.StatusCodes.Good)
        return [ua.Variant(seq, ua.VariantType.UInt16)]

    def _base_method_callback(self, name: str) -> Any:
        async def call(parent: ua.NodeId, *args: ua.Variant) -> Any:
            if not self._operator():
                return self._count(name, ua.StatusCodes.BadUserAccessDenied)
            if name == "SetUnitMode":
                mode = args[0].Value if args else None
                if mode != model.PRODUCE:
                    return self._count(name, ua.StatusCodes.BadOutOfRange)
                self._count(name, ua.StatusCodes.Good)
                return []
            return self._count(name, ua.StatusCodes.BadNotSupported)

        return call

    # --- writes -------------------------------------------------------------------------
    async def _write(self, user: Any, item: ua.WriteValue) -> ua.StatusCode:
        row = self._writable.get(item.NodeId)
        name = f"Write {row.name}" if row is not None else "Write"
        if row is None or item.AttributeId != ua.AttributeIds.Value:
            return self._count(name, ua.StatusCodes.BadNotWritable)
        if user is None or user.role == UserRole.Anonymous \
                or self.users.role_of(user.name) != "operator":
            return self._count(name, ua.StatusCodes.BadUserAccessDenied)
        variant = item.Value.Value if item.Value is not None else None
        if variant is None or variant.VariantType != ua.VariantType.UInt16 \
                or not isinstance(variant.Value, int):
            return self._count(name, ua.StatusCodes.BadTypeMismatch)
        address = reg.ADDRESS[row.source.split(":", 1)[1]]
        if address == reg.HEARTBEAT_IN:
            self.core.heartbeat_in(variant.Value)
        elif await self.core.write_registers(address, [variant.Value]) != 0:
            return self._count(name, ua.StatusCodes.BadOutOfRange)
        self._publish()
        return self._count(name, ua.StatusCodes.Good)

    # --- observability ------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Sessions, calls and refusals (status page, /metrics)."""
        return {"sessions": self.sessions, "calls": dict(self.calls),
                "refused_logins": self.users.refused, "refused": dict(self.limits.refused)}
