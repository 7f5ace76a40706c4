"""Modbus/TCP Security: client certificates and roles, against two TLS stacks (pymodbus' TLS
client on Python's ssl, and `openssl s_client` sending raw frames), plain TCP beside it."""

from __future__ import annotations

import asyncio
import datetime as dt
import logging
import shutil
import ssl
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import pytest
from pymodbus.client import AsyncModbusTlsClient
from pymodbus.exceptions import ModbusException

from pivotd.daemon.core import DaemonCore
from pivotd.plc import tls
from pivotd.plc.server import PlcServer, TlsListener
from tests.needs import require_binary

from .plc_support import FakeStore, JobFactory, run
from .raw import RawClient, adu, fc3, fc6

OPENSSL = shutil.which("openssl")


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("pki")
    files = tls.make_certs(d)
    out = {f"{k}.{e}": getattr(v, "cert" if e == "pem" else "key")
           for k, v in files.items() for e in ("pem", "key")}
    # an expired operator certificate from the right CA
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    ca_cert = x509.load_pem_x509_certificate(files["ca"].cert.read_bytes())
    ca_key = serialization.load_pem_private_key(files["ca"].key.read_bytes(), None)
    expired, _, _ = tls.issue(d, "expired", issuer=(ca_cert, ca_key), common_name="old",
                              role="operator", days=1,
                              not_before=dt.datetime.now(dt.UTC) - dt.timedelta(days=30))
    norole, _, _ = tls.issue(d, "norole", issuer=(ca_cert, ca_key), common_name="norole")
    # an operator certificate from another CA
    other = tls.make_certs(d / "other")
    out.update({"expired.pem": expired.cert, "expired.key": expired.key,
                "norole.pem": norole.cert, "norole.key": norole.key,
                "foreign.pem": other["operator"].cert, "foreign.key": other["operator"].key})
    return out


def test_role_extension_is_read_from_the_certificate(pki: dict[str, Path]) -> None:
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding

    for name, role in (("operator", "operator"), ("monitor", "monitor"), ("norole", None)):
        cert = x509.load_pem_x509_certificate(pki[f"{name}.pem"].read_bytes())
        assert tls.role_from_der(cert.public_bytes(Encoding.DER)) == role
    assert tls.role_extension_value("monitor") == b"\x0c\x07monitor"
    assert tls._utf8string(b"\x0c\x81\x03abc") == "abc"
    assert tls._utf8string(b"\x13\x03abc") is None  # PrintableString: not a role


@asynccontextmanager
async def tls_cell(pki: dict[str, Path]) -> AsyncIterator[tuple[DaemonCore, PlcServer]]:
    core = DaemonCore(JobFactory(), tool_ids=[1, 2], result_store=FakeStore())
    await core.start()
    context = tls.server_context(pki["server.pem"], pki["server.key"], pki["ca.pem"])
    listener = TlsListener(context, "127.0.0.1", 0, tls.rights_from_names(tls.DEFAULT_ROLES))
    server = PlcServer(core, port=0, tls=listener)
    await server.start()
    try:
        yield core, server
    finally:
        await server.stop()
        await core.shutdown()


def client_ctx(pki: dict[str, Path], name: str | None) -> ssl.SSLContext:
    if name is None:
        return tls.client_context(pki["ca.pem"])
    return tls.client_context(pki["ca.pem"], pki[f"{name}.pem"], pki[f"{name}.key"])


def refusals(caplog: pytest.LogCaptureFixture, text: str) -> list[str]:
    return [r.getMessage() for r in caplog.records
            if r.levelno >= logging.WARNING and text in r.getMessage()]


def test_pymodbus_tls_client_roles_and_refusals(pki: dict[str, Path],
                                               caplog: pytest.LogCaptureFixture) -> None:
    async def body() -> None:
        caplog.set_level(logging.INFO, logger="pivotd.plc.server")
        async with tls_cell(pki) as (core, server):
            # operator: reads and writes (Reset -> Idle)
            op = AsyncModbusTlsClient("127.0.0.1", port=server.tls_port,
                                      sslctx=client_ctx(pki, "operator"), timeout=2, retries=0)
            assert await op.connect()
            rr = await op.read_holding_registers(0, count=16, device_id=1)
            assert rr.registers[0] == 3 and rr.registers[14:16] == [0x47F1, 0x2000]
            rr = await op.write_registers(17, [1, 1, 0, 0], device_id=1)
            assert not rr.isError()
            assert await core.wait_state(4, timeout=2) == 4
            op.close()
            # monitor: reads; a write answers exception 01 and changes nothing
            mon = AsyncModbusTlsClient("127.0.0.1", port=server.tls_port,
                                       sslctx=client_ctx(pki, "monitor"), timeout=2, retries=0)
            assert await mon.connect()
            rr = await mon.read_holding_registers(4, count=1, device_id=1)
            assert rr.registers == [1]
            rr = await mon.write_registers(17, [3, 2, 0, 0], device_id=1)
            assert rr.isError() and rr.exception_code == 1
            rr = await mon.write_register(16, 5, device_id=1)
            assert rr.isError() and rr.exception_code == 1
            assert core.image.read(16, 5) == [0, 1, 1, 0, 0] and core.state == 4
            mon.close()
            infos = [r.getMessage() for r in caplog.records if "role monitor" in r.getMessage()
                     and "refused" in r.getMessage()]
            assert infos and "FC16 to 17-20: exception 01" in infos[0]
            # no certificate, another CA, an expired certificate: no answer, each logged
            for name, reason in ((None, "no certificate"),
                                 ("foreign", "unable to get local issuer certificate"),
                                 ("expired", "certificate has expired")):
                bad = AsyncModbusTlsClient("127.0.0.1", port=server.tls_port,
                                           sslctx=client_ctx(pki, name), timeout=1, retries=0,
                                           reconnect_delay=0)
                answered = False
                try:
                    if await bad.connect():
                        rr = await bad.read_holding_registers(0, count=1, device_id=1)
                        answered = not rr.isError()
                except ModbusException:
                    pass
                finally:
                    bad.close()
                assert not answered, name
                for _ in range(50):
                    if refusals(caplog, reason):
                        break
                    await asyncio.sleep(0.02)
                assert refusals(caplog, reason), (name, [r.getMessage() for r in caplog.records])
            # a certificate without a role: connected, every request answers 01
            nr = AsyncModbusTlsClient("127.0.0.1", port=server.tls_port,
                                      sslctx=client_ctx(pki, "norole"), timeout=2, retries=0)
            assert await nr.connect()
            rr = await nr.read_holding_registers(0, count=1, device_id=1)
            assert rr.isError() and rr.exception_code == 1
            nr.close()
            # plain Modbus TCP side by side
            raw = await RawClient.connect(server.port)
            await raw.send(adu(1, fc3(0, 1)))
            assert await raw.answer() == (1, 1, bytes([3, 2, 0, 3]))
            raw.close()

    run(body())


async def s_client(port: int, pki: dict[str, Path], name: str | None,
                   frame: bytes) -> tuple[bytes, str]:
    """`openssl s_client` with ``name``'s certificate: send ``frame``, the bytes it printed."""
    assert OPENSSL
    args = [OPENSSL, "s_client", "-connect", f"127.0.0.1:{port}", "-CAfile",
            str(pki["ca.pem"]), "-quiet", "-verify_return_error"]
    if name is not None:
        args += ["-cert", str(pki[f"{name}.pem"]), "-key", str(pki[f"{name}.key"])]
    proc = await asyncio.create_subprocess_exec(
        *args, stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE)
    assert proc.stdin and proc.stdout and proc.stderr
    proc.stdin.write(frame)
    await proc.stdin.drain()
    out = b""
    try:
        while len(out) < 9:
            chunk = await asyncio.wait_for(proc.stdout.read(256), 3.0)
            if not chunk:
                break
            out += chunk
    except TimeoutError:
        pass
    if proc.returncode is None:
        proc.kill()
    err = (await proc.stderr.read()).decode(errors="replace")
    await proc.wait()
    return out, err


def test_openssl_s_client_raw_frames(pki: dict[str, Path],
                                     caplog: pytest.LogCaptureFixture) -> None:
    require_binary("openssl")  # .ci/run installs it: a skip outside CI only
    async def body() -> None:
        caplog.set_level(logging.INFO, logger="pivotd.plc.server")
        async with tls_cell(pki) as (core, server):
            port = server.tls_port
            out, _ = await s_client(port, pki, "operator", adu(0x1234, fc3(14, 2)))
            assert out == adu(0x1234, bytes([3, 4, 0x47, 0xF1, 0x20, 0x00]))
            out, _ = await s_client(port, pki, "monitor", adu(0x0042, fc3(0, 1)))
            assert out == adu(0x0042, bytes([3, 2, 0, 3]))
            out, _ = await s_client(port, pki, "monitor", adu(0x0043, fc6(16, 7)))
            assert out == adu(0x0043, bytes([0x86, 1]))
            assert core.image[16] == 0
            out, _ = await s_client(port, pki, "operator", adu(0x0044, fc6(16, 7)))
            assert out == adu(0x0044, fc6(16, 7)) and core.image[16] == 7
            for name, reason in ((None, "no certificate"),
                                 ("foreign", "unable to get local issuer certificate"),
                                 ("expired", "certificate has expired")):
                caplog.clear()
                out, _ = await s_client(port, pki, name, adu(0x0045, fc6(16, 9)))
                assert out == b"", name
                assert refusals(caplog, reason), name
                assert core.image[16] == 7

    run(body())


def test_tls_config_keys_and_check(pki: dict[str, Path], tmp_path: Path) -> None:
    from pivotd.config import config_from_mapping
    from pivotd.errors import ConfigError

    base = {"robot": {"driver": "sim"}, "cameras": {"x": {"driver": "sim"},
                                                     "y": {"driver": "sim"}},
            "sim": {"scene": str(Path(__file__).resolve().parents[2] / "config" / "scenes"
                                 / "default.yaml")},
            "tools": {1: {"name": "stylus", "nominal_tcp_mm": [0, 0, -120],
                          "tip_radius_mm": 0.5}}}
    tls_keys = {"cert": str(pki["server.pem"]), "key": str(pki["server.key"]),
                "ca": str(pki["ca.pem"])}
    cfg = config_from_mapping({**base, "plc": {"host": "0.0.0.0", "plain_tcp": False,
                                               "tls": tls_keys}}, tmp_path / "c.yaml")
    assert cfg.plc.tls is not None and cfg.plc.tls.port == 802
    server = PlcServer.from_config(object(), cfg.plc)  # type: ignore[arg-type]
    assert server.requested_port is None and server.tls is not None
    assert server.tls.roles["monitor"].read and not server.tls.roles["monitor"].write
    with pytest.raises(ConfigError, match=r"plc\.tls\.cert: .*missing\.pem: no such file"):
        config_from_mapping({**base, "plc": {"tls": {**tls_keys, "cert": "missing.pem"}}},
                            tmp_path / "c.yaml")
    with pytest.raises(ConfigError, match=r"plc\.tls\.roles\.monitor: 'delete' is not a right"):
        config_from_mapping({**base, "plc": {"tls": {**tls_keys,
                                                     "roles": {"monitor": ["delete"]}}}},
                            tmp_path / "c.yaml")
    with pytest.raises(ConfigError, match=r"plc\.tls: cannot load"):
        config_from_mapping({**base, "plc": {"tls": {**tls_keys, "key": str(pki["ca.pem"])}}},
                            tmp_path / "c.yaml")


def test_safe_defaults_for_non_loopback_binds(tmp_path: Path) -> None:
    from pivotd.config import config_from_mapping
    from pivotd.errors import ConfigError

    base = {"robot": {"driver": "sim"}, "cameras": {"x": {"driver": "sim"},
                                                     "y": {"driver": "sim"}},
            "sim": {"scene": str(Path(__file__).resolve().parents[2] / "config" / "scenes"
                                 / "default.yaml")},
            "tools": {1: {"name": "stylus", "nominal_tcp_mm": [0, 0, -120],
                          "tip_radius_mm": 0.5}}}
    with pytest.raises(ConfigError) as err:
        config_from_mapping({**base, "plc": {"host": "0.0.0.0"}}, tmp_path / "c.yaml")
    assert str(err.value).startswith("plc.allow: plain Modbus TCP on 0.0.0.0 (not loopback)")
    assert "plc.allow: any" in str(err.value)
    for plc in ({"host": "0.0.0.0", "allow": ["10.0.0.5"]}, {"host": "0.0.0.0", "allow": "any"},
                {"host": "127.0.0.1"}, {"host": "::1"}, {"host": "localhost"}):
        cfg = config_from_mapping({**base, "plc": plc}, tmp_path / "c.yaml")
        assert cfg.plc.host == plc["host"]
    cfg = config_from_mapping({**base, "plc": {"host": "0.0.0.0", "allow": "any"}},
                              tmp_path / "c.yaml")
    assert PlcServer.from_config(object(), cfg.plc).allow is None  # type: ignore[arg-type]


def test_shipped_examples_use_an_allow_list_and_the_watchdog() -> None:
    import yaml

    examples = Path(__file__).resolve().parents[2] / "config" / "examples"
    files = sorted(examples.glob("*.yaml"))
    assert files
    for f in files:
        plc = yaml.safe_load(f.read_text())["plc"]
        assert isinstance(plc["allow"], list) and plc["allow"], f.name
        assert plc["watchdog_s"], f.name


