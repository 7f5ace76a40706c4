"""The tool body's axis in one view, and where the tip circle's centre lies off it.

A rod tool's body (stem, cone, cylinder) is a solid of revolution about its axis, so in an
orthographic view the midpoint of its two silhouette edges lies on the projected axis
whatever the body's radius or profile, and whatever the edge profile (a halo or blur moves
both edges alike). The body is cut at stations along the expected direction, from past the
ball to the frame's edge; on each cut the two edges are found at sub-pixel precision (the
level halfway between the body's and the backlight's grey of that cut, linear
interpolation) and their midpoint is an axis point. A line through the midpoints is the axis:
its direction (deg) and the tip circle centre's signed distance from it (px).

Image px, x right, y down; angles deg from image +x towards +y. Pure (numpy, OpenCV).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from pivotd.vision.robust import robust_sigma

#: the first cut lies this many tip radii (plus 8 px) beyond the tip centre: past the ball
START_RADII = 1.6
#: at most this many cuts, at least this far apart (px)
MAX_STATIONS = 24
MIN_SPACING_PX = 12.0
#: samples along a cut (px)
CUT_STEP_PX = 0.5


@dataclass(frozen=True)
class StemAxis:
    """The body's axis in one view.

    ``angle_deg``: its image direction from the tip towards the body (deg from +x towards
    +y); ``offset_px``: the signed distance of the tip circle's centre from the axis, along
    the axis direction turned +90 deg (px); ``angle_sigma_deg`` / ``offset_sigma_px``: their
    1-sigma from the line fit's residuals; ``stations``: cuts used; ``span_px``: how far
    along the axis they reach.
    """

    angle_deg: float
    offset_px: float
    angle_sigma_deg: float
    offset_sigma_px: float
    stations: int
    span_px: float

    def as_dict(self) -> dict[str, float | int]:
        return {"angle_deg": self.angle_deg, "offset_px": self.offset_px,
                "angle_sigma_deg": self.angle_sigma_deg,
                "offset_sigma_px": self.offset_sigma_px, "stations": self.stations,
                "span_px": self.span_px}


def _cut_midpoint(profile: np.ndarray, t: np.ndarray, bright: float, dark: float
                  ) -> tuple[float, float] | None:
    """(midpoint, width) of the dark run around t = 0 on one cut (``bright`` / ``dark``: the
    cut's backlight and body levels), or None if the cut does not hold the whole body between
    backlight on both sides."""
    if not bright - dark > 20.0:
        return None
    level = 0.5 * (bright + dark)
    valid = np.isfinite(profile)
    below = profile < level  # NaN compares False: outside the frame counts as bright
    centre = int(np.argmin(np.abs(t)))
    if not below[centre]:
        # the axis is near t = 0 (within the ball offset): take the nearest dark sample
        darks = np.flatnonzero(below)
        if darks.size == 0:
            return None
        centre = int(darks[np.argmin(np.abs(darks - centre))])
        if abs(t[centre]) > 0.1 * (t[-1] - t[0]):
            return None
    before = np.flatnonzero(~below[:centre])
    after = np.flatnonzero(~below[centre:])
    if before.size == 0 or after.size == 0:
        return None  # the run reaches the end of the cut: not the whole body
    lo = int(before[-1]) + 1
    hi = centre + int(after[0]) - 1
    if not (valid[lo - 1] and valid[hi + 1]):
        return None  # it reaches the frame's edge

    def crossing(a: int, b: int) -> float:
        fa, fb = profile[a] - level, profile[b] - level
        return float(t[a] + (t[b] - t[a]) * fa / (fa - fb))

    left = crossing(lo - 1, lo)
    right = crossing(hi, hi + 1)
    return 0.5 * (left + right), right - left


def measure_stem_axis(grey: np.ndarray, centre_px: tuple[float, float], radius_px: float,
                      body_dir: tuple[float, float], reach_px: float | None = None
                      ) -> StemAxis | None:
    """The body's axis in ``grey`` (uint8 H x W, the tool entering from the right) for a tip
    circle at ``centre_px`` with ``radius_px`` and the expected image direction ``body_dir``
    (unit, tip -> body); ``reach_px``: half length of a cut (default 4 radii + 24 px: wider
    bodies than that are not cut whole). None when fewer than 4 cuts hold the whole body."""
    h, w = grey.shape
    ux, uy = body_dir
    norm = math.hypot(ux, uy)
    if norm < 1e-9:
        return None
    ux, uy = ux / norm, uy / norm
    nx, ny = -uy, ux
    cx, cy = centre_px
    reach = float(reach_px) if reach_px is not None else 4.0 * radius_px + 24.0
    d0 = START_RADII * radius_px + 8.0
    # how far along the axis the frame lasts (the centre line, 4 px margin)
    d_end = math.inf
    for c, u, size in ((cx, ux, w), (cy, uy, h)):
        if u > 1e-9:
            d_end = min(d_end, (size - 5 - c) / u)
        elif u < -1e-9:
            d_end = min(d_end, (4 - c) / u)
    if not d_end > d0 + 3 * MIN_SPACING_PX:
        return None
    n = int(min(MAX_STATIONS, (d_end - d0) // MIN_SPACING_PX + 1))
    d = np.linspace(d0, d_end, n)
    t = np.arange(-reach, reach + 1e-9, CUT_STEP_PX)
    sx = (cx + d[:, None] * ux + t[None, :] * nx).astype(np.float32)
    sy = (cy + d[:, None] * uy + t[None, :] * ny).astype(np.float32)
    # only the region the cuts cover is converted to float (a whole frame costs ~10 ms)
    x0 = int(max(math.floor(float(np.nanmin(sx))) - 1, 0))
    y0 = int(max(math.floor(float(np.nanmin(sy))) - 1, 0))
    x1 = int(min(math.ceil(float(np.nanmax(sx))) + 2, w))
    y1 = int(min(math.ceil(float(np.nanmax(sy))) + 2, h))
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    crop = grey[y0:y1, x0:x1].astype(np.float32)
    cuts = cv2.remap(crop, sx - np.float32(x0), sy - np.float32(y0), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    # the 5th and 95th percentiles of every cut (NaN, outside the frame, sorts last)
    counts = np.isfinite(cuts).sum(axis=1)
    ordered = np.sort(cuts, axis=1)
    rows = np.arange(n)
    top = np.maximum(counts - 1, 0)
    levels = np.vstack([ordered[rows, (0.05 * top).astype(int)],
                        ordered[rows, (0.95 * top).astype(int)]])
    along, mids = [], []
    for k in range(n):
        if counts[k] < 16:
            continue
        found = _cut_midpoint(cuts[k], t, float(levels[1, k]), float(levels[0, k]))
        if found is not None:
            along.append(d[k])
            mids.append(found[0])
    if len(along) < 4:
        return None
    a = np.asarray(along)
    m = np.asarray(mids)
    keep = np.ones(a.size, bool)
    for _ in range(2):  # one robust pass: a cut through dust or a fixture drops out
        coef = np.polyfit(a[keep], m[keep], 1)
        res = m - np.polyval(coef, a)
        mad = robust_sigma(res[keep])
        new = np.abs(res) <= max(4.0 * mad, 0.05)
        if new.sum() < 4 or (new == keep).all():
            break
        keep = new
    a, m = a[keep], m[keep]
    slope, intercept = np.polyfit(a, m, 1)
    res = m - (slope * a + intercept)
    dof = max(a.size - 2, 1)
    s2 = float(res @ res) / dof
    am = a.mean()
    sxx = float(((a - am) ** 2).sum())
    sigma_slope = math.sqrt(s2 / sxx) if sxx > 0 else math.inf
    sigma_icpt = math.sqrt(s2 * (1.0 / a.size + am * am / sxx)) if sxx > 0 else math.inf
    angle = math.degrees(math.atan2(uy, ux) + math.atan(slope))
    return StemAxis(angle_deg=angle, offset_px=-float(intercept),
                    angle_sigma_deg=math.degrees(sigma_slope), offset_sigma_px=sigma_icpt,
                    stations=int(a.size), span_px=float(a.max() - a.min()))
