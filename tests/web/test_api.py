"""The status page's HTTP side in process: JSON API, path-traversal safety, read-only, allow
list, SSE, and /metrics values and names (own registry)."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path
from typing import Any

import pytest
from aiohttp import ClientSession
from prometheus_client.parser import text_string_to_metric_families

from pivotd.daemon.packml import State
from pivotd.web.hub import StatusHub
from pivotd.web.metrics import Metrics
from pivotd.web.plchooks import PlcHooks
from pivotd.web.server import StatusServer
from tests.web.web_support import StubCore, StubDevices, record

T0 = 1_800_000_000.0


def _hub(tmp_path: Path, history: list[dict[str, Any]] | None = None) -> StatusHub:
    reports = tmp_path / "reports"
    reports.mkdir(exist_ok=True)
    hooks = PlcHooks(client_count=lambda: 3)
    return StatusHub(StubCore(), StubDevices(), history or [], report_dir=reports, plc=hooks,
                     cell="cell-7", version="9.9", config_hash="abc123", plc_address="x:1")


def _serve(hub: StatusHub, scenario: Any, **kwargs: Any) -> Any:
    async def main() -> Any:
        server = StatusServer(hub, Metrics(hub), host="127.0.0.1", port=0, **kwargs)
        await server.start()
        try:
            async with ClientSession() as session:
                return await scenario(session, f"http://127.0.0.1:{server.port}")
        finally:
            await server.stop()

    return asyncio.run(main())


def _history() -> list[dict[str, Any]]:
    return [
        record(1, 1, 0, [0.2, -0.1, -120.5], T0, tcp_sigma_mm=[0.001, 0.002, 0.003],
               tcp_u95_mm=0.008),
        record(1, 2, 0, [0.2004, -0.1, -120.5], T0 + 100,
               details={"max_offset_mm": 0.0012}),
        record(1, 1, 0, [0.203, -0.096, -120.512], T0 + 200, tcp_sigma_mm=None,
               tcp_u95_mm=None),
        record(1, 2, 404, None, T0 + 300,
               details={"max_offset_mm": 0.09, "measured_tcp_mm": [0.29, -0.1, -120.5]}),
        record(2, 1, 402, None, T0 + 50),
    ]


def test_status_results_and_read_only(tmp_path: Path) -> None:
    hub = _hub(tmp_path, _history())
    hub.core.state = State.EXECUTE
    hub.core.error_code = 404

    async def scenario(s: ClientSession, base: str) -> None:
        async with s.get(base + "/api/status") as r:
            assert r.status == 200
            status = await r.json()
        assert status["schema"] == "pivotd.status/1"
        assert status["state"] == {"code": 6, "name": "Execute", "since": status["state"]["since"]}
        assert status["error"]["code"] == 404 and status["error"]["name"] == "VerifyFailed"
        assert "verify job measured the stored TCP" in status["error"]["meaning"]
        assert status["health"]["camera_y"] is False and status["health"]["plc_clients"] == 3
        tools = {t["tool_id"]: t for t in status["tools"]}
        # last = newest record (the failed verify), last good = newest code-0 record
        assert tools[1]["last"]["code"] == 404 and tools[1]["last"]["tcp_mm"] == [0.29, -0.1,
                                                                                   -120.5]
        assert tools[1]["last_good"]["time"] == T0 + 200
        assert tools[2]["last_good"] is None
        async with s.get(base + "/api/results?tool=1") as r:
            body = await r.json()
        results = body["tools"][0]["results"]
        assert [x["job_id"] for x in results] == [1, 2, 1, 2]
        assert results[0]["tcp_u95_mm"] == 0.008 and results[2]["tcp_u95_mm"] is None
        assert results[0]["tcp_sigma_mm"] == [0.001, 0.002, 0.003]
        for bad, code in (("abc", 400), ("0", 400), ("70000", 400), ("1;2", 400),
                          ("999", 404)):
            async with s.get(base + "/api/results", params={"tool": bad}) as r:
                assert r.status == code, bad
                assert "error" in await r.json()
        for method in ("POST", "PUT", "DELETE", "PATCH"):
            async with s.request(method, base + "/api/status", data=b"{}") as r:
                assert r.status == 405, method
        async with s.get(base + "/") as r:
            page = await r.text()
            assert r.headers["Content-Security-Policy"].startswith("default-src 'self'")
        assert 'id="st-Execute"' in page and "<script src=\"/static/app.js\"" in page
        assert "http" not in page.split("<body>")[1].replace("http://www.w3.org", "")

    _serve(hub, scenario)


def test_reports_are_safe_against_path_traversal(tmp_path: Path) -> None:
    hub = _hub(tmp_path)
    folder = hub.report_dir / "20260101-000000-pivot-calibration-tool1"
    folder.mkdir()
    (folder / "summary.json").write_text(json.dumps({"report": folder.name, "code": 0}))
    (folder / "pose01_x.png").write_bytes(b"\x89PNG fake")
    secret = tmp_path / "secret.json"
    secret.write_text('{"secret": 1}')
    (tmp_path / "summary.json").write_text('{"secret": 2}')
    (hub.report_dir / "escape").symlink_to(tmp_path)  # a link out of the report dir

    async def scenario(s: ClientSession, base: str) -> None:
        async with s.get(f"{base}/api/reports/{folder.name}") as r:
            assert r.status == 200 and (await r.json())["report"] == folder.name
        async with s.get(f"{base}/api/reports/{folder.name}/files/pose01_x.png") as r:
            assert r.status == 200 and r.content_type == "image/png"
        attacks = ["..", "%2e%2e", "..%2f..%2fsecret.json", "%2e%2e%2fsecret.json",
                   "escape", "..%5csecret.json", "%2fetc%2fpasswd", ".hidden", "a%00b"]
        for attack in attacks:
            async with s.get(f"{base}/api/reports/{attack}") as r:
                text = await r.text()
                assert r.status in (400, 404), attack
                assert "secret" not in text, attack
        for attack in ["..%2fsummary.json", "summary.json", "%2e%2e%2f%2e%2e%2fsecret.json",
                       "pose01_x.png%00.txt"]:
            async with s.get(f"{base}/api/reports/{folder.name}/files/{attack}") as r:
                assert r.status in (400, 404), attack
        async with s.get(f"{base}/api/reports/escape/files/pose01_x.png") as r:
            assert r.status == 404
        async with s.get(f"{base}/api/reports") as r:
            assert (await r.json())["reports"] == [folder.name]

    _serve(hub, scenario)


def test_allow_list_refuses_other_addresses(tmp_path: Path) -> None:
    hub = _hub(tmp_path)

    async def scenario(s: ClientSession, base: str) -> None:
        for path in ("/", "/api/status", "/metrics", "/api/events"):
            async with s.get(base + path) as r:
                assert r.status == 403, path

    _serve(hub, scenario, allow=("10.0.0.0/8",))

    async def allowed(s: ClientSession, base: str) -> None:
        async with s.get(base + "/api/status") as r:
            assert r.status == 200

    _serve(hub, allowed, allow=("10.0.0.0/8", "127.0.0.1"))


def test_sse_pushes_state_changes_and_results(tmp_path: Path) -> None:
    hub = _hub(tmp_path)

    async def scenario(s: ClientSession, base: str) -> list[tuple[str, Any]]:
        events: list[tuple[str, Any]] = []
        async with s.get(base + "/api/events") as r:
            assert r.headers["Content-Type"].startswith("text/event-stream")

            async def read_until(kind: str) -> None:
                name = None
                while True:
                    line = (await r.content.readline()).decode().rstrip("\n")
                    if line.startswith("event: "):
                        name = line[7:]
                    elif line.startswith("data: "):
                        events.append((name, json.loads(line[6:])))
                        if name == kind:
                            return

            await asyncio.wait_for(read_until("status"), 5)
            hub.core.state = State.STARTING
            hub.state_changed(State.IDLE, State.STARTING)
            await asyncio.wait_for(read_until("state"), 5)
            hub.result(record(1, 1, 0, [0.1, 0.2, -120.0], T0, tcp_u95_mm=0.004), None)
            await asyncio.wait_for(read_until("result"), 5)
        return events

    events = _serve(hub, scenario)
    kinds = [k for k, _ in events]
    assert kinds[0] == "status" and events[0][1]["state"]["name"] == "Idle"
    state = next(p for k, p in events if k == "state")
    assert (state["old"], state["state"]) == ("Idle", "Starting")
    result = next(p for k, p in events if k == "result")
    assert result["schema"] == "pivotd.result/1" and result["tcp_u95_mm"] == 0.004


def _samples(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_metrics_values_and_names(tmp_path: Path) -> None:
    hub = _hub(tmp_path, _history())
    metrics = Metrics(hub)
    hub.plc.requests["read"] += 5
    hub.plc.note_exception(3)
    hub.core.watchdog_trips = 2
    hub.result(record(1, 1, 0, [0.204, -0.095, -120.515], T0 + 400,
                      tcp_sigma_mm=[0.001, 0.001, 0.002], tcp_u95_mm=0.006,
                      duration_s=42.0, image_pairs=17, robot_moves=21), None)
    text = metrics.generate().decode()
    s = _samples(text)
    key = lambda name, **labels: (name, tuple(sorted(labels.items())))  # noqa: E731
    assert s[key("pivotd_jobs_total", job_type="pivot-calibration", code="0",
                 tool="1")] == 1
    # a verify in the history before the metrics started is not counted; the next one is, as
    # a job of its own kind (the counter counts every job, not only calibrations)
    hub.result(record(1, 2, 0, [0.204, -0.095, -120.515], T0 + 500), None)
    s = _samples(metrics.generate().decode())
    assert s[key("pivotd_jobs_total", job_type="verify", code="0", tool="1")] == 1
    assert s[key("pivotd_job_duration_seconds_sum", job_type="pivot-calibration")] == 42.0
    assert s[key("pivotd_job_duration_seconds_bucket", job_type="pivot-calibration",
                 le="30.0")] == 0
    assert s[key("pivotd_job_duration_seconds_bucket", job_type="pivot-calibration",
                 le="60.0")] == 1
    assert s[key("pivotd_job_image_pairs_sum", job_type="pivot-calibration")] == 17
    assert s[key("pivotd_job_robot_moves_sum", job_type="pivot-calibration")] == 21
    # base units: metres (Prometheus' convention), the unit in the name
    assert s[key("pivotd_tcp_meters", tool="1", axis="z")] == pytest.approx(-0.120515, abs=1e-12)
    assert s[key("pivotd_tcp_u95_meters", tool="1")] == pytest.approx(6e-6, abs=1e-15)
    assert s[key("pivotd_tcp_sigma_meters", tool="1", axis="z")] == pytest.approx(2e-6, abs=1e-15)
    # change against the previous good pivot calibration (T0+200), not against the verify
    d = (0.204 - 0.203, -0.095 + 0.096, -120.515 + 120.512)
    assert s[key("pivotd_tcp_change_meters", tool="1")] == pytest.approx(1e-3 * math.hypot(*d))
    assert s[key("pivotd_tcp_change_axis_meters", tool="1", axis="x")] == pytest.approx(1e-6)
    assert s[key("pivotd_plc_connections_total")] >= 0
    assert s[key("pivotd_plc_requests_total", kind="read")] == 5
    assert s[key("pivotd_plc_exceptions_total", code="03")] == 1
    assert s[key("pivotd_plc_clients")] == 3
    assert s[key("pivotd_plc_watchdog_trips_total")] == 2
    assert s[key("pivotd_robot_up")] == 1 and s[key("pivotd_camera_ok", camera="y")] == 0
    assert s[key("pivotd_info", version="9.9", config_hash="abc123", cell="cell-7")] == 1
    assert s[key("pivotd_state")] == int(State.IDLE)
    # tool 2 has no good calibration: no TCP series for it (absent, not 0)
    assert not any(n == "pivotd_tcp_meters" and ("tool", "2") in labels for n, labels in s)
    # no _created series (they double the series count), no name in mm any more
    assert not any(n.endswith("_created") for n, _ in s), sorted(n for n, _ in s)
    assert not any("_mm" in n for n, _ in s), sorted(n for n, _ in s)
    # every family is ours, on our own registry (nothing of the default registry: no
    # python_gc_*/process_* collectors)
    names = {f.name for f in text_string_to_metric_families(text)}
    assert all(n.startswith("pivotd_") for n in names), names


def test_metrics_count_the_views_by_how_they_were_located(tmp_path: Path) -> None:
    hub = _hub(tmp_path, _history())
    metrics = Metrics(hub)
    for windowed, fallbacks in ((12, 2), (14, 0)):
        hub.result(record(1, 1, 0, [0.2, -0.1, -120.5], T0 + 400 + windowed, details={
            "tip_window": {"windowed": windowed, "fallbacks": fallbacks, "full_frame": 6}}),
            None)
    s = _samples(metrics.generate().decode())
    key = lambda name, **labels: (name, tuple(sorted(labels.items())))  # noqa: E731
    job = "pivot-calibration"
    assert s[key("pivotd_tip_window_views_total", job_type=job, result="windowed")] == 26
    assert s[key("pivotd_tip_window_views_total", job_type=job, result="fallback")] == 2
    assert s[key("pivotd_tip_window_views_total", job_type=job, result="full_frame")] == 12
    # the result summary carries them (the /api/results and MQTT result payload)
    last = hub.last_result(1)
    assert last is not None and last["tip_window"]["fallbacks"] == 0
    assert last["phase_s"] is None


def test_metrics_histogram_the_jobs_time_split(tmp_path: Path) -> None:
    hub = _hub(tmp_path, _history())
    metrics = Metrics(hub)
    phases = {"moving": 2.4, "settling": 0.0, "grabbing": 0.02, "computing": 0.31,
              "waiting": 0.06, "other": 0.15, "elapsed": 2.63}
    hub.result(record(1, 1, 0, [0.2, -0.1, -120.5], T0 + 500,
                      details={"phase_s": phases}), None)
    s = _samples(metrics.generate().decode())
    key = lambda name, **labels: (name, tuple(sorted(labels.items())))  # noqa: E731
    job = "pivot-calibration"
    assert s[key("pivotd_job_phase_seconds_sum", job_type=job, phase="moving")] == 2.4
    assert s[key("pivotd_job_phase_seconds_bucket", job_type=job, phase="moving",
                 le="2.0")] == 0
    assert s[key("pivotd_job_phase_seconds_bucket", job_type=job, phase="moving",
                 le="5.0")] == 1
    assert s[key("pivotd_job_phase_seconds_sum", job_type=job, phase="waiting")] == 0.06
    assert s[key("pivotd_job_phase_seconds_count", job_type=job, phase="computing")] == 1
    # "elapsed" is the total, not a phase
    assert not any(n.startswith("pivotd_job_phase") and ("phase", "elapsed") in labels
                   for n, labels in s)
    assert hub.last_result(1)["phase_s"]["grabbing"] == 0.02  # type: ignore[index]


def test_u95_absent_is_not_exported(tmp_path: Path) -> None:
    hub = _hub(tmp_path, [record(1, 1, 0, [0.2, -0.1, -120.5], T0)])
    s = _samples(Metrics(hub).generate().decode())
    assert ("pivotd_tcp_meters", (("axis", "x"), ("tool", "1"))) in s
    assert not any(n == "pivotd_tcp_u95_meters" for n, _ in s)
    assert not any(n == "pivotd_tcp_change_meters" for n, _ in s)  # one calibration: no change


def test_image_after_a_restart_comes_from_the_newest_report(tmp_path: Path) -> None:
    hub_dir = tmp_path / "reports"
    hub_dir.mkdir()
    for name, stamp in (("20260101-000000-verify-tool1", 1), ("20260102-000000-verify-tool1", 2)):
        folder = hub_dir / name
        folder.mkdir()
        for f in ("verify01_x.png", "verify01_y.png", "verify02_x.png", "residuals.png"):
            (folder / f).write_bytes(b"\x89PNG " + name.encode() + f.encode())
        import os

        os.utime(folder, (stamp, stamp))
    hub = _hub(tmp_path)  # no job has run since the start
    info = hub.image_info()
    newest = "20260102-000000-verify-tool1"
    assert info["source"] == "report" and info["report"] == newest
    # the newest complete pair (verify02 has no y image)
    assert info["x"] == f"/api/reports/{newest}/files/verify01_x.png"
    assert info["y"] == f"/api/reports/{newest}/files/verify01_y.png"

    async def scenario(s: ClientSession, base: str) -> None:
        async with s.get(base + "/api/image/y.png") as r:
            assert r.status == 200 and r.url.path == info["y"]
            assert await r.read() == b"\x89PNG " + newest.encode() + b"verify01_y.png"
        async with s.get(base + "/api/image/z.png") as r:
            assert r.status == 404

    _serve(hub, scenario)


def test_live_image_pair_follows_the_job_at_most_every_interval(tmp_path: Path,
                                                                  monkeypatch: Any) -> None:
    import numpy as np

    from pivotd.web import hub as hub_module

    monkeypatch.setattr(hub_module, "LIVE_IMAGE_MIN_S", 0.3)
    hub = _hub(tmp_path)

    class Job:
        report_images: dict[str, Any] = {}

    job = Job()
    job.report_images = {}
    hub.core.job = job
    hub.core.state = State.EXECUTE
    assert hub.image_info() is None
    grey = np.zeros((8, 8), np.uint8)
    job.report_images.update(pose01_x=grey, pose01_y=grey)
    assert hub.image_info()["name"] == "pose01"
    job.report_images.update(pose02_x=grey, pose02_y=grey, pose03_x=grey)  # 03: no y yet
    assert hub.image_info()["name"] == "pose01"  # too soon for a new pair
    import time

    time.sleep(0.35)
    assert hub.image_info()["name"] == "pose02"  # the newest complete pair
    job.report_images.update(pose03_y=grey)
    hub.core.state = State.COMPLETE  # the job ended: its last pair at once
    info = hub.image_info()
    assert info["name"] == "pose03" and info["running"] is False

    async def scenario(s: ClientSession, base: str) -> None:
        async with s.get(base + info["x"]) as r:
            assert r.status == 200 and r.content_type == "image/png"
            assert (await r.read())[:4] == b"\x89PNG"

    _serve(hub, scenario)


def test_the_fleet_docs_example_result_is_a_real_one() -> None:
    """docs/fleet.md's example pivotd.result/1 has exactly the payload's keys and shows a
    calibration as it comes out (a u95, sigma per axis), not nulls."""
    import re

    from pivotd.web.results import result_summary
    from tests.web.web_support import REPO

    text = (REPO / "docs" / "fleet.md").read_text()
    block = re.search(r"```json\n(\{\"schema\": \"pivotd.result/1\".*?)\n```", text, re.S)
    assert block is not None
    example = json.loads(block.group(1))
    keys = set(result_summary(record(1, 1, 0, [0.2, -0.1, -120.5], T0))) | {"cell"}
    assert set(example) == keys
    assert example["tcp_u95_mm"] > 0 and len(example["tcp_sigma_mm"]) == 3
    assert isinstance(example["id"], int) and example["time"] != int(example["time"])


def _health(radius_um: float, in_spec: bool | None) -> dict[str, Any]:
    verdict = None if in_spec is None else {
        "in_spec": in_spec, "code": 0 if in_spec else 420,
        "message": "" if in_spec else "tool out of specification: stem angle 0.300 deg > 0.2 deg",
        "out": [] if in_spec else [{"figure": "stem_angle_deg"}],
        "limits": {"stem_angle_deg": 0.2}}
    return {"tip_radius_um": radius_um, "tip_radius_u95_um": 0.5, "out_of_roundness_um": 1.0,
            "out_of_roundness_u95_um": 0.2, "ball_offset_um": 2.0, "ball_offset_u95_um": 0.1,
            "stem_angle_deg": 0.3 if in_spec is False else 0.01, "stem_angle_u95_deg": 0.03,
            "change_since_first": {"tip_radius_um": {"change": -1.5, "u95": 0.7}},
            "verdict": verdict}


def test_tool_health_in_the_api_and_the_metrics(tmp_path: Path) -> None:
    """The result summary (the API and MQTT payload) carries the figures, their change and
    the verdict; /metrics the newest figures in metres / degrees and the out-of-spec flag."""
    history = [record(1, 1, 0, [0.2, -0.1, -120.5], T0, health=_health(500.0, True)),
               record(1, 1, 0, [0.2, -0.1, -120.5], T0 + 100, health=_health(498.5, False)),
               record(2, 1, 0, [0.2, -0.1, -120.5], T0 + 50, health=_health(300.0, None)),
               record(2, 2, 0, [0.2, -0.1, -120.5], T0 + 60)]
    hub = _hub(tmp_path, history)
    summary = hub.results(1)[-1]
    h = summary["health"]
    assert h["tip_radius_um"] == 498.5 and h["stem_angle_deg"] == 0.3
    assert h["in_spec"] is False and h["code"] == 420 and h["out"] == ["stem_angle_deg"]
    assert "stem angle 0.300 deg > 0.2 deg" in h["message"]
    assert h["change_since_first"] == {"tip_radius_um": -1.5}
    assert h["limits"] == {"stem_angle_deg": 0.2}
    assert hub.results(2)[-1]["health"] is None  # a verify without figures
    s = _samples(Metrics(hub).generate().decode())
    key = lambda name, **labels: (name, tuple(sorted(labels.items())))  # noqa: E731
    assert s[key("pivotd_tool_health", tool="1", figure="tip_radius_meters")] == pytest.approx(
        0.4985e-3)
    assert s[key("pivotd_tool_health", tool="1", figure="stem_angle_degrees")] == 0.3
    assert s[key("pivotd_tool_health_u95", tool="1", figure="ball_offset_meters")] == \
        pytest.approx(1e-7)
    assert s[key("pivotd_tool_out_of_spec", tool="1")] == 1
    # tool 2: the newest result with figures (the verify after it has none), no limits
    assert s[key("pivotd_tool_health", tool="2", figure="tip_radius_meters")] == \
        pytest.approx(0.3e-3)
    assert s[key("pivotd_tool_out_of_spec", tool="2")] == 0
