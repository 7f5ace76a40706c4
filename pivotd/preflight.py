"""Everything a config must pass before the daemon opens a device or logs a line.

``pivotd check-config`` and ``pivotd run`` both call :func:`check_environment` after
:func:`pivotd.config.load_config` and then build (without connecting) the drivers, so a mistake
is one line naming the key and exit 2 (a config error: systemd's ``RestartPreventExitStatus=2``
then does not restart the daemon), never ``start failed`` after the start-up log.

What the config's own validation cannot see, checked here:

- ``state_dir`` and ``report_dir`` must be writable directories (or creatable: their nearest
  existing parent writable) for the user running the command;
- the PLC server and the robot must not be the same endpoint: ``plc.host:plc.port`` equal to
  ``robot.host:robot.port`` (a Modbus TCP robot), or ``plc.rtu.port`` the serial device of a
  Modbus RTU robot.
"""

from __future__ import annotations

import errno
import ipaddress
import os
import socket
import tempfile
from pathlib import Path

from pivotd.config import PivotdConfig
from pivotd.errors import ConfigError, StateError

#: Addresses a server bound to every interface listens on.
_WILDCARDS = {"0.0.0.0", "::", ""}


def check_writable_dir(path: Path, key: str) -> None:
    """``path`` is a directory this process can create files in, or can be created.

    A real probe file, not ``os.access`` alone: ACLs, read-only mounts (systemd's
    ProtectSystem=strict) and root's privileges all make ``access()`` answer differently from
    what a write does. Nothing is left behind. Raises StateError (a ConfigError) naming ``key``.
    """
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise StateError(f"{key}: {p} exists and is not a directory")
        try:
            with tempfile.NamedTemporaryFile(dir=p, prefix=".pivotd-write-check-"):
                pass
        except OSError as exc:
            raise StateError(
                f"{key}: {p} is not writable for user {_user()} ({exc.strerror or exc}); "
                "fix its owner or permissions, or point the key at a writable directory"
            ) from None
        return
    parent = p.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    problem = f"{parent} is not a directory"
    if parent.is_dir():
        try:  # a probe directory in the nearest existing parent, removed at once
            os.rmdir(tempfile.mkdtemp(dir=parent, prefix=".pivotd-write-check-"))
            return
        except OSError as exc:
            problem = _why_not_writable(parent, exc)
            if exc.errno == errno.ENOENT:  # nothing to create there: only another place helps
                raise StateError(f"{key}: {p} cannot be created: {problem}; point the key at "
                                 "a directory on a disk, e.g. /var/lib/pivotd") from None
    raise StateError(f"{key}: {p} does not exist and cannot be created: {problem}; create it, "
                     "or point the key at a writable directory")


def _why_not_writable(parent: Path, exc: OSError) -> str:
    """Why no directory can be made in ``parent``, in words a person can act on (the OS's
    own words only where they are right: /proc answers "No such file or directory")."""
    if exc.errno == errno.ENOENT:
        return (f"{parent} takes no new directories (a virtual file system such as /proc or "
                "/sys holds only what the kernel puts there)")
    if exc.errno == errno.EROFS:
        return f"{parent} is on a read-only file system"
    return f"{parent} is not writable for user {_user()} ({exc.strerror or exc})"


def _user() -> str:
    try:
        import pwd

        return pwd.getpwuid(os.geteuid()).pw_name
    except (ImportError, KeyError):
        return str(os.geteuid())


def _local_addresses() -> set[str]:
    """This machine's own addresses (best effort: loopback plus what its name resolves to)."""
    out = {"127.0.0.1", "::1", "localhost"}
    try:
        for info in socket.getaddrinfo(socket.gethostname(), None):
            out.add(str(info[4][0]))
    except OSError:
        pass
    return out


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def same_tcp_endpoint(server_host: str, server_port: int, client_host: str,
                      client_port: int) -> bool:
    """True if a client connecting to ``client_host:client_port`` would reach the server bound
    to ``server_host:server_port`` on this machine (port 0: a free port, never a clash)."""
    if server_port == 0 or server_port != client_port:
        return False
    if server_host == client_host:
        return True
    if _is_loopback(server_host) and _is_loopback(client_host):
        return True
    if server_host in _WILDCARDS:
        return _is_loopback(client_host) or client_host in _local_addresses()
    return False


def check_endpoints(config: PivotdConfig) -> None:
    """The PLC server and the robot must not be the same address (the daemon would talk to
    itself: the robot's registers would be the PLC image)."""
    robot = config.robot
    plc = config.plc
    driver = robot.get("driver")
    if driver == "modbus-tcp":
        host, port = str(robot.get("host", "")), robot.get("port", 502)
        if isinstance(port, int) and same_tcp_endpoint(plc.host, plc.port, host, port):
            raise ConfigError(
                f"robot.port: the robot {host}:{port} is the PLC server's own address "
                f"(plc.host {plc.host}, plc.port {plc.port}); give the robot controller's "
                "address, or move the PLC server to another port")
    opcua = config.opcua
    if opcua is not None and opcua.port != 0:
        for key, host, port in (("plc", plc.host, plc.port),
                                ("http", *((config.http.host, config.http.port)
                                           if config.http is not None else ("", 0)))):
            if port and same_tcp_endpoint(opcua.host, opcua.port, host, port):
                raise ConfigError(
                    f"opcua.port: {opcua.host}:{opcua.port} is also {key}.host/{key}.port; "
                    "the OPC UA server needs a port of its own (4840 is OPC UA's)")
    if driver == "modbus-rtu" and plc.rtu is not None:
        if os.path.realpath(str(robot.get("port", ""))) == os.path.realpath(plc.rtu.port):
            raise ConfigError(
                f"robot.port: the robot's serial device {robot.get('port')} is also plc.rtu.port;"
                " the PLC and the robot need a serial line each")


def check_environment(config: PivotdConfig) -> None:
    """What the config's own validation cannot see: endpoints, writable directories."""
    check_endpoints(config)
    check_writable_dir(config.state_dir, "state_dir")
    check_writable_dir(config.report_dir, "report_dir")


def check_listen_address(host: str, port: int, key: str = "plc") -> None:
    """Bind ``host:port`` once and release it, so a PLC port that is taken (or not allowed)
    is one line naming the address and the fix instead of the Modbus library's generic words.

    The server binds right after this; a program that takes the port in between still fails
    there (with the server's own message). Raises PlcServerError (exit 1: a port in use may be
    free at the next start, so systemd's restart is right).
    """

    from pivotd.errors import PlcServerError

    if port == 0:
        return
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        # asyncio's servers set SO_REUSEADDR too: a port in TIME_WAIT is not "in use"
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise PlcServerError(
                    f"{key}.port: {host}:{port} is already in use by another program (another "
                    f"pivotd? `ss -ltnp 'sport = :{port}'` shows which): stop it or set "
                    f"{key}.port to a free port") from None
            if exc.errno == errno.EACCES:
                raise PlcServerError(
                    f"{key}.port: {host}:{port}: permission denied (ports below 1024 need "
                    "CAP_NET_BIND_SERVICE, which systemd/pivotd.service grants): run under the "
                    f"unit or set {key}.port to 1024 or above") from None
            if exc.errno == errno.EADDRNOTAVAIL:
                raise PlcServerError(
                    f"{key}.host: {host} is not an address of this machine (yet?): use one of "
                    "its addresses, or 0.0.0.0 for every interface") from None
            raise PlcServerError(f"{key}: cannot listen on {host}:{port} "
                                 f"({exc.strerror or exc})") from None


#: robot drivers that talk to a robot outside the process (the sim cameras cannot see it)
_EXTERNAL_ROBOTS = ("modbus-tcp", "modbus-rtu")


def config_warnings(config: PivotdConfig) -> list[str]:
    """What a config allows but will not work as meant, one line each (check-config prints
    them, ``pivotd run`` logs them): ``sim`` cameras beside a robot driven over Modbus render
    the in-process simulated cell at its own robot's pose, not the robot that moves, so the
    first reorientation fails with 305."""
    out: list[str] = []
    robot_driver = str(config.robot.get("driver", ""))
    sim_views = [name for name, cam in config.cameras.items() if cam.get("driver") == "sim"]
    if robot_driver in _EXTERNAL_ROBOTS and sim_views:
        views = ", ".join(f"cameras.{v}" for v in sim_views)
        out.append(
            f"{views}: driver sim renders the in-process simulated cell ({config.sim.scene}), "
            f"not the robot of robot.driver {robot_driver}: the images will not follow its "
            "moves (error 305 at the first reorientation); give real cameras, or folder "
            "cameras fed by `pivotd sim-cell --frames-dir DIR` for the simulated cell's robot")
    return out
