"""The OPC UA server: the second door to the same DaemonCore (docs/opcua.md).

Built from the node table (pivotd.opcua.table) by pivotd.opcua.build. The values come as
snapshots of the core (pivotd.opcua.door.SnapshotFeed: at every state change of the core,
after a call or a write and every 100 ms); :meth:`OpcuaServer.publish` writes the Variables
whose value changed, so a subscription sees each change. They are the same words the PLC reads
over Modbus (pivotd.opcua.values).

In the daemon this server runs in its own process (pivotd.opcua.process, .child) and its door
is the channel to the daemon; pivotd.opcua.inprocess runs it beside a core in one process
(tests).

Commands: the caller's role first (only an ``operator`` user calls and writes:
``BadUserAccessDenied`` otherwise), then the door: the PackML state methods and
``Pivotd.StartJob`` go through :meth:`DaemonCore.refusal` (PackML transition table, PLC
watchdog, shutting down) and answer ``BadInvalidState`` without changing anything when the
core would reject them; an accepted one is :meth:`DaemonCore.command` with a sequence number
from :meth:`DaemonCore.next_command_seq` (ACK_SEQ shows it at once, DONE_SEQ and RESULT_SEQ
when its job ends). A job or tool that is not in the tables: ``BadOutOfRange``. Suspend,
Unsuspend, ToComplete are not on the instance; SetMachSpeed/SetProduct/SetParameter answer
``BadNotSupported`` (the job and tool are Pivotd.Job/Pivotd.ToolId or StartJob's arguments);
SetUnitMode takes Produce (1) only.
"""

from __future__ import annotations

import asyncio
import logging
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

from asyncua import Server, ua
from asyncua.common.connection import TransportLimits
from asyncua.crypto.permission_rules import UserRole

from pivotd.daemon.packml import Command
from pivotd.errors import OpcuaServerError
from pivotd.opcua import model, publish, table
from pivotd.opcua.build import build, data_value, nan_safe, node_id
from pivotd.opcua.config import endpoint_url
from pivotd.opcua.session import CURRENT_USER, PivotdRuleset, SessionLimits, session_factory
from pivotd.opcua.status import Answer
from pivotd.opcua.users import PivotdUserManager
from pivotd.opcua.values import Snapshot, value_of

log = logging.getLogger("pivotd.opcua")

publish.install()  # at most 2 000 data changes a Publish response (asyncua sends them all)

#: the largest OPC UA message either way (bytes): 1000 monitored items or a read of a few
#: thousand values fit; a bigger request is refused at the transport before it is decoded
MAX_MESSAGE_BYTES = 256 * 1024

_POLICIES = {
    "None": ua.SecurityPolicyType.NoSecurity,
    "Basic256Sha256": ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
    "Aes256_Sha256_RsaPss": ua.SecurityPolicyType.Aes256Sha256RsaPss_SignAndEncrypt,
}


class Door(Protocol):
    """What the server asks of the daemon (pivotd.opcua.door.CoreDoor, or the channel to
    it): the answers of the operator's calls and writes (OPC UA status codes)."""

    async def command(self, name: str, command_name: str, unit_mode: int = 0) -> Answer: ...

    async def start_job(self, job: int, tool: int) -> Answer: ...

    async def write(self, register: str, value: int) -> int: ...


def _status(code: int) -> ua.StatusCode:
    return ua.StatusCode(code)


class OpcuaServer:
    """The OPC UA server for one DaemonCore.

    Args:
        config: the ``opcua`` section (pivotd.opcua.config.OpcuaConfig).
        door: where the operator's calls and writes go (pivotd.opcua.door.CoreDoor or the
            channel to the daemon); the values come through :meth:`publish`.
        tools: the tool table {id: ToolConfig} (read-only on the server).
        cell_name: the PackML TagID.
        base: the folder relative certificate paths resolve against (the config's).

    :meth:`prepare` loads asyncua's standard address space (pivotd.opcua.ns0);
    :meth:`start` builds pivotd's nodes and listens.
    """

    def __init__(self, config: Any, door: Door | None, tools: Mapping[int, Any],
                 cell_name: str, base: Path) -> None:
        self.config = config
        self.door = door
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
        self._port: int | None = None
        self._snapshot: Snapshot | None = None

    # --- lifecycle ----------------------------------------------------------------------
    @property
    def port(self) -> int:
        if self._port is None:
            raise RuntimeError("the OPC UA server is not running")
        return self._port

    @property
    def url(self) -> str:
        return endpoint_url(self.config.host, self.port)

    @property
    def running(self) -> bool:
        return self.server is not None

    @property
    def sessions(self) -> int:
        return len(self.limits.sessions)

    def _path(self, value: Path) -> Path:
        return value if value.is_absolute() else self.base / value

    async def prepare(self, ns0_shelf: Path | None = None) -> None:
        """The standard address space: asyncua builds it in a worker thread (~1 s of CPU,
        ~55 MB), or loads its nodes from ``ns0_shelf`` (pivotd.opcua.ns0) as they are used."""
        if self._prepared is None:
            server = Server(user_manager=self.users)  # type: ignore[arg-type]
            await server.init(ns0_shelf)
            self._prepared = server

    async def start(self, snap: Snapshot) -> None:
        """Build the address space with the values of ``snap`` and listen (OpcuaServerError
        when it cannot)."""
        if self.door is None:
            raise ValueError("OpcuaServer.start needs a door")
        self._snapshot = snap
        config = self.config
        await self.prepare()
        server = self._prepared
        assert server is not None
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
        server.set_endpoint(endpoint_url(config.host, config.port))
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
        self.publish(snap, force=True)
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

    async def stop(self) -> None:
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
    def publish(self, snap: Snapshot, force: bool = False) -> None:
        """Write every Variable whose value in ``snap`` differs from the last one written."""
        self._snapshot = snap
        if self.server is None:
            return
        aspace = self.server.iserver.aspace
        loop = asyncio.get_running_loop()
        for row in self._variables:
            value = value_of(row, snap)
            key = nan_safe(value) if not isinstance(value, list) else tuple(value)
            if not force and self._written.get(row.node_id, ()) == key:
                continue
            self._written[row.node_id] = key
            dv = data_value(row, value)
            nid = node_id(row.node_id)
            # the address space's own write: data change callbacks, no type re-check cost
            loop.create_task(aspace.write_attribute_value(nid, ua.AttributeIds.Value, dv))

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

    def _answer(self, name: str, answer: Answer) -> Any:
        """A door's Answer as asyncua's callback result (and counted)."""
        if answer.input_results:
            result = ua.CallMethodResult()
            result.StatusCode = self._count(name, answer.status)
            result.InputArgumentResults = [_status(code) for code in answer.input_results]
            return result
        status = self._count(name, answer.status)
        if not status.is_good():
            return status
        return [ua.Variant(value, getattr(ua.VariantType, kind))
                for value, kind in answer.outputs]

    def _command_callback(self, name: str, command: Command) -> Any:
        async def call(parent: ua.NodeId, *args: ua.Variant) -> Any:
            if not self._operator():
                return self._count(name, ua.StatusCodes.BadUserAccessDenied)
            assert self.door is not None
            mode = args[0].Value if args and isinstance(args[0].Value, int) else 0
            return self._answer(name, await self.door.command(name, command.name, mode))

        return call

    async def _start_job(self, parent: ua.NodeId, *args: ua.Variant) -> Any:
        name = "StartJob"
        if not self._operator():
            return self._count(name, ua.StatusCodes.BadUserAccessDenied)
        values = [a.Value for a in args]
        if len(values) != 2 or not all(isinstance(v, int) for v in values):
            return self._count(name, ua.StatusCodes.BadArgumentsMissing)
        assert self.door is not None
        return self._answer(name, await self.door.start_job(*values))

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
        assert self.door is not None
        status = await self.door.write(row.source.split(":", 1)[1], variant.Value)
        return self._count(name, status)

    # --- observability ------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Sessions, calls and refusals (status page, /metrics); ``restarts`` is the process
        supervisor's (pivotd.opcua.process), 0 here."""
        return {"sessions": self.sessions, "calls": dict(self.calls),
                "refused_logins": self.users.refused, "refused": dict(self.limits.refused),
                "restarts": 0}

