"""the final journal line per job; the demo's output folder, its PLC's fault
recovery (Clear, then Reset) and its 1-based pose numbering."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pivotd.commands.demo import _out_dir, _ProgressPrinter, default_demo_root
from pivotd.daemon.journal import job_result_line

REPO = Path(__file__).resolve().parents[2]


def test_final_line_of_a_pivot_calibration() -> None:
    record = {"seq": 3, "code": 0, "job": "pivot-calibration", "tool_id": 1,
              "tcp_mm": [0.230003, -0.169994, -120.621246], "rms_mm": 0.000171,
              "max_mm": 0.000231, "poses_used": 8, "duration_s": 31.24}
    assert job_result_line(record, Path("/var/lib/pivotd/reports/r1")) == (
        "job pivot-calibration tool 1 (seq 3) ok: TCP (0.2300, -0.1700, -120.6212) mm, "
        "u95 n/a, RMS 0.17 um, max 0.23 um, 8 poses, 31.2 s; report /var/lib/pivotd/reports/r1")
    with_u95 = {**record, "tcp_u95_mm": 0.0012}
    assert "u95 1.20 um" in job_result_line(with_u95, "r")


def test_final_line_of_a_failure_and_of_a_job_without_tcp() -> None:
    failed = {"seq": 4, "code": 403, "job": "verify", "tool_id": 2, "tcp_mm": None,
              "rms_mm": None, "max_mm": None, "poses_used": 0, "duration_s": 9.0,
              "message": "verify: the stored TCP is off by up to 31.0 um"}
    assert job_result_line(failed, None) == (
        "job verify tool 2 (seq 4) FAILED with error 403: verify: the stored TCP is off by up "
        "to 31.0 um (9.0 s); no report (see the error above)")
    c2r = {"seq": 5, "code": 0, "job": "camera-to-robot-calibration", "tool_id": 1,
           "tcp_mm": None, "rms_mm": 0.0011, "max_mm": 0.002, "poses_used": 9,
           "duration_s": 20.0}
    assert job_result_line(c2r, "rep") == (
        "job camera-to-robot-calibration tool 1 (seq 5) ok: RMS 1.10 um, max 2.00 um, 9 poses, "
        "20.0 s; report rep")


def test_demo_output_goes_under_the_xdg_state_home(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
    assert default_demo_root() == tmp_path / "xdg" / "pivotd" / "demo"
    first = _out_dir(None)
    second = _out_dir(None)
    assert first.parent == second.parent == tmp_path / "xdg" / "pivotd" / "demo"
    assert first != second and first.is_dir() and second.is_dir()
    assert second.name.startswith(first.name[:15])  # same second: a -2 suffix
    monkeypatch.delenv("XDG_STATE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_demo_root() == tmp_path / "home" / ".local" / "state" / "pivotd" / "demo"
    assert _out_dir(str(tmp_path / "given")) == tmp_path / "given"


def test_demo_never_uses_the_temp_dir(tmp_path: Path, monkeypatch) -> None:
    import tempfile

    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(tempfile, "mkdtemp", lambda *a, **k: pytest.fail("temp dir used"))
    assert str(_out_dir(None)).startswith(str(tmp_path / "xdg"))


def test_progress_poses_are_one_based(capsys) -> None:
    from types import SimpleNamespace

    printer = _ProgressPrinter(0.0, poses=8)
    for state, pose, progress in (("Execute", 0, 0), ("Execute", 1, 2), ("Execute", 8, 88),
                                  ("Complete", 8, 100)):
        printer(SimpleNamespace(state=state, state_name=state, pose_index=pose,
                                progress=progress))
    lines = [line.split("s  ", 1)[1] for line in capsys.readouterr().out.splitlines()]
    assert [line.split()[2] for line in lines] == ["-", "1/8", "8/8", "8/8"]


@pytest.mark.slow
def test_demo_on_a_faulted_scene_clears_and_names_the_report(tmp_path: Path) -> None:
    """A move that never arrives (robot-faults.yaml, the move timeout cut to 2 s): the job
    fails, the demo's PLC recovers the daemon with Clear (not Reset, which Aborted refuses) and
    prints the reason and the report, which holds the pictures taken before the failure."""
    config = tmp_path / "pivotd.yaml"
    shipped = yaml.safe_load((REPO / "config" / "pivotd.yaml").read_text())
    shipped.setdefault("calibration", {})["move_timeout_s"] = 2.0
    config.write_text(yaml.safe_dump(shipped))
    out = tmp_path / "demo"
    done = subprocess.run(
        [sys.executable, "-m", "pivotd", "demo", "--config", str(config), "--scene",
         str(REPO / "config" / "scenes" / "robot-faults.yaml"), "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=180, start_new_session=True)
    assert done.returncode == 1
    assert "rejected" not in done.stdout + done.stderr
    assert "PLC: Clear (state Aborted, error 202)" in done.stdout
    assert done.stderr.strip().splitlines()[-1].startswith(
        "pivotd demo: the calibration failed with error 202: robot 'robot': move seq ")
    report_line = next(line for line in done.stdout.splitlines() if line.startswith("report"))
    report = Path(report_line.split(None, 1)[1])
    assert report.parent == out / "reports"
    assert (report / "index.html").is_file() and (report / "pose01_reference_x.png").is_file()
    lines = done.stdout.strip().splitlines()
    assert lines[-2] == f"output   {out}"
    assert f"history  pivotd results --state-dir {out / 'state'}" in lines
    # --json: a failed demo still ends with one JSON object, the code in it too
    summary = json.loads(lines[-1])
    assert summary["ok"] is False and summary["error_code"] == 202
    assert summary["message"].startswith("robot 'robot': move seq ")
    assert summary["report"] == str(report) and summary["state_dir"] == str(out / "state")
