"""The daemon's configuration: one YAML file, validated into frozen dataclasses.

``load_config(path, overrides)`` reads the file, applies ``--set key.path=value`` overrides
(values parsed as YAML), and validates every section. Mistakes raise
:class:`pivotd.errors.ConfigError` with one line naming the key path and the reason, e.g.
``plc.port: 70000 is above the maximum 65535``; unknown keys are errors.

Paths (``sim.scene``, ``state_dir``, ``report_dir``) may use ``~`` and ``$VARIABLE`` (systemd
sets ``$STATE_DIRECTORY`` for ``StateDirectory=``) and are resolved relative to the directory of
the config file.

Sections
--------
``plc``: the Modbus server the PLC talks to (TCP, optionally also an RTU slave).
``robot``: ``driver:`` plus that driver's own keys (validated by the driver's ``from_config``).
``cameras``: ``x:`` and ``y:``, each ``driver:`` plus the driver's keys.
``sim``: ``scene:``, the simulated cell's scene file (required when any driver is ``sim``).
``cell``: the reference point, the nominal camera mapping and the robot's kinematic geometry.
``tools``: the tool table by integer id (1..65535, the PLC's TOOL_ID register).
``vision`` / ``calibration``: the vision pipeline's and the procedure's own sections,
validated by ``pivotd.vision.config.VisionConfig`` and ``pivotd.procedure.config.ProcedureConfig``
(their image y signs follow ``cell.cameras``).
``state_dir``, ``report_dir``, ``logging``.
``reports``: which pictures a report keeps and how many reports are kept (retention, the
free-space floor; pivotd.daemon.retention).
``http``: the read-only status page, JSON API and Prometheus ``/metrics`` (null: off).
``mqtt``: publishing state, progress and results to an MQTT broker (absent or null: off).
``opcua``: the OPC UA server (OPC 30050 PackML; pivotd.opcua.config; null: off).
"""

from __future__ import annotations

import copy
import dataclasses
import ipaddress
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pivotd.calibration.tool_limits import ToolLimits
from pivotd.configtools import from_mapping, load_yaml, set_key, unknown_key
from pivotd.errors import ConfigError
from pivotd.kinematics import RobotGeometry
from pivotd.opcua.config import OpcuaConfig, endpoint_url

if TYPE_CHECKING:  # imported when a config is read: pivotd.vision pulls in scipy/sklearn
    from pivotd.procedure.config import ProcedureConfig
    from pivotd.vision.config import VisionConfig

CAMERA_NAMES: tuple[str, ...] = ("x", "y")

SECTIONS: tuple[str, ...] = (
    "plc", "robot", "cameras", "sim", "cell", "tools", "vision", "calibration",
    "state_dir", "report_dir", "logging", "http", "mqtt", "worker_processes", "opcua",
    "reports",
)


def default_config_path() -> Path:
    """The shipped default config (``config/pivotd.yaml`` in the repo, package data in the
    wheel; see :mod:`pivotd.resources`)."""
    from pivotd.resources import default_config_path as shipped

    return shipped()


# --- sections -----------------------------------------------------------------------------
@dataclass(frozen=True)
class RtuSlaveConfig:
    """The optional Modbus RTU slave on a serial port, serving the same registers."""

    port: str = field(metadata={"doc": "serial device, e.g. /dev/ttyUSB0"})
    baudrate: int = field(default=19200, metadata={"min": 1200, "max": 921600})
    parity: Literal["N", "E", "O"] = "N"
    stopbits: int = field(default=1, metadata={"choices": (1, 2)})


@dataclass(frozen=True)
class PlcTlsConfig:
    """Modbus/TCP Security listener (pivotd.plc.tls): TLS 1.2/1.3, client certificate
    required, chained to ``ca``; rights by the certificate's role (``roles``: role ->
    rights, ``read`` and/or ``write``). Paths are relative to the config file."""

    cert: Path = field(metadata={"doc": "server certificate (PEM)"})
    key: Path = field(metadata={"doc": "its private key (PEM)"})
    ca: Path = field(metadata={"doc": "CA the client certificates must chain to (PEM)"})
    host: str | None = None  # default: plc.host
    port: int = field(default=802, metadata={"min": 0, "max": 65535})
    roles: dict[str, tuple[str, ...]] = field(default_factory=lambda: {
        "monitor": ("read",), "operator": ("read", "write")})

    def validate(self) -> None:
        for role, rights in self.roles.items():
            for right in rights:
                if right not in ("read", "write"):
                    raise ConfigError(f"roles.{role}: {right!r} is not a right "
                                      "(known: read, write)")


LOOPBACK_HOSTS = ("localhost",)


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and localhost (no other machine can connect)."""
    if host in LOOPBACK_HOSTS:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class PlcConfig:
    """The PLC-facing Modbus server.

    ``port`` 0 binds a free port (tests; the bound port is logged and in the systemd STATUS).
    ``allow``: client IP addresses or networks ("10.0.0.0/24") accepted on TCP and TLS, or
    ``any``; empty: any, which is only allowed on a loopback ``host`` or with TLS only.
    ``watchdog_s``: the PLC's HEARTBEAT_IN must change within this time (s), else error 601
    (and Hold during a job); null: off.
    ``unit_ids``: ``any`` answers every Modbus unit id over TCP; ``device_id`` only
    ``device_id`` (others get exception 0x0B). Limits: see docs/plc-register-map.md.
    """

    host: str = "127.0.0.1"
    port: int = field(default=5020, metadata={"min": 0, "max": 65535})
    allow: tuple[str, ...] | Literal["any"] = ()
    device_id: int = field(default=1, metadata={"min": 1, "max": 247})
    watchdog_s: float | None = field(default=None, metadata={"min": 0.05, "max": 3600.0})
    rtu: RtuSlaveConfig | None = None
    unit_ids: Literal["any", "device_id"] = "any"
    plain_tcp: bool = True
    max_connections: int = field(default=16, metadata={"min": 1, "max": 100000})
    max_connections_per_address: int = field(default=4, metadata={"min": 1, "max": 100000})
    idle_timeout_s: float = field(default=60.0, metadata={"min": 0.1, "max": 86400.0})
    frame_timeout_s: float = field(default=5.0, metadata={"min": 0.05, "max": 600.0})
    tls: PlcTlsConfig | None = None

    def validate(self) -> None:
        for i, address in enumerate(() if self.allow == "any" else self.allow):
            try:
                ipaddress.ip_network(address, strict=False)
            except ValueError:
                raise ConfigError(
                    f"allow[{i}]: {address!r} is not an IP address or network"
                ) from None
        try:
            ipaddress.ip_address(self.host)
        except ValueError:
            if not re.fullmatch(r"[A-Za-z0-9.-]+", self.host):
                raise ConfigError(
                    f"host: {self.host!r} is not an IP address or host name"
                ) from None
        if not self.plain_tcp and self.tls is None:
            raise ConfigError("plain_tcp: false needs a plc.tls listener (else nothing listens)")
        if self.max_connections_per_address > self.max_connections:
            raise ConfigError(f"max_connections_per_address: {self.max_connections_per_address}"
                              f" is above max_connections {self.max_connections}")
        if self.plain_tcp and not self.allow and not is_loopback(self.host):
            raise ConfigError(
                f"allow: plain Modbus TCP on {self.host} (not loopback) would let any machine "
                "that reaches the port start a job; list the PLC's address(es) in plc.allow "
                "(e.g. [192.168.10.10]), or set plc.allow: any to accept every client "
                "knowingly, or serve only TLS (plc.tls with plc.plain_tcp: false)")


@dataclass(frozen=True)
class SimConfig:
    """The in-process simulated cell. ``scene``: scene file (relative to the config file).
    ``render_processes``: render the sim cameras' frames in worker processes, off the
    daemon's event-loop process (drivers/sim/render_worker.py; default true)."""

    scene: Path | None = None
    render_processes: bool = True


@dataclass(frozen=True)
class CameraMapping:
    """Nominal mapping of one camera's image to the robot base (telecentric, constant scale).

    Image x follows robot +z; image y follows robot x (camera ``x``) or robot y (camera ``y``)
    times ``image_y_sign``. ``ppmm``: px per mm.
    """

    ppmm: float = field(default=359.774, metadata={"min": 1.0, "max": 100000.0})
    image_y_sign: int = field(default=1, metadata={"choices": (1, -1)})


@dataclass(frozen=True)
class CellCameras:
    x: CameraMapping = field(default_factory=CameraMapping)
    y: CameraMapping = field(default_factory=CameraMapping)


@dataclass(frozen=True)
class CellConfig:
    """The cell: where the two views cross (``reference_point_mm``, robot base, mm), the
    nominal camera mapping, and the robot's kinematic chain (ideal unless measured)."""

    reference_point_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    cameras: CellCameras = field(default_factory=CellCameras)
    geometry: RobotGeometry = field(default_factory=RobotGeometry)
    #: the cell's name on the status page, in metrics and in MQTT topics ("": the host name)
    name: str = ""


@dataclass(frozen=True)
class ToolConfig:
    """One tool of the tool table: nominal TCP (flange -> pivot, mm) and tip radius (mm);
    optionally the tip's out-of-roundness (mm, carried into the TCP's bound) and the
    tool-health limits (docs/tool-health.md): the tip radius may differ from
    ``tip_radius_mm`` by ``tip_radius_tolerance_mm``; out-of-roundness, stem angle to the
    flange axis and ball offset from the stem axis at most ``max_roundness_mm``,
    ``max_stem_angle_deg``, ``max_ball_offset_mm`` (null: not checked)."""

    name: str = ""
    nominal_tcp_mm: tuple[float, float, float] = (0.0, 0.0, -120.0)
    tip_radius_mm: float = field(default=0.5, metadata={"min": 0.01, "max": 50.0})
    #: out-of-roundness of the tip (largest minus smallest radius, mm), carried into the
    #: TCP's bound as the axial bias it causes (docs/uncertainty.md); None: assumed round
    tip_roundness_mm: float | None = field(default=None, metadata={"min": 0.0, "max": 5.0})
    tip_radius_tolerance_mm: float | None = field(default=None,
                                                  metadata={"min": 0.0, "max": 5.0})
    max_roundness_mm: float | None = field(default=None, metadata={"min": 0.0, "max": 5.0})
    max_stem_angle_deg: float | None = field(default=None, metadata={"min": 0.0, "max": 10.0})
    max_ball_offset_mm: float | None = field(default=None, metadata={"min": 0.0, "max": 5.0})

    def validate(self) -> None:
        if (self.tip_radius_tolerance_mm is not None
                and self.tip_radius_tolerance_mm >= self.tip_radius_mm):
            raise ConfigError(
                f"tip_radius_tolerance_mm: {self.tip_radius_tolerance_mm} must be below "
                f"tip_radius_mm {self.tip_radius_mm} (a tolerance, not a radius)")
        for key in ("max_roundness_mm", "max_ball_offset_mm"):
            value = getattr(self, key)
            if value is not None and value >= self.tip_radius_mm:
                raise ConfigError(f"{key}: {value} must be below tip_radius_mm "
                                  f"{self.tip_radius_mm}")

    def limits(self) -> ToolLimits:
        """The tool-health limits (pivotd/calibration/tool_limits.py)."""
        return ToolLimits(self.tip_radius_mm, self.tip_radius_tolerance_mm,
                          self.max_roundness_mm, self.max_stem_angle_deg,
                          self.max_ball_offset_mm)


@dataclass(frozen=True)
class ReportKeep:
    """How many report folders are kept (the oldest go first, except the newest successful
    and the newest failed report of each tool and the pinned ones). ``count``: folders;
    ``age_days``: days since the job ended; ``total_mb``: all folders together, MB (10^6
    bytes). null: no limit of that kind."""

    count: int | None = field(default=1000, metadata={"min": 1, "max": 10_000_000})
    age_days: float | None = field(default=365.0, metadata={"min": 0.001, "max": 36500.0})
    total_mb: float | None = field(default=2000.0, metadata={"min": 1.0, "max": 1e9})


@dataclass(frozen=True)
class ReportsConfig:
    """The report folders. ``images``: which jobs' reports keep their pictures (``all``,
    ``failed``: only failed jobs', ``none``: summary, plot and page only); ``keep``: the
    retention limits; ``min_free_mb``: the free-space floor (MB) on the report and state
    volumes: below it old reports are pruned before a report is written, and if that is not
    enough the report is written without pictures and "disk low" is shown (status page,
    /metrics, PLC STATUS_BITS b11) - a job never fails for it."""

    images: Literal["all", "failed", "none"] = "all"
    keep: ReportKeep = field(default_factory=ReportKeep)
    min_free_mb: float = field(default=1000.0, metadata={"min": 0.0, "max": 1e9})


@dataclass(frozen=True)
class LoggingConfig:
    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"


def _check_allow(allow: tuple[str, ...]) -> None:
    for i, address in enumerate(allow):
        try:
            ipaddress.ip_network(address, strict=False)
        except ValueError:
            raise ConfigError(f"allow[{i}]: {address!r} is not an IP address or network") from None


def _check_host(host: str) -> None:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not re.fullmatch(r"[A-Za-z0-9.-]+", host):
            raise ConfigError(f"host: {host!r} is not an IP address or host name") from None


@dataclass(frozen=True)
class TlsFiles:
    """TLS for a listener: PEM certificate chain and key; with ``client_ca`` clients must
    present a certificate signed by it (mutual TLS). Relative paths: to the config file."""

    cert: Path
    key: Path
    client_ca: Path | None = None


@dataclass(frozen=True)
class HttpConfig:
    """The read-only status page, its JSON API and Prometheus ``/metrics`` (pivotd.web).

    ``port`` 0 binds a free port (tests; the bound port is logged). ``allow``: client IP
    addresses or networks accepted (empty: any), as ``plc.allow``. ``tls``: serve HTTPS.
    """

    host: str = "127.0.0.1"
    port: int = field(default=8020, metadata={"min": 0, "max": 65535})
    allow: tuple[str, ...] = ()
    tls: TlsFiles | None = None

    def validate(self) -> None:
        _check_allow(self.allow)
        _check_host(self.host)


@dataclass(frozen=True)
class MqttTls:
    """TLS to the broker: ``ca`` verifies the broker (None: the system's CAs); ``cert`` and
    ``key``: a client certificate (instead of, or with, username/password)."""

    ca: Path | None = None
    cert: Path | None = None
    key: Path | None = None

    def validate(self) -> None:
        if (self.cert is None) != (self.key is None):
            raise ConfigError("cert, key: a client certificate needs both")


@dataclass(frozen=True)
class MqttConfig:
    """Publishing to an MQTT broker (pivotd.web.mqtt; needs the ``mqtt`` extra, paho-mqtt).

    ``topic_prefix`` ("": ``pivotd/<cell name>``). ``buffer_max``: results kept (on disk in
    the state dir) while the broker is away; beyond it the oldest are dropped and logged.
    """

    host: str = "127.0.0.1"
    port: int = field(default=1883, metadata={"min": 1, "max": 65535})
    tls: MqttTls | None = None
    username: str | None = None
    password: str | None = None
    client_id: str = ""
    topic_prefix: str = ""
    keepalive_s: int = field(default=30, metadata={"min": 5, "max": 3600})
    buffer_max: int = field(default=10000, metadata={"min": 1, "max": 1000000})

    def validate(self) -> None:
        _check_host(self.host)
        if any(c in self.topic_prefix for c in "+#\0") or self.topic_prefix.endswith("/"):
            raise ConfigError(f"topic_prefix: {self.topic_prefix!r} must not contain + or # "
                              "or end with /")
        if self.password is not None and self.username is None:
            raise ConfigError("password: needs a username")


@dataclass(frozen=True)
class PivotdConfig:
    """The whole validated config. ``source`` is the file it was read from (None: built in code).

    ``robot`` and ``cameras[name]`` are the driver mappings (``driver`` plus the driver's own
    keys); the drivers validate them when built (``pivotd.devices``).
    """

    plc: PlcConfig = field(default_factory=PlcConfig)
    robot: dict[str, Any] = field(default_factory=lambda: {"driver": "sim"})
    cameras: dict[str, dict[str, Any]] = field(
        default_factory=lambda: {"x": {"driver": "sim"}, "y": {"driver": "sim"}}
    )
    sim: SimConfig = field(default_factory=SimConfig)
    cell: CellConfig = field(default_factory=CellConfig)
    tools: dict[int, ToolConfig] = field(
        default_factory=lambda: {1: ToolConfig(name="tool 1")}
    )
    vision: VisionConfig = field(default_factory=lambda: _vision(None))
    calibration: ProcedureConfig = field(default_factory=lambda: _calibration(None))
    state_dir: Path = field(default_factory=lambda: default_state_dir())
    report_dir: Path = field(default_factory=lambda: default_state_dir() / "reports")
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    http: HttpConfig | None = field(default_factory=HttpConfig)
    mqtt: MqttConfig | None = None
    #: run the per-view vision and the report's drawing in worker processes (in
    #: threads they hold the interpreter the event loop needs to answer the PLC);
    #: false: in threads of the daemon (one process, e.g. to profile it)
    worker_processes: bool = True
    #: the OPC UA server; a config without the section gets one that is not ``required``
    opcua: OpcuaConfig | None = field(default_factory=lambda: OpcuaConfig(required=False))
    reports: ReportsConfig = field(default_factory=ReportsConfig)
    source: Path | None = None

    @property
    def cell_name(self) -> str:
        """``cell.name``, else the host name."""
        import socket

        return self.cell.name or socket.gethostname()

    @property
    def config_dir(self) -> Path:
        """Directory relative paths in device settings are resolved against."""
        return self.source.parent if self.source is not None else Path.cwd()

    def uses_sim(self) -> bool:
        """True if the robot or any camera uses the in-process simulated cell."""
        return self.robot.get("driver") == "sim" or any(
            c.get("driver") == "sim" for c in self.cameras.values()
        )

    def tool(self, tool_id: int) -> ToolConfig:
        """The tool ``tool_id``; ConfigError if it is not in the table."""
        try:
            return self.tools[tool_id]
        except KeyError:
            known = ", ".join(str(k) for k in sorted(self.tools))
            raise ConfigError(f"tools.{tool_id}: no such tool (known: {known})") from None

    def summary(self) -> list[str]:
        """A few human-readable lines (check-config, the daemon's start-up log)."""
        lines = [
            f"plc: modbus tcp {self.plc.host}:{self.plc.port} device {self.plc.device_id}"
            + (f", allow {', '.join(self.plc.allow)}" if self.plc.allow and self.plc.allow != "any"
               else ", any client")
            + (f", TLS {self.plc.tls.host or self.plc.host}:{self.plc.tls.port}"
               if self.plc.tls else "")
            + (f", rtu {self.plc.rtu.port} {self.plc.rtu.baudrate} {self.plc.rtu.parity}"
               if self.plc.rtu else "")
            + (f", watchdog {self.plc.watchdog_s:g} s" if self.plc.watchdog_s else ""),
            f"robot: {self.robot['driver']}",
            "cameras: " + ", ".join(f"{n} {c['driver']}" for n, c in self.cameras.items()),
        ]
        if self.sim.scene is not None:
            lines.append(f"sim scene: {self.sim.scene}")
        ref = ", ".join(f"{v:g}" for v in self.cell.reference_point_mm)
        lines.append(f"cell reference point: ({ref}) mm")
        for tid in sorted(self.tools):
            t = self.tools[tid]
            tcp = ", ".join(f"{v:g}" for v in t.nominal_tcp_mm)
            lines.append(
                f"tool {tid} {t.name!r}: nominal tcp ({tcp}) mm, tip radius {t.tip_radius_mm:g} mm"
            )
        if self.http is None:
            lines.append("http: off")
        else:
            lines.append(f"http: {'https' if self.http.tls else 'http'}://{self.http.host}:"
                         f"{self.http.port}/ (status page, /metrics)"
                         + (f", allow {', '.join(self.http.allow)}" if self.http.allow else ""))
        if self.mqtt is not None:
            lines.append(f"mqtt: {self.mqtt.host}:{self.mqtt.port}"
                         + (" tls" if self.mqtt.tls else ""))
        if self.opcua is None:
            lines.append("opcua: off")
        else:
            lines.append(f"opcua: {endpoint_url(self.opcua.host, self.opcua.port)} "
                         f"({', '.join(self.opcua.security)}; {len(self.opcua.users)} users, "
                         f"anonymous {self.opcua.anonymous})")
        lines.append(f"state dir: {self.state_dir}")
        lines.append(f"report dir: {self.report_dir}")
        keep = self.reports.keep
        limits = ([] if keep.count is None else [f"{keep.count} reports"]) + (
            [] if keep.age_days is None else [f"{keep.age_days:g} days"]) + (
            [] if keep.total_mb is None else [f"{keep.total_mb:g} MB"])
        lines.append(f"reports: images {self.reports.images}, keep "
                     f"{', '.join(limits) or 'all'}, free-space floor "
                     f"{self.reports.min_free_mb:g} MB")
        lines.append("vision and reports: "
                     + ("in worker processes" if self.worker_processes else "in threads"))
        return lines


# --- loading ------------------------------------------------------------------------------
def _resolve_path(value: Any, key: str, base: Path) -> Path:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{key}: expected a path string, got {value!r}")
    expanded = os.path.expandvars(os.path.expanduser(value))
    if "$" in expanded:
        missing = re.search(r"\$\{?(\w+)", expanded)
        name = missing.group(1) if missing else expanded
        raise ConfigError(f"{key}: environment variable {name} is not set")
    p = Path(expanded)
    return p if p.is_absolute() else (base / p)


def _plc(value: Any, base: Path) -> PlcConfig:
    """plc, with plc.tls's files resolved against the config's folder and loaded once (a
    missing or unreadable certificate is a config error naming the key)."""
    plc = from_mapping(PlcConfig, value, "plc")
    if plc.tls is not None:
        from pivotd.plc.tls import check_tls_files

        raw = value["tls"]
        tls = dataclasses.replace(plc.tls, **{
            name: _resolve_path(str(raw[name]), f"plc.tls.{name}", base)
            for name in ("cert", "key", "ca")})
        check_tls_files(tls)
        plc = dataclasses.replace(plc, tls=tls)
    return plc


def _device(value: Any, key: str) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise ConfigError(f"{key}: expected a mapping with a driver key, got {value!r}")
    driver = value.get("driver")
    if driver is None:
        raise ConfigError(f"{key}.driver: required key is missing")
    if not isinstance(driver, str):
        raise ConfigError(f"{key}.driver: expected a string, got {driver!r}")
    return copy.deepcopy(dict(value))


def _cameras(value: Any) -> dict[str, dict[str, Any]]:
    if not isinstance(value, Mapping):
        raise ConfigError(f"cameras: expected a mapping with keys x and y, got {value!r}")
    for name in value:
        if name not in CAMERA_NAMES:
            raise ConfigError(f"cameras.{name}: unknown camera (known here: x, y)")
    out = {}
    for name in CAMERA_NAMES:
        if name not in value:
            raise ConfigError(f"cameras.{name}: required key is missing")
        out[name] = _device(value[name], f"cameras.{name}")
    return out


def _tools(value: Any) -> dict[int, ToolConfig]:
    if not isinstance(value, Mapping) or not value:
        raise ConfigError("tools: expected a mapping of tool id -> tool, with at least one tool")
    out: dict[int, ToolConfig] = {}
    for key, tool in value.items():
        text = str(key)
        if not re.fullmatch(r"[0-9]+", text) or not 1 <= int(text) <= 65535:
            raise ConfigError(f"tools.{text}: tool id must be an integer 1..65535")
        if int(text) in out:
            raise ConfigError(f"tools.{text}: tool defined twice")
        out[int(text)] = from_mapping(ToolConfig, tool, f"tools.{text}")
    return out


def _vision(value: Any) -> VisionConfig:
    from pivotd.vision.config import VisionConfig

    return from_mapping(VisionConfig, value, "vision")


def _calibration(value: Any) -> ProcedureConfig:
    from pivotd.procedure.config import ProcedureConfig

    return from_mapping(ProcedureConfig, value, "calibration")


def default_state_dir() -> Path:
    """``$STATE_DIRECTORY`` (systemd's StateDirectory=), else ``$XDG_STATE_HOME/pivotd``,
    else ``~/.local/state/pivotd``."""
    if os.environ.get("STATE_DIRECTORY"):
        # systemd may pass several colon-separated directories; the first is ours
        return Path(os.environ["STATE_DIRECTORY"].split(":")[0])
    xdg = os.environ.get("XDG_STATE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".local" / "state") / "pivotd"


def _vision_with_cell_signs(vision: VisionConfig, raw: Any, cell: CellConfig) -> VisionConfig:
    """The vision pipeline's image y signs follow ``cell.cameras.<view>.image_y_sign``.

    The sign is a property of the cell, so it is configured there once; a ``vision`` section
    that sets it too must agree.
    """
    given = raw if isinstance(raw, Mapping) else {}
    changes: dict[str, int] = {}
    for view in CAMERA_NAMES:
        key = f"{view}_image_y_sign"
        if not hasattr(vision, key):
            continue
        sign = getattr(cell.cameras, view).image_y_sign
        if key in given and getattr(vision, key) != sign:
            raise ConfigError(
                f"vision.{key}: {getattr(vision, key)} disagrees with "
                f"cell.cameras.{view}.image_y_sign {sign} (set it in cell.cameras only)")
        changes[key] = sign
    return dataclasses.replace(vision, **changes) if changes else vision


def config_from_mapping(data: Any, source: Path | None = None) -> PivotdConfig:
    """Validate a parsed config mapping; relative paths resolve against ``source``'s folder."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"(top level): expected a mapping of sections, got {data!r}")
    for key in data:
        if key not in SECTIONS:
            raise ConfigError(unknown_key(str(key), SECTIONS))
    base = source.parent if source is not None else Path.cwd()
    kwargs: dict[str, Any] = {"source": source}
    kwargs["plc"] = _plc(data.get("plc"), base)
    if "robot" in data:
        kwargs["robot"] = _device(data["robot"], "robot")
    if "cameras" in data:
        kwargs["cameras"] = _cameras(data["cameras"])
    sim_raw = data.get("sim") or {}
    if not isinstance(sim_raw, Mapping):
        raise ConfigError(f"sim: expected a mapping, got {sim_raw!r}")
    for key in sim_raw:
        if key not in ("scene", "render_processes"):
            raise ConfigError(unknown_key(f"sim.{key}", ("scene", "render_processes")))
    scene = sim_raw.get("scene")
    render_processes = sim_raw.get("render_processes", True)
    if not isinstance(render_processes, bool):
        raise ConfigError(f"sim.render_processes: expected true or false, got "
                          f"{render_processes!r}")
    kwargs["sim"] = SimConfig(
        scene=None if scene is None else _resolve_path(scene, "sim.scene", base),
        render_processes=render_processes,
    )
    kwargs["cell"] = from_mapping(CellConfig, data.get("cell"), "cell")
    if "tools" in data:
        kwargs["tools"] = _tools(_tool_keys_as_text(data["tools"])
                                 if isinstance(data["tools"], Mapping) else data["tools"])
    kwargs["vision"] = _vision(data.get("vision"))
    kwargs["calibration"] = _calibration(data.get("calibration"))
    kwargs["vision"] = _vision_with_cell_signs(kwargs["vision"], data.get("vision"),
                                               kwargs["cell"])
    raw_state = data.get("state_dir")
    state_dir = (
        default_state_dir() if raw_state is None else _resolve_path(raw_state, "state_dir", base)
    )
    kwargs["state_dir"] = state_dir
    report = data.get("report_dir")
    kwargs["report_dir"] = (
        state_dir / "reports" if report is None else _resolve_path(report, "report_dir", base)
    )
    kwargs["logging"] = from_mapping(LoggingConfig, data.get("logging"), "logging")
    if "http" in data:  # present and null: the status page is off
        kwargs["http"] = (None if data["http"] is None
                          else from_mapping(HttpConfig, data["http"], "http"))
    if data.get("mqtt") is not None:
        kwargs["mqtt"] = from_mapping(MqttConfig, data["mqtt"], "mqtt")
    if "opcua" in data:  # present and null: the OPC UA server is off
        kwargs["opcua"] = (None if data["opcua"] is None
                           else from_mapping(OpcuaConfig, data["opcua"], "opcua"))
    workers = data.get("worker_processes", True)
    if not isinstance(workers, bool):
        raise ConfigError(f"worker_processes: expected true or false, got {workers!r}")
    kwargs["worker_processes"] = workers
    kwargs["reports"] = from_mapping(ReportsConfig, data.get("reports"), "reports")
    config = PivotdConfig(**kwargs)
    # a cell the motion guard could never run safely fails here, with its key
    from pivotd.procedure.bounds import check_config_bounds

    check_config_bounds(config)
    if config.uses_sim():
        if config.sim.scene is None:
            raise ConfigError("sim.scene: required when a driver is sim")
        if not config.sim.scene.is_file():
            raise ConfigError(f"sim.scene: {config.sim.scene}: no such file")
    if "tools" not in kwargs:
        # no invented default tool: calibrating a tool nobody described is a confident wrong
        # answer waiting to happen
        raise ConfigError("tools: required key is missing (the tool table, e.g. "
                          "tools: {1: {name: stylus, nominal_tcp_mm: [0, 0, -120], "
                          "tip_radius_mm: 0.5}})")
    return config


def _normalise_tool_keys(data: dict[str, Any]) -> None:
    # YAML gives `tools: {1: ...}` integer keys while `--set tools.1.name=x` makes string keys;
    # use strings throughout until validation so both address the same tool.
    tools = data.get("tools")
    if isinstance(tools, dict):
        data["tools"] = _tool_keys_as_text(tools)


def _tool_keys_as_text(tools: Mapping[Any, Any]) -> dict[str, Any]:
    """The tool table with text keys; two keys that name the same id (``1`` and ``'1'``, or
    ``1`` and ``01``) are refused instead of the last silently winning."""
    out: dict[str, Any] = {}
    given: dict[str, Any] = {}
    for key, tool in tools.items():
        text = str(key).strip()
        canonical = str(int(text)) if re.fullmatch(r"[0-9]+", text) else text
        if canonical in given:
            raise ConfigError(
                f"tools.{canonical}: tool id given twice (as {given[canonical]!r} and {key!r}); "
                "keep one")
        given[canonical] = key
        out[canonical] = tool
    return out


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> PivotdConfig:
    """Read, override and validate the config file at ``path``.

    ``overrides``: ``key.path=value`` strings (``--set``); the value is parsed as YAML.
    Raises ConfigError naming the file for unreadable YAML and the key path for bad values.
    """
    p = Path(path).resolve()
    data = load_yaml(p)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping of sections at the top level")
    _normalise_tool_keys(data)
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item}: expected key.path=value")
        set_key(data, key.strip(), value)
    return config_from_mapping(data, p)
