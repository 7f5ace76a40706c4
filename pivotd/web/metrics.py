"""Prometheus metrics of one daemon, on its own prometheus-client registry.

Names follow the Prometheus conventions: ``pivotd_`` prefix, the base unit in the name
(``_seconds``; lengths in ``_mm`` because every interface of pivotd speaks millimetres),
``_total`` for counters; labels only from small fixed sets (job name, result code, tool id,
axis, camera, request kind). The job's label is ``job_type``, not ``job``: Prometheus sets
``job`` (and ``instance``) on every scraped series itself. What is counted since the daemon
started (the counters) and what is read at scrape time (the gauges of :class:`_LiveCollector`):

=============================================  ==========================================
pivotd_calibrations_total{job_type,code,tool}      finished jobs by result code (0 = good)
pivotd_job_duration_seconds{job_type}              histogram of job durations
pivotd_job_image_pairs{job_type}                   histogram of image pairs per job
pivotd_job_robot_moves{job_type}                   histogram of robot moves per job
pivotd_tcp_mm{tool,axis}                        last good pivot calibration's TCP (flange)
pivotd_tcp_u95_mm{tool}                         its 95 % bound (only when the record has one)
pivotd_tcp_sigma_mm{tool,axis}                  its 1-sigma per axis (only when known)
pivotd_tcp_change_mm{tool}                      3-D TCP change vs the previous calibration
pivotd_tcp_change_axis_mm{tool,axis}            the same per axis (new - previous)
pivotd_last_result_timestamp_seconds{tool,job_type}  unix time of the last result
pivotd_plc_requests_total{kind}                 PLC reads / writes that reached the core
pivotd_plc_exceptions_total{code}               Modbus exception answers to PLC writes
pivotd_plc_clients                              PLC clients connected now
pivotd_robot_up                                 robot link up, no fault, no e-stop (1/0)
pivotd_camera_ok{camera}                        camera open and grabbing (1/0)
pivotd_plc_watchdog_trips_total                 PLC heartbeat watchdog trips
pivotd_plc_watchdog_tripped                     tripped now (1/0)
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

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from pivotd.web.hub import StatusHub

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
AXES = ("x", "y", "z")
DURATION_BUCKETS_S = (1, 2, 5, 10, 20, 30, 60, 120, 300, 600, 1200, 3600)
COUNT_BUCKETS = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)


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
        state = GaugeMetricFamily("pivotd_state", "PackML state (PackTags StateCurrent number)")
        state.add_metric([], float(int(hub.core.state)))
        yield state
        error = GaugeMetricFamily("pivotd_error_code", "ERROR_CODE register (0: no error)")
        error.add_metric([], float(int(hub.core.error_code)))
        yield error
        yield from self._disk()
        yield from self._tcp()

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
        tcp = GaugeMetricFamily("pivotd_tcp_mm", "TCP (flange -> pivot, flange frame) of the "
                                "last good pivot calibration, mm", labels=["tool", "axis"])
        u95 = GaugeMetricFamily("pivotd_tcp_u95_mm", "95 % bound on the 3-D TCP error of the "
                                "last good pivot calibration, mm", labels=["tool"])
        sigma = GaugeMetricFamily("pivotd_tcp_sigma_mm", "1-sigma TCP uncertainty per axis of "
                                  "the last good pivot calibration, mm", labels=["tool", "axis"])
        change = GaugeMetricFamily("pivotd_tcp_change_mm", "3-D TCP change of the last good "
                                   "pivot calibration against the one before, mm",
                                   labels=["tool"])
        change_axis = GaugeMetricFamily("pivotd_tcp_change_axis_mm", "TCP change per axis "
                                        "(last - previous good pivot calibration), mm",
                                        labels=["tool", "axis"])
        when = GaugeMetricFamily("pivotd_last_result_timestamp_seconds",
                                 "Unix time of the last result per tool and job",
                                 labels=["tool", "job_type"])
        for tool in hub.tools():
            label = str(tool)
            calibrations = hub.calibrations(tool)
            for job, t in sorted(hub.last_times(tool).items()):
                when.add_metric([label, job], t)
            if not calibrations:
                continue
            last = calibrations[-1]
            for axis, v in zip(AXES, last["tcp_mm"], strict=True):
                if v is not None:
                    tcp.add_metric([label, axis], v)
            if last["tcp_u95_mm"] is not None:
                u95.add_metric([label], last["tcp_u95_mm"])
            if last["tcp_sigma_mm"] is not None:
                for axis, v in zip(AXES, last["tcp_sigma_mm"], strict=True):
                    if v is not None:
                        sigma.add_metric([label, axis], v)
            if len(calibrations) >= 2:
                prev = calibrations[-2]["tcp_mm"]
                deltas = [None if a is None or b is None else a - b
                          for a, b in zip(last["tcp_mm"], prev, strict=True)]
                if all(d is not None for d in deltas):
                    change.add_metric([label], math.sqrt(sum(d * d for d in deltas)))
                for axis, d in zip(AXES, deltas, strict=True):
                    if d is not None:
                        change_axis.add_metric([label, axis], d)
        yield from (tcp, u95, sigma, change, change_axis, when)


class Metrics:
    """The daemon's metrics: counters fed by the hub's ``result`` events, gauges read live.

    ``generate()`` is the /metrics body (text exposition format 0.0.4).
    """

    def __init__(self, hub: StatusHub) -> None:
        self.hub = hub
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.calibrations = Counter(
            "pivotd_calibrations", "Finished jobs by job, result code (0 = good) and tool",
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
        info = Gauge("pivotd_info", "Daemon version, config hash and cell name (always 1)",
                     ["version", "config_hash", "cell"], registry=r)
        info.labels(hub.version, hub.config_hash, hub.cell).set(1)
        start = Gauge("pivotd_start_time_seconds", "Unix time the daemon started", registry=r)
        start.set(hub.started)
        r.register(_LiveCollector(hub))
        hub.add_listener(self._on_event)

    def _on_event(self, kind: str, payload: Mapping[str, Any]) -> None:
        if kind != "result":
            return
        job = payload["job"] or str(payload["job_id"])
        self.calibrations.labels(job, str(payload["code"]), str(payload["tool_id"])).inc()
        if payload["duration_s"] is not None:
            self.duration.labels(job).observe(payload["duration_s"])
        self.image_pairs.labels(job).observe(payload["image_pairs"])
        self.robot_moves.labels(job).observe(payload["robot_moves"])

    def generate(self) -> bytes:
        return generate_latest(self.registry)
