"""The ``opcua`` config section: defaults, key validation (exit 2, one line naming the key),
SecurityPolicy None only on loopback, password hashes at rest."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pivotd.cli import main
from pivotd.config import load_config
from pivotd.errors import ConfigError
from pivotd.opcua.users import hash_password, verify_password

REPO = Path(__file__).resolve().parents[2]
SCENE = REPO / "config" / "scenes" / "fast.yaml"
BASE = f"""\
plc: {{host: 127.0.0.1, port: 0}}
robot: {{driver: sim}}
cameras: {{x: {{driver: sim}}, y: {{driver: sim}}}}
sim: {{scene: {SCENE}}}
tools:
  1: {{name: stylus, nominal_tcp_mm: [0, 0, -120], tip_radius_mm: 0.5}}
"""


def _file(tmp_path: Path, extra: str = "") -> Path:
    path = tmp_path / "pivotd.yaml"
    path.write_text(BASE + f"state_dir: {tmp_path / 'state'}\n" + extra)
    return path


def test_defaults_and_off(tmp_path: Path) -> None:
    config = load_config(_file(tmp_path))
    assert config.opcua is not None
    assert (config.opcua.host, config.opcua.port, config.opcua.security) == \
        ("127.0.0.1", 4840, ("None",))
    assert config.opcua.anonymous == "read" and not config.opcua.required  # no section: best effort
    assert any(line.startswith("opcua: opc.tcp://127.0.0.1:4840/pivotd") for line in
               config.summary())
    assert load_config(_file(tmp_path, "opcua: null\n")).opcua is None
    explicit = load_config(_file(tmp_path, "opcua: {port: 4841}\n")).opcua
    assert explicit is not None and explicit.required and explicit.port == 4841


@pytest.mark.parametrize(("sets", "key"), [
    (["opcua.prot=1"], "opcua.prot: unknown key"),
    (["opcua.port=70000"], "opcua.port: 70000 is above the maximum 65535"),
    (["opcua.host=0.0.0.0"], "opcua.security: SecurityPolicy None on 0.0.0.0"),
    (["opcua.security=[Basic128Rsa15]"], "opcua.security[0]: 'Basic128Rsa15'"),
    (["opcua.security=[Basic256Sha256]"], "opcua.certificate: required with SecurityPolicy"),
    (["opcua.security=[]"], "opcua.security: lists no SecurityPolicy"),
    (["opcua.users={op: {role: operator, password_hash: secret}}"],
     "opcua.users.op.password_hash: not a hash"),
    (["opcua.users={op: {role: admin, password_hash: x}}"], "opcua.users.op.role: 'admin'"),
    (["opcua.users={op: {role: operator}}"], "opcua.users.op.password_hash: a user needs"),
    (["opcua.anonymous=write"], "opcua.anonymous: 'write'"),
    (["opcua.max_sessions=0"], "opcua.max_sessions: 0 is below the minimum 1"),
    (["plc.port=4840"], "opcua.port: 127.0.0.1:4840 is also plc.host/plc.port"),
    (["opcua.port=8020", "http.port=8020"], "opcua.port: 127.0.0.1:8020 is also http"),
])
def test_mistakes_are_exit_2_naming_the_key(tmp_path: Path, capsys, sets: list[str],
                                            key: str) -> None:
    path = _file(tmp_path)
    args = ["check-config", str(path)]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and key in err[0], err


def test_secure_endpoints_only_off_loopback(tmp_path: Path) -> None:
    pki = ("opcua: {host: 0.0.0.0, security: [Basic256Sha256, Aes256_Sha256_RsaPss], "
           "certificate: pki/server.der, private_key: pki/server.pem, trust_dir: pki/trusted}\n")
    config = load_config(_file(tmp_path, pki))
    assert config.opcua is not None and config.opcua.secure == ("Basic256Sha256",
                                                               "Aes256_Sha256_RsaPss")
    with pytest.raises(ConfigError, match="opcua.security: a SecurityPolicy is listed twice"):
        load_config(_file(tmp_path), ["opcua.security=[None, None]"])


@settings(max_examples=25, deadline=None)
@given(st.text(min_size=0, max_size=40), st.text(min_size=0, max_size=40))
def test_password_hash_accepts_only_its_password(password: str, other: str) -> None:
    stored = hash_password(password, log2_n=4)
    # never the password itself: not as the salt or the digest (the cost fields are numbers a
    # password may happen to be)
    assert password not in stored.split("$")[4:]
    assert verify_password(password, stored)
    assert verify_password(other, stored) == (other == password)
    assert hash_password(password, log2_n=4) != stored  # salted
