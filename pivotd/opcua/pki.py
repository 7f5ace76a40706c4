"""A commissioning PKI for the OPC UA server (``pivotd opcua make-certs DIR``).

OPC UA application certificates (OPC 10000-6 6.2.2): RSA 2048, SHA-256, subjectAltName with
the application URI and the host names, keyUsage digitalSignature, nonRepudiation,
keyEncipherment, dataEncipherment; the right extendedKeyUsage. Written:

- ``ca.pem`` / ``ca-key.pem``: a CA signing the client application certificates; ``trusted/ca.der``
  is the trust list (``opcua.trust_dir``): every client certificate it signed may connect.
  Keep ca-key.pem offline once the certificates are issued.
- ``server.der`` / ``server-key.pem``: the server's application certificate (URI
  ``urn:pivotd:server``), self-signed, ``opcua.certificate`` / ``opcua.private_key``.
- ``clients/plc.pem`` / ``.der`` / ``plc-key.pem``: a client application certificate for the PLC
  (URI ``urn:pivotd:plc``), signed by the CA.
- ``users/operator`` and ``users/monitor`` (``.pem`` / ``.der`` / ``-key.pem``): X.509 user
  certificates (the user identity tokens of the two roles), for ``opcua.users``.

Keys are written mode 0600.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SERVER_URI = "urn:pivotd:server"
CLIENT_URI = "urn:pivotd:plc"


@dataclass(frozen=True)
class Issued:
    cert: Path  # PEM
    der: Path
    key: Path


def _write_key(path: Path, key: Any) -> None:
    from cryptography.hazmat.primitives import serialization

    path.parent.mkdir(parents=True, exist_ok=True)
    data = key.private_bytes(serialization.Encoding.PEM,
                             serialization.PrivateFormat.TraditionalOpenSSL,
                             serialization.NoEncryption())
    path.touch(mode=0o600, exist_ok=True)
    path.chmod(0o600)
    path.write_bytes(data)


def _alt_names(uri: str, hosts: Sequence[str]) -> Any:
    from cryptography import x509

    names: list[Any] = [x509.UniformResourceIdentifier(uri)]
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def _issue(path: Path, name: str, *, uri: str | None, hosts: Sequence[str], usage: str,
           issuer: tuple[Any, Any] | None, days: int) -> tuple[Issued, Any, Any]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import rsa
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name),
                         x509.NameAttribute(NameOID.ORGANIZATION_NAME, "pivotd")])
    now = dt.datetime.now(dt.UTC)
    ca = usage == "ca"
    signer_name, signer_key = issuer if issuer is not None else (subject, key)
    builder = (x509.CertificateBuilder().subject_name(subject).issuer_name(signer_name)
               .public_key(key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now - dt.timedelta(minutes=5))
               .not_valid_after(now + dt.timedelta(days=days))
               .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True)
               .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                              critical=False))
    if ca:
        builder = builder.add_extension(x509.KeyUsage(
            digital_signature=True, content_commitment=False, key_encipherment=False,
            data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
            encipher_only=False, decipher_only=False), critical=True)
    else:
        builder = builder.add_extension(x509.KeyUsage(
            digital_signature=True, content_commitment=True, key_encipherment=True,
            data_encipherment=True, key_agreement=False, key_cert_sign=False, crl_sign=False,
            encipher_only=False, decipher_only=False), critical=True)
        purposes = {"server": [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH],
                    "client": [ExtendedKeyUsageOID.CLIENT_AUTH],
                    "user": [ExtendedKeyUsageOID.CLIENT_AUTH]}[usage]
        builder = builder.add_extension(x509.ExtendedKeyUsage(purposes), critical=False)
        builder = builder.add_extension(_alt_names(uri or f"urn:pivotd:user:{name}", hosts),
                                        critical=False)
    if issuer is not None:
        builder = builder.add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(signer_key.public_key()),
            critical=False)
    cert = builder.sign(signer_key, hashes.SHA256())
    path.parent.mkdir(parents=True, exist_ok=True)
    pem, der = path.with_suffix(".pem"), path.with_suffix(".der")
    pem.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    der.write_bytes(cert.public_bytes(serialization.Encoding.DER))
    key_path = path.with_name(f"{path.name}-key.pem")  # PEM (asyncua goes by the suffix)
    _write_key(key_path, key)
    return Issued(pem, der, key_path), cert, key


def make_certs(directory: Path, hosts: Sequence[str] = ("localhost", "127.0.0.1"),
               days: int = 825) -> dict[str, Issued]:
    """Write the commissioning PKI (see the module docstring); the files by role."""
    directory.mkdir(parents=True, exist_ok=True)
    files: dict[str, Issued] = {}
    files["ca"], ca_cert, ca_key = _issue(directory / "ca", "pivotd OPC UA CA", uri=None,
                                          hosts=(), usage="ca", issuer=None, days=days)
    trusted = directory / "trusted"
    trusted.mkdir(exist_ok=True)
    (trusted / "ca.der").write_bytes(files["ca"].der.read_bytes())
    files["server"], _, _ = _issue(directory / "server", "pivotd OPC UA server",
                                   uri=SERVER_URI, hosts=hosts, usage="server", issuer=None,
                                   days=days)
    files["plc"], _, _ = _issue(directory / "clients" / "plc", "pivotd PLC client",
                                uri=CLIENT_URI, hosts=(), usage="client",
                                issuer=(ca_cert.subject, ca_key), days=days)
    for role in ("operator", "monitor"):
        files[role], _, _ = _issue(directory / "users" / role, role, uri=None, hosts=(),
                                   usage="user", issuer=(ca_cert.subject, ca_key), days=days)
    return files


def application_uri(certificate: Path) -> str | None:
    """The URI in a certificate's subjectAltName (the application URI), or None."""
    from cryptography import x509

    data = certificate.read_bytes()
    cert = (x509.load_pem_x509_certificate(data) if b"-----BEGIN" in data
            else x509.load_der_x509_certificate(data))
    try:
        names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return None
    uris = names.get_values_for_type(x509.UniformResourceIdentifier)
    return uris[0] if uris else None
