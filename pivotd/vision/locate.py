"""Locate the pivot point in one image (thesis Program 5, lines 7-12).

Find the tool on a decimated frame, then work in an ROI around the tip: segment (blur, Otsu,
opening), tool contour, tip point and tip area, edge points (sub-pixel or pixel), the six
data selections and a geometric circle fit for each. A circle that cannot be the tip (radius
far from the tip-area scale, centre not behind the tip point, too short an arc: see
:func:`implausible`) is dropped. Without a reference the winner is the plausible method whose
circle agrees best with the whole tip area (the normalised fit of the tip area against its own
circle, see fitvalue.self_fit); no plausible circle, or a winner below ``min_score``, is a
VisionError - never a wrong answer.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from pivotd.errors import DegenerateFit, VisionError
from pivotd.vision.arc import SphereArc, find_sphere_arc, polar_deg
from pivotd.vision.circlefit import circle_rms, geometric_fit, radius_sigma_px
from pivotd.vision.config import VisionConfig
from pivotd.vision.fitvalue import self_fit
from pivotd.vision.methods import REGISTRY, TipData
from pivotd.vision.preprocess import to_grey
from pivotd.vision.projection import body_direction
from pivotd.vision.stemaxis import measure_stem_axis
from pivotd.vision.tiparea import (  # noqa: F401 - TipArea, find_tip_points: the module's API
    NO_OPEN_EDGES,
    OpenEdges,
    TipArea,
    WindowMiss,
    adaptive_tip_area,
    find_tip_points,
    search_extent,
    tip_radius_estimate,
)
from pivotd.vision.types import Circle, MethodResult, ViewMeasurement


def _check_angles(azimuth_deg: float, tilt_deg: float, cfg: VisionConfig) -> None:
    if not (math.isfinite(azimuth_deg) and math.isfinite(tilt_deg)):
        raise VisionError("azimuth and tilt must be finite numbers (deg)")
    if not cfg.min_tilt_deg <= tilt_deg <= cfg.max_tilt_deg:
        raise VisionError(f"tilt {tilt_deg:g} deg out of range "
                          f"{cfg.min_tilt_deg:g}..{cfg.max_tilt_deg:g} deg")


def implausible(circle: Circle, selected: np.ndarray, area: TipArea,
                body_dir: tuple[float, float], cfg: VisionConfig) -> str | None:
    """Why a method's circle cannot be the tip (one line), or None if it is plausible.

    In the frame where the tool enters from the right: the radius must lie within
    ``plausible_radius_factor`` times the tip-area distance; the centre must lie within
    ``plausible_centre_factor`` r of the point one radius behind the tip point along the
    tool axis (the tip point is on the circle's cap); the selected points must span at least
    ``plausible_min_arc_deg`` of arc about the centre.
    """
    cx, cy, r = circle.cx, circle.cy, circle.r
    if not (math.isfinite(cx) and math.isfinite(cy) and math.isfinite(r)) or r <= 0:
        return "non-finite circle"
    lo, hi = cfg.plausible_radius_factor
    if not lo * area.area_px <= r <= hi * area.area_px:
        return (f"radius {r:.1f} px outside {lo:g}..{hi:g} x the tip area "
                f"({area.area_px:.0f} px)")
    ex = area.tip[0] + r * body_dir[0]
    ey = area.tip[1] + r * body_dir[1]
    off = math.hypot(cx - ex, cy - ey)
    if off > cfg.plausible_centre_factor * r:
        return (f"centre {off:.1f} px from one radius behind the tip point "
                f"(> {cfg.plausible_centre_factor:g} r = {cfg.plausible_centre_factor * r:.1f} px)")
    span = 0.0
    if len(selected) >= 2:
        # the points are ordered along the arc: its ends are the first and the last point,
        # their angles measured from the mean direction (spans up to 360 deg)
        v = selected - np.array([cx, cy])
        mx, my = v.mean(axis=0)
        ends = v[[0, -1]]
        ang = np.arctan2(mx * ends[:, 1] - my * ends[:, 0], ends @ np.array([mx, my]))
        span = math.degrees(abs(float(ang[1] - ang[0])))
    if span < cfg.plausible_min_arc_deg:
        return f"arc of {span:.0f} deg < {cfg.plausible_min_arc_deg:g} deg"
    return None


_IMPLAUSIBLE = "implausible circle: "


def select_arc(area: TipArea, body_dir: tuple[float, float], cfg: VisionConfig
               ) -> tuple[np.ndarray, np.ndarray | None, tuple[tuple[float, float], ...],
                          tuple[tuple[str, str], ...], Circle]:
    """The points the methods choose from: (points N x 2 px, their indices into
    ``area.outline`` or None, arcs (start, end) deg from the tip direction, how each arc end
    was found, the geometric circle fit to all of the points).

    With ``arc_selection`` the spherical arc(s) between the tangent points
    (:func:`pivotd.vision.arc.find_sphere_arc`); if no circular arc is found there (a shape
    the arc model does not know) the tip area, its ends marked "tip-area"."""
    if cfg.arc_selection and area.outline is not None:
        arc: SphereArc | None = None
        # with the tool table's radius as a prior first; a prior that does not match the
        # image (a wrong table entry) must not lose the arc: then without it
        for prior in dict.fromkeys((cfg.tip_radius_px, None)):
            try:
                arc = find_sphere_arc(area.outline, area.tip, body_dir, area.radius_px, prior,
                                      cfg.arc_settings())
                break
            except (DegenerateFit, np.linalg.LinAlgError):
                continue
        if arc is not None:
            index = np.flatnonzero(arc.mask)
            # at most arc_max_points, evenly along the arc: neighbouring edge points (~0.7 px
            # apart under a ~1.5 px blur) are correlated, so more cost time and add little
            if len(index) > cfg.arc_max_points:  # increasing: no duplicates
                index = index[np.linspace(0, len(index) - 1, cfg.arc_max_points).round()
                              .astype(int)]
            return area.outline[index], index, arc.arcs_deg, arc.ends, arc.circle
    pts = area.points
    rough = geometric_fit(pts, max_iterations=cfg.lm_max_iterations)
    phi = polar_deg(pts[[0, -1]], rough, body_dir)
    return pts, None, ((float(phi[0]), float(phi[1])),), (("tip-area", "tip-area"),), rough


def _bottom(circle: Circle) -> tuple[float, float]:
    return (circle.cx - circle.r, circle.cy)


def locate(image: np.ndarray, view: str, azimuth_deg: float, tilt_deg: float,
           config: VisionConfig | None = None,
           open_edges: OpenEdges = NO_OPEN_EDGES,
           coarse_threshold: float | None = None) -> ViewMeasurement:
    """Locate the tip circle in one view ("x" or "y") of a tool at azimuth/tilt (deg).

    Returns the winning method's centre, bottom and radius (image px) and every method's
    result. Raises VisionError (no tool, tip on the border, bad image) or DegenerateFit
    (every method's circle fit refused). ``open_edges`` (left, top, right, bottom): the
    image is a window of a larger frame cut at these edges (:mod:`pivotd.vision.window`);
    a tip region crossing one raises :class:`WindowMiss`; ``coarse_threshold``: the whole
    frame's threshold of the coarse tool search (:func:`pivotd.vision.tiparea.coarse_threshold`
    of the oriented frame; None: the image's own).
    """
    cfg = config or VisionConfig()
    if view not in ("x", "y"):
        raise VisionError(f"view must be 'x' or 'y', got {view!r}")
    _check_angles(azimuth_deg, tilt_deg, cfg)
    grey = to_grey(image)
    h, w = grey.shape
    flip = cfg.entry_side == "left"
    if flip:
        grey = np.ascontiguousarray(grey[:, ::-1])
    try:
        body_dir = body_direction(view, azimuth_deg, tilt_deg, cfg.image_y_sign(view))
    except ValueError as exc:
        raise VisionError(str(exc)) from None
    if flip:  # the oriented image's left edge is the image's right edge
        open_edges = (open_edges[2], open_edges[1], open_edges[0], open_edges[3])
    area = find_tip_points(grey, body_dir, cfg, open_edges, coarse_threshold)
    pts, outline_index, arcs_deg, arc_ends, rough = select_arc(area, body_dir, cfg)
    if outline_index is not None and cfg.tip_area_radius_factor is not None:
        # the arc's circle is a better radius scale than the tip-area estimate (which a long
        # stem spoils): the plausibility range follows it
        area = replace(area, area_px=float(np.clip(cfg.tip_area_radius_factor * rough.r, 8.0,
                                                   cfg.tip_area_px)))
    tip = TipData(points=pts, body_dir=body_dir, rough=rough, inside=area.inside,
                  pixel_edges=cfg.edges == "pixel",
                  outline=area.outline if outline_index is not None else None,
                  outline_index=outline_index)
    results: dict[str, MethodResult] = {}
    refused: list[tuple[float, str, str]] = []  # (fit value, name, why) of implausible circles
    # methods that keep the same points share one fit and everything judged from it (the
    # regressions and raw often keep them all): (result, the refusal's fit value and why)
    done: dict[bytes, tuple[MethodResult, tuple[float, str] | None]] = {}
    for name in cfg.methods:
        try:
            keep = np.asarray(REGISTRY[name](tip, cfg), dtype=bool)
            selected = pts[keep]
            key = np.packbits(keep).tobytes() + len(keep).to_bytes(4, "little")
            if key in done:
                same, why_refused = done[key]
                results[name] = replace(same, name=name)
                if why_refused is not None:
                    refused.append((why_refused[0], name, why_refused[1]))
                continue
            circle = geometric_fit(selected, start=rough, max_iterations=cfg.lm_max_iterations)
        except (DegenerateFit, ValueError, np.linalg.LinAlgError) as exc:
            results[name] = MethodResult(name, None, 0, math.nan, -1.0, None, str(exc))
            continue
        why = implausible(circle, selected, area, body_dir, cfg)
        if why is not None:
            results[name] = MethodResult(name, None, len(selected), math.nan, -1.0, None,
                                         _IMPLAUSIBLE + why)
            value = self_fit(pts, circle, cfg.fit_ring_px)
            refused.append((value, name, why))
            done[key] = (results[name], (value, why))
            continue
        rms = circle_rms(circle, selected)
        if area.profile is not None:
            # the blurred disc's iso-contour lies sigma^2 / 2R inside the circle
            circle = Circle(circle.cx, circle.cy,
                            circle.r + area.profile.curvature_correction_px(circle.r))
        if flip:
            circle = Circle(w - 1 - circle.cx, circle.cy, circle.r)
            bottom = (circle.cx + circle.r, circle.cy)
            score_pts = np.column_stack([w - 1 - pts[:, 0], pts[:, 1]])
        else:
            bottom = _bottom(circle)
            score_pts = pts
        chosen = score_pts[keep]
        results[name] = MethodResult(
            name=name, circle=circle, n_points=len(chosen), rms_px=rms,
            score=self_fit(score_pts, circle, cfg.fit_ring_px), bottom_px=bottom,
            selected_px=chosen)
        done[key] = (results[name], None)
    ok = [r for r in results.values() if r.circle is not None]
    if not ok:
        if refused:
            _, name, why = max(refused)
            raise VisionError(f"no plausible tip circle in view {view} ({len(refused)} "
                              f"implausible, {len(results) - len(refused)} fits refused); "
                              f"best, {name}: {why}")
        reasons = "; ".join(f"{r.name}: {r.error}" for r in results.values())
        raise DegenerateFit(f"every circle fit was refused ({reasons})")
    # fit values closer than winner_margin cannot tell the circles apart (on a short arc the
    # methods' centres differ by a few hundredths of a pixel along the axis): of those, the
    # circle fitted to the most points, the one of least variance
    top = max(ok, key=lambda r: r.score)
    if top.score < cfg.min_score:
        raise VisionError(
            f"no tip circle fits in view {view}: best fit value {top.score:.2f} "
            f"({top.name}, r {top.circle.r:.1f} px) < {cfg.min_score:g}")
    winner = max((r for r in ok if r.score >= top.score - cfg.winner_margin),
                 key=lambda r: (r.n_points, r.score))
    tip_points = np.column_stack([w - 1 - pts[:, 0], pts[:, 1]]) if flip else pts
    assert winner.circle is not None and winner.bottom_px is not None
    # the radius' 1-sigma from the winner's fit (neighbouring edge points are correlated by
    # the blur: about two per independent sample) and the tip point's inset into the circle
    # (a worn flat), both in px
    radius_sigma = radius_sigma_px(winner.selected_px, winner.circle, winner.rms_px)
    oriented = winner.circle if not flip else Circle(w - 1 - winner.circle.cx,
                                                     winner.circle.cy, winner.circle.r)
    inset = float(oriented.r - ((oriented.cx - area.tip[0]) * body_dir[0]
                                + (oriented.cy - area.tip[1]) * body_dir[1]))
    stem = None
    if cfg.stem_axis:
        c = winner.circle
        stem = measure_stem_axis(grey, (w - 1 - c.cx if flip else c.cx, c.cy), c.r, body_dir)
        if stem is not None and flip:  # back into the caller's (mirrored) image
            stem = replace(stem, angle_deg=180.0 - stem.angle_deg, offset_px=-stem.offset_px)
    return ViewMeasurement(
        view=view, centre_px=winner.circle.centre_px, bottom_px=winner.bottom_px,
        radius_px=winner.circle.r, method=winner.name, methods=results,
        tip_points_px=tip_points, image_shape=(h, w), entry_side=cfg.entry_side,
        arcs_deg=tuple((-b, -a) for a, b in arcs_deg[::-1]) if flip else arcs_deg,
        arc_ends=tuple((b, a) for a, b in arc_ends[::-1]) if flip else arc_ends,
        edge_profile=area.profile, stem_axis=stem, radius_sigma_px=radius_sigma,
        tip_inset_px=inset)

