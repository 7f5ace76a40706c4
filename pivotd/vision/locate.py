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
from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.spatial import cKDTree

from pivotd.errors import DegenerateFit, VisionError
from pivotd.vision.arc import SphereArc, find_sphere_arc, polar_deg
from pivotd.vision.circlefit import circle_rms, geometric_fit, hyper_fit, radius_sigma_px
from pivotd.vision.config import VisionConfig
from pivotd.vision.contour import tip_area, tip_point, tool_contour
from pivotd.vision.edgeprofile import EdgeProfile
from pivotd.vision.fitvalue import self_fit
from pivotd.vision.methods import REGISTRY, TipData
from pivotd.vision.preprocess import segment, to_grey
from pivotd.vision.projection import body_direction
from pivotd.vision.stemaxis import measure_stem_axis
from pivotd.vision.subpixel import profiled_edges, subpixel_edges
from pivotd.vision.types import Circle, MethodResult, ViewMeasurement


def _check_angles(azimuth_deg: float, tilt_deg: float, cfg: VisionConfig) -> None:
    if not (math.isfinite(azimuth_deg) and math.isfinite(tilt_deg)):
        raise VisionError("azimuth and tilt must be finite numbers (deg)")
    if not cfg.min_tilt_deg <= tilt_deg <= cfg.max_tilt_deg:
        raise VisionError(f"tilt {tilt_deg:g} deg out of range "
                          f"{cfg.min_tilt_deg:g}..{cfg.max_tilt_deg:g} deg")


def tip_radius_estimate(contour: np.ndarray, tip: np.ndarray, cfg: VisionConfig
                        ) -> tuple[float, float]:
    """(tip-area distance px, radius estimate px) from two Hyper fits on the pixel contour.

    The distance is ``tip_area_px``, shrunk to ``tip_area_radius_factor`` times the radius for
    small tips (so a small ball's body flanks stay out of the tip area)."""
    area = cfg.tip_area_px
    radius = area / 1.39
    for _ in range(2):
        near = contour[tip_area(contour, tip, area)]
        try:
            radius = hyper_fit(near).r
        except DegenerateFit:
            return area, radius
        if cfg.tip_area_radius_factor is None:
            return area, radius
        area = min(cfg.tip_area_px, cfg.tip_area_radius_factor * radius)
    return max(area, 8.0), radius


def adaptive_tip_area(contour: np.ndarray, tip: np.ndarray, cfg: VisionConfig) -> float:
    """Tip-area distance (px), see :func:`tip_radius_estimate`."""
    return tip_radius_estimate(contour, tip, cfg)[0]


@dataclass(frozen=True)
class TipArea:
    """The tip-area edge points of one view (oriented so that the tool enters from the
    right): ``points`` (N x 2 image px, ordered along the contour), ``tip`` (the tip point of
    the edge points), ``area_px`` (the tip-area distance used) and ``inside`` (N x 2 points ->
    bool, True inside the tool silhouette). ``outline``: the edge points (M x 2, ordered
    along the contour) of the whole searched outline around the tip (``arc_search_factor``
    radii; the tip area when the arc selection is off); ``radius_px``: the radius estimate;
    ``profile``: the fitted edge model (``edge_position: profile``), else None."""

    points: np.ndarray
    tip: np.ndarray
    area_px: float
    inside: Callable[[np.ndarray], np.ndarray]
    outline: np.ndarray | None = None
    radius_px: float = 0.0
    profile: EdgeProfile | None = None


def _contiguous_run(pix: np.ndarray, tip_index: int, distance_px: float,
                    stop: np.ndarray | None = None) -> np.ndarray:
    """Indices of the contour run around ``tip_index`` within ``distance_px`` of it (the walk
    stops at the first point farther away, or flagged in ``stop``, on each side), in contour
    order."""
    n = len(pix)
    far = np.hypot(*(pix - pix[tip_index]).T) > distance_px
    if stop is not None:
        far = far | stop
    order = (np.arange(n) + tip_index - n // 2) % n  # the tip in the middle
    far = far[order]
    mid = n // 2
    after = np.flatnonzero(far[mid:])
    before = np.flatnonzero(far[:mid])
    hi = mid + (int(after[0]) - 1 if after.size else n - 1 - mid)
    lo = int(before[-1]) + 1 if before.size else 0
    return order[lo:hi + 1]


def _order_along(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Order of ``points`` along the ordered polyline ``path`` (nearest vertex, then the
    position along the local direction); points nearest an end vertex are dropped (-1)."""
    tree = cKDTree(path, balanced_tree=False, compact_nodes=False)  # faster to build
    _, j = tree.query(points)
    nxt = path[np.minimum(j + 1, len(path) - 1)]
    prv = path[np.maximum(j - 1, 0)]
    d = nxt - prv
    t = ((points - path[j]) * d).sum(axis=1) / np.maximum((d * d).sum(axis=1), 1e-12)
    key = j + np.clip(t, -0.5, 0.5)
    order = np.argsort(key, kind="stable")
    inner = (j[order] > 0) & (j[order] < len(path) - 1)
    return order[inner]


def _roi_box(tip: np.ndarray, body_dir: tuple[float, float], along_px: float,
             across_px: float, margin: float, w: int, h: int) -> tuple[int, int, int, int]:
    """The image bounding box of the rectangle from the tip point ``along_px`` along the body
    direction and ``across_px`` to either side of the axis, plus ``margin``, clipped to the
    image (every tool point the arc search needs lies there: the tip is the extreme point
    against the body direction)."""
    bx, by = body_dir
    corners_a = np.array([0.0, along_px, 0.0, along_px])
    corners_c = np.array([-across_px, -across_px, across_px, across_px])
    xs = tip[0] + corners_a * bx - corners_c * by
    ys = tip[1] + corners_a * by + corners_c * bx
    x0 = max(int(xs.min() - margin), 0)
    y0 = max(int(ys.min() - margin), 0)
    x1 = min(int(xs.max() + margin) + 1, w)
    y1 = min(int(ys.max() + margin) + 1, h)
    return x0, y0, x1, y1


def find_tip_points(grey: np.ndarray, body_dir: tuple[float, float],
                    cfg: VisionConfig) -> TipArea:
    """Tip-area edge points, the searched outline, tip point, tip-area distance and the
    inside-the-tool lookup.

    ``grey`` must already be oriented so that the tool enters from the right.
    """
    h, w = grey.shape
    f = cfg.decimation
    coarse = np.ascontiguousarray(grey[::f, ::f])
    coarse_mask = segment(coarse, cfg.blur_ksize, cfg.opening_ksize)
    contour = tool_contour(coarse_mask, cfg.min_tool_area_px / (f * f), body_dir,
                           cfg.entry_side).astype(float) * f
    tip0 = tip_point(contour, body_dir)
    edge = cfg.border_margin_px + f
    if tip0[0] < edge or tip0[1] < edge or tip0[0] > w - 1 - edge or tip0[1] > h - 1 - edge:
        raise VisionError(f"tip touching the image border at ({tip0[0]:.0f}, {tip0[1]:.0f}) px")
    search = across = cfg.tip_area_px
    if cfg.arc_selection:
        # the prior and the coarse estimate: the larger sizes the search (a wrong prior must
        # not cut the arc short)
        _, hint = tip_radius_estimate(contour, tip0, cfg)
        if cfg.tip_radius_px is not None:
            hint = max(hint, cfg.tip_radius_px)
        # 10 % over the coarse estimate: the search must hold the whole arc; across the axis
        # the sphere reaches r, the flank fit beyond a tangent point needs arc_flank_px more
        search = max(min(cfg.arc_search_factor * 1.1 * hint + 2 * f, cfg.arc_search_max_px),
                     cfg.tip_area_px)
        across = max(min(1.1 * hint + 2 * cfg.arc_flank_px + 2 * f, search), cfg.tip_area_px)
    x0, y0, x1, y1 = _roi_box(tip0, body_dir, search + f, across + f, cfg.roi_margin_px + f,
                              w, h)
    roi = grey[y0:y1, x0:x1]
    mask = segment(roi, cfg.blur_ksize, cfg.opening_ksize)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    local_tip = (float(tip0[0] - x0), float(tip0[1] - y0))
    best = None
    best_dist = math.inf
    for c in contours:
        if len(c) < 20:
            continue
        dist = abs(cv2.pointPolygonTest(c, local_tip, True))
        if dist < best_dist:
            best, best_dist = c, dist
    if best is None or best_dist > 4 * f:
        raise VisionError("no tool found in the tip region")
    tool_mask = np.zeros_like(mask)
    cv2.drawContours(tool_mask, [best], -1, 255, thickness=cv2.FILLED)
    pix_all = best[:, 0, :].astype(float)
    along = pix_all[:, 0] * body_dir[0] + pix_all[:, 1] * body_dir[1]
    tip_index = int(np.argmin(along))
    tip_pix = pix_all[tip_index]
    if cfg.arc_selection:
        # the coarse estimate sizes the search; the arc's own circle replaces it later
        radius = float(hint)
        area_px = (cfg.tip_area_px if cfg.tip_area_radius_factor is None else
                   float(np.clip(cfg.tip_area_radius_factor * radius, 8.0, cfg.tip_area_px)))
    else:
        area_px, radius = tip_radius_estimate(pix_all, tip_pix, cfg)
        search = area_px
    rh, rw = mask.shape
    on_roi_edge = ((pix_all[:, 0] <= 1) | (pix_all[:, 1] <= 1) | (pix_all[:, 0] >= rw - 2)
                   | (pix_all[:, 1] >= rh - 2))
    on_roi_edge &= ~(((pix_all[:, 0] + x0) >= w - 2) & (x1 == w))  # the real right border
    pix = pix_all[_contiguous_run(pix_all, tip_index, search, on_roi_edge)]
    gx = pix[:, 0] + x0
    gy = pix[:, 1] + y0
    m = cfg.border_margin_px
    near_border = (gx <= m) | (gy <= m) | (gx >= w - 1 - m) | (gy >= h - 1 - m)
    in_tip_pix = tip_area(pix, tip_pix, area_px)
    if near_border[in_tip_pix].any():
        raise VisionError("tip touching the image border: the tip area reaches the frame edge")
    if near_border.any():
        # the searched outline reaches the frame edge farther out: keep the run around the tip
        run = _contiguous_run(np.where(near_border[:, None], np.inf, pix),
                              int(np.argmin(pix @ np.asarray(body_dir))), search)
        pix = pix[np.sort(run)]
    profile = None
    if cfg.edges == "pixel":
        outline = pix
    else:
        band = np.zeros(mask.shape, np.uint8)
        band[pix[:, 1].astype(int), pix[:, 0].astype(int)] = 1
        band = cv2.dilate(band, np.ones((7, 7), np.uint8)).astype(bool)
        profile = None
        if cfg.edge_position == "profile":
            sub, profile = profiled_edges(roi, tool_mask, band, cfg.subpixel_blur_sigma_px,
                                          mask)
        else:
            sub = subpixel_edges(roi, tool_mask, band, cfg.subpixel_blur_sigma_px, mask)
        if len(sub) < 8:
            raise VisionError("no sub-pixel edge found in the tip region")
        outline = sub[_order_along(sub, pix)]
        if len(outline) < 8:
            raise VisionError("no sub-pixel edge found in the tip region")
    tip_sub = tip_point(outline, body_dir)
    pts = outline[tip_area(outline, tip_sub, area_px)]
    offset = np.array([x0, y0], dtype=float)
    pts = pts + offset
    outline = outline + offset
    tip = tip_point(pts, body_dir)

    def inside(q: np.ndarray) -> np.ndarray:
        ix = np.clip(np.rint(q[:, 0] - x0).astype(int), 0, tool_mask.shape[1] - 1)
        iy = np.clip(np.rint(q[:, 1] - y0).astype(int), 0, tool_mask.shape[0] - 1)
        return tool_mask[iy, ix] > 0

    return TipArea(pts, tip, float(area_px), inside, outline, float(radius), profile)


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
           config: VisionConfig | None = None) -> ViewMeasurement:
    """Locate the tip circle in one view ("x" or "y") of a tool at azimuth/tilt (deg).

    Returns the winning method's centre, bottom and radius (image px) and every method's
    result. Raises VisionError (no tool, tip on the border, bad image) or DegenerateFit
    (every method's circle fit refused).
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
    area = find_tip_points(grey, body_dir, cfg)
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
    fits: dict[bytes, Circle] = {}  # methods that keep the same points share one fit
    for name in cfg.methods:
        try:
            keep = np.asarray(REGISTRY[name](tip, cfg), dtype=bool)
            selected = pts[keep]
            key = np.packbits(keep).tobytes()
            circle = fits.get(key)
            if circle is None:
                circle = geometric_fit(selected, start=rough,
                                       max_iterations=cfg.lm_max_iterations)
                fits[key] = circle
        except (DegenerateFit, ValueError, np.linalg.LinAlgError) as exc:
            results[name] = MethodResult(name, None, 0, math.nan, -1.0, None, str(exc))
            continue
        why = implausible(circle, selected, area, body_dir, cfg)
        if why is not None:
            results[name] = MethodResult(name, None, len(selected), math.nan, -1.0, None,
                                         _IMPLAUSIBLE + why)
            refused.append((self_fit(pts, circle, cfg.fit_ring_px), name, why))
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
    ok = [r for r in results.values() if r.circle is not None]
    if not ok:
        if refused:
            _, name, why = max(refused)
            raise VisionError(f"no plausible tip circle in view {view} ({len(refused)} "
                              f"implausible, {len(results) - len(refused)} fits refused); "
                              f"best, {name}: {why}")
        reasons = "; ".join(f"{r.name}: {r.error}" for r in results.values())
        raise DegenerateFit(f"every circle fit was refused ({reasons})")
    winner = max(ok, key=lambda r: r.score)
    if winner.score < cfg.min_score:
        raise VisionError(
            f"no tip circle fits in view {view}: best fit value {winner.score:.2f} "
            f"({winner.name}, r {winner.circle.r:.1f} px) < {cfg.min_score:g}")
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

