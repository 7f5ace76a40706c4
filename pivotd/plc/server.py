"""The Modbus TCP server the PLC talks to: own MBAP framing over asyncio streams, limits, TLS.

Why not pymodbus' server: pymodbus 3.16.1 decodes one frame per received chunk and empties its
receive buffer when it sends, so a second request in the same TCP segment is lost (pipelined or
merely coalesced by Nagle/retransmission); its handler reads a per-connection ``last_pdu``
later, so a request arriving meanwhile is answered twice under the other's transaction id; it
answers FC7/8/11/12/17/21/24/43 with canned data and FC22 acts on the registers. Here every
connection has a reader task that takes every complete frame from the byte stream in order
(:mod:`pivotd.plc.mbap`) and a worker that answers them one by one with their own transaction
id (:mod:`pivotd.plc.pdu`).

Per connection: at most :data:`MAX_PENDING_REQUESTS` requests wait (the Implementation
Guide's NumberMaxOfServerTransaction); when the queue is full the server stops reading the
socket, so TCP flow control holds back the client and nothing is dropped. A frame must be
complete within ``frame_timeout_s`` of its first byte (slow-loris) and a connection without a
request for ``idle_timeout_s`` is closed; TCP keepalive finds dead peers.

Limits at accept: ``plc.allow`` (addresses / networks), ``max_connections`` in total (plain +
TLS) and ``max_connections_per_address``; the newest connection over a limit is closed at once
and logged once per address and minute. Out of file descriptors (EMFILE), the accept loop
backs off and logs at most one line per minute, while existing connections are served.

Logging: connect and disconnect at DEBUG; a framing error (WARNING) once per connection, at
most once per address, reason and minute; a refused write at INFO with the register, the
exception and the client (at most 10 lines per client and minute, then a count).
"""

from __future__ import annotations

import asyncio
import errno
import logging
import socket
import ssl
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

from pivotd.errors import PlcServerError
from pivotd.plc import mbap
from pivotd.plc.guard import (
    TLS_HANDSHAKE_TIMEOUT_S,
    AllowList,
    LogLimiter,
    ServerLimits,
    held_text,
    tls_reason,
    tune,
)
from pivotd.plc.pdu import (
    ALL_RIGHTS,
    DEVICE_FAILURE,
    GATEWAY_TARGET_FAILED,
    WRITE_FUNCTIONS,
    Refusal,
    RegisterAccess,
    Rights,
    exception_pdu,
    handle_pdu,
)
from pivotd.plc.rtu import RtuSlave, SerialSettings
from pivotd.plc.tls import TlsListener, listener_from_config

log = logging.getLogger("pivotd.plc.server")

#: Requests a connection may have waiting for their answer (NumberMaxOfServerTransaction).
MAX_PENDING_REQUESTS = 16
#: Bytes read from a socket at once.
READ_CHUNK = 4096

UnitPolicy = Literal["any", "device_id"]

__all__ = ["AllowList", "PlcServer", "SerialSettings", "ServerLimits", "TlsListener",
           "MAX_PENDING_REQUESTS"]


@dataclass
class _Peer:
    host: str
    port: int
    tls: bool
    role: str | None = None

    def __str__(self) -> str:
        text = f"{self.host}:{self.port}"
        if self.tls:
            text += f" (TLS, role {self.role or 'none'})"
        return text


class PlcServer:
    """Modbus TCP server (plus optional TLS listener and RTU slave) serving a RegisterAccess.

    ``host`` defaults to 127.0.0.1; ``port`` 0 binds a free port (see :attr:`port`; None: no
    plain TCP listener). ``allow``: when given, other client addresses are closed at accept.
    ``unit_ids``: ``any`` answers every unit id (PLCs send 0, 1 or 255); ``device_id`` answers
    only ``device_id`` and gives every other unit id exception 0x0B (gateway target failed to
    respond), so a client is never left waiting. The RTU slave answers only its device_id.
    """

    def __init__(
        self,
        registers: RegisterAccess,
        *,
        host: str = "127.0.0.1",
        port: int | None = 5020,
        allow: Iterable[str] | None = None,
        serial: SerialSettings | None = None,
        limits: ServerLimits | None = None,
        tls: TlsListener | None = None,
        unit_ids: UnitPolicy = "any",
        device_id: int = 1,
    ) -> None:
        self.registers = registers
        self.host = host
        self.requested_port = port
        self.allow = AllowList(allow) if allow is not None else None
        self.serial = serial
        self.limits = limits or ServerLimits()
        self.tls = tls
        self.unit_ids = unit_ids
        self.device_id = device_id
        self._listeners: list[socket.socket] = []
        self._accept_tasks: list[asyncio.Task[None]] = []
        self._connections: set[asyncio.Task[None]] = set()
        self._per_address: dict[str, int] = {}
        self._port: int | None = None
        self._tls_port: int | None = None
        self._rtu: RtuSlave | None = None
        self._refused_log = LogLimiter(60.0)
        self._framing_log = LogLimiter(60.0)
        self._write_log = LogLimiter(60.0, per_interval=10)
        self._accept_log = LogLimiter(60.0)
        #: counters for tests, benchmarks and the status page
        self.stats: dict[str, int] = {"accepted": 0, "refused": 0, "framing_errors": 0,
                                      "requests": 0, "accept_errors": 0, "timeouts": 0}

    @classmethod
    def from_config(cls, registers: RegisterAccess, plc: Any) -> PlcServer:
        """A server from a :class:`pivotd.config.PlcConfig`."""
        rtu = plc.rtu
        serial = None if rtu is None else SerialSettings(
            port=rtu.port, baudrate=rtu.baudrate, parity=rtu.parity, stopbits=rtu.stopbits,
            device_id=plc.device_id)
        allow = None if plc.allow == "any" or not plc.allow else plc.allow
        limits = ServerLimits(plc.max_connections, plc.max_connections_per_address,
                              plc.idle_timeout_s, plc.frame_timeout_s)
        tls = listener_from_config(plc.tls, plc.host) if plc.tls is not None else None
        return cls(registers, host=plc.host, port=plc.port if plc.plain_tcp else None,
                   allow=allow, serial=serial, limits=limits, tls=tls,
                   unit_ids=plc.unit_ids, device_id=plc.device_id)

    # --- ports --------------------------------------------------------------------------
    @property
    def port(self) -> int:
        """The bound plain TCP port (the real one when constructed with port 0)."""
        if self._port is None:
            raise RuntimeError("PlcServer has no plain TCP listener running")
        return self._port

    @property
    def tls_port(self) -> int:
        if self._tls_port is None:
            raise RuntimeError("PlcServer has no TLS listener running")
        return self._tls_port

    @property
    def connection_count(self) -> int:
        return sum(self._per_address.values())

    def addresses(self) -> str:
        """``host:port`` of the plain listener, then ``TLS host:port`` (log, systemd STATUS)."""
        parts = []
        if self._port is not None:
            parts.append(f"{self.host}:{self._port}")
        if self._tls_port is not None and self.tls is not None:
            parts.append(f"TLS {self.tls.host}:{self._tls_port}")
        return ", ".join(parts) or "no listener"

    def describe(self) -> str:
        parts = []
        if self._port is not None:
            parts.append(f"Modbus TCP {self.host}:{self._port}")
        if self._tls_port is not None and self.tls is not None:
            parts.append(f"Modbus/TCP Security {self.tls.host}:{self._tls_port}")
        if self._rtu is not None and self.serial is not None:
            parts.append(f"RTU slave {self.serial.device_id} on {self.serial.port}")
        return ", ".join(parts) or "no listener"

    # --- lifecycle ----------------------------------------------------------------------
    async def start(self) -> None:
        """Bind and serve in the background; PlcServerError if an address cannot be bound."""
        try:
            if self.requested_port is not None:
                sock = self._listen(self.host, self.requested_port, "plc")
                self._port = sock.getsockname()[1]
                self._serve(sock, tls=False)
            if self.tls is not None:
                sock = self._listen(self.tls.host, self.tls.port, "plc.tls")
                self._tls_port = sock.getsockname()[1]
                self._serve(sock, tls=True)
            if self.serial is not None:
                self._rtu = RtuSlave(self.serial, self.registers)
                await self._rtu.start()
        except BaseException:
            await self.stop()
            raise
        log.info("PLC server: %s", self.describe())

    def _listen(self, host: str, port: int, key: str) -> socket.socket:
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM,
                                       flags=socket.AI_PASSIVE)
            family, _, _, _, address = infos[0]
            sock = socket.socket(family, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(address)
            sock.listen(128)
            sock.setblocking(False)
        except OSError as exc:
            raise PlcServerError(
                f"{key}: cannot listen on {host}:{port} ({exc.strerror or exc}); another "
                f"process may hold the port, or the address is not on this machine") from exc
        self._listeners.append(sock)
        return sock

    def _serve(self, sock: socket.socket, *, tls: bool) -> None:
        task = asyncio.get_running_loop().create_task(
            self._accept_loop(sock, tls), name=f"plc-accept-{'tls' if tls else 'tcp'}")
        self._accept_tasks.append(task)

    async def stop(self) -> None:
        """Close the listeners and every client connection."""
        for task in self._accept_tasks:
            task.cancel()
        for sock in self._listeners:
            sock.close()
        for task in list(self._connections):
            task.cancel()
        pending = self._accept_tasks + list(self._connections)
        if pending:
            await asyncio.gather(*pending, return_exceptions=True)
        self._accept_tasks.clear()
        self._listeners.clear()
        self._connections.clear()
        if self._rtu is not None:
            await self._rtu.stop()
            self._rtu = None

    # --- accept -------------------------------------------------------------------------
    async def _accept_loop(self, listener: socket.socket, tls: bool) -> None:
        loop = asyncio.get_running_loop()
        while True:
            try:
                conn, address = await loop.sock_accept(listener)
            except asyncio.CancelledError:
                raise
            except OSError as exc:
                # EMFILE/ENFILE/ENOBUFS/ENOMEM: the pending client stays in the kernel's
                # backlog; retry after a pause, log at most once a minute (never a flood).
                self.stats["accept_errors"] += 1
                ok, held = self._accept_log.allow(exc.errno)
                if ok:
                    hint = " (raise LimitNOFILE or lower plc.max_connections)" \
                        if exc.errno in (errno.EMFILE, errno.ENFILE) else ""
                    log.error("PLC server: accept failed: %s%s%s", exc.strerror or exc, hint,
                              held_text(held))
                await asyncio.sleep(0.2)
                continue
            host, port = str(address[0]), int(address[1])
            reason = self._refusal(host)
            if reason:
                self.stats["refused"] += 1
                conn.close()
                ok, held = self._refused_log.allow((host, reason))
                if ok:
                    log.warning("PLC server: refused connection from %s: %s%s", host, reason,
                                held_text(held))
                else:
                    log.debug("PLC server: refused connection from %s: %s", host, reason)
                continue
            self.stats["accepted"] += 1
            self._per_address[host] = self._per_address.get(host, 0) + 1
            peer = _Peer(host, port, tls)
            task = loop.create_task(self._connection(conn, peer), name=f"plc-{host}:{port}")
            self._connections.add(task)
            task.add_done_callback(self._connections.discard)

    def _refusal(self, host: str) -> str:
        if self.allow is not None and not self.allow.permits(host):
            return "not in plc.allow"
        if self.connection_count >= self.limits.max_connections:
            return f"plc.max_connections ({self.limits.max_connections}) reached"
        if self._per_address.get(host, 0) >= self.limits.max_connections_per_address:
            return (f"plc.max_connections_per_address "
                    f"({self.limits.max_connections_per_address}) reached")
        return ""

    # --- one connection -----------------------------------------------------------------
    async def _connection(self, conn: socket.socket, peer: _Peer) -> None:
        loop = asyncio.get_running_loop()
        writer: asyncio.StreamWriter | None = None
        transport: Any = None
        try:
            tune(conn)
            reader = asyncio.StreamReader(limit=2 * READ_CHUNK)
            protocol = asyncio.StreamReaderProtocol(reader)
            transport, _ = await loop.connect_accepted_socket(lambda: protocol, sock=conn)
            rights = ALL_RIGHTS
            if peer.tls:
                # No StreamWriter on the plain transport: Python 3.11's StreamWriter.__del__
                # closes its transport, which would cut the TLS one laid over it.
                upgraded = await self._tls_handshake(transport, protocol, peer)
                if upgraded is None:
                    return
                rights, transport = upgraded
            writer = asyncio.StreamWriter(transport, protocol, reader, loop)
            protocol._replace_writer(writer)  # type: ignore[attr-defined]
            log.debug("PLC server: client %s connected", peer)
            await self._serve_connection(reader, writer, peer, rights)
        except asyncio.CancelledError:
            raise
        except (ConnectionError, OSError) as exc:
            log.debug("PLC server: client %s: %s", peer, exc)
        except Exception:
            log.exception("PLC server: connection %s failed", peer)
        finally:
            self._per_address[peer.host] -= 1
            if not self._per_address[peer.host]:
                del self._per_address[peer.host]
            if writer is not None:
                writer.close()
            elif transport is not None:
                transport.abort()
            else:
                conn.close()
            log.debug("PLC server: client %s disconnected", peer)

    async def _tls_handshake(self, transport: asyncio.BaseTransport,
                             protocol: asyncio.StreamReaderProtocol,
                             peer: _Peer) -> tuple[Rights, asyncio.Transport] | None:
        """Upgrade to TLS (client certificate required); the role's rights, or None after a
        refused handshake (logged: asyncio itself only logs those in debug mode)."""
        from pivotd.plc.tls import role_from_der
        from pivotd.plc.tlsalert import start_tls

        assert self.tls is not None
        try:
            # the refusal's TLS alert reaches the PLC (asyncio's start_tls drops it)
            new_transport = await start_tls(transport, protocol, self.tls.context,
                                            ssl_handshake_timeout=TLS_HANDSHAKE_TIMEOUT_S)
        except (ssl.SSLError, ConnectionError, OSError, TimeoutError) as exc:
            self.stats["refused"] += 1
            reason = tls_reason(exc)
            ok, held = self._refused_log.allow((peer.host, "tls", str(reason)))
            if ok:
                log.warning("PLC server: TLS handshake with %s:%d refused: %s%s", peer.host,
                            peer.port, reason, held_text(held))
            transport.abort()
            return None
        ssl_object = new_transport.get_extra_info("ssl_object")
        der = ssl_object.getpeercert(binary_form=True) if ssl_object is not None else None
        role = role_from_der(der) if der else None
        peer.role = role
        rights = self.tls.roles.get(role or "", Rights(False, False))
        if not (rights.read or rights.write):
            log.warning("PLC server: TLS client %s: role %r has no rights (plc.tls.roles); "
                        "every request answers exception 01", peer, role)
        return rights, new_transport

    async def _serve_connection(self, reader: asyncio.StreamReader,
                                writer: asyncio.StreamWriter, peer: _Peer,
                                rights: Rights) -> None:
        queue: asyncio.Queue[mbap.Frame | None] = asyncio.Queue(MAX_PENDING_REQUESTS)
        worker = asyncio.get_running_loop().create_task(
            self._answer(queue, writer, peer, rights))
        try:
            await self._read_frames(reader, queue, peer, worker)
        finally:
            if worker.done() and not worker.cancelled() and worker.exception() is not None:
                # the worker ended on a broken socket (reset, a client that stopped reading)
                log.debug("PLC server: %s: %r", peer, worker.exception())
            elif not worker.done():
                try:
                    await asyncio.wait_for(queue.put(None), self.limits.idle_timeout_s)
                    await asyncio.wait_for(asyncio.shield(worker), self.limits.idle_timeout_s)
                except (TimeoutError, asyncio.CancelledError):
                    worker.cancel()
                    raise
                finally:
                    if not worker.done():
                        worker.cancel()

    async def _read_frames(self, reader: asyncio.StreamReader,
                           queue: asyncio.Queue[mbap.Frame | None], peer: _Peer,
                           worker: asyncio.Task[None]) -> None:
        buffer = bytearray()
        partial_since = 0.0
        limits = self.limits
        while not worker.done():
            if buffer:
                timeout = partial_since + limits.frame_timeout_s - time.monotonic()
                what = f"frame not completed within plc.frame_timeout_s " \
                       f"({limits.frame_timeout_s:g} s)"
            else:
                timeout = limits.idle_timeout_s
                what = f"no request for plc.idle_timeout_s ({limits.idle_timeout_s:g} s)"
            try:
                data = await asyncio.wait_for(reader.read(READ_CHUNK), max(0.0, timeout))
            except TimeoutError:
                self.stats["timeouts"] += 1
                log.debug("PLC server: closing %s: %s", peer, what)
                return
            if not data:
                return  # EOF: the worker still answers what was received
            if not buffer:
                partial_since = time.monotonic()
            buffer += data
            frames, error = mbap.take_frames(buffer)
            for frame in frames:
                if queue.full():
                    # backpressure: stop reading until the worker has room (or has died)
                    put = asyncio.ensure_future(queue.put(frame))
                    await asyncio.wait({put, worker}, return_when=asyncio.FIRST_COMPLETED)
                    if not put.done():
                        put.cancel()
                        return
                else:
                    queue.put_nowait(frame)
            if error is not None:
                # the frames before the bad header are still answered (the worker drains
                # the queue), then the connection closes: MBAP cannot re-synchronise
                self.stats["framing_errors"] += 1
                ok, held = self._framing_log.allow((peer.host, error.split(" ")[0]))
                log.log(logging.WARNING if ok else logging.DEBUG,
                        "PLC server: closing %s: not Modbus TCP: %s%s", peer, error,
                        held_text(held))
                return
            if buffer and frames:
                partial_since = time.monotonic()

    async def _answer(self, queue: asyncio.Queue[mbap.Frame | None],
                      writer: asyncio.StreamWriter, peer: _Peer, rights: Rights) -> None:
        def refused(refusal: Refusal) -> None:
            if refusal.function not in WRITE_FUNCTIONS and refusal.exception != 1:
                log.debug("PLC server: %s: %s", peer, refusal.describe())
                return
            ok, held = self._write_log.allow(peer.host)
            if ok:
                log.info("PLC server: request from %s refused: %s%s", peer,
                         refusal.describe(), held_text(held))

        while True:
            frame = await queue.get()
            if frame is None:
                return
            self.stats["requests"] += 1
            if self.unit_ids == "device_id" and frame.unit_id != self.device_id:
                answer = exception_pdu(frame.pdu[0], GATEWAY_TARGET_FAILED)
                ok, held = self._write_log.allow(peer.host)
                if ok:
                    log.info("PLC server: request from %s for unit id %d refused "
                             "(plc.unit_ids: device_id, plc.device_id %d)%s", peer,
                             frame.unit_id, self.device_id, held_text(held))
            else:
                try:
                    answer = await handle_pdu(frame.pdu, self.registers, rights, refused)
                except Exception:
                    # a bug behind the registers must not cost the client its answer
                    ok, held = self._write_log.allow(("failure", peer.host))
                    if ok:
                        log.exception("PLC server: request from %s failed; answered "
                                      "exception 04%s", peer, held_text(held))
                    answer = exception_pdu(frame.pdu[0], DEVICE_FAILURE)
            writer.write(mbap.encode(frame.transaction_id, frame.unit_id, answer))
            if queue.empty():
                # a client that stops reading its answers is closed after the idle timeout
                await asyncio.wait_for(writer.drain(), self.limits.idle_timeout_s)
