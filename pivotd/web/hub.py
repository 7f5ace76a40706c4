"""The read-only view of a running daemon that the status page, /metrics and MQTT share.

:class:`StatusHub` reads the core (PackML state, register image, the running job), the devices'
health flags, the PLC server's client count (through a hook, see :class:`PlcHooks`) and the
results history; it never writes to any of them. It is fed by three hooks of the service:
``state_changed`` (every PackML transition), ``progress`` (the core's ``on_progress``) and
``result`` (after the history append and the report folder), and a 4 Hz ticker that notices
what has no hook (device health, PLC clients, the watchdog). Listeners (SSE clients, MQTT, the
metrics) get ``(kind, payload)`` events: ``status`` (a whole snapshot, schema
``pivotd.status/1``), ``state``, ``progress`` and ``result`` (a result summary, schema
``pivotd.result/1``).

Everything runs on the daemon's event loop, so every read here is O(1) in the history (per-tool
caches); the figures are in docs/benchmarks.md (benchmarks/web_cost.py, plc_load_real.py).
"""

from __future__ import annotations

import asyncio
import logging
import re
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from pivotd.daemon.packml import State
from pivotd.plc import registers as reg
from pivotd.procedure.jobs import JOB_NAMES
from pivotd.web.errortable import error_info
from pivotd.web.executor import web_executor
from pivotd.web.imagepairs import newest_pair
from pivotd.web.plchooks import PlcHooks
from pivotd.web.results import _triple, result_summary

log = logging.getLogger("pivotd.web")

STATUS_SCHEMA = "pivotd.status/1"
#: history points kept per tool for the drift plot and /api/results
HISTORY_PER_TOOL = 2000
TICK_S = 0.25
#: during a job the live image pair shown changes at most this often (s): each new pair costs
#: an overlay drawing per view; the page needs no more (the job's last pair is always shown)
LIVE_IMAGE_MIN_S = 2.0
#: a report id is a report folder's name (pivotd.daemon.reports.report_folder_name)
REPORT_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")

Listener = Callable[[str, dict[str, Any]], None]


class StatusHub:
    """The daemon's live status for the page, the API, /metrics and MQTT (read-only).

    Args:
        core: the DaemonCore (state, register image, ``job``, ``watchdog_trips``).
        devices: :class:`pivotd.devices.Devices` (``robot_ok``, ``camera_ok``).
        history: the records of the results history, oldest first (at start-up).
        report_dir: the report folders' directory (``/api/reports/<id>``).
        plc: the PLC hooks (client count, request counters).
        cell, version, config_hash, plc_address: shown as they are.
        storage: the report retention (``status()``: report folders, free space, disk low;
            :class:`pivotd.daemon.retention.ReportRetention`), None: not shown.
    """

    def __init__(self, core: Any, devices: Any, history: Iterable[Mapping[str, Any]], *,
                 report_dir: Path, plc: PlcHooks | None = None, cell: str = "",
                 version: str = "", config_hash: str = "", plc_address: str = "",
                 watchdog_s: float | None = None, storage: Any = None) -> None:
        self.core = core
        self.devices = devices
        self.report_dir = Path(report_dir)
        self.plc = plc or PlcHooks()
        self.cell = cell
        self.version = version
        self.config_hash = config_hash
        self.plc_address = plc_address
        self.watchdog_s = watchdog_s
        #: the OPC UA server (pivotd.opcua.process.OpcuaProcess) when it runs: its stats()
        self.opcua: Any = None
        self.storage = storage
        self.started = time.time()
        self._history: dict[int, deque[dict[str, Any]]] = {}
        self._last: dict[int, dict[str, Any]] = {}
        self._last_good: dict[int, dict[str, Any]] = {}
        # per tool: the last two good pivot calibrations, the last result time per job, the
        # serialised /api/results body (so /metrics and the page cost O(1), not O(history))
        self._calibrations: dict[int, deque[dict[str, Any]]] = {}
        self._last_time: dict[int, dict[str, float]] = {}
        self._last_code: dict[int, dict[str, int]] = {}
        self._results_json: dict[int, bytes] = {}
        self._report_pairs: dict[str, dict[str, str]] = {}
        self._live: tuple[float, str, dict[str, Any]] | None = None  # (time, key, pair) shown
        self._last_report: str | None = None
        self._progress: dict[str, Any] = {}
        #: (code, message) of the last failed job: the status shows its own words beside the
        #: code's meaning while ERROR_CODE holds that code
        self._failure: tuple[int, str] | None = None
        self._listeners: list[Listener] = []
        self._signature: tuple[Any, ...] | None = None
        self._task: asyncio.Task[None] | None = None
        self.state_since = time.time()
        for record in history:  # after a restart too, each result keeps its report link
            self._remember(record, self._report_of(record))
        self._last_report = self._newest_report_folder()

    # --- listeners ----------------------------------------------------------------------
    def add_listener(self, listener: Listener) -> None:
        self._listeners.append(listener)

    def remove_listener(self, listener: Listener) -> None:
        if listener in self._listeners:
            self._listeners.remove(listener)

    def _emit(self, kind: str, payload: dict[str, Any]) -> None:
        for listener in list(self._listeners):
            try:
                listener(kind, payload)
            except Exception:  # one bad listener must not stop the others or the core
                log.exception("status listener failed on %s", kind)

    # --- hooks (called by the service / core) -------------------------------------------
    def state_changed(self, old: State, new: State) -> None:
        self.state_since = time.time()
        if new in (State.STARTING, State.RESETTING):
            self._progress = {}
        self._emit("state", {"old": old.name.capitalize(), "state": new.name.capitalize(),
                             "code": int(new), "time": self.state_since})
        self._push_status()

    def progress(self, progress: Any) -> None:
        self._progress = {
            "job": getattr(progress, "job", ""),
            "percent": int(getattr(progress, "percent", 0)),
            "pose_index": int(getattr(progress, "pose_index", 0)),
            "pose_count": int(getattr(progress, "pose_count", 0)),
            "iteration": int(getattr(progress, "iteration", 0)),
            "residual_mm": _triple(getattr(progress, "residual_mm", None)),
            "message": str(getattr(progress, "message", "")),
        }
        self._emit("progress", {"time": time.time(), **self._progress})
        self._push_status()

    def result(self, record: Mapping[str, Any], report_folder: Path | None) -> None:
        report = report_folder.name if report_folder is not None else None
        if report is not None:
            self._last_report = report
        summary = self._remember(record, report)
        code = int(record.get("code") or 0)
        self._failure = (code, str(record.get("message") or "")) if code else None
        self._emit("result", summary)
        self._push_status()

    # --- history ------------------------------------------------------------------------
    def _remember(self, record: Mapping[str, Any], report: str | None) -> dict[str, Any]:
        summary = result_summary(record, report)
        tool = summary["tool_id"]
        self._history.setdefault(tool, deque(maxlen=HISTORY_PER_TOOL)).append(summary)
        previous = self._last.get(tool)
        if previous is None or (summary["time"] or 0) >= (previous["time"] or 0):
            self._last[tool] = summary
        if summary["ok"]:
            self._last_good[tool] = summary
        if summary["job_id"] == 1 and summary["ok"] and summary["tcp_mm"] is not None:
            self._calibrations.setdefault(tool, deque(maxlen=2)).append(summary)
        if summary["time"] is not None:
            self._last_time.setdefault(tool, {})[summary["job"]] = summary["time"]
            self._last_code.setdefault(tool, {})[summary["job"]] = summary["code"]
        self._results_json.pop(tool, None)
        return summary

    def _report_of(self, record: Mapping[str, Any]) -> str | None:
        """The report folder of a history record, found by the name the report writer gives
        it (its time, job and tool: pivotd.daemon.reports.report_folder_name); None when
        there is none (reports off, deleted, or an old record without its folder)."""
        from pivotd.daemon.reports import report_folder_name

        try:
            name = report_folder_name(float(record.get("time") or 0),
                                      str(record.get("job", "job")),
                                      int(record.get("tool_id") or 0))
        except (TypeError, ValueError):
            return None
        return name if (self.report_dir / name).is_dir() else None

    def tools(self) -> list[int]:
        known = set(self._history) | set(getattr(self.core, "tool_ids", ()))
        return sorted(t for t in known if t)

    def results(self, tool: int) -> list[dict[str, Any]]:
        """Every kept summary of ``tool``, oldest first."""
        return list(self._history.get(tool, ()))

    def last_result(self, tool: int) -> dict[str, Any] | None:
        return self._last.get(tool)

    def last_good(self, tool: int) -> dict[str, Any] | None:
        return self._last_good.get(tool)

    def calibrations(self, tool: int) -> list[dict[str, Any]]:
        """The tool's last two successful pivot calibrations (job 1, code 0) with a TCP,
        oldest first (what the TCP and TCP-change metrics need)."""
        return list(self._calibrations.get(tool, ()))

    def last_times(self, tool: int) -> dict[str, float]:
        """{job name: unix time of the tool's last result of that job}."""
        return dict(self._last_time.get(tool, {}))

    def last_codes(self, tool: int) -> dict[str, int]:
        """{job name: result code of the tool's last result of that job} (0: good)."""
        return dict(self._last_code.get(tool, {}))

    def results_json(self, tool: int) -> bytes:
        """/api/results' entry for ``tool``, serialised once per new result of the tool
        (2000 records take milliseconds to serialise: not on every page load)."""
        body = self._results_json.get(tool)
        if body is None:
            body = self._serialise(self._results_doc(tool))
            self._results_json[tool] = body
        return body

    async def results_json_async(self, tool: int) -> bytes:
        """:meth:`results_json` with the serialisation in a worker thread (the loop only
        copies the list; the summaries are never changed once made)."""
        body = self._results_json.get(tool)
        if body is None:
            doc = self._results_doc(tool)
            body = await asyncio.get_running_loop().run_in_executor(
                web_executor(), self._serialise, doc)
            if self._results_doc_version(tool) == doc["_version"]:
                self._results_json[tool] = body
        return body

    def _results_doc(self, tool: int) -> dict[str, Any]:
        return {"tool_id": tool, "last": self._last.get(tool),
                "last_good": self._last_good.get(tool),
                "results": list(self._history.get(tool, ())),
                "_version": self._results_doc_version(tool)}

    def _results_doc_version(self, tool: int) -> int:
        history = self._history.get(tool)
        return 0 if not history else id(history[-1])

    @staticmethod
    def _serialise(doc: dict[str, Any]) -> bytes:
        import json

        doc = {k: v for k, v in doc.items() if k != "_version"}
        return json.dumps(doc, allow_nan=False, separators=(",", ":")).encode()

    # --- images ----------------------------------------------------------------------------
    def _newest_report_folder(self) -> str | None:
        try:
            folders = [p for p in self.report_dir.iterdir() if p.is_dir()]
        except OSError:
            return None
        if not folders:
            return None
        return max(folders, key=lambda p: (p.stat().st_mtime, p.name)).name

    def live_images(self) -> tuple[str, dict[str, Any]] | None:
        """The running (or last) job's newest image pair: (key, {"x": image, "y": image}),
        the images as the job keeps them (OverlayImage or arrays); None without images.
        While the job runs, a newer pair replaces the one shown after LIVE_IMAGE_MIN_S."""
        job = getattr(self.core, "job", None)
        images = getattr(job, "report_images", None)
        if not images:
            return None
        names = list(images)
        chosen = newest_pair(names)
        if chosen is None:
            return None
        stem, x_name, y_name = chosen
        key = f"job{id(job):x}-{len(names)}-{stem}"
        newest = key, {"x": images[x_name], "y": images[y_name], "name": stem}
        now = time.monotonic()
        running = State(self.core.state) in (State.EXECUTE, State.HOLDING, State.UNHOLDING)
        shown = self._live
        if (shown is not None and running and shown[1].startswith(f"job{id(job):x}-")
                and newest[0] != shown[1] and now - shown[0] < LIVE_IMAGE_MIN_S):
            return shown[1], shown[2]
        if shown is None or newest[0] != shown[1]:
            self._live = (now, newest[0], newest[1])
        return newest

    def report_images(self, report: str) -> dict[str, str]:
        """{"x": file, "y": file} of a report folder's newest pair (by file name order);
        remembered per report (a finished report folder does not change)."""
        cached = self._report_pairs.get(report)
        if cached is not None:
            return cached
        folder = self.report_path(report)
        if folder is None:
            return {}
        pair: dict[str, str] = {}
        stems = sorted(p.name[:-4] for p in folder.glob("*.png"))
        chosen = newest_pair(stems)
        if chosen is not None:
            pair = {"x": chosen[1] + ".png", "y": chosen[2] + ".png", "name": chosen[0]}
        self._report_pairs = {report: pair}
        return pair

    def report_path(self, report: str) -> Path | None:
        """The folder of report ``report``, or None (unknown, or not a plain folder name:
        path traversal is impossible because only a single safe name is ever joined)."""
        if not isinstance(report, str) or not REPORT_ID.fullmatch(report) or ".." in report:
            return None
        base = self.report_dir.resolve()
        folder = (base / report).resolve()
        if folder.parent != base or not folder.is_dir():
            return None
        return folder

    def image_info(self) -> dict[str, Any] | None:
        live = self.live_images()
        if live is not None:
            key, pair = live
            running = State(self.core.state) in (State.EXECUTE, State.COMPLETING,
                                                  State.HOLDING, State.HELD, State.UNHOLDING)
            return {"source": "job", "key": key, "name": pair["name"], "running": running,
                    "x": f"/api/image/x.png?key={key}", "y": f"/api/image/y.png?key={key}"}
        if self._last_report:
            files = self.report_images(self._last_report)
            if files:
                base = f"/api/reports/{self._last_report}/files/"
                return {"source": "report", "key": f"report-{self._last_report}",
                        "name": files["name"], "report": self._last_report,
                        "x": base + files["x"], "y": base + files["y"]}
        return None

    # --- snapshot ---------------------------------------------------------------------------
    def health(self) -> dict[str, Any]:
        devices = self.devices
        camera_ok = dict(getattr(devices, "camera_ok", {}) or {})
        try:
            clients = self.plc.client_count()
        except Exception:
            clients = None
        return {
            "robot": bool(getattr(devices, "robot_ok", False)),
            "camera_x": bool(camera_ok.get("x", False)),
            "camera_y": bool(camera_ok.get("y", False)),
            "plc_clients": clients,
            "watchdog": {
                "enabled": self.watchdog_s is not None,
                "timeout_s": self.watchdog_s,
                "tripped": bool(getattr(self.core, "watchdog_tripped", False)),
                "trips": int(getattr(self.core, "watchdog_trips", 0)),
            },
        }

    def disk(self) -> dict[str, Any] | None:
        """The report folders and the free space (pivotd.daemon.retention's ``status()``:
        ``reports``, ``reports_bytes``, ``free_bytes``, ``min_free_bytes``, ``disk_low``,
        ``keep``, ``deleted_total``, ...); None without retention."""
        if self.storage is None:
            return None
        try:
            return dict(self.storage.status())
        except Exception:
            log.exception("disk status failed")
            return None

    def snapshot(self) -> dict[str, Any]:
        """The whole status (schema ``pivotd.status/1``): what /api/status returns and what
        every SSE ``status`` event carries."""
        core = self.core
        image = core.image
        state = State(core.state)
        error = int(core.error_code)
        active = state in (State.STARTING, State.EXECUTE, State.COMPLETING, State.HOLDING,
                           State.HELD, State.UNHOLDING)
        job_id = image[reg.ACTIVE_JOB]
        return {
            "schema": STATUS_SCHEMA,
            "cell": self.cell,
            "version": self.version,
            "config_hash": self.config_hash,
            "time": time.time(),
            "started": self.started,
            "simulated": bool(getattr(core, "simulated", False)),
            "state": {"code": int(state), "name": state.name.capitalize(),
                      "since": self.state_since},
            "error": {"code": error, **(error_info(error) if error else
                                         {"name": "", "meaning": "no error"}),
                      "message": self.failure_message(error)},
            "job": {
                "active": active,
                "job_id": job_id,
                "job": JOB_NAMES.get(job_id, ""),
                "tool_id": image[reg.ACTIVE_TOOL],
                "progress_percent": image[reg.PROGRESS],
                "pose_index": image[reg.POSE_INDEX],
                "pose_count": self._progress.get("pose_count"),
                "iteration": self._progress.get("iteration"),
                "residual_mm": self._progress.get("residual_mm"),
                "message": self._progress.get("message", ""),
            },
            "health": self.health(),
            "disk": self.disk(),
            "plc": {"address": self.plc_address},
            "opcua": self.opcua_status(),
            "image": self.image_info(),
            "tools": [
                {"tool_id": t, "last": self._last.get(t), "last_good": self._last_good.get(t)}
                for t in self.tools()
            ],
        }

    def failure_message(self, code: int) -> str:
        """The failed job's own message while ERROR_CODE is its ``code`` ("" otherwise, e.g.
        a watchdog trip or a rejected command, which have no job message)."""
        if code and self._failure is not None and self._failure[0] == code:
            return self._failure[1]
        return ""

    def opcua_status(self) -> dict[str, Any] | None:
        """The OPC UA server's URL, sessions and calls (None: not configured; ``running``
        false and ``url`` None while its process is being started again)."""
        server = self.opcua
        if server is None:
            return None
        try:
            stats = server.stats()
            running = server.running
            url = server.url if running else None
        except Exception:  # stopping
            return None
        calls = stats["calls"]
        return {"url": url, "running": running, "restarts": stats["restarts"],
                "sessions": stats["sessions"],
                "calls": sum(calls.values()),
                "refused_calls": sum(n for k, n in calls.items() if not k.endswith(" Good")),
                "refused_logins": stats["refused_logins"], "limits": stats["refused"]}

    def _signature_now(self) -> tuple[Any, ...]:
        core = self.core
        health = self.health()
        info = self.image_info()
        return (int(core.state), int(core.error_code), core.image[reg.PROGRESS],
                core.image[reg.POSE_INDEX], health["robot"], health["camera_x"],
                health["camera_y"], health["plc_clients"], health["watchdog"]["tripped"],
                info["key"] if info else None,
                self.opcua.sessions if self.opcua is not None else None,
                bool(getattr(self.storage, "disk_low", False)))

    def _push_status(self) -> None:
        self._signature = self._signature_now()
        if self._listeners:
            self._emit("status", self.snapshot())

    # --- ticker -----------------------------------------------------------------------------
    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._tick(), name="status-hub")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None

    async def _tick(self) -> None:
        while True:
            await asyncio.sleep(TICK_S)
            try:
                if self._signature_now() != self._signature:
                    self._push_status()
            except Exception:
                log.exception("status tick failed")
