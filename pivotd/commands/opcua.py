"""`pivotd opcua make-certs DIR` and `pivotd opcua hash-password`: the OPC UA server's
commissioning PKI and its users' password hashes (docs/opcua.md "Security").

    pivotd opcua make-certs /etc/pivotd/opcua --host 192.168.10.2 --host pivotd-cell1
    pivotd opcua hash-password < password.txt

make-certs writes a CA (its certificate is the trust list, ``trusted/``), the server's
application certificate, a client application certificate for the PLC and X.509 user
certificates for an operator and a monitor, and prints the ``opcua:`` section using them.
hash-password reads one password from stdin (or asks on a terminal) and prints the
``password_hash`` for ``opcua.users.<name>``; the password is never in the config.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pivotd.commands.plc import add_pki_arguments

HELP = ("OPC UA tools: make-certs DIR makes the server's PKI and user certificates; "
        "hash-password makes a password hash for opcua.users")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="opcua_command", metavar="ACTION", required=True)
    p = sub.add_parser("make-certs", help="make a CA (the trust list), the server certificate, "
                       "a PLC client certificate and operator + monitor user certificates",
                       description=__doc__.split("\n\n")[0])
    add_pki_arguments(p)
    sub.add_parser("hash-password", help="read a password from stdin, print its hash")


def run(args: argparse.Namespace) -> int:
    if args.opcua_command == "hash-password":
        return _hash_password()
    from pivotd.errors import CliError
    from pivotd.opcua.pki import make_certs

    if args.days < 1:
        raise CliError(f"--days: {args.days} must be at least 1")
    directory: Path = args.directory
    existing = [n for n in ("ca", "server") if (directory / f"{n}-key.pem").exists()]
    if existing and not args.force:
        raise CliError(f"{directory}: {', '.join(existing)} keys exist already "
                       "(--force overwrites them)")
    try:
        files = make_certs(directory, ["localhost", "127.0.0.1", *args.host], days=args.days)
    except OSError as exc:
        raise CliError(f"{directory}: cannot write ({exc.strerror or exc})") from exc
    for name, f in files.items():
        print(f"{name}: {f.der} {f.cert} {f.key}")
    print("config:\n  opcua:\n    host: 0.0.0.0\n"
          "    security: [Basic256Sha256, Aes256_Sha256_RsaPss]\n"
          f"    certificate: {files['server'].der}\n    private_key: {files['server'].key}\n"
          f"    trust_dir: {directory / 'trusted'}\n    users:\n"
          f"      operator: {{role: operator, certificate: {files['operator'].der}}}\n"
          f"      monitor: {{role: monitor, certificate: {files['monitor'].der}}}")
    return 0


def _hash_password() -> int:
    from pivotd.errors import CliError
    from pivotd.opcua.users import hash_password

    if sys.stdin.isatty():
        import getpass

        password = getpass.getpass("password: ")
    else:
        password = sys.stdin.readline().rstrip("\r\n")
    if not password:
        raise CliError("hash-password: an empty password")
    print(hash_password(password))
    return 0
