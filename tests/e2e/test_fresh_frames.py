"""Fresh frames end to end: `pivotd sim-cell --frames-dir` feeding the pylon camera
emulator, `pivotd run` with the ``basler`` driver on the emulator and the ``modbus-tcp`` robot
driver, the PLC over Modbus TCP (pivotd's PlcClient).

Before the fix this cell ended Complete with the nominal TCP: every grab right after
in-position returned the frame from before the move. Now the basler driver starts the
emulator's acquisition only once the feeder has written a frame whose render began after the
grab's not_before (the robot in position), so the calibration finds the true TCP; and with
the scene's camera fault ``repeat_previous`` (the feeder writes the previous rest pose's frame,
under a fresh file time) the job fails with 305 "image does not follow the robot", never a
success.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from pivotd.plc import client as plc
from tests.needs import require_module

from .e2e_support import (
    FEEDER_SCENE,
    DaemonProc,
    SimCellProc,
    error_um,
    run,
    true_tcp_mm,
    write_daemon_config,
)

# the basler extra (the Makefile installs it): a skip outside CI only, a failure in CI
require_module("pypylon")
pytestmark = pytest.mark.slow

MAX_ERROR_UM = 10.0  # as tests/e2e/test_calibration.py (1024 x 1024 frames)
CALIBRATION_TIMEOUT_S = 120.0
EMULATOR_SERIALS = {"x": "0815-0000", "y": "0815-0001"}


def _basler_config(folder: Path, sim: SimCellProc) -> Path:
    path = write_daemon_config(folder, sim.robot_port, frames_dir=sim.frames_dir)
    config: dict[str, Any] = yaml.safe_load(path.read_text())
    assert sim.frames_dir is not None
    config["cameras"] = {
        view: {"driver": "basler", "serial_number": EMULATOR_SERIALS[view],
               "emulator_image_folder": str(sim.frames_dir / view), "grab_timeout_s": 5.0}
        for view in ("x", "y")}
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def _cell(folder: Path, scene: Path, overrides: tuple[str, ...] = ()
          ) -> Iterator[tuple[SimCellProc, DaemonProc]]:
    procs: list[Any] = []
    try:
        sim = SimCellProc(folder, scene)
        procs.append(sim)
        sim.start()
        daemon = DaemonProc(folder, _basler_config(folder, sim), overrides=overrides)
        daemon.extra_env = {"PYLON_CAMEMU": "2"}
        procs.append(daemon)
        daemon.start()
        yield sim, daemon
    finally:
        for proc in reversed(procs):
            proc.stop()


async def _calibrate(daemon: DaemonProc) -> plc.PlcResult:
    async with daemon.client() as client:
        await client.check_map()
        await client.reset()
        seq = await client.start(plc.JOB_PIVOT, 1)
        return await client.wait_done(seq, timeout_s=CALIBRATION_TIMEOUT_S, check=False)


def test_basler_emulator_fed_by_sim_cell_gives_the_true_tcp(tmp_path: Path) -> None:
    for _sim, daemon in _cell(tmp_path, FEEDER_SCENE):
        result = run(_calibrate(daemon), timeout=CALIBRATION_TIMEOUT_S + 30)
        truth = true_tcp_mm(FEEDER_SCENE)
        assert result.code == 0, daemon.log()[-3000:]
        error = error_um(result.tcp_mm, truth)
        # the stale-frame failure reported the nominal (0, 0, -120): 670 um off
        assert error <= MAX_ERROR_UM, (result.tcp_mm, truth, error)
        assert "image does not follow the robot" not in daemon.log()


def test_stale_frames_from_the_feeder_fail_with_305_never_a_success(tmp_path: Path) -> None:
    # every grab returns the image of the pose the robot rested at before the move, as the
    # Basler emulator did; the job's first move goes straight to the reference (no pre-pose,
    # whose stale image the vision would refuse first: see the next test), so the reference
    # pair is the start pose's and every later pair is one pose behind
    scene: dict[str, Any] = yaml.safe_load(FEEDER_SCENE.read_text())
    scene["camera_faults"] = [{"kind": "repeat_previous"}]
    stale_scene = tmp_path / "feeder-stale.yaml"
    stale_scene.write_text(yaml.safe_dump(scene, sort_keys=False))
    # one tool in the table: no standoff above the first pose (with the spare 150 mm tool the
    # approach stops 30 mm higher first, and the look there sees the pre-pose's stale empty
    # view; the look at the first pose then sees that one and the job ends with 401 there)
    for _sim, daemon in _cell(tmp_path, stale_scene,
                              ("calibration.safety.approach_clearance_mm=0",
                               "tools={1: {name: stylus 1 mm, nominal_tcp_mm: [0, 0, -120], "
                               "tip_radius_mm: 0.5}}")):
        result = run(_calibrate(daemon), timeout=CALIBRATION_TIMEOUT_S + 30)
        assert result.code == 305, (result, daemon.log()[-3000:])
        log = daemon.log()
        assert "image does not follow the robot at pose" in log
        # the failure's record and report: pose, view, predicted vs seen stem angle and the
        # offending image pair
        record = json.loads((tmp_path / "state" / "results.jsonl").read_text().splitlines()[-1])
        details = record["details"]
        assert record["code"] == 305 and details["view"] in ("x", "y", "x+y")
        assert details["pose"] >= 2 and details["check"] in (
            "stem_direction", "unchanged_frame", "servo_shift")
        if details["check"] == "stem_direction":
            assert abs(details["predicted_stem_deg"] - details["seen_stem_deg"]) > 5.0
        report = Path(re.findall(r"report:? (\S+)", log)[-1])
        pictures = {p.name for p in report.glob("motion_*.png")}
        assert any(n.endswith("_current.png") for n in pictures), sorted(report.iterdir())
        assert any(n.endswith("_previous.png") for n in pictures), pictures


def test_stale_frames_from_the_first_grab_never_give_a_success(tmp_path: Path) -> None:
    """Stale from the very first grab: the reference pair shows the approach's pre-pose (the
    tool 10 mm above the reference, its tip out of the view's tip area), which the vision
    refuses (401) before any motion can be compared; whichever check sees it first, the job
    fails with a documented error and never reports a TCP."""
    scene: dict[str, Any] = yaml.safe_load(FEEDER_SCENE.read_text())
    scene["camera_faults"] = [{"kind": "repeat_previous"}]
    stale_scene = tmp_path / "feeder-stale-all.yaml"
    stale_scene.write_text(yaml.safe_dump(scene, sort_keys=False))
    for _sim, daemon in _cell(tmp_path, stale_scene):
        result = run(_calibrate(daemon), timeout=CALIBRATION_TIMEOUT_S + 30)
        assert result.code in (305, 401), (result, daemon.log()[-3000:])
        assert all(math.isnan(v) for v in result.tcp_mm)
