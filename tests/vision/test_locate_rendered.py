"""locate() and difference() on rendered images with known truth."""

from __future__ import annotations

import math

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
from pivotd.errors import DegenerateFit, VisionError
from pivotd.vision import (
    ALL_METHODS,
    Reference,
    VisionConfig,
    difference,
    locate,
    make_reference,
)

REALISTIC = ImagingConditions(second_object=True)  # noise 2, blur 1.2, 6 % vignetting, dust


def err(a, b) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])


@pytest.mark.parametrize("body, azimuth, tilt", [
    ("stylus", 0.0, 0.0), ("stylus", 135.0, 50.0), ("cone", 30.0, 35.0),
    ("cylinder", 200.0, 50.0), ("needle", 290.0, 20.0), ("cone", 250.0, 10.0),
])
def test_locate_four_shapes_any_azimuth(body: str, azimuth: float, tilt: float) -> None:
    rng = np.random.default_rng(int(azimuth + 7 * tilt))
    pair = render_pair(ToolShape(body=body), (0.03, -0.02, 0.01), azimuth, tilt, REALISTIC,
                       rng=rng)
    for view, rv in zip(("x", "y"), pair, strict=True):
        m = locate(rv.image, view, azimuth, tilt)
        assert err(m.centre_px, rv.truth.centre_px) < 0.05
        assert err(m.bottom_px, rv.truth.bottom_px) < 0.08
        assert m.radius_px == pytest.approx(rv.truth.radius_px, abs=0.1)
        assert set(m.methods) == set(ALL_METHODS)
        # the winner: of the circles whose fit values are within winner_margin of the best,
        # the one fitted to the most points
        best = max(r.score for r in m.methods.values())
        tied = [r for r in m.methods.values()
                if r.circle is not None and r.score >= best - VisionConfig().winner_margin]
        assert m.methods[m.method] in tied
        assert m.methods[m.method].n_points == max(r.n_points for r in tied)
        assert m.tip_points_px.shape[1] == 2 and len(m.tip_points_px) >= 300
        # without the margin: the best fit value alone
        plain = locate(rv.image, view, azimuth, tilt, VisionConfig(winner_margin=0.0))
        assert plain.methods[plain.method].score == best


@pytest.mark.parametrize("name", ALL_METHODS)
def test_each_method_alone_on_a_stylus(name: str) -> None:
    pair = render_pair(ToolShape(), (0.0, 0.0, 0.0), 60.0, 25.0, REALISTIC,
                       rng=np.random.default_rng(3))
    cfg = VisionConfig(methods=(name,))
    for view, rv in zip(("x", "y"), pair, strict=True):
        m = locate(rv.image, view, 60.0, 25.0, cfg)
        assert m.method == name and list(m.methods) == [name]
        assert err(m.centre_px, rv.truth.centre_px) < 0.05


def test_raw_data_is_biased_by_a_cone_flank_and_the_arc_selection_fixes_it() -> None:
    pair = render_pair(ToolShape(body="cone"), (0.0, 0.0, 0.0), 30.0, 35.0, REALISTIC,
                       rng=np.random.default_rng(4))
    truth = pair[0].truth.centre_px
    # the tip area (no arc selection) holds flank points: raw data is biased by them
    m = locate(pair[0].image, "x", 30.0, 35.0, VisionConfig(arc_selection=False))
    assert err(m.methods["raw"].centre_px, truth) > 1.0      # the flank is not on the sphere
    assert err(m.methods["curvature"].centre_px, truth) < 0.05
    assert err(m.centre_px, truth) < 0.05
    # between the tangent points every method, raw included, sees the sphere only
    m = locate(pair[0].image, "x", 30.0, 35.0)
    for name, result in m.methods.items():
        assert err(result.centre_px, truth) < 0.05, name
    assert m.arc_ends == (("tangent", "tangent"),)


def test_subpixel_position_sweep() -> None:
    """The systematic, position-dependent error: the pivot moved over sub-pixel offsets."""
    cond = ImagingConditions(noise_sigma_grey=0.0, dust_count=0)
    errors_sub, errors_pix = [], []
    cam = CameraModel("x")
    for k in range(6):
        offset = k / 6.0 / 359.774  # mm: 1/6 px steps in image y (robot x) and x (robot z)
        rv = render_view(ToolShape(), (offset, 0.0, offset * 0.7), tool_axis(0, 0), cam, cond)
        m = locate(rv.image, "x", 0.0, 0.0)
        errors_sub.append(err(m.centre_px, rv.truth.centre_px))
        p = locate(rv.image, "x", 0.0, 0.0, VisionConfig(edges="pixel"))
        errors_pix.append(err(p.centre_px, rv.truth.centre_px))
    assert max(errors_sub) < 0.02
    assert max(errors_pix) < 0.6  # the thesis's pixel contour: tenths of a pixel
    assert np.sqrt(np.mean(np.square(errors_sub))) < 0.2 * np.sqrt(np.mean(np.square(errors_pix)))


def test_left_entry_is_mirrored() -> None:
    rv = render_view(ToolShape(), (0.01, 0.0, 0.0), tool_axis(0, 20), CameraModel("x"),
                     REALISTIC, rng=np.random.default_rng(8))
    mirrored = np.ascontiguousarray(rv.image[:, ::-1])
    m = locate(mirrored, "x", 0.0, 20.0, VisionConfig(entry_side="left"))
    cx = 2447 - rv.truth.centre_px[0]
    assert err(m.centre_px, (cx, rv.truth.centre_px[1])) < 0.05
    assert m.bottom_px[0] == pytest.approx(m.centre_px[0] + m.radius_px)


def test_image_y_sign_follows_the_camera() -> None:
    cam = CameraModel("y", image_y_sign=-1)
    rv = render_view(ToolShape(), (0.0, 0.0, 0.0), tool_axis(90, 30), cam, REALISTIC,
                     rng=np.random.default_rng(9))
    m = locate(rv.image, "y", 90.0, 30.0, VisionConfig(y_image_y_sign=-1))
    assert err(m.centre_px, rv.truth.centre_px) < 0.05


def test_bad_inputs() -> None:
    blank = np.full((2048, 2448), 225, np.uint8)
    with pytest.raises(VisionError, match="no tool found"):
        locate(blank, "x", 0, 0)
    rv = render_view(ToolShape(), (2.7, 0.0, -3.2), tool_axis(0, 0), CameraModel("x"),
                     REALISTIC)  # the tip close to the top-left corner, cut by the border
    with pytest.raises(VisionError, match="border"):
        locate(rv.image, "x", 0, 0)
    with pytest.raises(VisionError, match="tilt"):
        locate(blank, "x", 0, 75)
    with pytest.raises(VisionError, match="view"):
        locate(blank, "z", 0, 0)
    with pytest.raises(VisionError, match="not an image"):
        locate("picture.png", "x", 0, 0)
    with pytest.raises(ValueError, match="unknown data-selection method"):
        VisionConfig(methods=("magic",))
    assert issubclass(DegenerateFit, Exception)


@pytest.fixture(scope="module")
def reference_pair():
    shape = ToolShape(body="needle")
    ref = render_pair(shape, (0.0, 0.0, 0.0), 0.0, 0.0, REALISTIC, rng=np.random.default_rng(1))
    refs = tuple(make_reference(rv.image, v) for v, rv in zip(("x", "y"), ref, strict=True))
    return shape, ref, refs


@pytest.mark.parametrize("mode", ["bottom", "centre"])
def test_difference_recovers_the_shift(reference_pair, mode: str) -> None:
    shape, ref, refs = reference_pair
    assert all(isinstance(r, Reference) for r in refs)
    cur = render_pair(shape, (0.012, -0.02, 0.03), 45.0, 30.0, REALISTIC,
                      rng=np.random.default_rng(2))
    d = difference(refs, (cur[0].image, cur[1].image), 45.0, 30.0, mode=mode)
    key = "bottom_px" if mode == "bottom" else "centre_px"
    for view, r, c in zip(("x", "y"), ref, cur, strict=True):
        vd = getattr(d, view)
        truth = np.subtract(getattr(r.truth, key), getattr(c.truth, key))
        assert err(vd.shift_px, truth) < 0.1
        assert vd.method in vd.methods and vd.fit == max(m.fit for m in vd.methods.values())
        assert -1.0 <= vd.fit <= 1.0
    assert d.z_view in ("x", "y")
    assert d.z_shift_px == pytest.approx(getattr(d, d.z_view).shift_px[0])
    # images as references give the same answer as the prebuilt Reference objects
    d2 = difference((ref[0].image, ref[1].image), (cur[0].image, cur[1].image), 45.0, 30.0,
                    mode=mode)
    assert d2.x.shift_px == pytest.approx(d.x.shift_px)


def test_difference_refuses_different_sizes(reference_pair) -> None:
    _, _, refs = reference_pair
    small = render_view(ToolShape(), (0, 0, 0), tool_axis(0, 0),
                        CameraModel("x", width_px=1224, height_px=1024), REALISTIC)
    with pytest.raises(VisionError, match="different sizes"):
        difference(refs, (small.image, small.image), 0.0, 0.0)


def test_wear_flat_is_rejected_by_the_selection() -> None:
    pair = render_pair(ToolShape(wear_flat_mm=0.02), (0.0, 0.0, 0.0), 20.0, 30.0,
                       ImagingConditions(), rng=np.random.default_rng(0))
    for view, rv in zip(("x", "y"), pair, strict=True):
        truth = rv.truth.centre_px
        m = locate(rv.image, view, 20.0, 30.0, VisionConfig(arc_selection=False))
        assert err(m.methods["raw"].centre_px, truth) > 2.0  # a 7 px deep flat biases raw data
        assert err(m.centre_px, truth) < 0.06
        m = locate(rv.image, view, 20.0, 30.0)  # the flat is outside both arcs
        assert err(m.methods["raw"].centre_px, truth) < 0.05
        assert err(m.centre_px, truth) < 0.05


def test_cameras_slightly_off_the_robot_axes() -> None:
    cams = (CameraModel("x", misalignment_deg=(0.5, -0.7, 0.4)),
            CameraModel("y", misalignment_deg=(-0.3, 0.6, -0.5)))
    pair = render_pair(ToolShape(body="needle"), (0.02, 0.01, -0.03), 111.0, 44.0, REALISTIC,
                       cameras=cams, rng=np.random.default_rng(2))
    for view, rv in zip(("x", "y"), pair, strict=True):
        assert err(locate(rv.image, view, 111.0, 44.0).centre_px, rv.truth.centre_px) < 0.05


@pytest.mark.parametrize("radius_mm, body", [(0.2, "cone"), (0.3, "stylus"), (1.0, "cylinder")])
def test_other_tip_radii(radius_mm: float, body: str) -> None:
    """A small ball on a cone: the tip area shrinks with the radius, so the flanks stay out."""
    shape = ToolShape(tip_radius_mm=radius_mm, body=body,
                      body_radius_mm=0.5 * radius_mm if body == "stylus" else None)
    pair = render_pair(shape, (0.0, 0.0, 0.0), 30.0, 30.0, REALISTIC,
                       rng=np.random.default_rng(1))
    m = locate(pair[0].image, "x", 30.0, 30.0)
    assert err(m.centre_px, pair[0].truth.centre_px) < 0.06
    assert m.radius_px == pytest.approx(pair[0].truth.radius_px, abs=0.1)
