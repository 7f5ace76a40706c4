"""SimCell: the cameras see the tool at the TRUE pose (true joints, true geometry, true TCP)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from sim_support import ManualTime, make_cell, small_scene

import pivotd.drivers.sim.world as world
from pivotd.drivers.sim.render import project_point
from pivotd.drivers.sim.scene import load_scene
from pivotd.joints import Joints
from pivotd.kinematics import IDEAL_GEOMETRY, pivot_position, reorient_about_point

ROOT = Path(__file__).resolve().parents[2]
NOMINAL_TCP = np.array([0.0, 0.0, -120.0])


def left_edge_px(image: np.ndarray, row: int, level: float) -> float:
    """Sub-pixel column where the profile of ``row`` first falls below ``level`` (from the left)."""
    profile = image[row].astype(float)
    i = int(np.argmax(profile < level))
    a, b = profile[i - 1], profile[i]
    return (i - 1) + (a - level) / (a - b)


def top_edge_px(image: np.ndarray, column: int, level: float) -> float:
    return left_edge_px(image.T, column, level)


def test_truth_is_the_projection_of_the_true_pivot(manual_time: ManualTime) -> None:
    tcp = (0.3, -0.2, -120.7)
    scene = small_scene(tool={"true_tcp_mm": list(tcp)})
    cell, driver = make_cell(scene, manual_time)
    target = reorient_about_point(NOMINAL_TCP, (0.4, -0.3, 0.2), azimuth_deg=35.0, tilt_deg=25.0)
    true = driver.move(target)
    assert true != target  # repeatability noise: the robot is not exactly where commanded
    pivot = pivot_position(true, tcp, IDEAL_GEOMETRY)
    np.testing.assert_allclose(cell.true_pivot_mm(), pivot, atol=1e-12)
    np.testing.assert_allclose(cell.true_tcp_mm, tcp)
    for view in ("x", "y"):
        rendered = cell.render_view(view, noise=False)
        # the ideal cameras of small_scene: image x = robot z, image y = robot x (or y)
        w, h, ppmm = 800, 600, 100.0
        expect_x = (w - 1) / 2 + ppmm * pivot[2]
        expect_y = (h - 1) / 2 + ppmm * pivot[0 if view == "x" else 1]
        cx, cy = rendered.truth.centre_px
        assert cx == pytest.approx(expect_x, abs=1e-9)
        assert cy == pytest.approx(expect_y, abs=1e-9)
        assert rendered.truth.radius_px == pytest.approx(50.0)
        # and the image shows the tip there: its left and top edges at the 50 % level
        level = 0.5 * (scene.cameras.x.imaging.background_grey * 0.97 + 20.0)
        assert left_edge_px(rendered.image, round(cy), level) == pytest.approx(cx - 50.0, abs=0.15)
        assert top_edge_px(rendered.image, round(cx), level) == pytest.approx(cy - 50.0, abs=0.15)


def test_cameras_see_the_true_not_the_reported_pose(manual_time: ManualTime) -> None:
    scene = small_scene(robot={"home": {"z": 120.0}, "repeatability_mm": 0.05,
                               "repeatability_deg": 0.05})
    cell, driver = make_cell(scene, manual_time)
    target = Joints(0.1, 0.2, 120.1, 0.0, 10.0)
    true = driver.move(target)
    camera = cell.camera_models["x"]
    truth = cell.render_view("x", noise=False).truth
    at_true = project_point(camera, pivot_position(true, NOMINAL_TCP))
    at_target = project_point(camera, pivot_position(target, NOMINAL_TCP))
    assert truth.centre_px == pytest.approx(at_true, abs=1e-9)
    assert np.hypot(*np.subtract(truth.centre_px, at_target)) > 2.0
    # the encoder reading differs from the truth only by the encoder resolution (0.1 um)
    reported = cell.controller.reported_joints.as_array()
    assert np.max(np.abs(reported - true.as_array())) <= 0.5e-4 + 1e-12


def test_true_geometry_offsets_move_the_image(manual_time: ManualTime) -> None:
    scene = load_scene(ROOT / "config" / "scenes" / "offsets.yaml")
    cell, driver = make_cell(scene, manual_time)
    target = reorient_about_point(NOMINAL_TCP, (0.0, 0.0, 0.0), azimuth_deg=-60.0, tilt_deg=30.0)
    true = driver.move(target)
    tcp = scene.tool.true_tcp_mm
    geometry = scene.robot.geometry.geometry()
    for view in ("x", "y"):
        camera = cell.camera_models[view]
        truth = cell.render_view(view, noise=False).truth
        assert truth.centre_px == pytest.approx(
            project_point(camera, pivot_position(true, tcp, geometry)), abs=1e-9)
        ideal = project_point(camera, pivot_position(true, tcp, IDEAL_GEOMETRY))
        assert np.hypot(*np.subtract(truth.centre_px, ideal)) > 5.0  # > 14 um: visible


def test_render_pair_default_scene_full_frames() -> None:
    cell = world.SimCell.from_file(ROOT / "config" / "scenes" / "default.yaml")
    pair = cell.render_pair()
    assert set(pair) == {"x", "y"}
    for view, image in pair.items():
        assert image.dtype == np.uint8 and image.shape == (2048, 2448)
        truth = cell.render_view(view).truth
        cx, cy = truth.centre_px
        assert 0 < cx - truth.radius_px and cx < 2448 and 0 < cy < 2048
        assert image[round(cy), round(cx)] < 60  # the tip is dark
        assert image[20, 20] > 150  # the backlight
    # at home the nominal tip is at the reference: the true tip is the TCP error away
    pivot = cell.true_pivot_mm()
    np.testing.assert_allclose(pivot, np.array(cell.scene.tool.true_tcp_mm) + [0, 0, 120.0],
                               atol=1e-12)


def test_noise_is_fresh_per_frame_with_the_scene_sigma(manual_time: ManualTime) -> None:
    cell, _ = make_cell(small_scene(), manual_time)
    a = cell.grab("x").image.astype(float)
    b = cell.grab("x").image.astype(float)
    patch = (slice(0, 100), slice(300, 500))  # background above the tool
    diff = a[patch] - b[patch]
    assert np.std(diff) / np.sqrt(2) == pytest.approx(2.0, abs=0.1)
    assert abs(np.mean(diff)) < 0.1
    # the fixed dust is the same in every frame: the frames average to the same picture
    assert np.abs(a - b).mean() < 3.0


def test_same_seed_same_frames_other_seed_other_noise(manual_time: ManualTime) -> None:
    first = make_cell(small_scene(), manual_time)[0].grab("y").image
    again = make_cell(small_scene(), manual_time)[0].grab("y").image
    other = make_cell(small_scene(seed=4), manual_time)[0].grab("y").image
    assert np.array_equal(first, again)
    assert not np.array_equal(first, other)


def test_noise_free_render_is_cached_per_pose(manual_time: ManualTime,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    real = world.render_view

    def counting(*args: object, **kwargs: object):
        calls.append(args[3].view)  # the camera model
        return real(*args, **kwargs)

    monkeypatch.setattr(world, "render_view", counting)
    cell, driver = make_cell(small_scene(), manual_time)
    for _ in range(3):
        cell.render_pair()
        cell.grab("x")
    # per view: the tool-less background once, and one noise-free render at one pose
    assert sorted(calls) == ["x", "x", "y", "y"]
    driver.move(Joints(0.1, 0.0, 120.0, 0.0, 5.0))
    cell.render_pair()
    assert sorted(calls) == ["x", "x", "x", "y", "y", "y"]


def test_true_axis_and_pose(manual_time: ManualTime) -> None:
    cell, driver = make_cell(small_scene(), manual_time)
    true = driver.move(Joints(0.0, 0.0, 110.0, 40.0, 30.0))
    a, t = np.radians(true.azimuth), np.radians(true.tilt)
    expected = [np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)]
    np.testing.assert_allclose(cell.true_axis(), expected, atol=1e-12)
    assert cell.true_pose().shape == (4, 4)
    with pytest.raises(ValueError, match="view must be 'x' or 'y'"):
        cell.render("z")


def test_scene_robot_faults_reach_the_controller(manual_time: ManualTime) -> None:
    scene = load_scene(ROOT / "config" / "scenes" / "robot-faults.yaml")
    cell, driver = make_cell(scene, manual_time)
    driver.move(Joints(0.0, 0.0, 121.0))
    driver.move(Joints(0.0, 0.0, 120.0))
    with pytest.raises(AssertionError):  # the 3rd move stalls halfway, never in position
        driver.move(Joints(0.0, 0.0, 122.0))
    snap = cell.controller.snapshot()
    assert snap.moving and not snap.in_position
    assert cell.true_pivot_mm()[2] == pytest.approx(1.0 + scene.tool.true_tcp_mm[2] + 120.0,
                                                     abs=0.01)


def test_feeder_frames_count_as_grabs_and_skip_timing_faults(manual_time: ManualTime) -> None:
    cell, _ = make_cell(small_scene(camera_faults=[
        {"kind": "blank", "camera": "x", "from_grab": 2, "grabs": 1},
        {"kind": "timeout", "camera": "y"}]), manual_time)
    first, second, third = (cell.feed_frames() for _ in range(3))
    assert first["x"].mean() > 150 and second["x"].mean() < 6 and third["x"].mean() > 150
    assert all(frames["y"].mean() > 150 for frames in (first, second, third))
    assert cell.grab_counts() == {"x": 3, "y": 3}


@pytest.mark.parametrize("body", ["stylus", "cone", "cylinder", "needle"])
def test_region_rendering_equals_the_whole_frame_render(body: str) -> None:
    """The cell renders only the tool's region into a cached background; the result must be
    the renderer's whole-frame image within one grey level of rounding."""
    import dataclasses

    from pivotd.drivers.sim.render import render_view

    base = load_scene(ROOT / "config" / "scenes" / "default.yaml")
    tool = dataclasses.replace(base.tool, body=body, body_radius_mm=None, asymmetry=0.01,
                               wear_flat_mm=0.01)
    cell = world.SimCell.from_scene(dataclasses.replace(base, tool=tool))
    poses = [((0.3, -0.2, 0.5), 30.0, 45.0), ((2.5, 0.0, 0.0), 0.0, 20.0),
             ((0.0, 0.0, 4.0), 0.0, 10.0)]
    for point, azimuth, tilt in poses:
        joints = reorient_about_point(NOMINAL_TCP, point, azimuth, tilt)
        pivot, axis = cell.true_pivot_mm(joints), cell.true_axis(joints)
        view = "x"
        cond = cell.imaging[view]
        camera = cell.camera_models[view]
        assert cell._tool_region(camera, pivot, axis, cond) is not None  # the fast path
        quiet = dataclasses.replace(cond, noise_sigma_grey=0.0, read_noise_grey=0.0)
        whole = render_view(cell.tool_shape, pivot, axis, camera, quiet)
        image, truth = cell._tool_image(view, pivot, axis, cond)
        diff = np.abs(np.floor(image + 0.5) - whole.image.astype(np.float32))
        assert diff.max() <= 1.0 and diff.mean() < 0.01
        assert truth.centre_px == pytest.approx(whole.truth.centre_px, abs=1e-9)
        assert truth.radius_px == pytest.approx(whole.truth.radius_px, abs=1e-12)
