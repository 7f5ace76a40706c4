"""Sub-pixel tool edge: iso-contour at the mid level of the flat-field-normalised ROI.

The ROI is divided by a plane fitted to its background (removing vignetting and illumination
gradients), smoothed by a small Gaussian, and the level halfway between the normalised tool
and background levels is located by linear interpolation on every pixel-grid edge that
crosses it (the vertices of a marching-squares iso-contour). For a straight edge under a
symmetric PSF that level is exactly the geometric edge; on a circle it moves the edge radially
by about sigma^2 / (2R), which changes the radius and leaves the centre unbiased.
"""

from __future__ import annotations

import cv2
import numpy as np

from pivotd.errors import VisionError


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
        tool_level = float(np.median(sub[iy, ix] / plane_in))
    else:
        tool_level = float(sub.min() / coef[0])
    return coef, tool_level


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
    ``band.shape`` (the ROI's shape and origin (0, 0) by default).

    The field is blur(ROI) / plane evaluated only at the band pixels (the plane is smooth,
    so dividing after the small blur equals dividing before it to far below 1e-3 px). The
    blur runs over the band's rectangle plus the kernel radius only (clipped to the ROI, whose
    border it replicates): the same values at every band pixel as a blur of the whole ROI.
    """
    h, w = roi.shape
    coef, tool_level = _background_plane(roi, tool_mask, dark_mask)
    if not 0.05 < 1.0 - tool_level:
        raise VisionError(f"no contrast in the tip ROI (normalised tool level {tool_level:.2f})")
    level = 0.5 * (1.0 + tool_level)
    ox, oy = band_origin
    bh, bw = band.shape
    # OpenCV's kernel size for a float image: round(8 sigma + 1), made odd
    reach = (int(round(blur_sigma_px * 8 + 1)) | 1) // 2 + 2 if blur_sigma_px > 0 else 1
    x0, y0 = max(ox - reach, 0), max(oy - reach, 0)
    x1, y1 = min(ox + bw + reach, w), min(oy + bh + reach, h)
    img = roi[y0:y1, x0:x1].astype(np.float32)
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
    found = cv2.findNonZero(band.view(np.uint8))
    if found is None:
        return np.empty((0, 2))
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
    return np.column_stack([np.concatenate(out_x), np.concatenate(out_y)])
