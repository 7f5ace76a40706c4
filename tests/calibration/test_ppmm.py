"""PPMM calibration (thesis Eq. 94): measured from robot moves, stored with the
transform, used instead of the nominal in the jobs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pivotd.calibration.camera_transform import (
    CameraToRobot,
    NominalCameraMapping,
    fit_camera_to_robot,
)
from pivotd.calibration.ppmm import (
    camera_ppmm,
    measure_grid_ppmm,
    measured_cell,
    ppmm_from_moves,
    vision_with_tip_prior,
)
from pivotd.daemon.persistence import ResultStore
from pivotd.daemon.service import transform_from_document
from pivotd.errors import DegenerateFit
from pivotd.procedure.jobs import CellSetup
from pivotd.vision import VisionConfig


def _rotation(ax: float, ay: float, az: float) -> np.ndarray:
    ax, ay, az = (math.radians(v) for v in (ax, ay, az))
    rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rz = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _grid(step: float = 0.4) -> np.ndarray:
    t = np.array([-step / 2, step / 2])
    return np.array(np.meshgrid(t, t, t, indexing="ij")).reshape(3, -1).T


def _camera_shifts(moves: np.ndarray, ppmm: float, rot: np.ndarray, view: str,
                   sign: int = 1, noise_px: float = 0.0, seed: int = 0) -> np.ndarray:
    """Reference - current image shifts (px) a telecentric camera sees for the moves (mm)."""
    e_u = rot @ np.array([0.0, 0.0, 1.0])
    e_v = rot @ (sign * (np.array([1.0, 0, 0]) if view == "x" else np.array([0, 1.0, 0])))
    s = -ppmm * np.column_stack([moves @ e_u, moves @ e_v])
    return s + np.random.default_rng(seed).normal(0.0, noise_px, s.shape)


def test_ppmm_is_recovered_from_moves_for_any_camera_rotation_and_sign() -> None:
    moves = _grid()
    for ppmm, rot, sign in ((359.95, _rotation(0.3, -0.2, 0.4), 1),
                            (412.0, _rotation(-2.0, 1.5, 5.0), -1),
                            (120.5, np.eye(3), 1)):
        cam = camera_ppmm(_camera_shifts(moves, ppmm, rot, "x", sign), moves)
        assert cam.ppmm == pytest.approx(ppmm, rel=1e-9)
        assert abs(cam.anisotropy) < 1e-9 and cam.rms_px < 1e-9


def test_ppmm_under_noise_and_the_nominal_would_be_wrong() -> None:
    moves = _grid()
    shifts = _camera_shifts(moves, 359.52, _rotation(0.2, 0.3, -0.3), "y", noise_px=0.01)
    cam = camera_ppmm(shifts, moves)
    # 0.01 px noise over 144 px moves: the PPMM within 1e-4; the nominal 359.774 is 7e-4 off
    assert cam.ppmm == pytest.approx(359.52, rel=1e-4)
    assert abs(cam.ppmm - 359.774) > 0.2
    assert cam.rms_px == pytest.approx(0.01, rel=0.6)


def test_non_square_pixels_show_as_anisotropy() -> None:
    moves = _grid()
    shifts = _camera_shifts(moves, 360.0, np.eye(3), "x") * np.array([1.0, 1.01])
    cam = camera_ppmm(shifts, moves)
    assert cam.anisotropy == pytest.approx(0.01, rel=1e-6)
    assert cam.ppmm == pytest.approx(360.0 * 1.005, rel=1e-9)


@pytest.mark.parametrize("moves", [
    np.zeros((3, 3)),  # too few
    np.column_stack([np.linspace(0, 1, 8), np.zeros(8), np.zeros(8)]),  # along one axis only
])
def test_degenerate_moves_are_refused(moves: np.ndarray) -> None:
    shifts = np.column_stack([moves[:, 2], moves[:, 0]]) * 360.0
    with pytest.raises(DegenerateFit, match="PPMM"):
        camera_ppmm(shifts, moves)


def test_both_cameras_y_scale_and_the_width_cross_check() -> None:
    moves = _grid()
    xs = _camera_shifts(moves, 359.95, np.eye(3), "x")
    ys = _camera_shifts(moves, 359.52, np.eye(3), "y")
    cal = ppmm_from_moves(xs, ys, moves, tip_radius_mm=0.5,
                          reference_radius_px=(0.5 * 359.95, 0.5 * 359.52 - 0.18))
    assert cal.ppmm == pytest.approx((359.95, 359.52), rel=1e-9)
    assert cal.y_scale == pytest.approx(359.95 / 359.52, rel=1e-9)
    # Eq. 94 from the tip width (2 r px / 2 r mm): reported, not used
    assert cal.x.width_ppmm == pytest.approx(359.95, rel=1e-9)
    assert cal.y.width_ppmm == pytest.approx(359.52 - 0.36, rel=1e-9)
    assert cal.as_dict()["y"]["width_ppmm"] == pytest.approx(359.16, abs=1e-6)


def test_grid_step_rebuilds_the_camera_points_with_the_measured_y_scale() -> None:
    moves = _grid()
    xs = _camera_shifts(moves, 359.95, np.eye(3), "x")
    ys = _camera_shifts(moves, 359.52, np.eye(3), "y")
    points = [{"shift_px": (tuple(x), tuple(y)), "camera_px": None}
              for x, y in zip(xs, ys, strict=True)]
    cal, cam = measure_grid_ppmm(points, list(moves), None, None)
    assert all("shift_px" not in p for p in points)
    cam = np.asarray(cam)
    # the y image in x-image px: a y move of d mm shows as 359.95 d in both camera axes
    assert np.allclose(np.abs(cam[:, 1]), 359.95 * np.abs(moves[:, 1]), atol=1e-6)
    transform = fit_camera_to_robot(cam, moves)
    assert transform.rms_mm < 1e-9
    # with the nominal y_scale (1) the y column would carry the y camera's own scale
    assert transform.mm_per_px[1] == pytest.approx(1 / 359.95, rel=1e-9)
    assert cal.y_scale == pytest.approx(359.95 / 359.52)


def test_stored_ppmm_round_trips_and_replaces_the_nominal(tmp_path) -> None:
    transform = CameraToRobot(np.eye(3, 4) / 360.0, np.zeros((8, 3)), 1e-4, 2e-4,
                              ppmm=(359.95, 359.52), y_scale=359.95 / 359.52)
    store = ResultStore(tmp_path)
    store.save_transform(transform.matrix, {"rms_mm": 1e-4, "ppmm_px_per_mm": transform.ppmm,
                                            "y_scale": transform.y_scale})
    loaded = transform_from_document(store.load_transform_document())
    assert loaded.ppmm == pytest.approx((359.95, 359.52)) and loaded.y_scale == transform.y_scale
    cell = CellSetup((0.0, 0.0, 0.0), NominalCameraMapping(359.774, 1, -1))
    measured = measured_cell(cell, loaded)
    assert measured.mapping.ppmm == pytest.approx(359.95)
    assert measured.mapping.image_y_sign_y == -1  # the configured signs stay
    assert measured.y_scale == pytest.approx(359.95 / 359.52)
    # no measurement (an old transform file): the nominal stays
    old = transform_from_document({"transform": np.eye(3, 4).tolist()})
    assert old.ppmm is None and measured_cell(cell, old) is cell
    assert measured_cell(cell, None) is cell
    # a hand-broken PPMM is ignored, not trusted
    broken = transform_from_document({"transform": np.eye(3, 4).tolist(),
                                      "ppmm_px_per_mm": [359.9, -1.0]})
    assert broken.ppmm is None


def test_tool_table_radius_becomes_the_vision_prior() -> None:
    cfg = vision_with_tip_prior(VisionConfig(), 0.74, 359.95)
    assert cfg.tip_radius_px == pytest.approx(0.74 * 359.95)
    explicit = VisionConfig(tip_radius_px=100.0)
    assert vision_with_tip_prior(explicit, 0.74, 359.95) is explicit
