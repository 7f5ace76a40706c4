"""``start_tls`` that tells the peer why it refuses: a TLS alert before the close.

asyncio's ``loop.start_tls`` aborts the TCP connection when the handshake fails, dropping the
alert record OpenSSL has just written (``certificate required``, ``unknown CA``,
``certificate expired``): the PLC sees "unexpected EOF", and with TLS 1.3, where the server
checks the client's certificate after its own Finished, the PLC believes the session is up
until its first request. :func:`start_tls` is ``loop.start_tls`` (server side, Python 3.11+)
with an SSL protocol that sends what OpenSSL has queued for the peer - the alert - before the
connection is closed. It relies on asyncio's SSLProtocol internals (``_outgoing``, the
transport's ``_start_tls_compatible``, ``_app_transport``); where they are not there it is
plain ``loop.start_tls`` (the refusal still holds, only the alert is missing).
"""

from __future__ import annotations

import asyncio
import ssl
from asyncio import sslproto
from typing import Any


class _AlertingSSLProtocol(sslproto.SSLProtocol):
    def _on_handshake_complete(self, handshake_exc: BaseException | None) -> None:
        if handshake_exc is not None:
            self._send_alert()
        super()._on_handshake_complete(handshake_exc)

    def _send_alert(self) -> None:
        try:
            alert = self._outgoing.read()  # type: ignore[attr-defined]
            transport = self._transport  # type: ignore[attr-defined]
            if alert and transport is not None and not transport.is_closing():
                transport.write(alert)  # a few bytes: the socket takes them at once
        except (AttributeError, OSError, RuntimeError):
            pass  # the refusal stands without its alert


def _supported(transport: Any) -> bool:
    return (getattr(transport, "_start_tls_compatible", False)
            and hasattr(sslproto.SSLProtocol, "_on_handshake_complete")
            and "_outgoing" in sslproto.SSLProtocol.__init__.__code__.co_names)


async def start_tls(transport: asyncio.BaseTransport, protocol: asyncio.BaseProtocol,
                    context: ssl.SSLContext, *, ssl_handshake_timeout: float
                    ) -> asyncio.Transport:
    """Upgrade a server-side ``transport`` to TLS as ``loop.start_tls`` does; a refused
    handshake raises as there, after the alert went out."""
    loop = asyncio.get_running_loop()
    if not _supported(transport):
        return await loop.start_tls(transport, protocol, context, server_side=True,
                                    ssl_handshake_timeout=ssl_handshake_timeout)
    waiter = loop.create_future()
    ssl_protocol = _AlertingSSLProtocol(loop, protocol, context, waiter, server_side=True,
                                        ssl_handshake_timeout=ssl_handshake_timeout,
                                        call_connection_made=False)
    # as BaseEventLoop.start_tls: pause so that data_received cannot come before
    # connection_made
    transport.pause_reading()  # type: ignore[attr-defined]
    transport.set_protocol(ssl_protocol)
    made = loop.call_soon(ssl_protocol.connection_made, transport)
    resumed = loop.call_soon(transport.resume_reading)  # type: ignore[attr-defined]
    try:
        await waiter
    except BaseException:
        transport.close()
        made.cancel()
        resumed.cancel()
        raise
    return ssl_protocol._app_transport  # type: ignore[attr-defined,no-any-return]
