"""Vision steps tested where a simpler step would give a different answer (part 5).

Each test names the simpler replacement it rules out: the algebraic (Hyper) fit for the LM
geometric fit, a fixed threshold for Otsu, no blur for the blur, r_ref / 2 for Eq. 99's
plateau, "the x view" for the z-view rule, the rightmost of all contours for "the rightmost of
the two largest", the tip-area points for the sphere arc, curvature on the arc alone for the
curvature over the outline, and a fixed trial count for the RANSAC consensus stop.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.optimize import least_squares

from pivotd.vision import VisionConfig, locate
from pivotd.vision.circlefit import geometric_fit, hyper_fit
from pivotd.vision.contour import tool_contour
from pivotd.vision.difference import MethodShift, ViewDifference, pair_difference
from pivotd.vision.fitvalue import _eq99
from pivotd.vision.methods import (
    TipData,
    ransac_consensus,
    select_curvature,
)
from pivotd.vision.preprocess import segment
from pivotd.vision.types import Circle

sys.path.insert(0, str(Path(__file__).resolve().parent))
from independent_render import pencil_profile, render_side_on  # noqa: E402

PPMM = 359.774


def _geometric_cost(pts: np.ndarray, c: Circle) -> float:
    return float(((np.hypot(pts[:, 0] - c.cx, pts[:, 1] - c.cy) - c.r) ** 2).sum())


# --- LM geometric fit vs the algebraic (Hyper) fit -------------------------------------------
def test_lm_reaches_the_geometric_optimum_where_hyper_does_not() -> None:
    # an elliptical arc (an out-of-round tip, 180 x 150 px, +-120 deg): the geometric and the
    # algebraic fit weigh the misfit differently, their centres differ by 0.19 px
    th = np.radians(np.linspace(60.0, 300.0, 200))
    pts = np.column_stack([1000 + 180 * np.cos(th), 800 + 150 * np.sin(th)])
    lm = geometric_fit(pts, max_iterations=50)
    hyper = hyper_fit(pts)
    ref = least_squares(lambda p: np.hypot(pts[:, 0] - p[0], pts[:, 1] - p[1]) - p[2],
                        [hyper.cx, hyper.cy, hyper.r], xtol=1e-14, ftol=1e-14, gtol=1e-14).x
    assert np.allclose([lm.cx, lm.cy, lm.r], ref, atol=1e-6)  # the geometric optimum
    assert math.hypot(lm.cx - hyper.cx, lm.cy - hyper.cy) > 0.15  # Hyper is not
    assert _geometric_cost(pts, lm) < _geometric_cost(pts, hyper) - 4.0


# --- Otsu and the blur vs a fixed threshold / no blur -----------------------------------------
def test_otsu_finds_the_tool_under_a_dim_backlight_where_a_fixed_threshold_fails() -> None:
    rng = np.random.default_rng(0)
    img = np.full((200, 300), 70, np.uint8)  # background 70 DN: a dim backlight
    img[80:120, 100:] = 12
    img = cv2.GaussianBlur(img, (0, 0), 1.2)
    img = np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    mask = segment(img, 5, 5)
    assert abs(int((mask > 0).sum()) - 40 * 200) < 40  # the tool, to a few edge pixels
    _, fixed = cv2.threshold(img, 127, 255, cv2.THRESH_BINARY_INV)
    assert int((fixed > 0).sum()) == img.size  # mid-grey: everything is "tool"


def test_the_blur_before_otsu_keeps_one_tool_region_under_heavy_noise() -> None:
    rng = np.random.default_rng(1)
    img = np.full((200, 300), 200.0)
    img[80:120, 100:] = 60.0
    img = np.clip(img + rng.normal(0, 45, img.shape), 0, 255).astype(np.uint8)
    counts = {}
    for k in (1, 5):
        contours, _ = cv2.findContours(segment(img, k, 5), cv2.RETR_LIST,
                                       cv2.CHAIN_APPROX_NONE)
        counts[k] = len(contours)
    assert counts[5] == 1 and counts[1] > 20


# --- Eq. 99: the plateau starts at (r_ref - N) / 2 --------------------------------------------
def test_eq99_plateau_region_and_values() -> None:
    circle, ring = Circle(0.0, 0.0, 180.0), 6.0
    r_big, r_small = 174.0, 87.0  # R = r_ref - N, r = (r_ref - N) / 2 (not r_ref / 2 = 90)
    plateau = -100.0 / (r_big - r_small + 1.0) - 1.0
    d = np.array([0.0, 50.0, 87.0, 88.0, 89.5, 130.0, 174.0, 174.5, 300.0])
    v = _eq99(d, circle, ring)
    assert np.allclose(v[:3], plateau)  # flat up to r
    assert v[3] < plateau and v[4] < v[3]  # already descending at 88 and 89.5 (< 90)
    assert v[5] == pytest.approx(-100.0 / 88.0 * (130.0 - 87.0 + 1.0) - 1.0)
    assert v[6] == pytest.approx(-101.0)  # -101 at R
    assert v[7] == v[8] == -105.0  # beyond R


# --- which view gives the z shift ---------------------------------------------------------------
def _view(view: str, fit: float, shift: tuple[float, float]) -> ViewDifference:
    ms = MethodShift("raw", shift, fit)
    return ViewDifference(view, shift, "raw", fit, {"raw": ms}, None, "bottom")  # type: ignore


@pytest.mark.parametrize(("fx", "fy", "view", "z"), [
    (0.90, 0.95, "y", -3.0), (0.97, 0.95, "x", 2.5), (0.95, 0.95, "x", 2.5)])
def test_the_z_shift_comes_from_the_view_with_the_better_fit(fx: float, fy: float, view: str,
                                                             z: float) -> None:
    d = pair_difference(_view("x", fx, (2.5, 0.1)), _view("y", fy, (-3.0, 0.2)))
    assert d.z_view == view and d.z_shift_px == z  # a tie goes to the x view


def test_the_measurer_weights_z_by_the_z_view() -> None:
    from pivotd.procedure.vision_measurer import VisionMeasurer

    # the y image's tip carries a dust particle: its fit is worse, z comes from x
    img = render_side_on(pencil_profile(0.5, 15.0, 1.2), (700.3, 600.6), seed=1)
    dusty = img.copy()
    cv2.circle(dusty, (520, 560), 6, 30, -1)
    m = VisionMeasurer()
    try:
        m.set_reference(img, img, 0.0, 0.0)
        shift = m.shift(img, dusty, 0.0, 0.0)
        assert shift.z_weight_x == 1.0
        # the record names the arc each view used (75 deg each side: a 15 deg cone)
        arcs = shift.as_record()["x"]["arcs_deg"]
        assert len(arcs) == 1 and arcs[0] == pytest.approx([75.0, -75.0], abs=1.5)
        shift = m.shift(dusty, img, 0.0, 0.0)
        assert shift.z_weight_x == 0.0
    finally:
        m.close()


# --- the two largest contours -------------------------------------------------------------------
def test_only_the_two_largest_contours_compete_for_the_tool() -> None:
    mask = np.zeros((300, 400), np.uint8)
    mask[120:180, 150:] = 255          # the tool (largest), enters from the right
    mask[220:290, 20:200] = 255        # a fixture (second largest), left
    mask[10:40, 330:] = 255            # a small bar further right, also on the right border
    contour = tool_contour(mask, 100.0)
    # the rightmost of the two largest is the tool; "the rightmost of all" would be the bar
    assert contour[:, 1].min() >= 119 and contour[:, 1].max() <= 180
    mask[120:180, 150:] = 0
    mask[130:150, 360:] = 255          # now the tool is small: third largest
    contour = tool_contour(mask, 100.0)
    assert contour[:, 1].min() < 40     # the bar (now second largest and rightmost) wins


# --- the sphere arc vs the tip area; curvature over the outline; the RANSAC stop --------------
def test_the_arc_selection_is_what_makes_the_pencil_exact() -> None:
    centre = (700.31, 600.77)
    img = render_side_on(pencil_profile(0.74, 10.0, 1.3), centre, seed=3)
    wide = VisionConfig(tip_area_px=420.0, arc_selection=False)  # a tip area reaching the flank
    m_area = locate(img, "x", 0.0, 0.0, wide)
    m_arc = locate(img, "x", 0.0, 0.0, VisionConfig(tip_area_px=420.0))
    def err(c: tuple[float, float] | None) -> float:
        assert c is not None
        return math.hypot(c[0] - centre[0], c[1] - centre[1])

    # the tip area holds flank points: the raw data's circle is pulled behind the centre
    assert err(m_area.methods["raw"].centre_px) > 0.2
    # between the tangent points every method is exact, raw data included
    assert all(err(r.centre_px) < 0.02 for r in m_arc.methods.values())
    assert m_arc.arc_ends == (("tangent", "tangent"),)
    assert m_arc.arc_deg == pytest.approx((80.0, -80.0), abs=1.0)


def test_curvature_over_the_outline_can_select_the_arc_ends() -> None:
    r = 180.0
    th = np.radians(np.arange(90.0, 270.0, 0.25))
    arc = np.column_stack([1000 + r * np.cos(th), 800 + r * np.sin(th)])
    # the outline continues on the same circle beyond the arc's ends
    th_out = np.radians(np.arange(60.0, 300.0, 0.25))
    outline = np.column_stack([1000 + r * np.cos(th_out), 800 + r * np.sin(th_out)])
    index = np.arange(120, 120 + len(arc))

    def inside(q: np.ndarray) -> np.ndarray:
        return np.hypot(q[:, 0] - 1000, q[:, 1] - 800) < r

    cfg = VisionConfig()
    on_arc = TipData(arc, (1.0, 0.0), Circle(1000.0, 800.0, r), inside)
    whole = TipData(arc, (1.0, 0.0), Circle(1000.0, 800.0, r), inside, outline=outline,
                    outline_index=index)
    alone, over = select_curvature(on_arc, cfg), select_curvature(whole, cfg)
    n = cfg.curvature_step + cfg.curvature_neighbours
    assert not alone[:n].any() and not alone[-n:].any()  # the ends can never be selected
    assert over.all()  # with the outline around them, they are


def test_ransac_stops_at_consensus_and_spends_the_limit_without_it() -> None:
    rng = np.random.default_rng(2)
    th = np.radians(np.linspace(100, 260, 400))
    pts = np.column_stack([np.cos(th), np.sin(th)]) * 180 + rng.normal(0, 0.03, (400, 2))
    cfg = VisionConfig()
    inl, drawn, reached = ransac_consensus(pts, 0.3, cfg)
    assert reached and drawn == cfg.ransac_batch and inl.mean() > 0.99
    # 30 % gross errors: the 90 % consensus cannot be reached, the largest set is kept
    bad = pts.copy()
    bad[::3] += rng.normal(0, 5, bad[::3].shape)
    inl, drawn, reached = ransac_consensus(bad, 0.3, cfg)
    assert not reached and drawn == cfg.ransac_iterations
    assert inl[1::3].mean() > 0.95 and inl[::3].mean() < 0.2
