"""`pivotd run` with the real calibration jobs on the simulated cell
(tests/e2e/scenes/small-frames.yaml), triggered over Modbus TCP: the TCP found against the
scene's truth, the report folder, and kill -9 during a calibration followed by a restart that
serves the last result again."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests.daemon_service.daemon_proc import SCENE, Daemon

pytestmark = pytest.mark.slow

IDLE, EXECUTE, COMPLETE, ABORTED, STOPPED = 4, 6, 17, 9, 2
RESET, START = 1, 2
POSES = 6


def test_calibration_kill_9_and_restart(tmp_path: Path) -> None:
    true_tcp = np.array(yaml.safe_load(SCENE.read_text())["tool"]["true_tcp_mm"])
    # 6 poses instead of 8: the same procedure, a quarter less test time
    extra = ["--set", f"calibration.poses={POSES}"]
    d = Daemon(tmp_path, fake_jobs=False, extra=extra)
    d2 = None
    try:
        d.wait_ready()
        d.command(RESET, 1)
        d.wait_state(IDLE)
        d.command(START, 2, 1, 1)
        assert d.wait_state(COMPLETE, ABORTED, timeout=60) == COMPLETE, d.log()
        assert d.read(32, 4) == [2, 0, 1, 1]
        tcp = np.array(d.floats(36, 3))
        error_um = 1000 * np.linalg.norm(tcp - true_tcp)
        assert error_um < 5.0, (tcp, true_tcp)
        rms_mm, max_mm = d.floats(48, 2)
        assert 0 < rms_mm < 0.010 and rms_mm <= max_mm
        assert d.read(52) == [POSES]  # POSES_USED
        # the tool's health, measured by the same calibration: a good 0.5 mm ball, no limits
        # in the tool table (HEALTH_CODE 0, no b10), the figures in the PLC's block
        radius_mm, radius_u95_mm = d.floats(82, 2)
        assert radius_mm == pytest.approx(0.5, abs=max(radius_u95_mm, 0.001))
        assert d.read(80, 2) == [0, 0] and not d.read(3)[0] >> 10 & 1

        history = tmp_path / "state" / "results.jsonl"
        record = json.loads(history.read_text())
        assert record["tcp_mm"] == pytest.approx(tcp.tolist(), abs=1e-5)
        poses = record["details"]["poses"]
        assert len(poses) == POSES
        for pose in poses[1:]:  # each pose: the winning method and every method's fit
            for view in ("x", "y"):
                vision = pose["vision"][view]
                assert vision["method"] in vision["methods"]
                assert len(vision["methods"]) >= 2
        assert record["health"]["tip_radius_um"] == pytest.approx(500.0, abs=2.0)
        assert record["health"]["change_since_first"] is None  # the tool's first
        assert record["health"]["verdict"] is None
        (report,) = (tmp_path / "state" / "reports").iterdir()
        summary = json.loads((report / "summary.json").read_text())
        assert summary["health"]["ball_offset_um"] == record["health"]["ball_offset_um"]
        assert "<h2>Tool health</h2>" in (report / "index.html").read_text()
        names = {p.name for p in report.iterdir()}
        last = f"pose{POSES:02d}_it{poses[-1]['servo_moves']}_y.png"
        assert {"summary.json", "residuals.png", "pose01_reference_x.png", last} <= names
        # an overlay per grabbed image (every servo iteration), and the residual plot
        assert len([n for n in names if n.endswith(".png")]) == 2 * record["image_pairs"] + 1

        # a second calibration, killed in the middle
        d.command(RESET, 3)
        d.wait_state(IDLE)
        d.command(START, 4, 1, 1)
        d.wait_state(EXECUTE)
        while d.read(8)[0] < 3:  # POSE_INDEX: well into the job
            d.wait_state(EXECUTE)
        d.kill()
        intact = history.read_bytes()

        d2 = Daemon(tmp_path, fake_jobs=False, extra=extra)
        d2.wait_ready()
        assert d2.read(2) == [STOPPED]
        assert d2.read(32, 4) == [2, 0, 1, 1]  # the last result, served again
        assert np.array(d2.floats(36, 3)) == pytest.approx(tcp, abs=1e-6)
        assert d2.read(3)[0] >> 9 & 1  # result valid
        assert history.read_bytes() == intact
        assert len(history.read_text().splitlines()) == 1
        rc, took = d2.terminate()
        assert rc == 0 and took < 15.0
    finally:
        d.close()
        if d2 is not None:
            d2.close()
