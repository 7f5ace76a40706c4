"""The tip window in the jobs: the tracker's prediction (pivotd/procedure/tip_tracker.py) and
a pivot calibration located in windows, with fallbacks to the full frame counted."""

from __future__ import annotations

import asyncio
from dataclasses import replace

import numpy as np
import pytest

from pivotd.calibration.camera_transform import NominalCameraMapping
from pivotd.errors import ImageDoesNotFollowRobot
from pivotd.joints import Joints
from pivotd.kinematics import IDEAL_GEOMETRY, pivot_position
from pivotd.procedure.config import ProcedureConfig, TipWindowSettings
from pivotd.procedure.jobs import make_job
from pivotd.procedure.measure import ViewCircle
from pivotd.procedure.motion_check import MotionCheckConfig, MotionChecker
from pivotd.procedure.tip_tracker import ROBOT_REPEATABILITY_MM, TipTracker
from tests.procedure.simcell import NOMINAL_PPMM, make_rig

PPMM = NOMINAL_PPMM


def _circle(x: float, y: float, r: float = 180.0) -> ViewCircle:
    return ViewCircle((x, y), (x - r, y), r, "poly")


def test_a_linear_move_shifts_the_prediction_by_the_mapping() -> None:
    settings = TipWindowSettings(mapping_error=0.03, min_uncertainty_px=12.0)
    tracker = TipTracker(settings, IDEAL_GEOMETRY)
    mapping = NominalCameraMapping(PPMM, image_y_sign_x=1, image_y_sign_y=-1)
    j0 = Joints(0.0, 0.0, 0.0, 30.0, 20.0)
    tracker.observe(j0, (_circle(1200.0, 1000.0), _circle(1210.0, 990.0)),
                    ((2048, 2448), (2048, 2448)))
    tcp = np.array([0.0, 0.0, -120.0])
    j1 = replace(j0, x=0.1, y=-0.2, z=0.05)
    delta = pivot_position(j1, tcp) - pivot_position(j0, tcp)
    px, py = tracker.predict(j1, tcp, 1.0, mapping)  # type: ignore[misc]
    # image x follows robot z; the x-image's y robot x, the y-image's y robot y (sign -1)
    assert px.centre_px == pytest.approx((1200.0 + delta[2] * PPMM, 1000.0 + delta[0] * PPMM))
    assert py.centre_px == pytest.approx((1210.0 + delta[2] * PPMM, 990.0 - delta[1] * PPMM))
    assert px.radius_px == 180.0
    # no reorientation: only the mapping's error on the move, the robot and the floor
    want = PPMM * (0.03 * np.linalg.norm(delta) + ROBOT_REPEATABILITY_MM) + 12.0
    assert px.uncertainty_px == pytest.approx(want)


def test_a_window_set_on_the_camera_holds_more_stem() -> None:
    # the tool enters from the right (azimuth 0, tilt 0: the stem runs along image +x): a
    # window the camera cuts reaches camera_stem_radii tip radii farther that way, for the
    # motion check's stem direction; the other sides are the vision's alone
    mapping = NominalCameraMapping(PPMM)
    j0 = Joints(0.0, 0.0, 0.0, 0.0, 0.0)
    tcp = np.array([0.0, 0.0, -120.0])
    plans = {}
    for on_camera in (False, True):
        tracker = TipTracker(TipWindowSettings(on_camera=on_camera, camera_stem_radii=2.0),
                             IDEAL_GEOMETRY)
        tracker.observe(j0, (_circle(800.0, 1000.0), _circle(800.0, 1000.0)),
                        ((2048, 2448), (2048, 2448)))
        plans[on_camera] = tracker.plan(j0, tcp, 0.0, mapping, 0.0, 0.0)
    memory, camera = plans[False].windows[0], plans[True].windows[0]  # type: ignore[union-attr]
    assert camera.x1 - memory.x1 == pytest.approx(2.0 * 180.0, abs=16)  # 16: the alignment
    assert (camera.x0, camera.y0, camera.y1) == (memory.x0, memory.y0, memory.y1)


def test_a_reorientation_about_the_estimate_predicts_no_shift_but_its_error() -> None:
    tracker = TipTracker(TipWindowSettings(min_uncertainty_px=0.0, mapping_error=0.0),
                         IDEAL_GEOMETRY)
    mapping = NominalCameraMapping(PPMM)
    tcp = np.array([0.2, -0.1, -120.0])
    j0 = Joints(0.0, 0.0, 0.0, 0.0, 0.0)
    tracker.observe(j0, (_circle(1200.0, 1000.0), _circle(1200.0, 1000.0)),
                    ((2048, 2448), (2048, 2448)))
    # the same pivot (by the estimate) at a 30 deg tilt: the linear axes compensate
    j1 = replace(j0, tilt=30.0)
    j1 = replace(j1, **dict(zip("xyz", -(pivot_position(j1, tcp) - pivot_position(j0, tcp))
                                + np.array([j1.x, j1.y, j1.z]), strict=True)))
    assert np.allclose(pivot_position(j1, tcp), pivot_position(j0, tcp), atol=1e-9)
    px, _ = tracker.predict(j1, tcp, 0.5, mapping)  # type: ignore[misc]
    assert px.centre_px == pytest.approx((1200.0, 1000.0), abs=1e-6)
    # |R1 - R0| = 2 sin(15 deg) for a 30 deg turn: 0.5 mm of TCP error shows as at most that
    turn = 2 * np.sin(np.radians(15.0))
    assert px.uncertainty_px == pytest.approx(PPMM * (turn * 0.5 + ROBOT_REPEATABILITY_MM))
    # nothing observed (or the window off): no prediction
    tracker.reset()
    assert tracker.predict(j1, tcp, 0.5, mapping) is None
    off = TipTracker(TipWindowSettings(enabled=False), IDEAL_GEOMETRY)
    off.observe(j0, (_circle(1.0, 1.0), _circle(1.0, 1.0)), ((64, 64), (64, 64)))
    assert off.predict(j1, tcp, 0.5, mapping) is None


def _pivot(settings: TipWindowSettings, motion_check: bool = True,
           y_camera_windows: bool = True):  # noqa: ANN202
    rig = make_rig()
    rig.cameras[1].windows = y_camera_windows
    config = replace(ProcedureConfig(), tip_window=settings,
                     motion_check=MotionCheckConfig(enabled=motion_check))
    config.validate()
    job = make_job(1, rig.tool, rig.robot, rig.cameras, rig.setup, config)
    result = asyncio.run(job.run(lambda p: None))
    return (np.asarray(result.tcp_mm) - rig.cell.true_tcp_mm) * 1000.0, result, rig


@pytest.mark.slow
def test_a_calibration_in_windows_equals_the_full_frames_and_counts_its_fallbacks() -> None:
    full_um, full, _ = _pivot(TipWindowSettings(enabled=False))
    delivered = full.details["tip_window"].pop("delivered_mpx")
    assert full.details["tip_window"] == {
        "windowed": 0, "fallbacks": 0, "full_frame": 2 * full.image_pairs,
        "camera_refusals": 0, "pixels_fraction": 1.0, "fallback_reasons": [],
        "delivered_fraction": 1.0}
    # every pair's two whole 2448 x 2048 frames and the approach's looks
    assert delivered >= 2 * full.image_pairs * 2448 * 2048 / 1e6
    # windows claimed too tight (no TCP error, no floor): the first predictions after a
    # reorientation miss and fall back to the full frame; the later ones hold
    win_um, win, _ = _pivot(TipWindowSettings(tcp_uncertainty_mm=0.0, min_uncertainty_px=0.0))
    stats = win.details["tip_window"]
    assert stats["windowed"] >= 8 and stats["fallbacks"] >= 1
    assert stats["delivered_fraction"] == 1.0  # cut in memory: the cameras send whole frames
    assert stats["windowed"] + stats["fallbacks"] + stats["full_frame"] == 2 * win.image_pairs
    assert stats["full_frame"] >= 2  # the reference pair
    assert len(stats["fallback_reasons"]) == min(stats["fallbacks"], 8)
    assert stats["pixels_fraction"] < 0.8
    # the same images, the same measurements: the same TCP to well under the accuracy
    assert win.image_pairs == full.image_pairs
    assert np.linalg.norm(win_um - full_um) < 0.05, (win_um, full_um)
    assert np.linalg.norm(win_um) <= 2.0
    # the time split: every phase there, the known ones within the elapsed time
    phases = win.details["phase_s"]
    assert set(phases) == {"moving", "settling", "grabbing", "computing", "waiting", "other",
                           "elapsed"}
    assert phases["moving"] > 0 and phases["grabbing"] > 0 and phases["computing"] > 0
    assert phases["waiting"] > 0 and phases["settling"] == 0.0
    assert (phases["moving"] + phases["settling"] + phases["grabbing"] + phases["waiting"]
            + phases["other"]) == pytest.approx(phases["elapsed"], abs=0.01)


@pytest.mark.slow
def test_windows_set_on_the_camera_and_a_camera_that_refuses_them(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # the x camera delivers the windows, the y camera refuses (cut in memory); the claimed
    # uncertainty is tight, so some windows miss: the whole frames are grabbed again there.
    # The motion check judges every pair as delivered: the x camera's windows and the whole
    # frames grabbed again after a miss too
    checked: list[tuple[bool, bool]] = []
    check_pair = MotionChecker.check_pair

    def counted(self: MotionChecker, frames, azimuth_deg: float, tilt_deg: float):  # noqa: ANN001, ANN202
        checked.append(tuple(f.window is not None for f in frames))  # type: ignore[arg-type]
        return check_pair(self, frames, azimuth_deg, tilt_deg)

    monkeypatch.setattr(MotionChecker, "check_pair", counted)
    settings = TipWindowSettings(on_camera=True, tcp_uncertainty_mm=0.0, min_uncertainty_px=0.0)
    cam_um, cam, rig = _pivot(settings, y_camera_windows=False)
    assert len(checked) == cam.image_pairs
    assert sum(x for x, _ in checked) >= 8 and not any(y for _, y in checked)
    monkeypatch.setattr(MotionChecker, "check_pair", check_pair)
    full_um, full, _ = _pivot(TipWindowSettings(enabled=False))
    x_camera, y_camera = rig.cameras
    assert x_camera.windows_set >= 2 and y_camera.windows_set == 0
    assert y_camera.window is None
    stats = cam.details["tip_window"]
    assert stats["camera_refusals"] >= 5  # every windowed grab of the y camera
    # the x camera's windows crossed its cable, the y camera's whole frames
    whole = full.details["tip_window"]
    assert 0.5 < stats["delivered_fraction"] < 0.85 and whole["delivered_fraction"] == 1.0
    assert stats["windowed"] >= 8 and stats["fallbacks"] >= 1
    # a missed camera window costs a grab of whole frames at the same pose
    assert cam.image_pairs > full.image_pairs
    assert np.linalg.norm(cam_um - full_um) < 0.05, (cam_um, full_um)
    # the report's pictures of the camera's windows are in frame px (pasted into the frame)
    pictures = [v for k, v in cam.report_images.items() if k.endswith("_x")]
    assert all(p.image.ndim == 2 for p in pictures)


@pytest.mark.slow
@pytest.mark.parametrize("fault", [
    {"kind": "repeat_previous", "camera": "x", "from_grab": 9},  # the previous rest pose
    {"kind": "frozen", "camera": "x", "from_grab": 9},  # one exposure from then on
])
def test_a_stale_camera_delivering_windows_ends_in_305(fault: dict) -> None:
    # from its 9th grab (the x camera delivers windows from its 4th) the x camera's frames
    # are the exposure of the grab before, read out through the current window, a larger
    # one: its pixels are the previous frame's where the two windows overlap
    rig = make_rig(camera_faults=[fault])
    config = replace(ProcedureConfig(), tip_window=TipWindowSettings(on_camera=True))
    config.validate()
    job = make_job(1, rig.tool, rig.robot, rig.cameras, rig.setup, config)
    with pytest.raises(ImageDoesNotFollowRobot) as info:
        asyncio.run(job.run(lambda p: None))
    assert info.value.code == 305 and info.value.details["view"] == "x"
    assert info.value.details["likely_cause"] == "camera x", info.value.details
    assert info.value.details["check"] == "unchanged_frame"
    assert "bit-identical" in str(info.value) and info.value.details["pose"] >= 4
    assert rig.cameras[0].windows_set >= 3  # windows were delivered before the fault
    assert rig.robot_is_stopped()


@pytest.mark.slow
def test_the_grid_and_the_repeatability_jobs_in_windows_equal_the_full_frames() -> None:
    from pivotd.procedure.config import CameraToRobotSettings, RepeatabilitySettings

    results = {}
    for enabled in (False, True):
        config = replace(ProcedureConfig(), tip_window=TipWindowSettings(enabled=enabled),
                         repeatability=RepeatabilitySettings(pairs=3),
                         camera_to_robot=CameraToRobotSettings(points_per_axis=2))
        for job_id in (3, 4):
            rig = make_rig()
            job = make_job(job_id, rig.tool, rig.robot, rig.cameras, rig.setup, config)
            results[enabled, job_id] = asyncio.run(job.run(lambda p: None))
    for job_id in (3, 4):
        full, win = results[False, job_id], results[True, job_id]
        assert win.details["tip_window"]["windowed"] >= 2 * (win.image_pairs - 1)
        assert win.details["tip_window"]["fallbacks"] == 0
        assert win.rms_mm == pytest.approx(full.rms_mm, rel=1e-6)
        assert win.max_mm == pytest.approx(full.max_mm, rel=1e-6)
    # the repeatability's circles, pair by pair (px)
    np.testing.assert_allclose(results[True, 4].details["pairs"],
                               results[False, 4].details["pairs"], atol=1e-4)
