"""Prometheus metrics of one daemon, on its own prometheus-client registry.

Names follow the Prometheus conventions: ``pivotd_`` prefix, values in base units with the unit
in the name (``_seconds``, ``_meters``: a TCP of -120.62 mm is -0.12062; multiply by 1e3 for
mm, 1e6 for um in a dashboard), ``_total`` for counters, no ``_created`` series; labels only
from small fixed sets (job name, result code, tool id, axis, camera, request kind). The job's
label is ``job_type``, not ``job``: Prometheus sets ``job`` (and ``instance``) on every scraped
series itself. What is counted since the daemon
started (the counters) and what is read at scrape time (the gauges of :class:`_LiveCollector`):

=============================================  ==========================================
pivotd_jobs_total{job_type,code,tool}           finished jobs by result code (0 = good)
pivotd_job_duration_seconds{job_type}              histogram of job durations
pivotd_job_image_pairs{job_type}                   histogram of image pairs per job
pivotd_job_robot_moves{job_type}                   histogram of robot moves per job
pivotd_job_phase_seconds{job_type,phase}           histogram of each job's time per phase:
                                                   moving, settling, grabbing, computing,
                                                   waiting (for computing), other
pivotd_tip_window_views_total{job_type,result}     views located: windowed, fallback (the
                                                   window's result refused, the full frame
                                                   processed), full_frame (no window)
pivotd_tcp_meters{tool,axis}                    last good pivot calibration's TCP (flange)
pivotd_tcp_u95_meters{tool}                     its 95 % bound (only when the record has one)
pivotd_tcp_sigma_meters{tool,axis}              its 1-sigma per axis (only when known)
pivotd_tcp_change_meters{tool}                  3-D TCP change vs the previous calibration
pivotd_tcp_change_axis_meters{tool,axis}        the same per axis (new - previous)
pivotd_tool_health{tool,figure}                 last health figures (tip_radius_meters,
                                                roundness_meters, ball_offset_meters,
                                                stem_angle_degrees)
pivotd_tool_health_u95{tool,figure}             their 95 % bounds
pivotd_tool_out_of_spec{tool}                   1: beyond a tool-table limit (code 420)
pivotd_last_result_timestamp_seconds{tool,job_type}  unix time of the last result
pivotd_last_result_code{tool,job_type}          its result code (0 = good)
pivotd_last_good_calibration_timestamp_seconds{tool}  unix time of the last good calibration
pivotd_quality_max_u95_meters                   the quality gate (calibration.quality.max_u95_mm)
pivotd_plc_requests_total{kind}                 PLC reads / writes that reached the core
pivotd_plc_exceptions_total{code}               Modbus exception answers to PLC writes
pivotd_plc_clients                              PLC clients connected now
pivotd_plc_connections_total                    PLC connections accepted since start
pivotd_robot_up                                 robot link up, no fault, no e-stop (1/0)
pivotd_camera_ok{camera}                        camera open and grabbing (1/0)
pivotd_plc_watchdog_trips_total                 PLC heartbeat watchdog trips
pivotd_plc_watchdog_tripped                     tripped now (1/0)
pivotd_opcua_up                                 OPC UA server process listening (1/0)
pivotd_opcua_restarts_total                     OPC UA server process started again after dying
pivotd_opcua_sessions                           OPC UA sessions open now (when the server runs)
pivotd_opcua_calls_total{method,status}         OPC UA method calls and writes by status name
pivotd_opcua_refused_total{what}                sessions/subscriptions/monitored items at a
                                                limit, and refused logins
pivotd_state                                    PackML state number (PackTags)
pivotd_error_code                               ERROR_CODE register
pivotd_info{version,config_hash,cell}           1
pivotd_start_time_seconds                       unix time the daemon started
pivotd_disk_free_bytes                          free space, the smaller of report/state volume
pivotd_disk_low                                 free space below reports.min_free_mb (1/0)
pivotd_reports                                  report folders kept
pivotd_reports_bytes                            their size
pivotd_reports_deleted_total                    report folders deleted by retention
=============================================  ==========================================
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from typing import Any

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    disable_created_metrics,
    generate_latest,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from pivotd.web.hub import StatusHub

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
AXES = ("x", "y", "z")
DURATION_BUCKETS_S = (1, 2, 5, 10, 20, 30, 60, 120, 300, 600, 1200, 3600)
COUNT_BUCKETS = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)
#: mm (every interface of pivotd) -> m (Prometheus' base unit)
M_PER_MM = 1e-3


def _m(value_mm: float) -> float:
    return value_mm * M_PER_MM
PHASE_BUCKETS_S = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 60, 300)
#: the phases of a job's time split (JobResult.details["phase_s"])
PHASES = ("moving", "settling", "grabbing", "computing", "waiting", "other")


class _LiveCollector(Collector):
    """Gauges read from the hub at scrape time (no stale copies to keep up to date)."""

    def __init__(self, hub: StatusHub) -> None:
        self.hub = hub

    def collect(self) -> Iterator[Metric]:
        hub = self.hub
        health = hub.health()
        up = GaugeMetricFamily("pivotd_robot_up", "Robot link up, no fault, no e-stop (1/0)")
        up.add_metric([], 1.0 if health["robot"] else 0.0)
        yield up
        cam = GaugeMetricFamily("pivotd_camera_ok", "Camera open and its last grab ok (1/0)",
                                labels=["camera"])
        cam.add_metric(["x"], 1.0 if health["camera_x"] else 0.0)
        cam.add_metric(["y"], 1.0 if health["camera_y"] else 0.0)
        yield cam
        if health["plc_clients"] is not None:
            clients = GaugeMetricFamily("pivotd_plc_clients", "PLC (Modbus) clients connected")
            clients.add_metric([], float(health["plc_clients"]))
            yield clients
        requests = CounterMetricFamily("pivotd_plc_requests", "PLC requests that reached the "
                                       "core, by kind", labels=["kind"])
        for kind, n in sorted(hub.plc.requests.items()):
            requests.add_metric([kind], float(n))
        yield requests
        exceptions = CounterMetricFamily("pivotd_plc_exceptions", "Modbus exception answers "
                                         "to PLC requests, by exception code", labels=["code"])
        for code, n in sorted(hub.plc.exceptions.items()):
            exceptions.add_metric([f"{code:02d}"], float(n))
        yield exceptions
        conns = CounterMetricFamily("pivotd_plc_connections", "PLC connections accepted")
        conns.add_metric([], float(hub.plc.connections_total))
        yield conns
        trips = CounterMetricFamily("pivotd_plc_watchdog_trips",
                                    "PLC heartbeat watchdog trips since start")
        trips.add_metric([], float(health["watchdog"]["trips"]))
        yield trips
        tripped = GaugeMetricFamily("pivotd_plc_watchdog_tripped",
                                    "PLC heartbeat watchdog tripped now (1/0)")
        tripped.add_metric([], 1.0 if health["watchdog"]["tripped"] else 0.0)
        yield tripped
        yield from self._opcua()
        state = GaugeMetricFamily("pivotd_state", "PackML state (PackTags StateCurrent number)")
        state.add_metric([], float(int(hub.core.state)))
        yield state
        error = GaugeMetricFamily("pivotd_error_code", "ERROR_CODE register (0: no error)")
        error.add_metric([], float(int(hub.core.error_code)))
        yield error
        yield from self._disk()
        yield from self._tcp()

    def _opcua(self) -> Iterator[Metric]:
        server = self.hub.opcua
        if server is None:
            return
        stats = server.stats()
        up = GaugeMetricFamily("pivotd_opcua_up", "OPC UA server process listening (1/0)")
        up.add_metric([], 1.0 if server.running else 0.0)
        yield up
        restarts = CounterMetricFamily("pivotd_opcua_restarts", "OPC UA server process started "
                                       "again after dying")
        restarts.add_metric([], float(stats["restarts"]))
        yield restarts
        sessions = GaugeMetricFamily("pivotd_opcua_sessions", "OPC UA sessions open now")
        sessions.add_metric([], float(stats["sessions"]))
        yield sessions
        calls = CounterMetricFamily("pivotd_opcua_calls", "OPC UA method calls and writes, by "
                                    "method and status", labels=["method", "status"])
        for key, n in sorted(stats["calls"].items()):
            method, _, status = key.rpartition(" ")
            calls.add_metric([method, status], float(n))
        yield calls
        refused = CounterMetricFamily("pivotd_opcua_refused", "OPC UA sessions, subscriptions "
                                      "and monitored items refused at a limit, and refused "
                                      "logins", labels=["what"])
        for what, n in sorted(stats["refused"].items()):
            refused.add_metric([what], float(n))
        refused.add_metric(["logins"], float(stats["refused_logins"]))
        yield refused

    def _disk(self) -> Iterator[Metric]:
        disk = self.hub.disk()
        if disk is None:
            return
        if disk["free_bytes"] is not None:
            free = GaugeMetricFamily("pivotd_disk_free_bytes", "Free space on the report/state "
                                     "volume (the smaller of the two), bytes")
            free.add_metric([], float(disk["free_bytes"]))
            yield free
        low = GaugeMetricFamily("pivotd_disk_low", "Free space below reports.min_free_mb "
                                "even after pruning old reports (1/0)")
        low.add_metric([], 1.0 if disk["disk_low"] else 0.0)
        yield low
        count = GaugeMetricFamily("pivotd_reports", "Report folders kept")
        count.add_metric([], float(disk["reports"]))
        yield count
        size = GaugeMetricFamily("pivotd_reports_bytes", "Size of the report folders, bytes")
        size.add_metric([], float(disk["reports_bytes"]))
        yield size
        deleted = CounterMetricFamily("pivotd_reports_deleted", "Report folders deleted by "
                                      "retention since start")
        deleted.add_metric([], float(disk["deleted_total"]))
        yield deleted

    def _tcp(self) -> Iterator[Metric]:
        hub = self.hub
        tcp = GaugeMetricFamily("pivotd_tcp_meters", "TCP (flange -> pivot, flange frame) of "
                                "the last good pivot calibration, m", labels=["tool", "axis"])
        u95 = GaugeMetricFamily("pivotd_tcp_u95_meters", "95 % bound on the 3-D TCP error of "
                                "the last good pivot calibration, m", labels=["tool"])
        sigma = GaugeMetricFamily("pivotd_tcp_sigma_meters", "1-sigma TCP uncertainty per axis "
                                  "of the last good pivot calibration, m",
                                  labels=["tool", "axis"])
        change = GaugeMetricFamily("pivotd_tcp_change_meters", "3-D TCP change of the last good "
                                   "pivot calibration against the one before, m",
                                   labels=["tool"])
        change_axis = GaugeMetricFamily("pivotd_tcp_change_axis_meters", "TCP change per axis "
                                        "(last - previous good pivot calibration), m",
                                        labels=["tool", "axis"])
        when = GaugeMetricFamily("pivotd_last_result_timestamp_seconds",
                                 "Unix time of the last result per tool and job",
                                 labels=["tool", "job_type"])
        code = GaugeMetricFamily("pivotd_last_result_code", "Result code of the last result "
                                 "per tool and job (0 = good)", labels=["tool", "job_type"])
        good_when = GaugeMetricFamily("pivotd_last_good_calibration_timestamp_seconds",
                                      "Unix time of the last good pivot calibration per tool",
                                      labels=["tool"])
        for tool in hub.tools():
            label = str(tool)
            calibrations = hub.calibrations(tool)
            for job, t in sorted(hub.last_times(tool).items()):
                when.add_metric([label, job], t)
            for job, c in sorted(hub.last_codes(tool).items()):
                code.add_metric([label, job], float(c))
            if not calibrations:
                continue
            last = calibrations[-1]
            if last["time"] is not None:
                good_when.add_metric([label], last["time"])
            for axis, v in zip(AXES, last["tcp_mm"], strict=True):
                if v is not None:
                    tcp.add_metric([label, axis], _m(v))
            if last["tcp_u95_mm"] is not None:
                u95.add_metric([label], _m(last["tcp_u95_mm"]))
            if last["tcp_sigma_mm"] is not None:
                for axis, v in zip(AXES, last["tcp_sigma_mm"], strict=True):
                    if v is not None:
                        sigma.add_metric([label, axis], _m(v))
            if len(calibrations) >= 2:
                prev = calibrations[-2]["tcp_mm"]
                deltas = [None if a is None or b is None else a - b
                          for a, b in zip(last["tcp_mm"], prev, strict=True)]
                if all(d is not None for d in deltas):
                    change.add_metric([label], _m(math.sqrt(sum(d * d for d in deltas))))
                for axis, d in zip(AXES, deltas, strict=True):
                    if d is not None:
                        change_axis.add_metric([label, axis], _m(d))
        yield from (tcp, u95, sigma, change, change_axis, when, code, good_when)
        yield from self._health()

    def _health(self) -> Iterator[Metric]:
        """The newest result with tool-health figures per tool (lengths in metres,
        Prometheus' base unit; the stem angle in degrees)."""
        value = GaugeMetricFamily("pivotd_tool_health", "tool-health figures of the newest "
                                  "result that has them (m, deg)", labels=["tool", "figure"])
        bound = GaugeMetricFamily("pivotd_tool_health_u95", "their 95 % bounds (m, deg)",
                                  labels=["tool", "figure"])
        out = GaugeMetricFamily("pivotd_tool_out_of_spec", "1 when the tool's newest health "
                                "figures are beyond a tool-table limit (code 420)",
                                labels=["tool"])
        for tool in self.hub.tools():
            newest = next((r for r in reversed(self.hub.results(tool)) if r.get("health")),
                          None)
            if newest is None:
                continue
            h = newest["health"]
            label = str(tool)
            for name, key, scale in HEALTH_METRICS:
                if h.get(key) is not None:
                    value.add_metric([label, name], h[key] * scale)
                u = h.get(key.replace("_um", "_u95_um").replace("_deg", "_u95_deg"))
                if u is not None:
                    bound.add_metric([label, name], u * scale)
            out.add_metric([label], 1.0 if h.get("in_spec") is False else 0.0)
        yield from (value, bound, out)


#: (metric figure label, health summary key, scale to m / deg)
HEALTH_METRICS = (("tip_radius_meters", "tip_radius_um", 1e-6),
                  ("roundness_meters", "out_of_roundness_um", 1e-6),
                  ("ball_offset_meters", "ball_offset_um", 1e-6),
                  ("stem_angle_degrees", "stem_angle_deg", 1.0))


class Metrics:
    """The daemon's metrics: counters fed by the hub's ``result`` events, gauges read live.

    ``generate()`` is the /metrics body (text exposition format 0.0.4).
    """

    def __init__(self, hub: StatusHub, max_u95_mm: float | None = None) -> None:
        self.hub = hub
        # a counter's _created series doubles the series count and no rule here uses it
        disable_created_metrics()
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.jobs = Counter(
            "pivotd_jobs", "Finished jobs (every kind) by job, result code (0 = good) and tool",
            ["job_type", "code", "tool"], registry=r)
        self.duration = Histogram(
            "pivotd_job_duration_seconds", "Job duration (Start to result), s", ["job_type"],
            buckets=DURATION_BUCKETS_S, registry=r)
        self.image_pairs = Histogram(
            "pivotd_job_image_pairs", "Image pairs grabbed per job", ["job_type"],
            buckets=COUNT_BUCKETS, registry=r)
        self.robot_moves = Histogram(
            "pivotd_job_robot_moves", "Robot moves sent per job", ["job_type"],
            buckets=COUNT_BUCKETS, registry=r)
        self.phase = Histogram(
            "pivotd_job_phase_seconds", "Job time per phase (moving, settling, grabbing, "
            "computing, waiting for computing, other), s", ["job_type", "phase"],
            buckets=PHASE_BUCKETS_S, registry=r)
        self.window_views = Counter(
            "pivotd_tip_window_views", "Views located per way: windowed, fallback (the "
            "window's result refused: the full frame processed), full_frame (no window)",
            ["job_type", "result"], registry=r)
        info = Gauge("pivotd_info", "Daemon version, config hash and cell name (always 1)",
                     ["version", "config_hash", "cell"], registry=r)
        info.labels(hub.version, hub.config_hash, hub.cell).set(1)
        start = Gauge("pivotd_start_time_seconds", "Unix time the daemon started", registry=r)
        start.set(hub.started)
        if max_u95_mm is not None:  # what an alert compares the u95 with
            gate = Gauge("pivotd_quality_max_u95_meters", "Quality gate on the 95 % bound of "
                         "the TCP error (calibration.quality.max_u95_mm), m", registry=r)
            gate.set(_m(max_u95_mm))
        r.register(_LiveCollector(hub))
        hub.add_listener(self._on_event)

    def _on_event(self, kind: str, payload: Mapping[str, Any]) -> None:
        if kind != "result":
            return
        job = payload["job"] or str(payload["job_id"])
        self.jobs.labels(job, str(payload["code"]), str(payload["tool_id"])).inc()
        if payload["duration_s"] is not None:
            self.duration.labels(job).observe(payload["duration_s"])
        self.image_pairs.labels(job).observe(payload["image_pairs"])
        self.robot_moves.labels(job).observe(payload["robot_moves"])
        phases = payload.get("phase_s")
        if isinstance(phases, Mapping):
            for phase in PHASES:
                seconds = phases.get(phase)
                if isinstance(seconds, (int, float)) and math.isfinite(seconds):
                    self.phase.labels(job, phase).observe(float(seconds))
        windows = payload.get("tip_window")
        if isinstance(windows, Mapping):
            for result, key in (("windowed", "windowed"), ("fallback", "fallbacks"),
                                ("full_frame", "full_frame")):
                count = windows.get(key)
                if isinstance(count, int) and count > 0:
                    self.window_views.labels(job, result).inc(count)

    def generate(self) -> bytes:
        return generate_latest(self.registry)
