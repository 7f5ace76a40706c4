"""Acceptance-audit cases: implausible circles and wrong entry sides are refused, the tilt
range, the regressions' selection distance from the prediction uncertainty, strict JSON with a
failed method, and the difference by bottom and by centre per method."""

from __future__ import annotations

import json
import math
import sys

import cv2
import numpy as np
import pytest

from pivotd.drivers.sim.render import (
    CameraModel,
    ImagingConditions,
    ToolShape,
    render_pair,
    render_view,
    tool_axis,
)
from pivotd.errors import VisionError
from pivotd.vision import ALL_METHODS, VisionConfig, difference, locate, make_reference
from pivotd.vision.circlefit import geometric_fit
from pivotd.vision.contour import tool_contour
from pivotd.vision.methods import TipData, _polar, select_poly, select_svr
from pivotd.vision.preprocess import segment
from pivotd.vision.types import Circle, MethodResult, ViewMeasurement

# ``pivotd.vision.locate`` is the function; the module is needed for TipArea / implausible
locate_module = sys.modules["pivotd.vision.locate"]
REALISTIC = ImagingConditions(second_object=True)


def err(a, b) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])


def tiny_tip_view(view: str = "x"):
    """A 0.1 mm tip (36 px) on a 0.05 mm stem at azimuth 30, tilt 40: the audit's case."""
    shape = ToolShape(tip_radius_mm=0.1, body="stylus", body_radius_mm=0.05)
    return render_view(shape, (0.0, 0.0, 0.0), tool_axis(30, 40), CameraModel(view), REALISTIC,
                       rng=np.random.default_rng(0))


def mirrored_view(second_object: bool = True) -> np.ndarray:
    """A stylus entering from the left (the image mirrored), with or without the dark block
    (which then sits on the right border)."""
    rv = render_view(ToolShape(), (0.01, 0.0, 0.0), tool_axis(0, 20), CameraModel("x"),
                     ImagingConditions(second_object=second_object),
                     rng=np.random.default_rng(8))
    return np.ascontiguousarray(rv.image[:, ::-1])


# --- 1. implausible circles, the entry side, the score floor -------------------------------
def test_tiny_tip_on_a_stem_is_located_by_its_arc_or_refused_never_at_25000_px() -> None:
    rv = tiny_tip_view()
    assert rv.truth.radius_px == pytest.approx(35.98, abs=0.01)
    # the sphere arc between the stem corners: located exactly
    m = locate(rv.image, "x", 30.0, 40.0)
    assert err(m.centre_px, rv.truth.centre_px) < 0.02
    assert m.arc_ends == (("corner", "corner"),)
    assert 120.0 < m.arc_deg[0] < 150.0 and -150.0 < m.arc_deg[1] < -120.0
    # from the tip area (no arc selection), without the plausibility checks the winner is a
    # ~25,600 px circle far outside the frame; with them it is refused
    lax = VisionConfig(plausible_radius_factor=(1e-6, 1e6), plausible_centre_factor=1e6,
                       plausible_min_arc_deg=0.0, min_score=-2.0, arc_selection=False)
    garbage = locate(rv.image, "x", 30.0, 40.0, lax)
    assert garbage.radius_px > 5000 and garbage.centre_px[0] < -2000
    assert garbage.methods[garbage.method].score < -0.5
    with pytest.raises(VisionError, match=r"no plausible tip circle in view x .*radius \d{4,5}\.\d "
                                          r"px outside 0.4..4 x the tip area \(250 px\)"):
        locate(rv.image, "x", 30.0, 40.0, VisionConfig(arc_selection=False))


def test_mirrored_tool_with_a_block_on_the_entry_border_is_refused() -> None:
    image = mirrored_view(second_object=True)
    lax = VisionConfig(plausible_radius_factor=(1e-6, 1e6), plausible_centre_factor=1e6,
                       plausible_min_arc_deg=0.0, min_score=-2.0)
    corner = locate(image, "x", 0.0, 20.0, lax)  # the block's corner, r 65 px, fit < -0.5
    assert 50.0 < corner.radius_px < 80.0  # the corner of the block, rounded by the blur
    assert corner.methods[corner.method].score < -0.5
    with pytest.raises(VisionError, match="no plausible tip circle in view x"):
        locate(image, "x", 0.0, 20.0)
    # the circle checks alone drop every circle; the score floor alone refuses it too
    only_floor = VisionConfig(plausible_radius_factor=(1e-6, 1e6), plausible_centre_factor=1e6,
                              plausible_min_arc_deg=0.0)
    with pytest.raises(VisionError, match=r"best fit value -0\.5\d \(ransac, r \d\d\.\d px\) < 0"):
        locate(image, "x", 0.0, 20.0, only_floor)
    # configured for a left entry, the same image locates
    m = locate(image, "x", 0.0, 20.0, VisionConfig(entry_side="left"))
    assert m.radius_px == pytest.approx(179.887, abs=0.1)


def test_tool_from_the_wrong_side_is_refused_in_the_contour_step() -> None:
    with pytest.raises(VisionError, match="no tool entering from the right"):
        locate(mirrored_view(second_object=False), "x", 0.0, 20.0)
    # a mask: a bar entering from the left only; from the right only; a floating blob
    mask = np.zeros((200, 300), np.uint8)
    cv2.rectangle(mask, (0, 80), (120, 120), 255, -1)
    with pytest.raises(VisionError, match="no tool entering from the right"):
        tool_contour(mask, 500.0, (1.0, 0.0))
    with pytest.raises(VisionError, match="no tool entering from the left"):
        tool_contour(mask, 500.0, (1.0, 0.0), "left")  # (the caller mirrors the mask)
    assert len(tool_contour(mask, 500.0)) > 0  # without a body direction: no entry check
    right = np.ascontiguousarray(mask[:, ::-1])
    c = tool_contour(right, 500.0, (1.0, 0.0))
    assert c[:, 0].max() == 299 and c[:, 0].min() == 179
    # a steep tool leaving through the bottom border, right of its tip, enters from the right
    steep = np.zeros((200, 300), np.uint8)
    cv2.line(steep, (100, 50), (160, 199), 255, 30)
    assert tool_contour(steep, 500.0, (0.37, 0.93))[:, 1].max() == 199
    blob = segment(np.where(cv2.circle(np.zeros((200, 300), np.uint8), (150, 100), 40, 1, -1),
                            20, 220).astype(np.uint8), 5, 5)
    with pytest.raises(VisionError, match="no tool entering"):
        tool_contour(blob, 500.0, (1.0, 0.0))


def test_implausible_circle_checks_with_numbers() -> None:
    th = np.radians(np.linspace(92, 268, 200))  # the cap of a 36 px tip pointing left
    pts = np.column_stack([1223.5 + 36 * np.cos(th), 1023.5 + 36 * np.sin(th)])
    area = locate_module.TipArea(pts, np.array([1187.5, 1023.5]), 50.0, lambda q: q[:, 0] > 0)
    cfg = VisionConfig()

    def why(circle: Circle, sel: np.ndarray = pts) -> str | None:
        return locate_module.implausible(circle, sel, area, (1.0, 0.0), cfg)

    assert why(Circle(1223.5, 1023.5, 36.0)) is None
    assert why(Circle(1223.5, 1023.5, 36.0), pts[90:110]) == "arc of 17 deg < 40 deg"
    assert why(Circle(-13903.0, 21950.0, 25821.0)).startswith("radius 25821.0 px outside")
    assert why(Circle(1223.5, 1023.5, 19.0)) == ("radius 19.0 px outside 0.4..4 x the tip "
                                                  "area (50 px)")
    assert why(Circle(1223.5, 1050.5, 36.0)) == ("centre 27.0 px from one radius behind the "
                                                  "tip point (> 0.5 r = 18.0 px)")
    assert why(Circle(math.nan, 1023.5, 36.0)) == "non-finite circle"


def test_winner_below_the_score_floor_is_refused() -> None:
    pair = render_pair(ToolShape(), (0.0, 0.0, 0.0), 60.0, 25.0, REALISTIC,
                       rng=np.random.default_rng(3))
    m = locate(pair[0].image, "x", 60.0, 25.0)
    top = max((r for r in m.methods.values() if r.circle is not None), key=lambda r: r.score)
    best = top.score
    assert 0.9 < best < 1.0
    # the floor judges the best fit value (the winner margin only chooses among good ones)
    with pytest.raises(VisionError, match=rf"best fit value {best:.2f} \({top.name}, r 179\.\d "
                                          r"px\) < 0\.999"):
        locate(pair[0].image, "x", 60.0, 25.0, VisionConfig(min_score=0.999))


# --- 5. tilt range -------------------------------------------------------------------------
def test_tilt_minus_one_is_located_and_the_range_is_minus_one_to_fifty() -> None:
    cfg = VisionConfig()
    assert (cfg.min_tilt_deg, cfg.max_tilt_deg) == (-1.0, 50.0)
    for body, az in (("cone", 0.0), ("needle", 135.0)):
        pair = render_pair(ToolShape(body=body), (0.01, -0.02, 0.0), az, -1.0, REALISTIC,
                           rng=np.random.default_rng(4))
        for view, rv in zip(("x", "y"), pair, strict=True):
            m = locate(rv.image, view, az, -1.0)
            assert err(m.centre_px, rv.truth.centre_px) < 0.05
    blank = np.full((2048, 2448), 225, np.uint8)
    for tilt in (-1.5, 50.5):
        with pytest.raises(VisionError, match=rf"tilt {tilt:g} deg out of range -1..50 deg"):
            locate(blank, "x", 0.0, tilt)


# --- 3. selection distance from the prediction uncertainty --------------------------------
def _arc_tip(noise: float, seed: int = 0) -> TipData:
    rng = np.random.default_rng(seed)
    th = np.radians(np.linspace(95, 265, 600))
    pts = np.column_stack([1000 + 180 * np.cos(th), 800 + 180 * np.sin(th)])
    pts += rng.normal(0, noise, pts.shape)
    return TipData(points=pts, body_dir=(1.0, 0.0), rough=geometric_fit(pts),
                   inside=lambda q: np.hypot(q[:, 0] - 1000, q[:, 1] - 800) < 180)


def test_poly_distance_is_sigma_sqrt_one_plus_leverage() -> None:
    tip = _arc_tip(0.1)
    cfg = VisionConfig(selection_k=1.0)  # a tight band: the leverage decides at the margin
    s, rho = _polar(tip)
    x = np.vander(s, cfg.poly_degree + 1, increasing=True)
    p = cfg.poly_alpha * len(s) * np.eye(x.shape[1])
    p[0, 0] = 0.0
    hat = x @ np.linalg.solve(x.T @ x + p, x.T)  # the full 600 x 600 ridge hat matrix
    res = (rho - rho.mean()) - hat @ (rho - rho.mean())
    h = np.diag(hat)
    assert h[300] == pytest.approx(0.00508, abs=1e-4)  # mid-arc
    assert h[0] == pytest.approx(0.0508, abs=1e-3) and h[-1] == pytest.approx(0.0509, abs=1e-3)
    assert h.sum() == pytest.approx(5.14, abs=0.01)  # effective dof of the 7-term ridge fit
    expected = np.abs(res) <= 1.4826 * np.median(np.abs(res - np.median(res))) * np.sqrt(1.0 + h)
    keep = select_poly(tip, cfg)
    assert np.array_equal(keep, expected)
    assert 0.6 < keep.mean() < 0.75  # +-1 sigma of a Gaussian: 68 %


def test_svr_distance_is_the_held_out_residual_std() -> None:
    tip = _arc_tip(0.1, seed=1)
    cfg = VisionConfig()
    keep = select_svr(tip, cfg)
    assert keep.mean() > 0.99  # 3 held-out sigma keeps the Gaussian noise
    cut = select_svr(tip, VisionConfig(selection_k=1.0))
    assert 0.6 < cut.mean() < 0.76  # the held-out std is the noise std (0.1 px), not smaller
    # a small tip area (fewer than svr_max_points + 20 points): every other point held out
    small = TipData(points=tip.points[::8], body_dir=tip.body_dir, rough=tip.rough,
                    inside=tip.inside)
    assert 0.6 < select_svr(small, VisionConfig(selection_k=1.0)).mean() < 0.8


# --- 2. strict JSON when a method fails ----------------------------------------------------
def test_as_dict_writes_null_for_non_finite_numbers() -> None:
    failed = MethodResult("curvature", None, 0, math.nan, -1.0, None, "0 points")
    ok = MethodResult("raw", Circle(10.0, 20.0, 5.0), 40, 0.01, 0.95, (5.0, 20.0))
    m = ViewMeasurement("x", (10.0, 20.0), (5.0, 20.0), 5.0, "raw",
                        {"raw": ok, "curvature": failed}, np.zeros((0, 2)))
    doc = json.loads(json.dumps(m.as_dict(), allow_nan=False))
    assert doc["methods"]["curvature"]["rms_px"] is None
    assert doc["methods"]["curvature"]["centre_px"] is None
    assert doc["methods"]["raw"]["rms_px"] == 0.01 and doc["centre_px"] == [10.0, 20.0]


# --- 4. difference by bottom and by centre for every method --------------------------------
def test_difference_reports_both_modes_per_method() -> None:
    shape = ToolShape(body="cone")
    ref = render_pair(shape, (0.0, 0.0, 0.0), 0.0, 0.0, REALISTIC, rng=np.random.default_rng(1))
    refs = tuple(make_reference(rv.image, v) for v, rv in zip(("x", "y"), ref, strict=True))
    cur = render_pair(shape, (0.02, -0.01, 0.015), 200.0, 35.0, REALISTIC,
                      rng=np.random.default_rng(2))
    images = (cur[0].image, cur[1].image)
    by_bottom = difference(refs, images, 200.0, 35.0, mode="bottom")
    by_centre = difference(refs, images, 200.0, 35.0, mode="centre")
    for view, r, c in zip(("x", "y"), ref, cur, strict=True):
        tb = np.subtract(r.truth.bottom_px, c.truth.bottom_px)
        tc = np.subtract(r.truth.centre_px, c.truth.centre_px)
        vb, vc = getattr(by_bottom, view), getattr(by_centre, view)
        assert vb.mode == "bottom" and vc.mode == "centre"
        assert err(vb.shift_px, tb) < 0.1 and err(vc.shift_px, tc) < 0.1
        assert set(vb.methods) == set(ALL_METHODS)
        for name, ms in vb.methods.items():
            if ms.shift_px is None:
                continue
            assert ms.shift_px == ms.shift_bottom_px and ms.fit == ms.fit_bottom
            assert vc.methods[name].shift_px == ms.shift_centre_px
            assert vc.methods[name].fit == pytest.approx(ms.fit_centre)
            # the two translations differ by the radius change (reference - current) only
            r_ref = refs[0 if view == "x" else 1].measurement.methods[name].circle.r
            r_cur = vb.current.methods[name].circle.r
            assert ms.shift_bottom_px[0] - ms.shift_centre_px[0] == pytest.approx(
                -(r_ref - r_cur), abs=1e-9)
            assert ms.shift_bottom_px[1] == ms.shift_centre_px[1]
        winner = vb.methods[vb.method]
        assert err(winner.shift_centre_px, tc) < 0.1 and winner.fit_centre > 0.5
        assert err(winner.shift_bottom_px, winner.shift_centre_px) < 0.05
        assert vb.fit == max(m.fit_bottom for m in vb.methods.values())
    doc = json.loads(json.dumps(by_bottom.as_dict(), allow_nan=False))
    assert doc["z_view"] in ("x", "y") and doc["mode"] == "bottom"
    assert doc["z_shift_px"] == pytest.approx(doc[doc["z_view"]]["shift_px"][0])
    m0 = doc["x"]["methods"][doc["x"]["method"]]
    assert len(m0["shift_bottom_px"]) == 2 and len(m0["shift_centre_px"]) == 2
