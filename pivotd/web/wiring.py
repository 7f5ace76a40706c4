"""Builds the status hub, /metrics, the status page and the MQTT publisher for a Service.

The service calls :func:`start_observability` once the core and the PLC server run, forwards
its hooks (``state_changed``, ``progress``, ``result``) and awaits :meth:`Observability.stop`
before it closes the devices. None of these windows is needed for a calibration: a status page
that cannot bind, or a broker that is away, is logged (error 700 / 701) and the daemon goes
on calibrating.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import Any

from pivotd.daemon.packml import State
from pivotd.errors import MqttUnavailable, StatusPageError
from pivotd.web.hub import StatusHub
from pivotd.web.plchooks import CountingRegisters, PlcHooks, default_client_count

log = logging.getLogger("pivotd.web")


def config_hash(config: Any) -> str:
    """12 hex digits of SHA-256 over the effective config (file plus --set overrides)."""
    text = repr({k: v for k, v in vars(config).items() if k != "source"})
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def daemon_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pivotd")
    except PackageNotFoundError:
        return "0+unknown"


def _path(config: Any, value: Path | None) -> Path | None:
    if value is None:
        return None
    value = Path(value).expanduser()
    return value if value.is_absolute() else config.config_dir / value


class Observability:
    """The hub plus whatever of page/metrics/MQTT the config turns on."""

    def __init__(self, hub: StatusHub) -> None:
        self.hub = hub
        self.metrics: Any = None
        self.server: Any = None
        self.mqtt: Any = None

    # hooks -------------------------------------------------------------------------------
    def state_changed(self, old: State, new: State) -> None:
        self.hub.state_changed(old, new)

    def progress(self, progress: Any) -> None:
        self.hub.progress(progress)

    def result(self, record: dict[str, Any], folder: Path | None) -> None:
        self.hub.result(record, folder)

    @property
    def url(self) -> str | None:
        return self.server.url if self.server is not None and self.server.port else None

    async def stop(self) -> None:
        if self.mqtt is not None:
            try:
                await self.mqtt.stop()
            except Exception:
                log.exception("MQTT publisher stop failed")
        if self.server is not None:
            try:
                await self.server.stop()
            except Exception:
                log.exception("status page stop failed")
        await self.hub.stop()


#: records of the history's end the status page starts from
HISTORY_RECORDS = 2000


def plc_hooks() -> PlcHooks:
    return PlcHooks()


def counting_registers(core: Any, hooks: PlcHooks) -> CountingRegisters:
    """What the PLC server is given instead of the core: the core, counting requests."""
    return CountingRegisters(core, hooks)


async def start_observability(config: Any, core: Any, devices: Any, store: Any, plc: Any,
                              hooks: PlcHooks, opcua: Any = None,
                              storage: Any = None) -> Observability:
    """Build the hub from the running core, then the page, metrics and MQTT per config.
    ``storage``: the report retention (:class:`pivotd.daemon.retention.ReportRetention`:
    report folders, free space, disk low), shown on the page and in /metrics."""
    hooks.client_count = default_client_count(plc)
    hooks.server_stats = getattr(plc, "stats", None)
    plc_address = plc.addresses() if plc is not None else ""
    # the last records (the drift plot) and every tool's last and last good from the index:
    # a few MB of the history's end, however long it is
    recent = getattr(store, "recent", None)
    history = ([] if store is None else recent(HISTORY_RECORDS) if callable(recent)
               else list(store.records()))
    hub = StatusHub(core, devices, history, report_dir=config.report_dir, plc=hooks,
                    cell=config.cell_name, version=daemon_version(),
                    config_hash=config_hash(config), plc_address=plc_address,
                    watchdog_s=config.plc.watchdog_s, storage=storage)
    hub.opcua = opcua  # the OPC UA server's sessions and calls (None: not running)
    hub.start()
    obs = Observability(hub)
    if config.http is not None:
        from pivotd.web.metrics import Metrics
        from pivotd.web.server import StatusServer, server_ssl_context

        http = config.http
        obs.metrics = Metrics(hub, max_u95_mm=config.calibration.quality.max_u95_mm)
        try:
            context = None
            if http.tls is not None:
                context = server_ssl_context(_path(config, http.tls.cert),
                                             _path(config, http.tls.key),
                                             _path(config, http.tls.client_ca))
            server = StatusServer(hub, obs.metrics, host=http.host, port=http.port,
                                  allow=http.allow, ssl_context=context)
            await server.start()
            obs.server = server
        except (OSError, ValueError) as exc:
            err = StatusPageError(f"http: cannot serve on {http.host}:{http.port} ({exc}); "
                                  "the daemon runs on without its status page")
            log.error("error %d: %s", err.code, err)
    if config.mqtt is not None:
        try:
            from pivotd.web.mqtt import MqttPublisher
        except ImportError as exc:
            err = MqttUnavailable(f"mqtt: paho-mqtt is not installed ({exc}); install the "
                                  "mqtt extra (pip install 'pivotd[mqtt]')")
            log.error("error %d: %s", err.code, err)
        else:
            obs.mqtt = MqttPublisher(config.mqtt, hub, config.state_dir, config.cell_name,
                                     config_dir=config.config_dir)
            obs.mqtt.start()
    return obs
