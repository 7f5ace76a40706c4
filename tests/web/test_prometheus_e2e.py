"""A real Prometheus server (Debian's ``prometheus``) scrapes a running daemon.

Its own temp config, storage and loopback port; stopped after. After one pivot calibration
(the fake job: TCP = (0.1 * tool, 0.01 * job, nominal z - 0.5) mm) its HTTP API must return
the calibration counter and the last TCP, with the target labels Prometheus adds.
"""

from __future__ import annotations

import json
import subprocess
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from pivotd.resources import monitoring_dir
from tests.daemon_service.daemon_proc import Daemon
from tests.web.web_support import free_port, page_url, require_binary, wait_for

RULES = monitoring_dir() / "prometheus-alerts.yaml"

pytestmark = pytest.mark.slow


def _query(base: str, promql: str) -> list[dict[str, Any]]:
    url = f"{base}/api/v1/query?" + urllib.parse.urlencode({"query": promql})
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            body = json.loads(r.read())
    except OSError:
        return []
    assert body["status"] == "success", body
    return body["data"]["result"]


def _rules(base: str) -> list[dict[str, Any]]:
    """The alerting rules once each has been evaluated (health no longer "unknown")."""
    with urllib.request.urlopen(f"{base}/api/v1/rules", timeout=5) as r:
        groups = json.loads(r.read())["data"]["groups"]
    rules = [rule for group in groups for rule in group["rules"]]
    return rules if rules and all(r["health"] != "unknown" for r in rules) else []


def _ready(base: str) -> bool:
    try:
        with urllib.request.urlopen(f"{base}/-/ready", timeout=2) as r:
            return r.status == 200
    except OSError:
        return False


def test_prometheus_scrapes_calibration_counter_and_tcp(tmp_path: Path) -> None:
    prometheus = require_binary("prometheus")
    daemon = Daemon(tmp_path, extra=["--set", "http.port=0", "--set", "cell.name=cell-a"])
    proc = None
    try:
        daemon.wait_ready(timeout=60)
        url = page_url(next(m for m in daemon.messages if "page http" in m))
        target = urllib.parse.urlparse(url).netloc
        config = tmp_path / "prometheus.yml"
        config.write_text(
            "global: {scrape_interval: 1s, evaluation_interval: 1s}\n"
            f"rule_files: ['{RULES}']\n"
            "scrape_configs:\n"
            "  - job_name: pivotd\n"
            "    scrape_interval: 1s\n"
            "    scrape_timeout: 900ms\n"
            f"    static_configs: [{{targets: ['{target}'], labels: {{cell: cell-a}}}}]\n")
        port = free_port()
        base = f"http://127.0.0.1:{port}"
        log = open(tmp_path / "prometheus.log", "wb")
        proc = subprocess.Popen(
            [prometheus, f"--config.file={config}", f"--storage.tsdb.path={tmp_path / 'tsdb'}",
             f"--web.listen-address=127.0.0.1:{port}", "--log.level=warn"],
            stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path)
        wait_for(lambda: _ready(base) or proc.poll() is not None, 60, "prometheus ready")
        assert proc.poll() is None, (tmp_path / "prometheus.log").read_text()
        # the target is up and scraped before any calibration: the robot is up
        wait_for(lambda: _query(base, 'up{job="pivotd"} == 1'), 30, "target up")
        up = wait_for(lambda: _query(base, "pivotd_robot_up"), 30, "pivotd_robot_up")
        assert up[0]["metric"]["instance"] == target and up[0]["value"][1] == "1"

        daemon.command(1, 1)  # Reset
        daemon.wait_state(4)
        daemon.command(2, 2, job=1, tool=1)  # Start pivot calibration, tool 1
        daemon.wait_state(17)  # Complete

        counter = wait_for(lambda: _query(
            base, 'pivotd_jobs_total{job_type="pivot-calibration",code="0",tool="1"}'),
            30, "the job counter")
        assert len(counter) == 1 and float(counter[0]["value"][1]) == 1.0
        assert counter[0]["metric"]["job"] == "pivotd"  # Prometheus' own label, not clobbered
        tcp = wait_for(lambda: _query(base, 'pivotd_tcp_meters{tool="1"}'), 30, "the last TCP")
        by_axis = {s["metric"]["axis"]: float(s["value"][1]) for s in tcp}
        # metres, Prometheus' base unit: 0.1 mm is 1e-4 m
        assert by_axis == pytest.approx({"x": 1e-4, "y": 1e-5, "z": -0.1205}, rel=1e-9)
        assert _query(base, '{__name__=~"pivotd_.*_created"}') == []
        assert _query(base, '{__name__=~"pivotd_.*_mm"}') == []
        gate = _query(base, "pivotd_quality_max_u95_meters")
        assert float(gate[0]["value"][1]) == pytest.approx(5e-5)
        # the shipped alerting rules load and evaluate in this Prometheus
        rules = wait_for(lambda: _rules(base), 30, "the rules evaluated")
        assert {r["name"] for r in rules} >= {"PivotdTcpChanged", "PivotdNoCalibration"}
        assert all(r["health"] == "ok" for r in rules), [(r["name"], r.get("lastError"))
                                                         for r in rules]
        duration = _query(base, 'pivotd_job_duration_seconds_count{job_type="pivot-calibration"}')
        assert float(duration[0]["value"][1]) == 1.0
        info = _query(base, "pivotd_info")
        assert info[0]["metric"]["cell"] == "cell-a" and len(info[0]["metric"]["config_hash"]) == 12
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        rc, _ = daemon.terminate()
        assert rc == 0, daemon.log()
