"""The tip region of one view: find the tool on a decimated frame, cut the region of interest
around its tip and trace the tip's outline there (pixel contour or sub-pixel edges), in image
px of the image the tool enters from the right.

A window of a larger frame (:mod:`pivotd.vision.window`) names its cut edges: a region that
would reach across one is a :class:`WindowMiss`, never a result that differs from the
frame's.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from pivotd.errors import DegenerateFit, VisionError
from pivotd.vision.circlefit import hyper_fit
from pivotd.vision.config import VisionConfig
from pivotd.vision.contour import tip_area, tip_point, tool_contour
from pivotd.vision.edgeprofile import EdgeProfile
from pivotd.vision.preprocess import otsu_threshold, segment
from pivotd.vision.subpixel import profiled_edges, subpixel_edges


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


def roi_box(tip: np.ndarray, body_dir: tuple[float, float], along_px: float,
             across_px: float, margin: float, w: int | None, h: int | None
             ) -> tuple[int, int, int, int]:
    """The image bounding box of the rectangle from the tip point ``along_px`` along the body
    direction and ``across_px`` to either side of the axis, plus ``margin``, clipped to the
    image (every tool point the arc search needs lies there: the tip is the extreme point
    against the body direction; not clipped when ``w`` and ``h`` are None)."""
    bx, by = body_dir
    corners_a = np.array([0.0, along_px, 0.0, along_px])
    corners_c = np.array([-across_px, -across_px, across_px, across_px])
    xs = tip[0] + corners_a * bx - corners_c * by
    ys = tip[1] + corners_a * by + corners_c * bx
    x0, y0 = math.floor(xs.min() - margin), math.floor(ys.min() - margin)
    x1, y1 = int(xs.max() + margin) + 1, int(ys.max() + margin) + 1
    if w is None or h is None:
        return x0, y0, x1, y1
    return max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)


#: which edges of an image are cuts of a larger frame (left, top, right, bottom)
OpenEdges = tuple[bool, bool, bool, bool]
NO_OPEN_EDGES: OpenEdges = (False, False, False, False)


class WindowMiss(VisionError):
    """The tip's region is not whole inside a window of the frame (a cut edge crosses it):
    the full frame has to be processed."""


def search_extent(hint_px: float, cfg: VisionConfig) -> tuple[float, float]:
    """(along, across) px: how far the searched outline reaches from the tip point along the
    body direction and to either side of the axis, for a tip-radius estimate ``hint_px``
    (with ``arc_selection``; the tip area otherwise)."""
    if not cfg.arc_selection:
        return cfg.tip_area_px, cfg.tip_area_px
    f = cfg.decimation
    # 10 % over the coarse estimate: the search must hold the whole arc; across the axis
    # the sphere reaches r, the flank fit beyond a tangent point needs arc_flank_px more
    search = max(min(cfg.arc_search_factor * 1.1 * hint_px + 2 * f, cfg.arc_search_max_px),
                 cfg.tip_area_px)
    across = max(min(1.1 * hint_px + 2 * cfg.arc_flank_px + 2 * f, search), cfg.tip_area_px)
    return search, across


def coarse_frame(grey: np.ndarray, cfg: VisionConfig) -> np.ndarray:
    """The decimated frame the tool is found on (every ``decimation``-th pixel of the
    oriented image)."""
    f = cfg.decimation
    return np.ascontiguousarray(grey[::f, ::f])


def coarse_threshold(grey: np.ndarray, cfg: VisionConfig) -> float:
    """The threshold (grey levels) the tool is found with on the decimated ``grey`` (the
    oriented frame): Otsu's on the whole frame. A window of the frame given it finds the
    frame's coarse tool, not one its own histogram would give."""
    return otsu_threshold(coarse_frame(grey, cfg), cfg.blur_ksize)


def find_tip_points(grey: np.ndarray, body_dir: tuple[float, float],
                    cfg: VisionConfig, open_edges: OpenEdges = NO_OPEN_EDGES,
                    threshold: float | None = None) -> TipArea:
    """Tip-area edge points, the searched outline, tip point, tip-area distance and the
    inside-the-tool lookup.

    ``grey`` must already be oriented so that the tool enters from the right. ``open_edges``
    (left, top, right, bottom): edges of ``grey`` that cut a larger frame (a window); a tip
    region that would reach across one raises :class:`WindowMiss` (the frame's own result
    could differ), as does the tip touching it. ``threshold``: the coarse threshold of the
    whole frame (:func:`coarse_threshold`; None: Otsu's on ``grey``).
    """
    h, w = grey.shape
    f = cfg.decimation
    coarse = coarse_frame(grey, cfg)
    coarse_mask = segment(coarse, cfg.blur_ksize, cfg.opening_ksize, threshold)
    contour = tool_contour(coarse_mask, cfg.min_tool_area_px / (f * f), body_dir,
                           cfg.entry_side).astype(float) * f
    tip0 = tip_point(contour, body_dir)
    edge = cfg.border_margin_px + f
    if tip0[0] < edge or tip0[1] < edge or tip0[0] > w - 1 - edge or tip0[1] > h - 1 - edge:
        if any(open_edges):
            raise WindowMiss(f"tip at ({tip0[0]:.0f}, {tip0[1]:.0f}) px touches the window edge")
        raise VisionError(f"tip touching the image border at ({tip0[0]:.0f}, {tip0[1]:.0f}) px")
    search = across = cfg.tip_area_px
    if cfg.arc_selection:
        # the prior and the coarse estimate: the larger sizes the search (a wrong prior must
        # not cut the arc short)
        _, hint = tip_radius_estimate(contour, tip0, cfg)
        if cfg.tip_radius_px is not None:
            hint = max(hint, cfg.tip_radius_px)
        search, across = search_extent(hint, cfg)
    x0, y0, x1, y1 = roi_box(tip0, body_dir, search + f, across + f, cfg.roi_margin_px + f,
                              w, h)
    if any(open_edges):
        # a window: the region must not be cut where the frame goes on (the frame's own ROI
        # would hold more), a frame edge inside the window cuts both alike
        rx0, ry0, rx1, ry1 = roi_box(tip0, body_dir, search + f, across + f,
                                      cfg.roi_margin_px + f, None, None)
        # (reaching the cut edge is a cut too: the right border counts as the frame's)
        cut = (rx0 <= 0, ry0 <= 0, rx1 >= w, ry1 >= h)
        if any(c and o for c, o in zip(cut, open_edges, strict=True)):
            raise WindowMiss(f"the tip region ({rx0}..{rx1}, {ry0}..{ry1}) px leaves the "
                             f"{w} x {h} px window")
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
        if any(open_edges):
            raise WindowMiss("the tip area reaches the window edge")
        raise VisionError("tip touching the image border: the tip area reaches the frame edge")
    if near_border.any():
        # the searched outline reaches the frame edge farther out: keep the run around the tip
        run = _contiguous_run(np.where(near_border[:, None], np.inf, pix),
                              int(np.argmin(pix @ np.asarray(body_dir))), search)
        pix = pix[np.sort(run)]
    if len(pix) < 8:
        # nothing of the outline is left away from the frame's edge: no tip to measure
        raise VisionError("the tool's outline near the tip lies on the image border")
    profile = None
    if cfg.edges == "pixel":
        outline = pix
    else:
        # the band: 3 px around the outline, built in the outline's bounding box (+3 px)
        # only - dilating the whole ROI costs ~0.2 ms for the same pixels
        ix, iy = pix[:, 0].astype(int), pix[:, 1].astype(int)
        bx0, by0 = max(int(ix.min()) - 3, 0), max(int(iy.min()) - 3, 0)
        bx1, by1 = min(int(ix.max()) + 4, rw), min(int(iy.max()) + 4, rh)
        band = np.zeros((by1 - by0, bx1 - bx0), np.uint8)
        band[iy - by0, ix - bx0] = 1
        band = cv2.dilate(band, np.ones((7, 7), np.uint8)).astype(bool)
        if cfg.edge_position == "profile":
            sub, profile = profiled_edges(roi, tool_mask, band, cfg.subpixel_blur_sigma_px,
                                          mask, band_origin=(bx0, by0))
        else:
            sub = subpixel_edges(roi, tool_mask, band, cfg.subpixel_blur_sigma_px, mask,
                                 band_origin=(bx0, by0))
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
