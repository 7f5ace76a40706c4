"""Modbus/TCP Security (Modbus Organization MB-TLS): server context, client roles, test PKI.

- TLS 1.2 or 1.3 only, mutual authentication: the client must present an X.509v3 certificate
  chained to the configured CA (``plc.tls.ca``); expired, foreign or missing certificates fail
  the handshake (the server logs each, see pivotd.plc.server).
- The client's role is the certificate's role extension, OID 1.3.6.1.4.1.50316.802.1, an
  ASN.1 UTF8String. ``plc.tls.roles`` maps roles to rights (``read``: FC3/4; ``write``:
  FC6/16/23 to 16-20). A request the role may not make answers exception 01 (illegal
  function), as the spec says; a certificate without a known role may do nothing.
- :func:`make_certs` (``pivotd plc make-certs DIR``) makes a commissioning PKI with the
  ``cryptography`` package: a CA, a server certificate, and an operator and a monitor client
  certificate carrying the role extension.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import ssl
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pivotd.errors import ConfigError
from pivotd.plc.pdu import Rights

ROLE_OID = "1.3.6.1.4.1.50316.802.1"
DEFAULT_TLS_PORT = 802
RIGHT_NAMES = ("read", "write")
DEFAULT_ROLES: dict[str, tuple[str, ...]] = {"monitor": ("read",),
                                             "operator": ("read", "write")}


def _utf8string(der: bytes) -> str | None:
    """The text of a DER UTF8String (tag 12), or None if ``der`` is not exactly one."""
    if len(der) < 2 or der[0] != 0x0C:
        return None
    length, at = der[1], 2
    if length & 0x80:
        n = length & 0x7F
        if n == 0 or n > 4 or len(der) < 2 + n:
            return None
        length, at = int.from_bytes(der[2:2 + n], "big"), 2 + n
    if len(der) != at + length:
        return None
    try:
        return der[at:].decode("utf-8")
    except UnicodeDecodeError:
        return None


def role_from_der(certificate_der: bytes) -> str | None:
    """The role extension of a DER certificate, or None (no extension, not a UTF8String)."""
    from cryptography import x509
    from cryptography.x509.oid import ObjectIdentifier

    try:
        cert = x509.load_der_x509_certificate(certificate_der)
        ext = cert.extensions.get_extension_for_oid(ObjectIdentifier(ROLE_OID))
    except (ValueError, x509.ExtensionNotFound):
        return None
    value = ext.value
    raw = getattr(value, "value", None)  # an UnrecognizedExtension: the DER of the value
    return _utf8string(raw) if isinstance(raw, bytes) else None


def rights_from_names(roles: Mapping[str, Sequence[str]]) -> dict[str, Rights]:
    return {role: Rights(read="read" in names, write="write" in names)
            for role, names in roles.items()}


def server_context(cert: Path, key: Path, ca: Path) -> ssl.SSLContext:
    """TLS 1.2/1.3 server context requiring a client certificate chained to ``ca``."""
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    context.maximum_version = ssl.TLSVersion.TLSv1_3
    context.verify_mode = ssl.CERT_REQUIRED
    context.load_cert_chain(str(cert), str(key))
    context.load_verify_locations(cafile=str(ca))
    return context


def client_context(ca: Path, cert: Path | None = None, key: Path | None = None,
                   check_hostname: bool = False) -> ssl.SSLContext:
    """A client context for `pivotd status` and tests: trusts ``ca``, presents ``cert``."""
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    context.check_hostname = check_hostname
    context.load_verify_locations(cafile=str(ca))
    if cert is not None:
        context.load_cert_chain(str(cert), str(key) if key is not None else None)
    return context


def check_tls_files(tls: Any) -> None:
    """ConfigError naming the key when a certificate, key or CA cannot be loaded."""
    for name in ("cert", "key", "ca"):
        path = getattr(tls, name)
        if not Path(path).is_file():
            raise ConfigError(f"plc.tls.{name}: {path}: no such file "
                              f"(make a set with `pivotd plc make-certs DIR`)")
    try:
        server_context(tls.cert, tls.key, tls.ca)
    except (ssl.SSLError, OSError) as exc:
        raise ConfigError(f"plc.tls: cannot load {tls.cert} / {tls.key} / {tls.ca}: {exc}") \
            from exc


@dataclass(frozen=True)
class TlsListener:
    """The Modbus/TCP Security listener: a server context that requires client certificates
    and the role -> rights map (a role not in it has no rights)."""

    context: ssl.SSLContext
    host: str
    port: int = 802
    roles: dict[str, Rights] = field(default_factory=dict)


def listener_from_config(tls: Any, default_host: str) -> TlsListener:
    """The :class:`TlsListener` of a PlcTlsConfig (plc.tls)."""
    return TlsListener(server_context(tls.cert, tls.key, tls.ca), tls.host or default_host,
                       tls.port, rights_from_names(tls.roles))


# --- a commissioning PKI ------------------------------------------------------------------
@dataclass(frozen=True)
class CertFiles:
    cert: Path
    key: Path


def _write_key(path: Path, key: Any) -> None:
    from cryptography.hazmat.primitives import serialization

    path.write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                       serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    path.chmod(0o600)


def _name(common_name: str) -> Any:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "pivotd"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def role_extension_value(role: str) -> bytes:
    """DER of the UTF8String ``role`` (the role extension's value)."""
    data = role.encode("utf-8")
    if len(data) < 0x80:
        return bytes((0x0C, len(data))) + data
    n = (len(data).bit_length() + 7) // 8
    return bytes((0x0C, 0x80 | n)) + len(data).to_bytes(n, "big") + data


def issue(directory: Path, name: str, *, issuer: tuple[Any, Any] | None,
          common_name: str, role: str | None = None, server_names: Iterable[str] = (),
          days: int = 825, not_before: dt.datetime | None = None,
          is_ca: bool = False, role_critical: bool = False) -> tuple[CertFiles, Any, Any]:
    """Write ``name``.pem / ``name``.key: a CA (issuer None: self-signed) or a certificate
    signed by ``issuer`` = (cert, key). Returns the files, the certificate and its key.

    The role extension is non-critical: OpenSSL refuses a certificate with a critical
    extension it does not know ("unhandled critical extension"), so a critical role makes the
    daemon refuse the PLC (``role_critical`` exists to prove that, docs/security.md)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, ObjectIdentifier

    key = ec.generate_private_key(ec.SECP256R1())
    start = not_before or (dt.datetime.now(dt.UTC) - dt.timedelta(minutes=5))
    subject = _name(common_name)
    issuer_cert, issuer_key = issuer if issuer is not None else (None, key)
    builder = (x509.CertificateBuilder()
               .subject_name(subject)
               .issuer_name(issuer_cert.subject if issuer_cert is not None else subject)
               .public_key(key.public_key())
               .serial_number(x509.random_serial_number())
               .not_valid_before(start)
               .not_valid_after(start + dt.timedelta(days=days))
               .add_extension(x509.BasicConstraints(ca=is_ca, path_length=None), critical=True)
               .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                              critical=False))
    if is_ca:
        builder = builder.add_extension(x509.KeyUsage(
            digital_signature=True, content_commitment=False, key_encipherment=False,
            data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
            encipher_only=False, decipher_only=False), critical=True)
    else:
        usage = ExtendedKeyUsageOID.SERVER_AUTH if server_names else \
            ExtendedKeyUsageOID.CLIENT_AUTH
        builder = builder.add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
    if issuer_cert is not None:
        builder = builder.add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(issuer_cert.public_key()),
            critical=False)
    names: list[x509.GeneralName] = []
    for host in server_names:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    if names:
        builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
    if role is not None:
        builder = builder.add_extension(
            x509.UnrecognizedExtension(ObjectIdentifier(ROLE_OID), role_extension_value(role)),
            critical=role_critical)
    cert = builder.sign(issuer_key, hashes.SHA256())
    directory.mkdir(parents=True, exist_ok=True)
    files = CertFiles(directory / f"{name}.pem", directory / f"{name}.key")
    files.cert.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_key(files.key, key)
    return files, cert, key


def make_certs(directory: Path, server_names: Sequence[str] = ("localhost", "127.0.0.1"),
               days: int = 825) -> dict[str, CertFiles]:
    """ca, server, operator and monitor certificates in ``directory`` (keys mode 0600)."""
    ca_files, ca_cert, ca_key = issue(directory, "ca", issuer=None,
                                      common_name="pivotd PLC CA", days=days, is_ca=True)
    out = {"ca": ca_files}
    out["server"], _, _ = issue(directory, "server", issuer=(ca_cert, ca_key),
                                common_name="pivotd PLC server",
                                server_names=server_names, days=days)
    for role in ("operator", "monitor"):
        out[role], _, _ = issue(directory, role, issuer=(ca_cert, ca_key),
                                common_name=f"pivotd {role}", role=role, days=days)
    return out
