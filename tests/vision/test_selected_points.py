"""Each method's selected points (MethodResult.selected_px) on rendered images with known truth."""

from __future__ import annotations

import json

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
from pivotd.vision import ALL_METHODS, VisionConfig, locate

REALISTIC = ImagingConditions(second_object=True)


def _distance_to(points: np.ndarray, centre, radius: float) -> np.ndarray:
    return np.abs(np.hypot(points[:, 0] - centre[0], points[:, 1] - centre[1]) - radius)


def _rows(a: np.ndarray) -> set[tuple[float, float]]:
    return {(float(x), float(y)) for x, y in a}


@pytest.mark.parametrize("azimuth, tilt", [(40.0, 30.0), (250.0, 10.0)])
def test_selected_points_lie_on_the_true_edge(azimuth: float, tilt: float) -> None:
    """A stylus: the whole tip area is on the sphere, so every method's points are."""
    pair = render_pair(ToolShape(), (0.02, -0.01, 0.0), azimuth, tilt, REALISTIC,
                       rng=np.random.default_rng(5))
    for view, rv in zip(("x", "y"), pair, strict=True):
        m = locate(rv.image, view, azimuth, tilt)
        tip = _rows(m.tip_points_px)
        assert set(m.methods) == set(ALL_METHODS)
        for name, r in m.methods.items():
            pts = r.selected_px
            assert pts.shape == (r.n_points, 2) and pts.dtype == float, name
            assert r.n_points >= 100, name
            assert _rows(pts) <= tip, name  # a subset of the tip-area edge points
            d = _distance_to(pts, rv.truth.centre_px, rv.truth.radius_px)
            assert d.max() < 1.0, (name, d.max())  # on the rendered edge, within 1 px
            assert np.median(d) < 0.1, (name, np.median(d))
            # the method's own circle goes through its points
            assert r.circle is not None
            assert _distance_to(pts, r.circle.centre_px, r.circle.r).max() < 0.5
        assert len(m.methods["raw"].selected_px) == len(m.tip_points_px)


def test_the_cone_flanks_are_left_out_by_the_winner() -> None:
    pair = render_pair(ToolShape(body="cone"), (0.02, -0.01, 0.0), 250.0, 10.0, REALISTIC,
                       rng=np.random.default_rng(5))
    for view, rv in zip(("x", "y"), pair, strict=True):
        truth, r = rv.truth.centre_px, rv.truth.radius_px
        # from the tip area (no arc selection) the raw data holds flank points
        m = locate(rv.image, view, 250.0, 10.0, VisionConfig(arc_selection=False))
        assert _distance_to(m.methods["raw"].selected_px, truth, r).max() > 2.0  # the flanks
        for name in (m.method, "ransac", "curvature"):
            assert _distance_to(m.methods[name].selected_px, truth, r).max() < 1.0, name
        # between the tangent points there are none, for any method
        m = locate(rv.image, view, 250.0, 10.0)
        assert _distance_to(m.tip_points_px, truth, r).max() < 0.5


def test_a_wear_flat_is_left_out_of_the_selected_points() -> None:
    pair = render_pair(ToolShape(wear_flat_mm=0.02), (0.0, 0.0, 0.0), 20.0, 30.0,
                       ImagingConditions(), rng=np.random.default_rng(0))
    for view, rv in zip(("x", "y"), pair, strict=True):
        truth, r = rv.truth.centre_px, rv.truth.radius_px
        m = locate(rv.image, view, 20.0, 30.0, VisionConfig(arc_selection=False))
        raw = _distance_to(m.methods["raw"].selected_px, truth, r)
        assert raw.max() > 4.0  # the flat's points, a few px inside the true circle
        kept = _distance_to(m.methods[m.method].selected_px, truth, r)
        assert kept.max() < 1.0, kept.max()  # the winner kept none of them
        assert m.methods[m.method].n_points < len(m.tip_points_px)
        # the arc selection splits the arc at the flat's corners: two arcs, no flat point
        m = locate(rv.image, view, 20.0, 30.0)
        assert len(m.arcs_deg) == 2 and m.arc_ends[0][1] == m.arc_ends[1][0] == "corner"
        assert _distance_to(m.tip_points_px, truth, r).max() < 0.5


def test_left_entry_points_are_in_the_original_image() -> None:
    rv = render_view(ToolShape(), (0.01, 0.0, 0.0), tool_axis(0, 20), CameraModel("x"),
                     REALISTIC, rng=np.random.default_rng(8))
    mirrored = np.ascontiguousarray(rv.image[:, ::-1])
    m = locate(mirrored, "x", 0.0, 20.0, VisionConfig(entry_side="left"))
    centre = (2447 - rv.truth.centre_px[0], rv.truth.centre_px[1])
    for r in m.methods.values():
        assert _distance_to(r.selected_px, centre, rv.truth.radius_px).max() < 1.0
        assert r.selected_px[:, 0].max() > centre[0] + 0.9 * rv.truth.radius_px  # tip right


def test_points_stay_out_of_the_json_repr_and_comparison() -> None:
    rv = render_pair(ToolShape(), (0, 0, 0), 0.0, 0.0, ImagingConditions(),
                     rng=np.random.default_rng(1))[0]
    m = locate(rv.image, "x", 0.0, 0.0)
    text = json.dumps(m.as_dict())
    assert "selected" not in text and len(text) < 3000
    r = m.methods["poly"]
    assert "selected_px" not in repr(r)
    assert r == type(r)(**{**r.__dict__, "selected_px": np.zeros((1, 2))})
    failed = type(r)("svr", None, 0, float("nan"), -1.0, None, "refused")
    assert failed.selected_px.shape == (0, 2)
