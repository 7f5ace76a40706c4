"""The status page over TLS (http.tls): HTTPS with the configured certificate, and with
``client_ca`` a client certificate is required. Certificates are made with openssl."""

from __future__ import annotations

import asyncio
import ssl
import subprocess
from pathlib import Path

import pytest
from aiohttp import ClientError, ClientSession, TCPConnector

from pivotd.web.hub import StatusHub
from pivotd.web.metrics import Metrics
from pivotd.web.server import StatusServer, server_ssl_context
from tests.web.web_support import StubCore, StubDevices, require_binary


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run([require_binary("openssl"), *args], cwd=cwd, check=True,
                   capture_output=True)


def _certs(d: Path) -> None:
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out",
             "ca.pem", "-days", "2", "-subj", "/CN=test ca", cwd=d)
    for name, cn in (("server", "127.0.0.1"), ("client", "grafana")):
        _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out",
                 f"{name}.csr", "-subj", f"/CN={cn}", cwd=d)
        ext = d / f"{name}.ext"
        ext.write_text("subjectAltName=IP:127.0.0.1\n" if name == "server" else
                       "extendedKeyUsage=clientAuth\n")
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                 "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile",
                 str(ext), cwd=d)


def test_https_and_client_certificates(tmp_path: Path) -> None:
    _certs(tmp_path)
    hub = StatusHub(StubCore(), StubDevices(), [], report_dir=tmp_path)

    async def main() -> None:
        for client_ca in (None, tmp_path / "ca.pem"):
            context = server_ssl_context(tmp_path / "server.pem", tmp_path / "server.key",
                                         client_ca)
            server = StatusServer(hub, Metrics(hub), port=0, ssl_context=context)
            await server.start()
            assert server.url.startswith("https://127.0.0.1:")
            trust = ssl.create_default_context(cafile=str(tmp_path / "ca.pem"))
            with_cert = ssl.create_default_context(cafile=str(tmp_path / "ca.pem"))
            with_cert.load_cert_chain(str(tmp_path / "client.pem"), str(tmp_path / "client.key"))
            try:
                if client_ca is None:
                    async with ClientSession(connector=TCPConnector(ssl=trust)) as s:
                        async with s.get(server.url + "api/status") as r:
                            assert r.status == 200
                    async with ClientSession() as s:  # plain HTTP on the TLS port: no answer
                        with pytest.raises((ClientError, OSError)):
                            async with s.get(server.url.replace("https", "http")) as r:
                                await r.read()
                else:
                    async with ClientSession(connector=TCPConnector(ssl=trust)) as s:
                        with pytest.raises((ClientError, OSError)):  # TLS 1.3: disconnect
                            async with s.get(server.url + "metrics") as r:
                                await r.read()
                    async with ClientSession(connector=TCPConnector(ssl=with_cert)) as s:
                        async with s.get(server.url + "metrics") as r:
                            assert r.status == 200
                            assert b"pivotd_state" in await r.read()
            finally:
                await server.stop()

    asyncio.run(main())
