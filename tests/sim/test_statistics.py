"""Repeatability and resolution statistics of the simulated cell, robot and cameras."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from sim_support import ManualTime, make_cell, small_scene

from pivotd.drivers.sim.scene import load_scene
from pivotd.joints import Joints

ROOT = Path(__file__).resolve().parents[2]
A = Joints(0.2, -0.1, 120.0, 0.0, 0.0)
B = Joints(1.5, 1.0, 121.0, 20.0, 10.0)


def visits(manual_time: ManualTime, n: int, **robot: float) -> np.ndarray:
    """True joints after each of n arrivals at A (coming from B every time), shape (n, 5)."""
    cell, driver = make_cell(small_scene(robot={"home": {"z": 120.0}, **robot}), manual_time)
    out = []
    for _ in range(n):
        driver.move(B)
        out.append(driver.move(A).as_array())
    return np.array(out)


def test_robot_repeatability_is_the_scene_sigma(manual_time: ManualTime) -> None:
    n = 150
    true = visits(manual_time, n)
    err = true - A.as_array()
    std = err.std(axis=0, ddof=1)
    # 1 um and 0.001 deg (scene defaults); the sample std of 150 draws is within ~+-17 %
    np.testing.assert_allclose(std[:3], 0.001, rtol=0.2)
    np.testing.assert_allclose(std[3:], 0.001, rtol=0.2)
    np.testing.assert_allclose(err.mean(axis=0), 0.0, atol=4 * 0.001 / np.sqrt(n))


def test_larger_repeatability_scales(manual_time: ManualTime) -> None:
    true = visits(manual_time, 60, repeatability_mm=0.01, repeatability_deg=0.0)
    std = (true - A.as_array()).std(axis=0, ddof=1)
    np.testing.assert_allclose(std[:3], 0.01, rtol=0.3)
    assert np.all(std[3:] == 0.0)


@pytest.mark.parametrize(("resolution", "commanded", "arrives"), [
    (0.001, 0.0004, 0.0), (0.001, 0.0006, 0.001), (0.001, 0.1234567, 0.123),
    (0.01, 0.004, 0.0), (0.01, 0.006, 0.01), (0.01, 0.0149, 0.01), (0.01, -0.026, -0.03),
])
def test_command_resolution_rounds_the_target(manual_time: ManualTime, resolution: float,
                                              commanded: float, arrives: float) -> None:
    cell, driver = make_cell(small_scene(robot={
        "home": {"z": 120.0}, "repeatability_mm": 0.0, "repeatability_deg": 0.0,
        "command_resolution_mm": resolution}), manual_time)
    true = driver.move(Joints(commanded, -commanded, 120.0 + commanded, 0.0, 0.0))
    assert true.x == pytest.approx(arrives, abs=1e-12)
    assert true.y == pytest.approx(-arrives, abs=1e-12)
    assert true.z == pytest.approx(120.0 + arrives, abs=1e-9)


def test_coarse_robot_scene_has_10um_steps(manual_time: ManualTime) -> None:
    scene = load_scene(ROOT / "config" / "scenes" / "coarse-robot.yaml")
    cell, driver = make_cell(scene, manual_time)
    targets = [Joints(0.004 + 0.001 * k, 0.0, 120.0, 0.0, 0.0) for k in range(30)]
    offsets = [driver.move(t).x - round(t.x / 0.01) * 0.01 for t in targets]
    # the arrivals scatter by 5 um around the 10 um grid, never around the commanded value
    assert np.std(offsets, ddof=1) == pytest.approx(0.005, rel=0.35)
    assert abs(np.mean(offsets)) < 3 * 0.005 / np.sqrt(30)


def test_encoder_reports_the_truth_to_its_resolution(manual_time: ManualTime) -> None:
    cell, driver = make_cell(small_scene(), manual_time)
    for k in range(20):
        true = driver.move(Joints(0.01 * k, 0.3, 120.0 - 0.02 * k, 3.0 * k, 1.5 * k)).as_array()
        reported = cell.controller.reported_joints.as_array()
        assert np.max(np.abs(reported - true)) <= 0.5e-4 + 1e-12
        np.testing.assert_allclose(reported / 1e-4, np.round(reported / 1e-4), atol=1e-6)


def edge_positions(image: np.ndarray, cx: float, cy: float, r: float,
                   level: float) -> tuple[float, float]:
    """Sub-pixel left edge on the centre row and top edge on the centre column (px)."""
    def first_crossing(profile: np.ndarray, start: int) -> float:
        i = start + int(np.argmax(profile[start:] < level))
        a, b = profile[i - 1], profile[i]
        return (i - 1) + (a - level) / (a - b)

    row = image[round(cy)].astype(float)
    column = image[:, round(cx)].astype(float)
    return (first_crossing(row, max(int(cx - r) - 20, 1)),
            first_crossing(column, max(int(cy - r) - 20, 1)))


def test_image_repeatability_static_and_after_moves(manual_time: ManualTime) -> None:
    """At rest the tip's image position scatters by the image noise only (hundredths of a
    px); after repeated moves it scatters by the robot's repeatability seen through the true
    kinematics: image x (robot z) by 1 um, image y (robot x) by sqrt(1 + (120 mm * 0.001 deg)^2)
    um, because the tilt noise swings the 120 mm tool about the flange."""
    ppmm = 360.0
    scene = small_scene(cameras={"x": {"ppmm": ppmm}, "y": {"ppmm": ppmm}})
    cell, driver = make_cell(scene, manual_time)
    level = 0.5 * (225.0 * 0.98 + 20.0)
    r = 0.5 * ppmm
    truth = cell.render_view("x", noise=False).truth
    static = np.array([edge_positions(cell.grab("x").image, *truth.centre_px, r, level)
                       for _ in range(12)])
    assert np.all(static.std(axis=0, ddof=1) < 0.08)
    moved = []
    for _ in range(40):
        driver.move(B)
        driver.move(A)
        truth = cell.render_view("x", noise=False).truth
        moved.append(edge_positions(cell.grab("x").image, *truth.centre_px, r, level))
    std_um = np.array(moved).std(axis=0, ddof=1) / ppmm * 1000.0
    lever_um = 120.0 * np.radians(0.001) * 1000.0
    assert std_um[0] == pytest.approx(1.0, rel=0.35)  # image x: robot z
    assert std_um[1] == pytest.approx(np.hypot(1.0, lever_um), rel=0.35)  # image y: robot x
