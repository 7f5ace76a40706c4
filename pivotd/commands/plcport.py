"""The PLC-port options shared by the commands that talk to a running daemon as a PLC does
(``pivotd status``, ``pivotd job``): which address, plain Modbus TCP or Modbus/TCP Security
with a client certificate.

Host and port default to the config's ``plc`` section (a wildcard bind address is reached on
loopback); with only a TLS listener configured, ``--tls`` is implied.
"""

from __future__ import annotations

import argparse
import ssl
from dataclasses import dataclass
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser, *, role: str) -> None:
    """``--config --set --host --port --tls --cert --key --ca --timeout``; ``role`` names the
    certificate role the command needs (docs/security.md), for the help text."""
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="daemon config (default: the embedded config/pivotd.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY.PATH=VALUE", help="override a config key")
    parser.add_argument("--host", default=None, metavar="HOST",
                        help="the daemon's PLC address (default: plc.host)")
    parser.add_argument("--port", type=int, default=None, metavar="PORT",
                        help="its PLC port (default: plc.port, or plc.tls.port with --tls)")
    parser.add_argument("--tls", action="store_true",
                        help="use the Modbus/TCP Security listener (needs --cert and --key)")
    parser.add_argument("--cert", type=Path, default=None, metavar="FILE",
                        help=f"client certificate, PEM (role {role} or above)")
    parser.add_argument("--key", type=Path, default=None, metavar="FILE",
                        help="its private key, PEM")
    parser.add_argument("--ca", type=Path, default=None, metavar="FILE",
                        help="CA of the daemon's certificate, PEM (default: plc.tls.ca)")
    parser.add_argument("--timeout", type=float, default=3.0, metavar="SECONDS",
                        help="timeout per Modbus request in seconds (default 3)")


@dataclass(frozen=True)
class Endpoint:
    """Where the daemon's PLC port is and how to talk to it."""

    host: str
    port: int
    tls: ssl.SSLContext | None

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"


def endpoint(args: argparse.Namespace, config: Any, *, role: str) -> Endpoint:
    """The daemon's PLC endpoint from the options and the config; CliError for a missing
    certificate, CA or port."""
    from pivotd.errors import CliError
    from pivotd.plc import tls as plc_tls

    plc_cfg = config.plc
    use_tls = args.tls or not plc_cfg.plain_tcp
    host = args.host or (plc_cfg.tls.host if use_tls and plc_cfg.tls and plc_cfg.tls.host
                         else plc_cfg.host)
    if host in ("0.0.0.0", ""):
        host = "127.0.0.1"
    elif host == "::":
        host = "::1"
    context = None
    if use_tls:
        if args.cert is None or args.key is None:
            raise CliError(f"--tls: give a client certificate with --cert and --key (role "
                           f"{role} or above)")
        ca = args.ca or (plc_cfg.tls.ca if plc_cfg.tls else None)
        if ca is None:
            raise CliError("--ca: the CA of the daemon's certificate is needed")
        context = plc_tls.client_context(ca, args.cert, args.key)
        port = args.port or (plc_cfg.tls.port if plc_cfg.tls else 802)
    else:
        port = args.port or plc_cfg.port
    if port == 0:
        raise CliError("plc.port is 0 (a free port): give the daemon's port with --port")
    return Endpoint(host, port, context)


def unreachable_hint(point: Endpoint) -> str:
    """What to check when the PLC port does not answer."""
    if point.tls is not None:
        return ""
    return f" (is the daemon running? is {point.host} in plc.allow?)"
