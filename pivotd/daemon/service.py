"""The daemon process: config, devices, PLC server, DaemonCore, systemd supervision.

Start-up: open the devices (one shared simulated cell when a driver is ``sim``) and connect
them, open the result store, start :class:`pivotd.daemon.core.DaemonCore` and bind the PLC
server; then ``READY=1``. The main loop, every ``WATCHDOG_USEC/2`` (1 s without a watchdog),
runs a health check - a robot status poll when no job runs (bounded by a timeout, it sets the
PLC's robot-ok bit) and the core's HEARTBEAT_OUT having advanced since the last check - and
only then sends ``WATCHDOG=1``, so systemd restarts a daemon whose event loop or core hangs.
Device faults (an e-stop, a lost camera) are not watchdog failures: they show in the PLC
status bits.

Signals: SIGTERM / SIGINT -> ``STOPPING=1``, the core rejects new commands (603) and stops a
running job, the robot is stopped, the PLC server and the devices closed, exit 0 (bounded by
``STOP_BUDGET_S``, under the unit's TimeoutStopSec=15s). SIGHUP -> reload the config when no
job is active (Stopped, Idle, Complete, Aborted): the tool table, cell, vision, calibration,
report_dir and logging apply to the next job; changes to plc, robot, cameras, sim or state_dir
are logged as needing a restart. A reload in another state, or of a bad file, is logged and
the running config kept.

Each finished job: the core appends its record to the history (ResultStore); the
``on_result`` hook here stores a camera-to-robot transform atomically (job 3) and writes the
report folder (pivotd.daemon.reports) before the PLC sees RESULT_SEQ/DONE_SEQ.
"""

from __future__ import annotations

import asyncio
import collections
import functools
import gc
import importlib
import logging
import signal
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pivotd.config import PivotdConfig, load_config
from pivotd.daemon.core import DaemonCore
from pivotd.daemon.journal import job_result_line
from pivotd.daemon.logs import setup_logging
from pivotd.daemon.packml import State
from pivotd.daemon.persistence import ResultStore
from pivotd.daemon.reports import recover_incomplete_reports, write_report
from pivotd.daemon.retention import ReportRetention
from pivotd.daemon.sdnotify import Notifier, watchdog_interval_s
from pivotd.devices import Devices, open_devices
from pivotd.errors import ConfigError, PivotdError
from pivotd.plc import registers as reg
from pivotd.plc.server import PlcServer
from pivotd.procedure.base import Job, JobResult

log = logging.getLogger("pivotd.service")

#: The whole shutdown (job stop, robot stop, closing) gets this long (s); systemd waits 15 s.
STOP_BUDGET_S = 12.0
#: Main-loop period without a systemd watchdog (s).
IDLE_TICK_S = 1.0
#: report folders the service remembers (``reports_written``: the demo and tests read it)
REPORTS_REMEMBERED = 100
#: how often the free space of the report and state volumes is measured between jobs (s)
DISK_CHECK_S = 10.0
#: States in which no job is active: a SIGHUP reload is applied only in these.
RELOADABLE_STATES = frozenset({State.STOPPED, State.IDLE, State.COMPLETE, State.ABORTED})
#: States in which the main loop polls the robot's status (no job is moving it).
POLL_ROBOT_STATES = RELOADABLE_STATES | {State.HELD}
#: Config sections that need a restart to change.
#: how long the stop waits for each worker pool's processes to end (s; see pivotd.processes)
WORKER_STOP_S = 2.0

RESTART_SECTIONS = ("plc", "robot", "cameras", "sim", "state_dir", "http", "mqtt",
                    "worker_processes", "opcua")

#: Sections that decide what the robot may do: a reload changing any of them is
#: taken only in these states, after the same validation as at start-up
MOTION_SECTIONS = ("cell", "tools", "calibration.safety", "robot")
MOTION_RELOAD_STATES = frozenset({State.STOPPED, State.IDLE})


def _section(config: PivotdConfig, name: str) -> Any:
    value: Any = config
    for part in name.split("."):
        value = getattr(value, part)
    return value


def reload_refusal(old: PivotdConfig, new: PivotdConfig, state: State) -> str:
    """Why a validated reload must not be taken now ("" when it may): a change to what the
    robot may do (MOTION_SECTIONS) is taken only in Stopped or Idle; any other
    change in every state without an active job (RELOADABLE_STATES)."""
    if state not in RELOADABLE_STATES:
        return f"a job is active ({state.name})"
    motion = [name for name in MOTION_SECTIONS if _section(new, name) != _section(old, name)]
    if motion and state not in MOTION_RELOAD_STATES:
        return (f"{', '.join(motion)} changed, which is taken only in Stopped or Idle (now "
                f"{state.name})")
    return ""


DEFAULT_JOB_FACTORY = "pivotd.procedure.jobs:make_job"

#: ``make_job(job_id, tool, robot, cameras, cell, config, stored_transform=None,
#: vision_config=None) -> Job`` (pivotd.procedure.jobs.make_job's signature).
MakeJob = Callable[..., Job]


def load_job_maker(spec: str) -> MakeJob:
    """Import ``module:function`` (the job maker; tests pass a fake one)."""
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise ConfigError(f"--job-factory {spec}: expected module:function")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"--job-factory {spec}: cannot import {module_name} ({exc})") from exc
    maker = getattr(module, attr, None)
    if not callable(maker):
        raise ConfigError(f"--job-factory {spec}: {attr} is not a function of {module_name}")
    return maker


def cell_setup(config: PivotdConfig, robot: Any) -> Any:
    """The jobs' CellSetup from the cell config (and the robot driver's joint limits if known).

    Image y signs: ``cell.cameras.<view>.image_y_sign``; y_scale = PPMM of the x camera over
    the y camera's (the jobs convert y-camera pixels to x-camera pixels with it).
    """
    from pivotd.calibration.camera_transform import NominalCameraMapping
    from pivotd.kinematics import DEFAULT_LIMITS
    from pivotd.procedure.jobs import CellSetup

    cam = config.cell.cameras
    limits = getattr(robot, "limits", None)
    if limits is None or not hasattr(limits, "check"):
        limits = DEFAULT_LIMITS
    return CellSetup(
        reference_point_mm=config.cell.reference_point_mm,
        mapping=NominalCameraMapping(cam.x.ppmm, cam.x.image_y_sign, cam.y.image_y_sign),
        geometry=config.cell.geometry,
        joint_limits=limits,
        y_scale=cam.x.ppmm / cam.y.ppmm,
    )


def transform_from_document(document: dict[str, Any] | None) -> Any:
    """A stored camera-to-robot transform as ``CameraToRobot``, or None."""
    if not document or document.get("transform") is None:
        return None
    from pivotd.calibration.camera_transform import CameraToRobot

    matrix = np.asarray(document["transform"], dtype=float)
    if matrix.shape != (3, 4) or not np.all(np.isfinite(matrix)):
        log.error("stored camera-to-robot transform has shape %s; ignored", matrix.shape)
        return None
    residuals = np.asarray(document.get("residuals_mm") or np.zeros((0, 3)), float).reshape(-1, 3)
    ppmm = document.get("ppmm_px_per_mm")
    if ppmm is not None:
        ppmm_arr = np.asarray(ppmm, dtype=float)
        if ppmm_arr.shape != (2,) or not np.all(np.isfinite(ppmm_arr)) or np.any(ppmm_arr <= 0):
            log.error("stored PPMM %r is not two positive numbers; the nominal is used", ppmm)
            ppmm = None
        else:
            ppmm = (float(ppmm_arr[0]), float(ppmm_arr[1]))
    y_scale = document.get("y_scale")
    y_scale = float(y_scale) if ppmm is not None and isinstance(y_scale, (int, float)) else None
    return CameraToRobot(matrix, residuals, float(document.get("rms_mm") or 0.0),
                         float(document.get("max_residual_mm") or 0.0), ppmm, y_scale)


@dataclass
class _ToolState:
    """The last successful pivot calibration per tool: the TCP the verify job checks."""

    calibrated_tcp_mm: dict[int, tuple[float, float, float]]

    @classmethod
    def from_history(cls, history: Iterable[dict[str, Any]]) -> _ToolState:
        tcp: dict[int, tuple[float, float, float]] = {}
        for record in history:
            cls._note(tcp, record)
        return cls(tcp)

    @staticmethod
    def _note(tcp: dict[int, tuple[float, float, float]], record: dict[str, Any]) -> None:
        from pivotd.procedure.jobs import JOB_CLASSES

        cls = JOB_CLASSES.get(record.get("job_id"))  # type: ignore[arg-type]
        if cls is not None and cls.sets_tool_tcp and record.get("code") == 0 \
                and record.get("tcp_mm"):
            try:
                x, y, z = (float(v) for v in record["tcp_mm"])
            except (TypeError, ValueError):
                return
            tcp[int(record["tool_id"])] = (x, y, z)

    def note(self, record: dict[str, Any]) -> None:
        self._note(self.calibrated_tcp_mm, record)


def _preload_vision(plot: bool = True) -> None:
    """Import what the first job would otherwise import on the event loop; with ``plot``
    the report's plot library too (when the report is drawn in this process)."""
    import importlib

    # the report's plot library: importing it in the report thread would hold the GIL
    # for a good part of a second while the PLC waits
    plot_modules = ("matplotlib.backends.backend_agg", "matplotlib.figure") if plot else ()
    for name in ("pivotd.vision", "pivotd.procedure.vision_measurer", *plot_modules):
        try:
            importlib.import_module(name)
        except ImportError as exc:  # a custom job factory may not need them
            log.debug("not preloading %s: %s", name, exc)


class Service:
    """One daemon run. ``await Service(config).run()`` returns the exit code."""

    def __init__(self, config: PivotdConfig, overrides: Sequence[str] = (),
                 job_maker: MakeJob | None = None, notifier: Notifier | None = None,
                 device_opener: Callable[[PivotdConfig], Devices] | None = None) -> None:
        """``job_maker``: make_job's signature (default pivotd.procedure.jobs.make_job);
        ``device_opener``: builds the Devices from the config (default
        :func:`pivotd.devices.open_devices`; the demo passes one sharing its own cell)."""
        self.config = config
        self.device_opener = device_opener
        self.overrides = list(overrides)
        self.job_maker = job_maker
        self.notifier = notifier or Notifier()
        self.devices: Devices | None = None
        self.store: ResultStore | None = None
        self.core: DaemonCore | None = None
        self.plc: PlcServer | None = None
        self.opcua: Any = None  # pivotd.opcua.process.OpcuaProcess (config opcua)
        self._opcua_prepared: tuple[Any, asyncio.Future[None]] | None = None
        self.tools = _ToolState({})
        self.stored_transform: Any = None
        self._stop = asyncio.Event()
        self._reload = asyncio.Event()
        self._last_heartbeat = -1
        self._last_status = ""
        # the last report folders written (bounded: a daemon runs for months)
        self.reports_written: collections.deque[Path] = collections.deque(
            maxlen=REPORTS_REMEMBERED)
        self.robot_lock: Any = None
        self._last_job: Job | None = None
        self.observability: Any = None  # pivotd.web.wiring.Observability (page, metrics, MQTT)
        # the per-view vision and the report's drawing (config worker_processes; see
        # pivotd.processes): None = in threads of this process
        self.view_workers: Any = None
        self.report_workers: Any = None
        self.retention: ReportRetention | None = None

    # --- job factory --------------------------------------------------------------------
    def _maker(self) -> MakeJob:
        if self.job_maker is None:
            self.job_maker = load_job_maker(DEFAULT_JOB_FACTORY)
        return self.job_maker

    def job_factory(self, job_id: int, tool_id: int) -> Job:
        """The job for (JOB, TOOL_ID), built from the current config (DaemonCore calls it)."""
        from pivotd.procedure.jobs import ToolSetup
        from pivotd.procedure.tool_table import table_of

        assert self.devices is not None
        config = self.config
        tool = config.tool(tool_id)
        setup = ToolSetup(tool_id, tool.nominal_tcp_mm,
                          self.tools.calibrated_tcp_mm.get(tool_id),
                          tip_radius_mm=tool.tip_radius_mm,
                          tip_roundness_mm=tool.tip_roundness_mm, table=table_of(config.tools),
                          limits=tool.limits())
        # the measured PPMM (stored with the transform) replaces the nominal one,
        # and the tool table's tip radius becomes the vision's radius prior (px)
        from pivotd.calibration.ppmm import measured_cell, vision_with_tip_prior

        cell = measured_cell(cell_setup(config, self.devices.robot), self.stored_transform)
        self._last_job = self._maker()(
            job_id, setup, self.devices.robot, self.devices.cameras,
            cell, config.calibration, stored_transform=self.stored_transform,
            vision_config=vision_with_tip_prior(config.vision, tool.tip_radius_mm,
                                                cell.mapping.ppmm),
        )
        return self._last_job

    async def on_result(self, record: dict[str, Any], result: JobResult | None) -> None:
        """After the history append, before the PLC sees the result: transform + report."""
        assert self.store is not None
        self.tools.note(record)
        loop = asyncio.get_running_loop()
        transform = getattr(result, "camera_to_robot", None)
        if result is not None and transform is not None:
            # a failure here is a real failure of the job (the PLC must not see "ok")
            meta = {"time": record.get("time"), "tool_id": record.get("tool_id"),
                    "seq": record.get("seq"),
                    "rms_mm": float(getattr(transform, "rms_mm", 0.0)),
                    "max_residual_mm": float(getattr(transform, "max_residual_mm", 0.0)),
                    "residuals_mm": np.asarray(getattr(transform, "residuals_mm", [])),
                    # the measured PPMM of the (x, y) camera, stored with the transform
                    "ppmm_px_per_mm": getattr(transform, "ppmm", None),
                    "y_scale": getattr(transform, "y_scale", None)}
            await loop.run_in_executor(
                None, self.store.save_transform, np.asarray(transform.matrix), meta)
            self.stored_transform = transform
            log.info("camera-to-robot transform stored (RMS %.2f um)", meta["rms_mm"] * 1000)
        folder: Path | None = None
        # a failed job has no result: its report holds the pictures it took until it failed
        images = None if result is not None else getattr(self._last_job, "report_images", None)
        cam = self.config.cell.cameras
        pictures, plot, omitted = await self._report_room(record)
        from pivotd.procedure.jobs import JOB_CLASSES

        job_class = JOB_CLASSES.get(record.get("job_id"))  # type: ignore[arg-type]
        report = functools.partial(
            write_report, images=images, ppmm={"x": cam.x.ppmm, "y": cam.y.ppmm},
            tool_names={tid: t.name for tid, t in self.config.tools.items()},
            pictures=pictures, plot=plot, omitted=omitted,
            series=job_class.report_series if job_class is not None else "")
        try:
            if self.report_workers is not None:  # drawn and written in the report process
                folder = await self.report_workers.run(report, self.config.report_dir,
                                                       record, result)
            else:
                folder = await loop.run_in_executor(None, report, self.config.report_dir,
                                                    record, result)
            self.reports_written.append(folder)
            if self.retention is not None:
                await loop.run_in_executor(None, self.retention.added, folder)
        except Exception:  # a report is secondary: the result stands
            log.exception("report for %s tool %s not written", record.get("job"),
                          record.get("tool_id"))
        # the one line per job a person reads in the journal (pivotd.daemon.journal)
        log.log(logging.INFO if record.get("code") == 0 else logging.ERROR, "%s",
                job_result_line(record, folder))
        if self.observability is not None:
            self.observability.result(record, folder)

    async def _report_room(self, record: dict[str, Any]) -> tuple[bool, bool, str]:
        """(pictures, plot, why omitted) for the next report: ``reports.images`` decides the
        pictures; below the free-space floor old reports are pruned first, and if there is
        still no room the report is written without pictures and plot (disk low: shown on
        the page, /metrics and the PLC bit; the job's result stands)."""
        mode = self.config.reports.images
        pictures = mode == "all" or (mode == "failed" and record.get("code") != 0)
        omitted = "" if pictures else f"reports.images is {mode}"
        if self.retention is None:
            return pictures, True, omitted
        room = await asyncio.get_running_loop().run_in_executor(
            None, self.retention.before_write)
        if not room:
            free = self.retention.free_bytes or 0
            return False, False, (f"disk low: {free / 1e6:.0f} MB free, below "
                                  f"reports.min_free_mb {self.config.reports.min_free_mb:g}")
        return pictures, True, omitted

    def on_state(self, old: State, new: State) -> None:
        # the core logs the change; systemd's STATUS follows it
        self._notify_status()
        if self.observability is not None:
            self.observability.state_changed(old, new)

    async def _reset_robot_fault(self) -> None:
        """Clearing's work: the PLC's Clear also clears a latched robot controller fault
        (docs/safety.md); the core enters Stopped when this returns."""
        robot = self.devices.robot if self.devices is not None else None
        reset = getattr(robot, "reset_fault", None)
        if reset is None:
            return
        try:
            status = await asyncio.wait_for(robot.status(), 2.0)  # type: ignore[union-attr]
            if status.fault or status.estop:
                await asyncio.wait_for(reset(), 2.0)
                log.info("Clear: robot controller fault %d reset", status.fault_code)
        except (TimeoutError, PivotdError) as exc:
            log.warning("Clear: resetting the robot controller's fault failed: %s", exc)

    def _status_text(self) -> str:
        core = self.core
        if core is None:
            return "starting"
        text = core.state.name.capitalize()
        if core.state in (State.STARTING, State.EXECUTE, State.COMPLETING, State.HOLDING,
                          State.HELD, State.UNHOLDING):
            job = core.image[reg.ACTIVE_JOB]
            tool = core.image[reg.ACTIVE_TOOL]
            text += f": job {job} tool {tool}, pose {core.image[reg.POSE_INDEX]}, " \
                    f"{core.image[reg.PROGRESS]} %"
        if core.error_code:
            text += f"; error {core.error_code}"
        if self.plc is not None:
            text += f"; PLC {self.plc.addresses()}"
        if self.opcua is not None:
            text += f"; OPC UA {self.opcua.url}"
        url = getattr(self.observability, "url", None)
        if url:
            text += f"; page {url}"
        return text

    def _notify_status(self) -> None:
        text = self._status_text()
        if text != self._last_status:
            self._last_status = text
            self.notifier.status(text)

    # --- lifecycle ----------------------------------------------------------------------
    async def start(self) -> None:
        """Everything up to READY=1 (raises PivotdError on a device or bind failure)."""
        config = self.config
        for line in config.summary():
            log.info("config: %s", line)
        # the loop thread gets the interpreter back from the vision workers within 0.5 ms,
        # not Python's 5 ms (pivotd/threads.py: PLC p99 halved in real calibrations)
        from pivotd.threads import shorten_gil_switch_interval

        shorten_gil_switch_interval()
        # Import the jobs and the vision now (scipy, scikit-learn: about a second), not on the
        # event loop at the first Start, where it would stall the PLC server's answers.
        self.notifier.status("loading the calibration code")
        self._prepare_opcua(config)
        self._maker()
        _preload_vision(plot=not config.worker_processes)
        if config.worker_processes:
            self._spawn_workers()
        # and what the first job would do once (the pose plan, the bound's Monte-Carlo draws,
        # lazy imports, the plot's fonts: ~0.5 s, holding the interpreter in long pieces):
        # now, before READY, not while the PLC polls during the first calibration
        await self._warm_up(config)
        if config.worker_processes:
            await self._workers_started()
        # a state dir that cannot be written is found now (error 103),
        # before any device is opened or moved; report folders a killed daemon left
        # unfinished are finished from the history or marked incomplete
        self.store = ResultStore(config.state_dir)
        self.store.check_writable()
        await asyncio.get_running_loop().run_in_executor(
            None, recover_incomplete_reports, self.config.report_dir,
            self.store.newest_first())
        # the report folders are read once; retention keeps them within reports.keep
        self.retention = ReportRetention(config.report_dir, config.reports, config.state_dir)
        await asyncio.get_running_loop().run_in_executor(None, self._start_retention)
        # one owner of the robot: `pivotd robot move` refuses while this daemon holds it
        from pivotd.daemon.robot_lock import RobotLock, robot_endpoint

        self.robot_lock = RobotLock(config.state_dir, "pivotd run", robot_endpoint(config.robot))
        self.robot_lock.acquire()
        self.notifier.status("connecting devices")
        opener = self.device_opener or open_devices
        self.devices = opener(config)
        await self.devices.connect_all()
        from pivotd.procedure.bounds import report_controller_limits

        robot_limits = getattr(self.devices.robot, "limits", None)
        if robot_limits is not None:
            report_controller_limits(robot_limits,
                                     getattr(self.devices.robot, "controller_limits", None))
        log.info("devices connected: robot %s, cameras %s", config.robot["driver"],
                 ", ".join(f"{n} {c['driver']}" for n, c in config.cameras.items()))
        if self.store.torn_lines:
            log.warning("results history had a torn last line (a crash during a write); "
                        "repaired, %d records kept", self.store.records_read)
        # the index's records hold every tool's last good result of every job
        self.tools = _ToolState.from_history(self.store.kept_records())
        self.stored_transform = transform_from_document(self.store.load_transform_document())
        if self.stored_transform is not None:
            log.info("using the stored camera-to-robot transform")
        devices = self.devices
        self.core = DaemonCore(
            self.job_factory, config.tools.keys(), self.store,
            robot_ok=lambda: devices.robot_ok,
            camera_x_ok=lambda: devices.camera_ok.get("x", False),
            camera_y_ok=lambda: devices.camera_ok.get("y", False),
            simulated=config.uses_sim(), watchdog_s=config.plc.watchdog_s,
            disk_low=lambda: self.retention is not None and self.retention.disk_low,
            on_result=self.on_result, on_state=self.on_state, safe_stop=devices.stop_robot,
            clearing=self._reset_robot_fault,
        )
        await self.core.start()
        from pivotd.preflight import check_listen_address
        from pivotd.web import wiring  # status page, /metrics, MQTT (pivotd.web)

        await self._start_opcua(config)
        check_listen_address(config.plc.host, config.plc.port)  # a taken port: one clear line
        plc_hooks = wiring.plc_hooks()
        self.plc = PlcServer.from_config(wiring.counting_registers(self.core, plc_hooks),
                                         config.plc)
        await self.plc.start()
        self.observability = await wiring.start_observability(
            config, self.core, devices, self.store, self.plc, plc_hooks, opcua=self.opcua,
            storage=self.retention)
        self.core.on_progress = self.observability.progress
        log.info("ready: PLC server on %s%s, state %s", self.plc.addresses(),
                 f", OPC UA {self.opcua.url}" if self.opcua is not None else "",
                 self.core.state.name)
        self._last_status = self._status_text()
        self.notifier.ready(self._last_status)

    async def _start_opcua(self, config: PivotdConfig) -> None:
        """The OPC UA door (pivotd.opcua): a required one that cannot listen stops the start
        (error 605); the default one of a config without the section is logged and skipped."""
        if self._opcua_prepared is None:
            return
        server, preparing = self._opcua_prepared
        self._opcua_prepared = None
        try:
            await preparing
            await server.start(self.core)
        except PivotdError as exc:
            await server.stop()
            if config.opcua.required:
                raise
            log.error("error %d: %s; running without OPC UA", exc.code, exc)
            return
        self.opcua = server

    def _prepare_opcua(self, config: PivotdConfig) -> None:
        """Start the OPC UA server's process now: it loads its standard address space beside
        the warm-up."""
        if config.opcua is None:
            return
        from pivotd.opcua.process import OpcuaProcess

        server = OpcuaProcess(config.opcua, config.tools, config.cell_name,
                              config.config_dir)
        self._opcua_prepared = (server, asyncio.ensure_future(server.prepare()))

    def _start_retention(self) -> None:
        assert self.retention is not None
        self.retention.scan()
        self.retention.prune()  # limits lowered since the last run apply now
        status = self.retention.status()
        log.info("reports: %d folders, %.1f MB in %s; %s MB free", status["reports"],
                 status["reports_bytes"] / 1e6, status["report_dir"],
                 "?" if status["free_bytes"] is None else f"{status['free_bytes'] / 1e6:.0f}")

    def _spawn_workers(self) -> None:
        """Start the view and report worker processes (pivotd.processes; spawn and imports:
        ~1-2 s of CPU, better at start-up, alongside the warm-up, than in the first job)."""
        from pivotd.daemon import warmup
        from pivotd.processes import WorkerProcesses

        self.view_workers = WorkerProcesses("view", 2, warm_up=warmup.warm_view_process)
        self.report_workers = WorkerProcesses("report", 1, warm_up=warmup.warm_report_process)
        for workers in (self.view_workers, self.report_workers):
            workers.start()

    async def _workers_started(self) -> None:
        """Wait for the worker processes' start-up; then the jobs use them."""
        from pivotd.procedure import vision_measurer

        loop = asyncio.get_running_loop()
        view_pids, report_pids = await asyncio.gather(
            loop.run_in_executor(None, self.view_workers.pids),
            loop.run_in_executor(None, self.report_workers.pids))
        vision_measurer.set_view_workers(self.view_workers)
        log.info("worker processes: vision %s, report %s",
                 ", ".join(map(str, view_pids)) or "threads",
                 ", ".join(map(str, report_pids)) or "threads")

    async def _stop_workers(self) -> None:
        from pivotd.procedure import vision_measurer

        if self.view_workers is not None:
            vision_measurer.set_view_workers(None)
        loop = asyncio.get_running_loop()
        # both at once; a process still starting up ends before we do
        await asyncio.gather(*(loop.run_in_executor(None, workers.stop, WORKER_STOP_S)
                               for workers in (self.view_workers, self.report_workers)
                               if workers is not None))
        self.view_workers = self.report_workers = None

    async def _warm_up(self, config: PivotdConfig) -> None:
        """pivotd.daemon.warmup for ``config``'s calibration, in a worker thread."""
        from pivotd.daemon.warmup import warm_up

        seconds = await asyncio.get_running_loop().run_in_executor(
            None, functools.partial(warm_up, config.calibration, config.cell.geometry,
                                    plot=not config.worker_processes))
        # The imports (scipy, scikit-learn, matplotlib, OpenCV) leave ~10^6 long-lived
        # objects, which every full garbage collection walks - 0.3 s holding the interpreter,
        # in the first job (measured: benchmarks/loop_blocks.py); nothing of them is garbage:
        # collect once now and exempt them from later collections (gc.freeze), which then
        # only walk what the jobs allocate
        started = time.perf_counter()
        gc.collect()
        gc.freeze()
        log.info("warm-up done in %.2f s; %d objects exempt from garbage collection (%.2f s)",
                 seconds, gc.get_freeze_count(), time.perf_counter() - started)

    async def health_check(self) -> bool:
        """Poll the robot's status when no job runs (bounded; updates the PLC's robot-ok bit)
        and check that the core's HEARTBEAT_OUT advanced since the last check (its task and
        the loop are alive). True when the daemon should tell systemd it is alive.

        While a job runs the job owns the robot link: no extra requests on it (an RS-485 bus
        has little to spare, and the job's own calls report a lost robot with its error code).
        """
        assert self.devices is not None and self.core is not None
        if self.core.state in POLL_ROBOT_STATES:
            await self.devices.refresh_health()
        heartbeat = self.core.image[reg.HEARTBEAT_OUT]
        alive = heartbeat != self._last_heartbeat
        self._last_heartbeat = heartbeat
        if not alive:
            log.error("health check: HEARTBEAT_OUT did not advance; no watchdog ping")
        return alive and self.plc is not None and self.devices.connected

    async def main_loop(self) -> None:
        interval = watchdog_interval_s()
        tick = IDLE_TICK_S if interval is None else min(IDLE_TICK_S, interval)
        disk_checked = time.monotonic()
        while not self._stop.is_set():
            try:
                await asyncio.wait_for(self._stop.wait(), tick)
            except TimeoutError:
                pass
            if self._stop.is_set():
                break
            if self._reload.is_set():
                self._reload.clear()
                await self.reload()
            if self.retention is not None and time.monotonic() - disk_checked >= DISK_CHECK_S:
                # free space also changes by what others write: "disk low" follows it
                disk_checked = time.monotonic()
                await asyncio.get_running_loop().run_in_executor(
                    None, self.retention.refresh_disk)
            healthy = await self.health_check()
            if healthy and interval is not None:
                self.notifier.watchdog()
            self._notify_status()

    async def reload(self) -> None:
        """SIGHUP: re-read the config file; apply it only when no job is active."""
        assert self.core is not None
        source = self.config.source
        if source is None:
            log.warning("reload: the config was not read from a file; nothing to reload")
            return
        if self.core.state not in RELOADABLE_STATES:
            log.warning("reload refused in %s: a job is active; keeping the running config",
                        self.core.state.name)
            return
        self.notifier.reloading()
        try:
            from pivotd.preflight import check_writable_dir

            new = load_config(source, self.overrides)
            check_writable_dir(new.report_dir, "report_dir")
        except PivotdError as exc:
            log.error("reload failed, keeping the running config: %s", exc)
            self.notifier.ready(self._status_text())
            return
        refusal = reload_refusal(self.config, new, self.core.state)
        if refusal:
            log.warning("reload refused: %s; keeping the running config", refusal)
            self.notifier.ready(self._status_text())
            return
        for section in RESTART_SECTIONS:
            if getattr(new, section) != getattr(self.config, section):
                log.warning("reload: %s changed; that takes a restart (kept the running one)",
                            section)
        old_calibration, old_geometry = self.config.calibration, self.config.cell.geometry
        self.config = PivotdConfig(
            plc=self.config.plc, robot=self.config.robot, cameras=self.config.cameras,
            sim=self.config.sim, cell=new.cell, tools=new.tools, vision=new.vision,
            calibration=new.calibration, state_dir=self.config.state_dir,
            report_dir=new.report_dir, logging=new.logging, http=self.config.http,
            mqtt=self.config.mqtt, worker_processes=self.config.worker_processes,
            opcua=self.config.opcua, reports=new.reports, source=new.source)
        if self.retention is not None:
            if new.report_dir != self.retention.report_dir:
                self.retention = ReportRetention(new.report_dir, new.reports,
                                                 self.config.state_dir)
                await asyncio.get_running_loop().run_in_executor(None, self._start_retention)
            else:
                self.retention.config = new.reports
        self.core.tool_ids = frozenset(self.config.tools)
        setup_logging(self.config.logging.level)
        if new.calibration != old_calibration or new.cell.geometry != old_geometry:
            # a new plan: made on the vision worker now, where the next job would make it
            # (the job's own call then queues behind it and finds it cached)
            from pivotd.daemon.warmup import warm_up
            from pivotd.procedure.worker import vision_executor

            asyncio.get_running_loop().run_in_executor(
                vision_executor(), warm_up, new.calibration, new.cell.geometry)
        log.info("config reloaded from %s: tools %s", source,
                 ", ".join(str(t) for t in sorted(self.config.tools)))
        self.notifier.ready(self._status_text())

    async def stop(self) -> None:
        """Reject new commands, stop the job and the robot, close everything."""
        self.notifier.stopping("stopping")
        log.info("stopping")
        if self.core is not None:
            try:
                await asyncio.wait_for(self.core.shutdown(), STOP_BUDGET_S - 4.0)
            except TimeoutError:
                log.error("the job did not stop in time; closing anyway")
        if self.devices is not None:
            await self.devices.stop_robot(timeout_s=2.0)
        if self.observability is not None:
            try:
                await asyncio.wait_for(self.observability.stop(), 3.0)
            except (TimeoutError, Exception) as exc:  # closing goes on regardless
                log.warning("status page / MQTT stop: %s", exc or "timeout")
        if self._opcua_prepared is not None:  # start-up ended before the server started
            server, preparing = self._opcua_prepared
            self._opcua_prepared = None
            preparing.cancel()
            await asyncio.gather(preparing, return_exceptions=True)
            await server.stop()  # its process, started by prepare
        if self.opcua is not None:
            try:
                await asyncio.wait_for(self.opcua.stop(), 1.5)
            except (TimeoutError, Exception) as exc:  # closing goes on regardless
                log.warning("OPC UA server stop: %s", exc or "timeout")
        if self.plc is not None:
            try:
                await asyncio.wait_for(self.plc.stop(), 2.0)
            except (TimeoutError, Exception) as exc:  # closing goes on regardless
                log.warning("PLC server stop: %s", exc or "timeout")
        if self.devices is not None:
            await self.devices.close_all(timeout_s=2.0)
        await self._stop_workers()  # after the job: its last report has been written
        if self.robot_lock is not None:
            self.robot_lock.release()
        log.info("stopped")

    def request_stop(self) -> None:
        self._stop.set()

    def request_reload(self) -> None:
        self._reload.set()

    async def run(self) -> int:
        """Start, serve until SIGTERM/SIGINT, stop; the exit code: 0 clean stop (also when
        stopped during start-up), 2 a config error found at start-up, 1 start-up failed
        otherwise or the main loop failed."""
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGTERM, self.request_stop)
        loop.add_signal_handler(signal.SIGINT, self.request_stop)
        loop.add_signal_handler(signal.SIGHUP, self.request_reload)
        try:
            # start-up may wait on devices; a SIGTERM meanwhile must not wait for it
            starting = asyncio.ensure_future(self.start())
            stop_requested = asyncio.ensure_future(self._stop.wait())
            await asyncio.wait({starting, stop_requested}, return_when=asyncio.FIRST_COMPLETED)
            stop_requested.cancel()
            if not starting.done():
                log.warning("stop requested during start-up")
                starting.cancel()
                try:
                    await starting
                except (asyncio.CancelledError, Exception):  # noqa: BLE001 - we are stopping
                    pass
                await self.stop()
                return 0
            try:
                starting.result()
            except Exception as exc:
                if isinstance(exc, ConfigError):
                    # a config mistake the preflight could not see: restarting will not help
                    log.error("config error %d: %s", exc.code, exc)
                    self.notifier.status(f"config error {exc.code}: {exc}")
                    await self.stop()
                    return 2
                if isinstance(exc, PivotdError):
                    log.error("start failed (error %d): %s", exc.code, exc)
                    self.notifier.status(f"start failed: error {exc.code}: {exc}")
                else:
                    log.exception("start failed")
                    self.notifier.status(f"start failed: {exc!r}")
                await self.stop()
                return 1
            code = 0
            try:
                await self.main_loop()
            except Exception:
                # a bug in the loop: still stop the robot and close the devices, then let
                # systemd restart the daemon (exit 1, Restart=on-failure)
                log.exception("main loop failed")
                code = 1
            started = time.monotonic()
            await self.stop()
            log.info("shutdown took %.2f s", time.monotonic() - started)
            return code
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
                loop.remove_signal_handler(sig)
            self.notifier.close()


def run_service(config_path: str | Path, overrides: Sequence[str] = (),
                job_factory: str | None = None) -> int:
    """Load the config (ConfigError: exit 2 through the CLI), set up logging, run the loop."""
    from pivotd.preflight import check_environment, config_warnings

    # Every config mistake is found here, before the first log line and before any device is
    # opened: ConfigError -> one line, exit 2 (systemd: RestartPreventExitStatus=2).
    config = load_config(config_path, overrides)
    check_environment(config)
    maker = load_job_maker(job_factory) if job_factory else None
    devices = open_devices(config)  # builds the drivers (their own keys), connects nothing
    setup_logging(config.logging.level)
    for warning in config_warnings(config):
        log.warning("config: %s", warning)
    service = Service(config, overrides, job_maker=maker, device_opener=lambda _config: devices)
    return asyncio.run(service.run())
