"""Security as OPC UA defines it, with the PKI `pivotd opcua make-certs` writes: SignAndEncrypt
with Basic256Sha256 and Aes256_Sha256_RsaPss, the trust list, X.509 user certificates mapped
to the operator and monitor roles, with asyncua's and node-opcua's clients."""

from __future__ import annotations

import asyncio
import datetime as dt
from pathlib import Path

import pytest
from asyncua import Client, ua
from asyncua.crypto.security_policies import (
    SecurityPolicyAes256Sha256RsaPss,
    SecurityPolicyBasic256Sha256,
)

from pivotd.cli import main
from pivotd.daemon.packml import State
from pivotd.opcua.config import OpcuaConfig, OpcuaUser
from pivotd.opcua.pki import CLIENT_URI, make_certs
from tests.daemon_plc.plc_support import TCP_MM, JobFactory, run
from tests.opcua.node_client import require_node_opcua, run_client
from tests.opcua.opcua_support import both, call, u16

pytestmark = pytest.mark.slow
POLICIES = {"Basic256Sha256": SecurityPolicyBasic256Sha256,
            "Aes256_Sha256_RsaPss": SecurityPolicyAes256Sha256RsaPss}


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("pki")
    assert main(["opcua", "make-certs", str(directory)]) == 0
    # a client certificate nobody signed into the trust list
    make_certs(directory / "stranger")
    return directory


def _config(pki: Path) -> OpcuaConfig:
    return OpcuaConfig(
        port=0, security=("Basic256Sha256", "Aes256_Sha256_RsaPss"),
        certificate=pki / "server.der", private_key=pki / "server-key.pem",
        trust_dir=pki / "trusted", anonymous="off",
        users={"operator": OpcuaUser(role="operator", certificate=pki / "users/operator.der"),
               "monitor": OpcuaUser(role="monitor", certificate=pki / "users/monitor.pem")})


async def _client(url: str, pki: Path, policy: str, user: str | None,
                  app: str = "clients/plc") -> Client:
    client = Client(url, timeout=5)
    client.application_uri = CLIENT_URI
    await client.set_security(POLICIES[policy], str(pki / f"{app}.der"),
                              str(pki / f"{app}-key.pem"),
                              server_certificate=str(pki / "server.der"),
                              mode=ua.MessageSecurityMode.SignAndEncrypt)
    if user is not None:
        await _user_certificate(client, pki, user)
    return client


async def _user_certificate(client: Client, pki: Path, user: str) -> None:
    """An X.509 user identity token (asyncua calls the user's certificate its "client
    certificate"; the channel's application certificate is set_security's)."""
    await client.load_client_certificate(str(pki / f"users/{user}.der"))
    await client.load_private_key(str(pki / f"users/{user}-key.pem"))


def test_sign_and_encrypt_trust_list_and_user_certificates(pki: Path) -> None:
    async def body() -> None:
        async with both(_config(pki), factory=JobFactory(step_s=0.02)) as cell:
            endpoints = await Client(cell.url).connect_and_get_server_endpoints()
            offered = {(e.SecurityPolicyUri.rsplit("#", 1)[1], e.SecurityMode)
                       for e in endpoints}
            assert offered == {("Basic256Sha256", ua.MessageSecurityMode.SignAndEncrypt),
                               ("Aes256_Sha256_RsaPss", ua.MessageSecurityMode.SignAndEncrypt)}
            tokens = {t.TokenType for e in endpoints for t in e.UserIdentityTokens}
            assert tokens == {ua.UserTokenType.Certificate}  # anonymous off, no passwords
            # plain (None) is not served at all
            plain = Client(cell.url, timeout=3)
            with pytest.raises(Exception):  # noqa: B017 - refused at the channel, any form
                await plain.connect()
            # the operator's user certificate over each policy: Abort and Clear work
            for policy in POLICIES:
                operator = await _client(cell.url, pki, policy, "operator")
                async with operator:
                    await call(operator, "Cell.BaseStateMachine.Abort")
                    await cell.core.wait_state(State.ABORTED, timeout=5)
                    await call(operator, "Cell.BaseStateMachine.Clear")
                    await cell.core.wait_state(State.STOPPED, timeout=5)
            assert cell.server.calls["Clear Good"] == 2
            operator = await _client(cell.url, pki, "Aes256_Sha256_RsaPss", "operator")
            async with operator:
                await call(operator, "Cell.BaseStateMachine.MachineState.Reset")
                await cell.core.wait_state(State.IDLE, timeout=5)
                seq = await call(operator, "Pivotd.StartJob", u16(1), u16(1))
                assert seq >= 1
            # the monitor's certificate reads, its StartJob is refused
            monitor = await _client(cell.url, pki, "Basic256Sha256", "monitor")
            async with monitor:
                await cell.core.wait_state(State.COMPLETE, timeout=10)
                await asyncio.sleep(0.25)  # the OPC UA side samples every 100 ms
                assert await monitor.get_node(ua.NodeId("Pivotd.Result.TcpX", 3)).read_value() \
                    == TCP_MM[0]
                with pytest.raises(ua.UaStatusCodeError) as refused:
                    await call(monitor, "Pivotd.StartJob", u16(1), u16(1))
                assert refused.value.code == ua.StatusCodes.BadUserAccessDenied
            # an application certificate outside the trust list: no channel
            stranger = await _client(cell.url, pki, "Basic256Sha256", None,
                                     app="stranger/clients/plc")
            with pytest.raises(Exception):  # noqa: B017 - BadSecurityChecksFailed / closed
                await stranger.connect()
            # a user certificate not in opcua.users: no session
            unknown = await _client(cell.url, pki, "Basic256Sha256", None)
            await _user_certificate(unknown, pki / "stranger", "operator")
            with pytest.raises(ua.UaStatusCodeError):
                await unknown.connect()
            assert cell.server.users.refused >= 1

    run(body(), timeout=120)


def test_node_opcua_over_sign_and_encrypt(pki: Path, tmp_path: Path) -> None:
    require_node_opcua()

    async def body() -> None:
        async with both(_config(pki), factory=JobFactory(step_s=0.02)) as cell:
            common = {"url": cell.url, "mode": "SignAndEncrypt", "appUri": CLIENT_URI,
                      "appCert": str(pki / "clients/plc.pem"),
                      "appKey": str(pki / "clients/plc-key.pem"), "pki": str(tmp_path / "pki")}
            operator = await run_client({
                **common, "policy": "Basic256Sha256",
                "userCert": str(pki / "users/operator.pem"),
                "userKey": str(pki / "users/operator-key.pem"), "steps": ["reset", "start"]})
            assert operator["connect"] == "Good", operator
            assert operator["calls"] == {"reset": "Good", "startJob": "Good"}, operator
            assert operator["done"] and operator["tcp"] == list(TCP_MM)
            monitor = await run_client({
                **common, "policy": "Aes256_Sha256_RsaPss",
                "userCert": str(pki / "users/monitor.pem"),
                "userKey": str(pki / "users/monitor-key.pem"), "steps": ["start"]})
            assert monitor["connect"] == "Good", monitor
            assert monitor["calls"] == {"startJob": "BadUserAccessDenied"}

    run(body(), timeout=120)


def test_expired_client_certificate_is_refused(pki: Path, tmp_path: Path) -> None:
    """A client certificate of the trusted CA that has expired: no channel."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization

    ca_cert = x509.load_pem_x509_certificate((pki / "ca.pem").read_bytes())
    ca_key = serialization.load_pem_private_key((pki / "ca-key.pem").read_bytes(), None)
    plc = x509.load_pem_x509_certificate((pki / "clients/plc.pem").read_bytes())
    now = dt.datetime.now(dt.UTC)
    builder = (x509.CertificateBuilder().subject_name(plc.subject)
               .issuer_name(ca_cert.subject).public_key(plc.public_key())
               .serial_number(x509.random_serial_number())
               .not_valid_before(now - dt.timedelta(days=30))
               .not_valid_after(now - dt.timedelta(days=1)))
    for ext in plc.extensions:
        builder = builder.add_extension(ext.value, ext.critical)
    expired = builder.sign(ca_key, hashes.SHA256())  # type: ignore[arg-type]
    (tmp_path / "clients").mkdir()
    (tmp_path / "clients/plc.der").write_bytes(expired.public_bytes(serialization.Encoding.DER))
    (tmp_path / "clients/plc-key.pem").write_bytes((pki / "clients/plc-key.pem").read_bytes())
    (tmp_path / "server.der").write_bytes((pki / "server.der").read_bytes())

    async def body() -> None:
        async with both(_config(pki)) as cell:
            client = await _client(cell.url, tmp_path, "Basic256Sha256", None)
            with pytest.raises(Exception):  # noqa: B017 - refused at the channel
                await client.connect()

    run(body(), timeout=60)
