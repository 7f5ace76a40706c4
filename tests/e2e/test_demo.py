"""`pivotd demo --json` on a fresh output folder: exit 0, one JSON object on the last line with
the figures of a successful calibration against the scene's truth."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from .e2e_support import REPO, SCENES, error_um, true_tcp_mm

pytestmark = pytest.mark.slow

KEYS = {"tcp_mm", "true_tcp_mm", "error_um", "poses", "image_pairs", "robot_moves",
        "sim_time_s", "rms_mm"}


def test_demo_json(tmp_path: Path) -> None:
    scene = SCENES / "small-frames.yaml"
    out = tmp_path / "demo"
    done = subprocess.run(
        [sys.executable, "-m", "pivotd", "demo", "--json", "--scene", str(scene),
         "--out", str(out), "--http-port", "0"],
        cwd=REPO, capture_output=True, text=True, timeout=120, start_new_session=True)
    assert done.returncode == 0, done.stdout + done.stderr
    lines = done.stdout.strip().splitlines()
    summary = json.loads(lines[-1])
    assert KEYS <= set(summary)
    truth = true_tcp_mm(scene)
    assert summary["true_tcp_mm"] == list(truth)
    assert abs(summary["error_um"] - error_um(summary["tcp_mm"], truth)) < 0.01
    assert summary["error_um"] <= 10.0
    assert 6 <= summary["poses"] <= 8
    assert summary["image_pairs"] >= summary["poses"]
    assert summary["robot_moves"] >= summary["poses"]
    assert 0.0 < summary["rms_mm"] <= 0.005
    assert summary["sim_time_s"] > 0.0
    # the default budget: the bound names what it assumes, in the JSON and on its own line
    assert "robot_linear_scale_ppm" in summary["bound_assumes"]
    assert any(line.strip().startswith("bound assumes") for line in lines[:-1])
    # progress lines came before, as the PLC saw them, and the report folder exists
    assert any("Execute" in line and "pose" in line for line in lines[:-1])
    report = Path(summary["report"])
    assert report.parent == out / "reports" and (report / "summary.json").is_file()
    assert (out / "state" / "results.jsonl").is_file()
    # the demo names what a person looks at next: the page it served and the history command
    assert summary["ok"] is True and summary["state_dir"] == str(out / "state")
    assert summary["status_page"].startswith("http://127.0.0.1:")
    assert f"history  pivotd results --state-dir {out / 'state'}" in lines
    assert f"  status page       {summary['status_page']}" in lines
    history = subprocess.run(
        [sys.executable, "-m", "pivotd", "results", "--state-dir", str(out / "state"), "--json"],
        cwd=REPO, capture_output=True, text=True, timeout=60)
    assert history.returncode == 0, history.stderr
    assert [r["code"] for r in json.loads(history.stdout)["records"]] == [0]


def test_demo_keep_serves_the_page_until_interrupted(tmp_path: Path) -> None:
    """``--keep``: after the result the status page stays up (it shows the finished job) until
    Ctrl-C, which ends the demo with the calibration's exit code."""
    import signal
    import urllib.request

    out = tmp_path / "demo"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pivotd", "demo", "--keep", "--scene",
         str(SCENES / "small-frames.yaml"), "--out", str(out), "--http-port", "0"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True)
    try:
        url = None
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.startswith("  status page"):
                url = line.split()[-1]
            if "keep running; Ctrl-C ends the demo" in line:
                break
        else:
            raise AssertionError(f"no keep line; stderr: {proc.stderr.read()}")
        assert url is not None and url in line
        with urllib.request.urlopen(url + "api/status", timeout=10) as answer:
            status = json.loads(answer.read())
        assert status["state"]["name"] == "Idle"
        assert proc.poll() is None  # still serving
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
