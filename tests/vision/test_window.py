"""The tip window (pivotd/vision/window.py): the window's result is the full frame's (centre
within 0.002 px), and where it could differ the full frame is processed instead."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pivotd.drivers.sim.render import CameraModel, ImagingConditions, ToolShape, render_pair
from pivotd.vision import VisionConfig, locate
from pivotd.vision.window import (
    TipPrediction,
    Window,
    WindowMiss,
    locate_in_window,
    locate_with_fallback,
    tip_window,
)

W, H = 1600, 1280  # small frames: a window is a third of one
CAMERAS = (CameraModel("x", width_px=W, height_px=H, misalignment_deg=(0.3, -0.2, 0.4)),
           CameraModel("y", width_px=W, height_px=H, misalignment_deg=(-0.25, 0.35, -0.3)))
SAME_PX = 0.002


def _pair(body: str, azimuth: float, tilt: float, pivot=(0.0, 0.0, 0.0), seed: int = 3,
          second: bool = False):  # noqa: ANN202
    rng = np.random.default_rng(seed)
    return render_pair(ToolShape(body=body), pivot, azimuth, tilt,
                       ImagingConditions(second_object=second), cameras=CAMERAS, rng=rng)


def _off(a, b) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])


@pytest.mark.parametrize("body, azimuth, tilt, entry", [
    ("stylus", 20.0, 5.0, "right"), ("cone", 140.0, 45.0, "right"),
    ("needle", 250.0, 30.0, "right"), ("cylinder", 320.0, 20.0, "left"),
])
def test_the_window_gives_the_full_frames_result(body: str, azimuth: float, tilt: float,
                                                 entry: str) -> None:
    cfg = VisionConfig(entry_side=entry)
    rng = np.random.default_rng(7)
    for view, rv in zip("xy", _pair(body, azimuth, tilt, second=True), strict=True):
        image = rv.image[:, ::-1].copy() if entry == "left" else rv.image
        full = locate(image, view, azimuth, tilt, cfg)
        guess = np.add(full.centre_px, rng.uniform(-20.0, 20.0, 2))
        pred = TipPrediction((float(guess[0]), float(guess[1])), full.radius_px, 30.0)
        window = tip_window(pred, view, azimuth, tilt, image.shape, cfg)
        assert window is not None and window.width * window.height < 0.5 * W * H
        assert window.x0 % 16 == 0 and window.y0 % 16 == 0
        if entry == "left":  # the coarse grid counts from the entry side
            assert (W - window.x1) % 4 == 0
        # the camera's window (a copy of the pixels) and the frame cut in memory alike
        got = locate_in_window(window.crop(image).copy(), window, image.shape, view, azimuth,
                               tilt, cfg, pred)
        assert _off(got.centre_px, full.centre_px) <= SAME_PX
        assert _off(got.bottom_px, full.bottom_px) <= SAME_PX
        assert got.image_shape == image.shape and got.method == full.method
        assert got.tip_points_px[:, 0].min() >= window.x0
        # cut in memory, the tool is searched with the whole frame's coarse threshold: the
        # frame's own result (to the float rounding of OpenCV's vectorised blur)
        result = locate_with_fallback(image, window, view, azimuth, tilt, cfg, pred)
        assert result.fallback is None and result.window == window
        assert _off(result.measurement.centre_px, full.centre_px) <= 1e-6
        assert result.measurement.radius_px == pytest.approx(full.radius_px, abs=1e-6)


def test_a_prediction_off_by_more_than_the_window_falls_back_to_the_full_frame() -> None:
    cfg = VisionConfig()
    rv = _pair("stylus", 60.0, 25.0)[0]
    full = locate(rv.image, "x", 60.0, 25.0, cfg)
    # 150 px off with 10 px claimed: the window holds half the tip at best
    wrong = TipPrediction((full.centre_px[0] + 150.0, full.centre_px[1] - 150.0),
                          full.radius_px, 10.0)
    window = tip_window(wrong, "x", 60.0, 25.0, rv.image.shape, cfg)
    assert window is not None
    with pytest.raises(WindowMiss):
        locate_in_window(rv.image, window, rv.image.shape, "x", 60.0, 25.0, cfg, wrong)
    result = locate_with_fallback(rv.image, window, "x", 60.0, 25.0, cfg, wrong)
    assert result.fallback is not None and result.window == window
    assert result.measurement.centre_px == full.centre_px  # the full frame's own result


def test_a_second_object_entering_the_window_sends_it_to_the_full_frame() -> None:
    cfg = VisionConfig()
    rv = _pair("stylus", 0.0, 0.0)[0]
    full = locate(rv.image, "x", 0.0, 0.0, cfg)
    pred = TipPrediction(full.centre_px, full.radius_px, 20.0)
    window = tip_window(pred, "x", 0.0, 0.0, rv.image.shape, cfg)
    assert window is not None
    # a dark block across the window's top edge near its right corner, clear of the tool and
    # of the frame's edges: the frame ignores it (it enters from no side), in the window it is
    # a region entering from the top, farther right than the cut tool (tool_contour's pick)
    assert window.y0 >= 120
    image = rv.image.copy()
    image[window.y0 - 100: window.y0 + 160, window.x1 - 230:window.x1 - 30] = 25
    full_with_bar = locate(image, "x", 0.0, 0.0, cfg)
    assert _off(full_with_bar.centre_px, full.centre_px) < 0.05  # the frame still sees the tip
    with pytest.raises(WindowMiss, match="touches the window edge"):
        locate_in_window(image, window, image.shape, "x", 0.0, 0.0, cfg, pred)
    result = locate_with_fallback(image, window, "x", 0.0, 0.0, cfg, pred)
    assert result.fallback is not None
    assert result.measurement.centre_px == full_with_bar.centre_px


def test_a_window_cut_by_the_frame_edge() -> None:
    cfg = VisionConfig()
    # the pivot 1 mm towards the top of the x-image: the tip circle ~ 50 px from the edge
    rv = _pair("cone", 0.0, 0.0, pivot=(-1.0, 0.0, 0.0))[0]
    full = locate(rv.image, "x", 0.0, 0.0, cfg)
    assert full.centre_px[1] - full.radius_px < 150
    pred = TipPrediction(full.centre_px, full.radius_px, 25.0)
    window = tip_window(pred, "x", 0.0, 0.0, rv.image.shape, cfg)
    assert window is not None and window.y0 == 0 and window.open_edges(rv.image.shape)[1] is False
    result = locate_with_fallback(rv.image, window, "x", 0.0, 0.0, cfg, pred)
    assert result.fallback is None
    assert _off(result.measurement.centre_px, full.centre_px) <= SAME_PX


def test_a_radius_unlike_the_predicted_one_is_refused() -> None:
    cfg = VisionConfig()
    rv = _pair("stylus", 0.0, 10.0)[0]
    full = locate(rv.image, "x", 0.0, 10.0, cfg)
    pred = TipPrediction(full.centre_px, 1.3 * full.radius_px, 20.0)
    window = tip_window(pred, "x", 0.0, 10.0, rv.image.shape, cfg)
    assert window is not None
    with pytest.raises(WindowMiss, match="radius"):
        locate_in_window(rv.image, window, rv.image.shape, "x", 0.0, 10.0, cfg, pred)


def test_window_geometry_and_refusals() -> None:
    cfg = VisionConfig()
    shape = (H, W)
    # an uncertainty as large as the frame: no window (the full frame is cheaper)
    assert tip_window(TipPrediction((800.0, 640.0), 180.0, 900.0), "x", 0.0, 0.0, shape,
                      cfg) is None
    assert tip_window(TipPrediction((math.nan, 640.0), 180.0, 10.0), "x", 0.0, 0.0, shape,
                      cfg) is None
    w = Window(16, 32, 64, 48)
    assert (w.x1, w.y1, w.shape) == (80, 80, (48, 64))
    assert w.open_edges((80, 80)) == (True, True, False, False)
    assert Window(0, 0, W, H).is_full(shape)
    with pytest.raises(Exception, match="window image"):
        locate_in_window(np.zeros((40, 40), np.uint8), w, shape, "x", 0.0, 0.0, cfg)


def test_a_centre_off_the_prediction_is_refused() -> None:
    cfg = VisionConfig()
    rv = _pair("needle", 90.0, 15.0)[1]
    full = locate(rv.image, "y", 90.0, 15.0, cfg)
    # the window holds the tip (sized for 60 px), but the prediction claimed 1 px
    roomy = TipPrediction(full.centre_px, full.radius_px, 60.0)
    window = tip_window(roomy, "y", 90.0, 15.0, rv.image.shape, cfg)
    assert window is not None
    claimed = TipPrediction((full.centre_px[0] + 40.0, full.centre_px[1]), full.radius_px, 1.0)
    with pytest.raises(WindowMiss, match="centre 40.0 px from the prediction"):
        locate_in_window(rv.image, window, rv.image.shape, "y", 90.0, 15.0, cfg, claimed)
    got = locate_in_window(rv.image, window, rv.image.shape, "y", 90.0, 15.0, cfg, roomy)
    assert _off(got.centre_px, full.centre_px) <= SAME_PX
