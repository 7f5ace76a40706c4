"""`pivotd plc make-certs DIR`: a commissioning PKI for Modbus/TCP Security.

    pivotd plc make-certs /etc/pivotd/tls --host 192.168.10.2 --host pivotd-cell1 [--days 825]

Writes ``ca.pem``/``ca.key``, ``server.pem``/``server.key`` (subject alternative names:
localhost, 127.0.0.1 and every ``--host``), and client certificates ``operator.pem``/``.key``
and ``monitor.pem``/``.key`` carrying the Modbus/TCP Security role extension
(OID 1.3.6.1.4.1.50316.802.1, UTF8String ``operator`` / ``monitor``). Keys are written mode
0600. Point ``plc.tls.cert/key/ca`` at server.pem, server.key, ca.pem; give the PLC its client
certificate and key and ca.pem. Keep ca.key offline once the certificates are issued.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "PLC interface tools: make-certs DIR makes a CA, server and role client certificates"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="plc_command", metavar="ACTION", required=True)
    p = sub.add_parser("make-certs", help="make a CA, a server certificate and operator + "
                       "monitor client certificates (Modbus/TCP Security roles)",
                       description=__doc__.split("\n\n")[0])
    add_pki_arguments(p)


def add_pki_arguments(p: argparse.ArgumentParser) -> None:
    """The options of a ``make-certs`` command (this one and ``pivotd opcua make-certs``)."""
    p.add_argument("directory", metavar="DIR", type=Path)
    p.add_argument("--host", action="append", default=[], metavar="NAME_OR_IP",
                   help="another name or address of the daemon for the server certificate")
    p.add_argument("--days", type=int, default=825, metavar="DAYS",
                   help="validity in days (default 825)")
    p.add_argument("--force", action="store_true", help="overwrite existing files")


def run(args: argparse.Namespace) -> int:
    from pivotd.errors import CliError
    from pivotd.plc.tls import make_certs

    if args.days < 1:
        raise CliError(f"--days: {args.days} must be at least 1")
    directory: Path = args.directory
    existing = [n for n in ("ca", "server", "operator", "monitor")
                if (directory / f"{n}.pem").exists() or (directory / f"{n}.key").exists()]
    if existing and not args.force:
        raise CliError(f"{directory}: {', '.join(existing)} certificates exist already "
                       "(--force overwrites them)")
    try:
        files = make_certs(directory, ["localhost", "127.0.0.1", *args.host], days=args.days)
    except OSError as exc:
        raise CliError(f"{directory}: cannot write ({exc.strerror or exc})") from exc
    for name, f in files.items():
        print(f"{name}: {f.cert} {f.key}")
    print("config:\n  plc:\n    tls:\n"
          f"      cert: {files['server'].cert}\n      key: {files['server'].key}\n"
          f"      ca: {files['ca'].cert}")
    return 0
