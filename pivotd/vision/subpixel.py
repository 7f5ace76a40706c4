"""Sub-pixel tool edge: iso-contour at the mid level of the flat-field-normalised ROI.

The ROI is divided by a plane fitted to its background (removing vignetting and illumination
gradients), smoothed by a small Gaussian, and the level halfway between the normalised tool
and background levels is located by linear interpolation on every pixel-grid edge that
crosses it (the vertices of a marching-squares iso-contour). For a straight edge under a
symmetric PSF that level is exactly the geometric edge; on a circle it moves the edge radially
by about sigma^2 / (2R), which changes the radius and leaves the centre unbiased.

A real backlit edge is not a symmetric step (a bright fringe outside it, see
:mod:`pivotd.vision.edgeprofile`): :func:`profiled_edges` samples the normalised profile
across the whole edge, fits the edge model once per view and moves every mid-level point along
its normal onto the model's geometric edge.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from pivotd.errors import VisionError
from pivotd.vision.edgeprofile import EdgeProfile, fit_edge_profile
from pivotd.vision.robust import median

# the edge profile is sampled up to this far (px) from the mid-level edge, every
# PROFILE_STEP_PX, along the normals of at most PROFILE_MAX_POINTS edge points (evenly thinned:
# the model has 6 parameters)
PROFILE_REACH_PX = 12.0
#: farthest the profile is sampled when the first fit's blur and fringe need more
#: (:func:`reach_needed_px`)
PROFILE_MAX_REACH_PX = 24.0
PROFILE_STEP_PX = 0.25
PROFILE_MAX_POINTS = 200


def _background_plane(roi: np.ndarray, tool_mask: np.ndarray,
                      dark_mask: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """(plane coefficients c0 + c1 (x - w/2) + c2 (y - h/2) of the background, tool median).

    Estimated on a 3-px subsample: background farther than ~6 px from the tool and from
    every other dark region of ``dark_mask`` (a fixture, a second object, dust: they are not
    backlight), tool pixels deeper than ~6 px inside it.
    """
    h, w = roi.shape
    step = 3
    sub_mask = tool_mask[::step, ::step]
    kernel = np.ones((5, 5), np.uint8)
    dark = sub_mask if dark_mask is None else np.maximum(sub_mask, dark_mask[::step, ::step])
    near = cv2.dilate(dark, kernel)
    inner = cv2.erode(sub_mask, kernel)
    sub = roi[::step, ::step].astype(np.float32)
    bg = cv2.findNonZero((near == 0).view(np.uint8))
    if bg is None or bg.size < 100:
        raise VisionError("tip ROI has almost no background: cannot normalise the edge")
    # at most ~6000 background samples: a plane needs no more (findNonZero: numpy's nonzero
    # costs ~1 ms on an ROI this size)
    bg = bg.reshape(-1, 2)
    bg = bg[:: max(len(bg) // 6000, 1)]
    xs, ys = bg[:, 0], bg[:, 1]
    vals = sub[ys, xs]
    design = np.column_stack([np.ones(xs.size), xs * step - w / 2.0, ys * step - h / 2.0])
    coef = np.linalg.solve(design.T @ design, design.T @ vals)
    if coef[0] <= 1.0:
        raise VisionError("tip ROI background is black: no backlight")
    deep = cv2.findNonZero(inner)
    if deep is not None:
        deep = deep.reshape(-1, 2)
        deep = deep[:: max(len(deep) // 3000, 1)]
        ix, iy = deep[:, 0], deep[:, 1]
        plane_in = coef[0] + coef[1] * (ix * step - w / 2.0) + coef[2] * (iy * step - h / 2.0)
        tool_level = median(sub[iy, ix] / plane_in)
    else:
        tool_level = float(sub.min() / coef[0])
    return coef, tool_level


def _kernel_reach(blur_sigma_px: float) -> int:
    """How far (px) a blur's kernel reaches, with 2 px to spare: OpenCV's kernel size for a
    float image is round(8 sigma + 1), made odd."""
    return (int(round(blur_sigma_px * 8 + 1)) | 1) // 2 + 2 if blur_sigma_px > 0 else 1


def _blurred(roi: np.ndarray, rect: tuple[int, int, int, int], blur_sigma_px: float
             ) -> tuple[np.ndarray, tuple[int, int]]:
    """(the float32 Gaussian blur of ``roi[y0:y1, x0:x1]``, (x0, y0)) for ``rect`` (x0, y0,
    x1, y1) of the ROI; the ROI's border is replicated, so pixels farther than the kernel
    reach from the rectangle's cut sides have the whole ROI's blurred values."""
    x0, y0, x1, y1 = rect
    img = roi[y0:y1, x0:x1].astype(np.float32)
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
    return img, (x0, y0)


def _band_blurred(roi: np.ndarray, band_origin: tuple[int, int], band_shape: tuple[int, int],
                  beyond_px: float, blur_sigma_px: float) -> tuple[np.ndarray, tuple[int, int]]:
    """:func:`_blurred` of the band's rectangle (top-left ``band_origin`` (x, y), ``band_shape``
    (rows, columns) px) widened by ``beyond_px`` and the kernel's reach, clipped to the ROI:
    the whole ROI's blurred values out to ``beyond_px`` from the band's rectangle."""
    h, w = roi.shape
    ox, oy = band_origin
    bh, bw = band_shape
    reach = _kernel_reach(blur_sigma_px) + int(math.ceil(beyond_px))
    return _blurred(roi, (max(ox - reach, 0), max(oy - reach, 0), min(ox + bw + reach, w),
                          min(oy + bh + reach, h)), blur_sigma_px)


def iso_crossings(field: np.ndarray, level: float, band: np.ndarray) -> np.ndarray:
    """Points (N x 2, px, ROI coordinates) where ``field`` crosses ``level`` on a grid edge
    whose two pixels both lie in ``band`` (full-array reference version)."""
    a = field[:, :-1] - level
    b = field[:, 1:] - level
    hx = (a * b < 0) & band[:, :-1] & band[:, 1:]
    iy, ix = np.nonzero(hx)
    fa = a[iy, ix]
    fx = ix + fa / (fa - b[iy, ix])
    a = field[:-1, :] - level
    b = field[1:, :] - level
    vy = (a * b < 0) & band[:-1, :] & band[1:, :]
    jy, jx = np.nonzero(vy)
    fa = a[jy, jx]
    fy = jy + fa / (fa - b[jy, jx])
    xs = np.concatenate([fx, jx.astype(float)])
    ys = np.concatenate([iy.astype(float), fy])
    return np.column_stack([xs, ys])


def subpixel_edges(roi: np.ndarray, tool_mask: np.ndarray, band: np.ndarray,
                   blur_sigma_px: float, dark_mask: np.ndarray | None = None,
                   band_origin: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Sub-pixel edge points (N x 2, ROI px) of the tool within ``band`` (bool): the band of
    the ROI's rectangle whose top-left pixel is ``band_origin`` (x, y) and whose shape is
    ``band.shape`` (the ROI's shape and origin (0, 0) by default); the mid-level iso-contour
    (see the module docstring)."""
    return _mid_level_edges(roi, tool_mask, band, blur_sigma_px, dark_mask, band_origin)[0]


def profiled_edges(roi: np.ndarray, tool_mask: np.ndarray, band: np.ndarray,
                   blur_sigma_px: float, dark_mask: np.ndarray | None = None,
                   band_origin: tuple[int, int] = (0, 0)) -> tuple[np.ndarray, EdgeProfile]:
    """Geometric edge points (N x 2, ROI px) within ``band`` and the view's fitted edge model.

    The mid-level points, each moved along its outward normal (the blurred image's Sobel
    gradient at the nearest pixel) by the model's offset. The profile is sampled in the same
    normalised, blurred field along the normals of up to ``PROFILE_MAX_POINTS`` edge points,
    every ``PROFILE_STEP_PX`` out to ``PROFILE_REACH_PX`` on both sides (bilinear: on random
    sub-pixel phases its error averages to a symmetric extra blur, which the fitted sigma
    takes); per distance the median over the points is fitted.
    """
    h, w = roi.shape
    # one blur for the mid-level edges and the profile: the band's rectangle plus the
    # profile's reach (and a pixel for the bilinear samples), plus the kernel radius - the
    # same values there as a blur of the whole ROI
    blurred = _band_blurred(roi, band_origin, band.shape, PROFILE_REACH_PX + 1.0,
                            blur_sigma_px)
    pts, coef, level, tool_level = _mid_level_edges(roi, tool_mask, band, blur_sigma_px,
                                                    dark_mask, band_origin, blurred)
    img, (x0, y0) = blurred
    if len(pts) < 8:
        raise VisionError("no sub-pixel edge found in the tip region")
    ih, iw = img.shape
    ix = np.clip(np.rint(pts[:, 0]).astype(int) - x0, 1, iw - 2)
    iy = np.clip(np.rint(pts[:, 1]).astype(int) - y0, 1, ih - 2)
    gx = (img[iy - 1, ix + 1] + 2 * img[iy, ix + 1] + img[iy + 1, ix + 1]
          - img[iy - 1, ix - 1] - 2 * img[iy, ix - 1] - img[iy + 1, ix - 1])
    gy = (img[iy + 1, ix - 1] + 2 * img[iy + 1, ix] + img[iy + 1, ix + 1]
          - img[iy - 1, ix - 1] - 2 * img[iy - 1, ix] - img[iy - 1, ix + 1])
    norm = np.hypot(gx, gy)
    good = norm > 0
    normals = np.zeros_like(pts)
    normals[good, 0] = gx[good] / norm[good]
    normals[good, 1] = gy[good] / norm[good]
    use = np.flatnonzero(good)
    use = use[:: max(len(use) // PROFILE_MAX_POINTS, 1)]
    profile = _fitted_profile(blurred, pts[use], normals[use], coef, (h, w), PROFILE_REACH_PX,
                              tool_level, blur_sigma_px)
    need = reach_needed_px(profile)
    if need > PROFILE_REACH_PX:
        # a wide blur or a wide fringe: the samples must reach the flat background beyond
        # them, or the fringe trades against the edge offset (0.07 px of radius at 3 px of
        # blur with a halo, 0.04 px sampled this far)
        wide = min(float(math.ceil(need)), PROFILE_MAX_REACH_PX)
        blurred = _band_blurred(roi, band_origin, band.shape, wide + 1.0, blur_sigma_px)
        try:
            profile = _fitted_profile(blurred, pts[use], normals[use], coef, (h, w), wide,
                                      tool_level, blur_sigma_px)
        except VisionError:
            pass  # too few normals stay inside the ROI that far: the first fit stands
    return pts + profile.offset_px * normals, profile


def reach_needed_px(profile: EdgeProfile) -> float:
    """How far (px) the profile must be sampled on each side of the edge to see the flat
    levels beyond it: 3 blur sigmas, 3 fringe widths (when fitted) and the 3 px the noise is
    measured over."""
    return 3.0 * profile.blur_px + 3.0 * profile.halo_width_px + 3.0


def _fitted_profile(blurred: tuple[np.ndarray, tuple[int, int]], pts: np.ndarray,
                    normals: np.ndarray, coef: np.ndarray, roi_shape: tuple[int, int],
                    reach_px: float, tool_level: float, blur_sigma_px: float) -> EdgeProfile:
    """The edge model fitted to the profile sampled along ``normals`` at ``pts`` (ROI px)
    every PROFILE_STEP_PX out to ``reach_px`` on both sides, in the normalised blurred field
    (``blurred``: the blur and its origin in the ROI; ``coef``: the background plane)."""
    img, (x0, y0) = blurred
    h, w = roi_shape
    offsets = np.arange(-reach_px, reach_px + 1e-9, PROFILE_STEP_PX)
    sx = (pts[:, 0, None] + offsets[None, :] * normals[:, 0, None]).astype(np.float32)
    sy = (pts[:, 1, None] + offsets[None, :] * normals[:, 1, None]).astype(np.float32)
    # only normals that stay inside the ROI (a plain median then, no NaN handling)
    inside = ((sx >= 0) & (sy >= 0) & (sx <= w - 1) & (sy <= h - 1)).all(axis=1)
    sx, sy = sx[inside], sy[inside]
    if len(sx) < 8:
        raise VisionError("no edge profile in the tip region: the edge runs along the ROI border")
    values = cv2.remap(img, sx - np.float32(x0), sy - np.float32(y0), cv2.INTER_LINEAR)
    values = values / (coef[0] + coef[1] * (sx - w / 2.0) + coef[2] * (sy - h / 2.0))
    counts = np.full(offsets.size, len(sx))
    medians = np.median(values, axis=0)
    # single-sample noise: the spread across the points far outside the edge
    far = values[:, offsets >= reach_px - 3.0]
    noise = float(1.4826 * np.median(np.abs(far - np.median(far, axis=0))))
    return fit_edge_profile(offsets, medians, counts, max(noise, 0.002), tool_level,
                            float(np.hypot(blur_sigma_px, 1.0)))


def _mid_level_edges(roi: np.ndarray, tool_mask: np.ndarray, band: np.ndarray,
                     blur_sigma_px: float, dark_mask: np.ndarray | None,
                     band_origin: tuple[int, int] = (0, 0),
                     blurred: tuple[np.ndarray, tuple[int, int]] | None = None
                     ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(points N x 2 ROI px, background plane, level, tool level) of the band (see
    :func:`subpixel_edges`).

    The field is blur(ROI) / plane evaluated only at the band pixels (the plane is smooth,
    so dividing after the small blur equals dividing before it to far below 1e-3 px). The
    blur runs over the band's rectangle plus the kernel radius only (clipped to the ROI, whose
    border it replicates): the same values at every band pixel as a blur of the whole ROI.
    ``blurred``: that blur already made (:func:`_blurred` of a rectangle holding it).
    """
    h, w = roi.shape
    coef, tool_level = _background_plane(roi, tool_mask, dark_mask)
    if not 0.05 < 1.0 - tool_level:
        raise VisionError(f"no contrast in the tip ROI (normalised tool level {tool_level:.2f})")
    level = 0.5 * (1.0 + tool_level)
    ox, oy = band_origin
    bh, bw = band.shape
    if blurred is None:
        blurred = _band_blurred(roi, band_origin, band.shape, 0.0, blur_sigma_px)
    img, (x0, y0) = blurred
    found = cv2.findNonZero(band.view(np.uint8))
    if found is None:
        return np.empty((0, 2)), coef, level, tool_level
    found = found.reshape(-1, 2)  # (N, 1, 2) or (N, 2) by OpenCV version
    bx, by = found[:, 0], found[:, 1]  # band coordinates
    row_gain = coef[2] * (np.arange(bh) + oy - h / 2.0)

    def field_at(yy: np.ndarray, xx: np.ndarray) -> np.ndarray:
        plane = coef[0] + coef[1] * (xx + ox - w / 2.0) + row_gain[yy]
        return img[yy + oy - y0, xx + ox - x0] / plane - level

    f0 = field_at(by, bx)
    out_x: list[np.ndarray] = []
    out_y: list[np.ndarray] = []
    # horizontal grid edges (x, y) - (x + 1, y)
    right = bx + 1 < bw
    hy, hx, h0 = by[right], bx[right], f0[right]
    keep = band[hy, hx + 1]
    hy, hx, h0 = hy[keep], hx[keep], h0[keep]
    h1 = field_at(hy, hx + 1)
    cross = h0 * h1 < 0
    out_x.append(hx[cross] + ox + h0[cross] / (h0[cross] - h1[cross]))
    out_y.append((hy[cross] + oy).astype(float))
    # vertical grid edges (x, y) - (x, y + 1)
    down = by + 1 < bh
    vy, vx, v0 = by[down], bx[down], f0[down]
    keep = band[vy + 1, vx]
    vy, vx, v0 = vy[keep], vx[keep], v0[keep]
    v1 = field_at(vy + 1, vx)
    cross = v0 * v1 < 0
    out_x.append((vx[cross] + ox).astype(float))
    out_y.append(vy[cross] + oy + v0[cross] / (v0[cross] - v1[cross]))
    pts = np.column_stack([np.concatenate(out_x), np.concatenate(out_y)])
    return pts, coef, level, tool_level
