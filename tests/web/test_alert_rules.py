"""The shipped fleet monitoring files (config/monitoring, package data pivotd.defaults):
Prometheus alerting rules proven by ``promtool test rules`` (Debian's prometheus package), a
provisioning-ready Grafana dashboard, and every metric either names is one pivotd exports."""

from __future__ import annotations

import json
import re
import subprocess
import tomllib
from pathlib import Path

import yaml

from pivotd.resources import monitoring_dir
from pivotd.web.hub import StatusHub
from pivotd.web.metrics import Metrics
from pivotd.web.plchooks import PlcHooks
from tests.web.web_support import REPO, StubCore, StubDevices, record, require_binary

RULES = monitoring_dir() / "prometheus-alerts.yaml"
DASHBOARD = monitoring_dir() / "grafana-dashboard.json"
RULE_TESTS = Path(__file__).resolve().parent / "promtool" / "prometheus-alerts-test.yaml"
#: alerts the fleet needs (the issue's list): failures, TCP change, u95 against the gate, PLC
#: watchdog, robot and cameras, no calibration for a day, the daemon itself
ALERTS = {"PivotdDown", "PivotdJobFailed", "PivotdRepeatedFailures", "PivotdTcpChanged",
          "PivotdU95OverGate", "PivotdU95NearGate", "PivotdPlcWatchdogTripped",
          "PivotdRobotDown", "PivotdCameraDown", "PivotdNoCalibration"}


def test_promtool_checks_and_tests_the_rules() -> None:
    promtool = require_binary("promtool")
    check = subprocess.run([promtool, "check", "rules", str(RULES)], capture_output=True,
                           text=True, timeout=60)
    assert check.returncode == 0, check.stdout + check.stderr
    assert f"SUCCESS: {len(ALERTS)} rules found" in check.stdout
    tested = subprocess.run([promtool, "test", "rules", str(RULE_TESTS)], capture_output=True,
                            text=True, timeout=120, cwd=RULE_TESTS.parent)
    assert tested.returncode == 0, tested.stdout + tested.stderr
    # every alert has a firing case in the unit tests
    cases = yaml.safe_load(RULE_TESTS.read_text())["tests"]
    fired = {t["alertname"] for group in cases for t in group["alert_rule_test"]
             if t["exp_alerts"]}
    assert fired == ALERTS
    # the test file loads the shipped rules, not a copy
    assert (RULE_TESTS.parent / yaml.safe_load(RULE_TESTS.read_text())["rule_files"][0]
            ).resolve() == RULES.resolve()


def _exported_names(tmp_path: Path) -> set[str]:
    """Every series name pivotd's /metrics has after two calibrations and a verify."""
    reports = tmp_path / "reports"
    reports.mkdir()
    history = [record(1, 1, 0, [0.2, -0.1, -120.5], 1_797_000_000, tcp_u95_mm=0.008,
                      tcp_sigma_mm=[0.001, 0.002, 0.003]),
               record(1, 1, 0, [0.201, -0.1, -120.5], 1_797_000_100, tcp_u95_mm=0.008,
                      tcp_sigma_mm=[0.001, 0.002, 0.003])]
    hub = StatusHub(StubCore(), StubDevices(), history, report_dir=reports,
                    plc=PlcHooks(client_count=lambda: 1), cell="c")
    metrics = Metrics(hub, max_u95_mm=0.05)
    hub.result(record(1, 2, 404, None, 1_797_000_200), None)
    text = metrics.generate().decode()
    return {line.split("{")[0].split(" ")[0] for line in text.splitlines()
            if line and not line.startswith("#")}


def _names_in(expr: str) -> set[str]:
    return set(re.findall(r"\bpivotd_[a-z0-9_]+", expr))


def test_rules_and_dashboard_use_only_exported_metrics(tmp_path: Path) -> None:
    exported = _exported_names(tmp_path)
    rules = yaml.safe_load(RULES.read_text())["groups"][0]["rules"]
    assert {r["alert"] for r in rules} == ALERTS
    used = set().union(*(_names_in(r["expr"]) for r in rules))
    dashboard = json.loads(DASHBOARD.read_text())
    exprs = [t["expr"] for p in dashboard["panels"] for t in p["targets"]]
    exprs += [v["definition"] for v in dashboard["templating"]["list"] if "definition" in v]
    used |= set().union(*(_names_in(e) for e in exprs))
    assert used <= exported, sorted(used - exported)
    assert not any(name.endswith("_mm") for name in used)  # base units: metres


def test_the_dashboard_is_provisioning_ready() -> None:
    """One JSON model (no import-only __inputs), a fixed uid, the data source chosen by a
    variable (no uid of someone's Grafana baked in), every panel placed and unique."""
    dashboard = json.loads(DASHBOARD.read_text())
    assert dashboard["uid"] == "pivotd-fleet" and "__inputs" not in dashboard
    assert "id" not in dashboard
    variables = {v["name"]: v for v in dashboard["templating"]["list"]}
    assert variables["datasource"]["type"] == "datasource"
    assert variables["datasource"]["query"] == "prometheus"
    assert {"cell", "tool"} <= set(variables)
    ids = [p["id"] for p in dashboard["panels"]]
    assert len(ids) == len(set(ids)) >= 10
    for panel in dashboard["panels"]:
        assert panel["datasource"] == {"type": "prometheus", "uid": "${datasource}"}, panel
        assert {"x", "y", "w", "h"} <= set(panel["gridPos"])
        assert panel["gridPos"]["x"] + panel["gridPos"]["w"] <= 24
        for target in panel["targets"]:
            assert target["datasource"]["uid"] == "${datasource}"
    titles = " ".join(p["title"] for p in dashboard["panels"])
    for needed in ("State", "TCP", "u95", "Jobs", "PLC", "Devices"):
        assert needed in titles
    provisioning = yaml.safe_load((monitoring_dir() / "grafana-provisioning.yaml").read_text())
    assert provisioning["apiVersion"] == 1 and provisioning["providers"][0]["type"] == "file"


def test_the_monitoring_files_are_package_data() -> None:
    setuptools = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "monitoring/*" in setuptools["package-data"]["pivotd.defaults"]
    assert {p.name for p in monitoring_dir().iterdir()} >= {
        "prometheus-alerts.yaml", "grafana-dashboard.json", "grafana-provisioning.yaml"}
