"""The image must follow the motion (pivotd/procedure/motion_check.py): the pure checks on
rendered frames, and faults that used to end in a wrong success ending in 305 on the
simulated cell: a stale frame (the previous pose's image under a fresh frame counter), a
frozen camera, a camera looking at a dummy image."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from pivotd.errors import ImageDoesNotFollowRobot
from pivotd.kinematics import reorient_about_point
from pivotd.procedure.config import ProcedureConfig
from pivotd.procedure.jobs import make_job
from pivotd.procedure.motion_check import (
    MotionCheckConfig,
    MotionChecker,
    changed_fraction,
    measure_stem,
    predicted_stem_deg,
)
from pivotd.procedure.stem import unchanged_measure
from pivotd.protocols import Frame
from pivotd.vision import VisionConfig, locate
from pivotd.vision.window import TipPrediction, tip_window
from tests.procedure.simcell import make_rig

ORIENTATIONS = [(0.0, 0.0), (30.0, 20.0), (120.0, 45.0), (-90.0, 10.0), (180.0, 30.0),
                (-150.0, 40.0)]


@pytest.fixture(scope="module")
def rendered() -> dict[tuple[float, float], dict[str, np.ndarray]]:
    rig = make_rig()
    tcp = rig.cell.true_tcp_mm
    out = {}
    for az, tilt in ORIENTATIONS:
        joints = reorient_about_point(tcp, np.zeros(3), az, tilt, rig.cell.geometry)
        out[(az, tilt)] = {v: rig.cell.render_view(v, joints).image for v in "xy"}
    return out


def _frames(images: dict[str, np.ndarray], seq: int = 1) -> tuple[Frame, Frame]:
    return (Frame(images["x"], 0.0, "x", 1.0, seq, seq),
            Frame(images["y"], 0.0, "y", 1.0, seq, seq))


def test_stem_direction_is_measured_within_1_5_deg(rendered) -> None:
    for (az, tilt), images in rendered.items():
        for view in "xy":
            stem = measure_stem(images[view])
            assert stem is not None and stem.length_px > 1000
            error = stem.angle_deg - predicted_stem_deg(view, az, tilt)
            assert abs(error) < 1.5, (az, tilt, view, stem.angle_deg)


@pytest.mark.slow
@pytest.mark.parametrize("shape", ["cone", "needle", "cylinder"])
def test_stem_direction_of_other_tool_shapes(shape: str) -> None:
    # a cone's silhouette is clipped by the frame: the edges' midline keeps it within 1.5 deg
    # (the silhouette's principal axis alone was up to 12.7 deg off)
    from pivotd.drivers.sim.world import SimCell
    from pivotd.resources import default_scene_path

    cell = SimCell.from_file(default_scene_path().parent / f"{shape}.yaml")
    tcp = cell.true_tcp_mm
    for az, tilt in ORIENTATIONS:
        joints = reorient_about_point(tcp, np.zeros(3), az, tilt, cell.geometry)
        for view in "xy":
            stem = measure_stem(cell.render_view(view, joints).image)
            assert stem is not None
            error = stem.angle_deg - predicted_stem_deg(view, az, tilt)
            assert abs(error) < 1.5, (shape, az, tilt, view, stem.angle_deg)


@pytest.mark.slow
@pytest.mark.parametrize("size", [(2448, 1024), (1024, 1024)])
def test_stem_direction_of_wide_bodies_in_small_frames(size: tuple[int, int]) -> None:
    """The cases the principal axis (and its ring refinement) got wrong by 15-90 deg: a wide
    cone, a wide body and a pencil the frame clips on several sides, the tip centred or a
    quarter of the field of view off (benchmarks/stem.py has the whole grid). A silhouette
    that meets the frame's edge twice is not judged (None); at most one frame here."""
    import dataclasses

    from pivotd.drivers.sim.scene import load_scene
    from pivotd.drivers.sim.world import SimCell
    from pivotd.resources import scenes_dir

    library = load_scene(scenes_dir() / "tip-shapes.yaml")
    width, height = size
    not_judged = []
    for name in ("cone30", "wide", "pencil"):
        scene = dataclasses.replace(library, tool=library.tools[name], mounted=name)
        cams = scene.cameras
        scene = dataclasses.replace(scene, cameras=dataclasses.replace(
            cams, x=dataclasses.replace(cams.x, width_px=width, height_px=height),
            y=dataclasses.replace(cams.y, width_px=width, height_px=height)))
        cell = SimCell(scene)
        half = min(width, height) / scene.cameras.x.ppmm / 2
        off = min(half / 2, half - 1.5 * scene.tool.tip_radius_mm)
        for point in ((0.0, 0.0, 0.0), (off, off, 0.0)):
            for az, tilt in [(0.0, 0.0), (-95.0, 38.0), (22.0, 34.0), (160.0, 18.0)]:
                joints = reorient_about_point(cell.true_tcp_mm, np.asarray(point), az, tilt,
                                              cell.geometry)
                for view in "xy":
                    stem = measure_stem(cell.render_view(view, joints).image)
                    if stem is None:
                        not_judged.append((name, point, az, tilt, view))
                        continue
                    error = stem.angle_deg - predicted_stem_deg(view, az, tilt)
                    assert stem.refined and abs(error) < 1.5, (
                        name, size, point, az, tilt, view, stem.angle_deg, stem.refined)
    assert len(not_judged) <= 1, not_judged


def test_a_frame_of_another_pose_is_refused_with_the_angles(rendered) -> None:
    checker = MotionChecker(MotionCheckConfig())
    assert checker.check_pair(_frames(rendered[(30.0, 20.0)]), 30.0, 20.0) is None
    violation = checker.check_pair(_frames(rendered[(0.0, 0.0)]), 30.0, 20.0)
    assert violation is not None and violation.check == "stem_direction"
    assert violation.view == "x"
    assert violation.figures["predicted_stem_deg"] == pytest.approx(17.5, abs=0.1)
    assert abs(violation.figures["seen_stem_deg"]) < 1.0


def test_unchanged_frames_after_a_reorientation_are_refused(rendered) -> None:
    checker = MotionChecker(MotionCheckConfig(stem_tolerance_deg=45.0))  # only this check
    first = _frames(rendered[(180.0, 30.0)])
    checker.accept(first, 180.0, 30.0)
    # bit-identical (a repeated buffer)
    v = checker.check_pair(first, 175.0, 30.0)
    assert v is not None and v.check == "unchanged_frame" and v.figures["bit_identical"]
    # nearly identical: the same scene with fresh sensor noise
    rng = np.random.default_rng(1)
    noisy = {k: np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
             for k, img in rendered[(180.0, 30.0)].items()}
    v = checker.check_pair(_frames(noisy), 175.0, 30.0)
    assert v is not None and v.check == "unchanged_frame" and not v.figures["bit_identical"]
    assert v.figures["changed_fraction"] <= 0.0005
    # a really moved pose passes; no reorientation (a servo move, a repeat) is not judged
    assert checker.check_pair(_frames(rendered[(-150.0, 40.0)]), -150.0, 40.0) is None
    assert checker.check_pair(first, 180.0, 30.0) is None
    assert changed_fraction(rendered[(0.0, 0.0)]["x"], rendered[(30.0, 20.0)]["x"]) > 0.01


def _tip_windows(images: dict[str, np.ndarray], az: float, tilt: float
                 ) -> dict[str, tuple[int, int, int, int]]:
    """Each view's tip window (x0, y0, width, height) around its located tip, as the job
    asks the cameras for."""
    out = {}
    for view, image in images.items():
        circle = locate(image, view, az, tilt, VisionConfig())
        window = tip_window(TipPrediction(circle.centre_px, circle.radius_px, 30.0), view, az,
                            tilt, image.shape)
        assert window is not None
        out[view] = (window.x0, window.y0, window.width, window.height)
    return out


def _cut(image: np.ndarray, window: tuple[int, int, int, int]) -> np.ndarray:
    x0, y0, w, h = window
    return np.ascontiguousarray(image[y0:y0 + h, x0:x0 + w])


def _window_frames(images: dict[str, np.ndarray], windows: dict, seq: int = 1
                   ) -> tuple[Frame, Frame]:
    return tuple(Frame(_cut(images[v], windows[v]), 0.0, v, 1.0, seq, seq, window=windows[v])
                 for v in "xy")  # type: ignore[return-value]


def test_the_stem_is_judged_in_a_cameras_tip_window(rendered) -> None:
    checker = MotionChecker(MotionCheckConfig())
    for (az, tilt), images in rendered.items():
        windows = _tip_windows(images, az, tilt)
        for view in "xy":
            cut = _cut(images[view], windows[view])
            assert cut.size < 0.3 * images[view].size
            seen, whole = measure_stem(cut), measure_stem(images[view])
            assert seen is not None and seen.refined
            assert seen.length_px >= 3 * MotionCheckConfig().min_stem_length_px
            assert abs(seen.angle_deg - predicted_stem_deg(view, az, tilt)) < 1.5
            assert abs(seen.angle_deg - whole.angle_deg) < 1.0
        assert checker.check_pair(_window_frames(images, windows), az, tilt) is None
    # another pose's window: its stem is refused as in a whole frame
    windows = _tip_windows(rendered[(0.0, 0.0)], 0.0, 0.0)
    violation = checker.check_pair(_window_frames(rendered[(0.0, 0.0)], windows), 30.0, 20.0)
    assert violation is not None and violation.check == "stem_direction"
    assert violation.figures["predicted_stem_deg"] == pytest.approx(17.5, abs=0.1)


def test_an_old_exposure_in_a_moved_window_is_an_unchanged_frame(rendered) -> None:
    checker = MotionChecker(MotionCheckConfig(stem_tolerance_deg=45.0))  # only this check
    old = rendered[(180.0, 30.0)]
    windows = _tip_windows(old, 180.0, 30.0)
    checker.accept(_window_frames(old, windows), 180.0, 30.0)
    # the next pose's window is 48 px further and 32 px larger: the old exposure read out
    # through it has the old pixels where the windows overlap
    moved = {v: (x0 + 48, y0 - 32, w + 32, h) for v, (x0, y0, w, h) in windows.items()}
    v = checker.check_pair(_window_frames(old, moved), 175.0, 30.0)
    assert v is not None and v.check == "unchanged_frame" and v.figures["bit_identical"]
    # the old buffer sent again, labelled with the new window
    resent = tuple(Frame(f.image, 0.0, f.camera, 1.0, 2, 2, window=moved[f.camera])
                   for f in checker.previous)  # type: ignore[union-attr]
    v = checker.check_pair(resent, 175.0, 30.0)  # type: ignore[arg-type]
    assert v is not None and v.check == "unchanged_frame" and v.figures["bit_identical"]
    # the old exposure with fresh noise through the moved window: nearly identical
    rng = np.random.default_rng(2)
    noisy = {k: np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
             for k, img in old.items()}
    v = checker.check_pair(_window_frames(noisy, moved), 175.0, 30.0)
    assert v is not None and v.check == "unchanged_frame" and not v.figures["bit_identical"]
    # the reoriented tool through the new window passes, and so does a whole frame of it
    new = rendered[(-150.0, 40.0)]
    assert checker.check_pair(_window_frames(new, _tip_windows(new, -150.0, 40.0)),
                              -150.0, 40.0) is None
    assert checker.check_pair(_frames(new), -150.0, 40.0) is None
    # windows that barely overlap are not compared (nothing to tell from 40 px)
    a = np.zeros((200, 200), np.uint8)
    assert unchanged_measure(a, (0, 0, 200, 200), a[:, :100], (160, 0, 100, 200)) == (1.0, False)
    assert unchanged_measure(a, (0, 0, 200, 200), a[:100, :100], (100, 100, 100, 100)) \
        == (0.0, True)


def test_servo_shift_must_follow_the_commanded_correction() -> None:
    checker = MotionChecker(MotionCheckConfig())
    before = np.array([0.120, -0.090, 0.060])  # 162 um: the limit is 81 + 30 um
    commanded = -before
    assert checker.check_servo(commanded, before, before * 0.02) is None  # landed
    assert checker.check_servo(commanded, before, before * 0.4) is None  # 60 % of it
    stale = checker.check_servo(commanded, before, before + 1e-4)  # the image did not move
    assert stale is not None and stale.check == "servo_shift"
    assert stale.figures["limit_mm"] == pytest.approx(0.5 * np.linalg.norm(before) + 0.03,
                                                      abs=1e-6)
    wrong_sign = checker.check_servo(commanded, before, 2 * before)
    assert wrong_sign is not None
    assert checker.check_servo(np.array([0.001, 0, 0]), np.zeros(3), np.zeros(3)) is None
    # a robot whose unobserved error differs by 7 um per axis between two moves
    # (config/scenes/realistic.yaml): a 31 um correction landing 22 um off is fresh
    small = np.array([0.0306, 0.0049, -0.0029])
    measured = np.array([0.0479, 0.0016, -0.0158])
    assert checker.check_servo(small, np.zeros(3), measured) is None
    # a small correction whose shift has the wrong sign within that scatter: not judged
    assert checker.check_servo(np.array([0.008, 0, 0]), np.zeros(3),
                               np.array([-0.004, 0.0, 0.0])) is None


def _expect_305(rig, job_id: int = 1) -> ImageDoesNotFollowRobot:
    job = make_job(job_id, rig.tool, rig.robot, rig.cameras, rig.setup, ProcedureConfig())
    with pytest.raises(ImageDoesNotFollowRobot) as info:
        asyncio.run(job.run(lambda p: None))
    assert rig.robot_is_stopped()
    exc = info.value
    assert exc.code == 305
    assert exc.details["pose"] >= 1 and exc.details["view"] in ("x", "y", "x+y")
    # the offending pair is in the error and in the job's report images
    images = exc.report_images  # type: ignore[attr-defined]
    assert images and set(images) <= set(job.report_images)
    assert any(name.endswith("_current") for name in images)
    # a camera fault never reads as the robot's (that would be 210)
    assert exc.details["likely_cause"] in ("camera x", "camera y", "undecided"), exc.details
    assert exc.details["likely_cause"] in str(exc) and exc.details["cause_reason"]
    return exc


@pytest.mark.slow
@pytest.mark.parametrize("fault", [
    {"kind": "repeat_previous"},  # every frame shows the previous rest pose
    {"kind": "repeat_previous", "camera": "y", "from_grab": 3},
    {"kind": "frozen", "from_grab": 2},  # the camera stops updating after the reference
])
def test_stale_and_frozen_frames_end_in_305_never_a_success(fault) -> None:
    rig = make_rig(camera_faults=[fault])
    exc = _expect_305(rig)
    assert exc.details["check"] in ("stem_direction", "unchanged_frame", "servo_shift")
    if fault.get("camera") == "y":  # one camera's fault: that camera is named
        assert exc.details["likely_cause"] == "camera y", exc.details
    if exc.details["check"] == "stem_direction":
        assert exc.details["predicted_stem_deg"] is not None
        assert exc.details["seen_stem_deg"] is not None


@pytest.mark.slow
def test_a_camera_looking_at_a_dummy_image_ends_in_305(tmp_path) -> None:
    """Both cameras replay one recorded frame pair of the reference pose (a dummy image)."""
    import cv2

    from pivotd.registry import DriverContext, create_driver

    rig = make_rig()
    joints = reorient_about_point(rig.cell.true_tcp_mm, np.zeros(3), 0.0, 0.0,
                                  rig.cell.geometry)
    cameras = []
    for view in "xy":
        path = tmp_path / f"dummy-{view}.png"
        cv2.imwrite(str(path), rig.cell.render_view(view, joints).image)
        cameras.append(create_driver("camera", view, {"driver": "folder", "files": [str(path)],
                                                      "loop": True},
                                     DriverContext(key_path=f"cameras.{view}")))

    async def open_all() -> None:
        for cam in cameras:
            await cam.open()

    asyncio.run(open_all())
    rig.cameras = tuple(cameras)  # type: ignore[assignment]
    exc = _expect_305(rig)
    # the plan's pose 2 is the first reorientation (tilt 45 deg): the dummy image of the
    # reference pose does not show its stem direction
    assert exc.details["pose"] == 2


@pytest.mark.slow
def test_the_verify_job_refuses_a_stale_camera_too() -> None:
    rig = make_rig(camera_faults=[{"kind": "repeat_previous"}])
    _expect_305(rig, job_id=2)


def test_a_frame_without_the_tool_has_no_stem() -> None:
    rig = make_rig()
    empty = rig.cell.render_view("x", faults=[_fault("out_of_view")]).image
    assert measure_stem(empty) is None
    assert measure_stem(np.full((256, 256), 200, np.uint8)) is None


def _fault(kind: str):
    from pivotd.drivers.sim.scene import CameraFault

    return CameraFault(kind=kind)
