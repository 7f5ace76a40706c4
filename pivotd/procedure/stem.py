"""Pure image measurements of the image-follows-the-motion checks
(pivotd/procedure/motion_check.py): the tool's stem direction in a backlit frame (or a
camera's window of it), the fraction of a frame that changed, the predicted stem direction
and the reorientation between two commanded orientations.

Angles deg, image px (x right, y down, origin the centre of the top-left pixel).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from pivotd.vision.projection import projection_angle_deg, tool_vector

#: a downscaled pixel differing by more than this counts as changed (DN)
UNCHANGED_GREY = 12.0
#: downscale factor of the unchanged-frame comparison and of the stem measurement
DOWNSCALE = 8
#: a silhouette's mean grey must be below this fraction of the rest of the frame's
SILHOUETTE_CONTRAST = 0.6


# --- pure measurements ---------------------------------------------------------------------
@dataclass(frozen=True)
class StemMeasurement:
    """The stem seen in one image: ``angle_deg`` of the tip -> body direction from image +x
    (towards +y positive), ``length_px`` of the silhouette along it (full-frame px) and the
    silhouette's centroid (full-frame px). ``refined``: the direction is the midline of the
    silhouette's two edges (good to ~1 deg); False: the edges could not be followed (the
    frame clips them near the tip) and it is the coarse tip -> entry direction (to ~15 deg)."""

    angle_deg: float
    length_px: float
    centroid_px: tuple[float, float]
    refined: bool = True


def _factor(image: np.ndarray) -> int:
    """The downscale factor: DOWNSCALE, less for a small frame (at least 32 px remain)."""
    return max(1, min(DOWNSCALE, min(image.shape[:2]) // 32))


def _small(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    f = _factor(image)
    if f == 1:
        return np.asarray(image, dtype=np.uint8)
    return cv2.resize(np.asarray(image, dtype=np.uint8), (w // f, h // f),
                      interpolation=cv2.INTER_AREA)


def measure_stem(image: np.ndarray) -> StemMeasurement | None:
    """The tool's stem direction in a backlit frame (uint8 HxW), or None if no dark region
    enters the frame from its border (nothing to judge).

    The dark silhouette (Otsu on the 8x area-downscaled frame) that touches the border and is
    largest is taken. A first direction runs from its tip (the point farthest from where it
    enters the frame) to that entry (_entry_axis; the principal axis, used before, turned up
    to 98 deg where the frame clips a wide body on several sides); it is refined to the
    midline of the silhouette's two edges, about which a body of revolution seen
    telecentrically is symmetric (_midline_direction); where the frame clips the edges near the
    tip so that no midline can be followed, the coarse direction is returned with ``refined``
    False. benchmarks/stem.py: within 1.2 deg on
    every tool of config/scenes/tip-shapes.yaml, frames of 2448 x 2048, 2448 x 1024 and 1024
    x 1024, the tip centred or off-centre (docs/benchmarks.md)."""
    small = _small(image)
    scale = _factor(image)
    h, w = small.shape
    _, mask = cv2.threshold(small, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    best, best_area = 0, 0
    for label in range(1, count):
        x, y, bw, bh, area = stats[label]
        touches = x == 0 or y == 0 or x + bw >= w or y + bh >= h
        if touches and area > best_area:
            best, best_area = label, int(area)
    if best == 0 or best_area < 20:
        return None
    inside = labels == best
    # a silhouette meeting the frame's edge in two places (the body, and the tip ball or a
    # flank near it the frame cuts too) has no end that is surely its tip: nothing to judge
    # (benchmarks/stem.py: 180 deg off with the tip at the frame's edge); the vision refuses
    # a cut tip on its own terms (401)
    stretches = _edge_stretches(inside)
    if len(stretches) != 1:
        return None
    entry = stretches[0].mean(axis=0)  # where the body enters the frame (downscaled px)
    # a backlit tool is a dark silhouette: a region barely darker than the rest (vignetting
    # in the corners of a frame without the tool) is no stem
    if float(small[inside].mean()) > SILHOUETTE_CONTRAST * float(small[~inside].mean()):
        return None
    ys, xs = np.nonzero(inside)
    pts = np.column_stack([xs, ys]).astype(float)
    centroid = pts.mean(axis=0)
    centred = pts - centroid
    _, vecs = np.linalg.eigh(centred.T @ centred)
    axis = vecs[:, -1]
    if float(axis @ (entry - centroid)) < 0:
        axis = -axis
    axis, refined = _refine(inside, pts, axis, entry)
    along = centred @ axis
    length = float(along.max() - along.min()) * scale
    angle = math.degrees(math.atan2(axis[1], axis[0]))
    return StemMeasurement(angle, length, (float(centroid[0] * scale + scale / 2 - 0.5),
                                           float(centroid[1] * scale + scale / 2 - 0.5)),
                           refined)


#: the largest turn the midline refinement may make from its start (deg)
MIDLINE_MAX_TURN_DEG = 45.0
#: its stop: a turn below this (deg)
MIDLINE_SETTLED_DEG = 0.02
#: the largest turn left at the angle it returns (deg; else it does not settle: None)
MIDLINE_RESIDUAL_DEG = 0.5
#: the check of the axis found: the turn 3 deg either side of it must fall by at least
#: 0.5 deg per deg (about 1 for a cylinder, more for a cone)
MIDLINE_PROBE_DEG = 3.0
MIDLINE_MIN_GAIN = 0.5
#: fewest unclipped slices (downscaled px) the midline fit needs
MIDLINE_MIN_SLICES = 6


def _midline_step(pts: np.ndarray, on_border: np.ndarray, angle: float) -> float | None:
    """How far (deg) the midline of the silhouette's edges turns from the direction
    ``angle`` (deg): the slope of the line through the middles of the whole slices across it
    (see _midline_direction); None with fewer than MIDLINE_MIN_SLICES whole slices."""
    axis = np.array([math.cos(math.radians(angle)), math.sin(math.radians(angle))])
    normal = np.array([-axis[1], axis[0]])
    along = pts @ axis
    across = pts @ normal
    slices = np.floor(along - along.min()).astype(int)
    count = int(slices.max()) + 1
    low = np.full(count, np.inf)
    high = np.full(count, -np.inf)
    np.minimum.at(low, slices, across)
    np.maximum.at(high, slices, across)
    clipped = np.zeros(count, bool)
    clipped[slices[on_border]] = True
    whole = np.isfinite(low) & ~clipped
    if int(whole.sum()) < MIDLINE_MIN_SLICES:
        return None
    s = np.nonzero(whole)[0].astype(float)
    slope = float(np.polyfit(s, 0.5 * (low[whole] + high[whole]), 1)[0])
    return math.degrees(math.atan(slope))


def _midline_direction(inside: np.ndarray, pts: np.ndarray,
                       axis: np.ndarray) -> np.ndarray | None:
    """The stem direction as the midline of the silhouette's two edges, from ``axis``.

    A body of revolution seen telecentrically has a silhouette symmetric about its projected
    axis: cut into slices 1 px wide across a direction, the middles of the slices lie on a
    line along it when it is the axis, and on a line turned by about the error when it is not
    (exactly so for a cylinder; a cone's edges scale the turn, so plain steps overshoot). The
    direction where the turn is zero is found by the secant method from ``axis``, to
    MIDLINE_SETTLED_DEG. Slices that touch the frame border are left out (the frame clips
    them: their middle is not the body's). None when fewer than MIDLINE_MIN_SLICES slices are
    whole, it goes more than MIDLINE_MAX_TURN_DEG from ``axis``, it does not settle, or the
    turn does not fall through zero there (MIDLINE_MIN_GAIN)."""
    h, w = inside.shape
    xs, ys = pts[:, 0], pts[:, 1]
    on_border = (xs <= 0) | (ys <= 0) | (xs >= w - 1) | (ys >= h - 1)
    start = math.degrees(math.atan2(axis[1], axis[0]))
    a0 = start
    f0 = _midline_step(pts, on_border, a0)
    if f0 is None:
        return None
    best = (abs(f0), a0)
    a1 = a0 + f0
    for _ in range(12):
        if abs(angle_difference_deg(a1, start)) > MIDLINE_MAX_TURN_DEG:
            return None
        f1 = _midline_step(pts, on_border, a1)
        if f1 is None:
            return None
        best = min(best, (abs(f1), a1))
        if abs(f1) < MIDLINE_SETTLED_DEG:
            break
        slope = (f1 - f0) / (a1 - a0) if a1 != a0 else 0.0
        # the turn falls with the angle (slope about -1, -2 for a wide cone): a secant step;
        # a plain step where the secant is flat or the wrong way
        step = -f1 / slope if slope < -0.2 else f1
        a0, f0, a1 = a1, f1, a1 + max(-MIDLINE_MAX_TURN_DEG, min(MIDLINE_MAX_TURN_DEG, step))
    # on a coarse silhouette the slices' quantisation leaves a turn of a few 0.01 deg that
    # moves with the angle: the angle with the least turn, if that is small
    turn, angle = best
    if turn > MIDLINE_RESIDUAL_DEG:
        return None
    # the axis is where the turn falls through zero (too low an angle turns it up): with few
    # whole slices (the frame clipping an edge near the tip) the turn can cross zero the
    # other way too, and the secant finds such a crossing as well - no axis
    before = _midline_step(pts, on_border, angle - MIDLINE_PROBE_DEG)
    after = _midline_step(pts, on_border, angle + MIDLINE_PROBE_DEG)
    if before is None or after is None or \
            (before - after) / (2 * MIDLINE_PROBE_DEG) < MIDLINE_MIN_GAIN:
        return None
    return np.array([math.cos(math.radians(angle)), math.sin(math.radians(angle))])


#: stretches of the frame's edge shorter than this (downscaled px) are the threshold's noise
EDGE_STRETCH_MIN_PX = 2


def _edge_stretches(inside: np.ndarray) -> list[np.ndarray]:
    """The stretches of the frame's edge (walked around it) the silhouette covers, each as
    its edge pixels' (x, y) (downscaled px), longest first."""
    h, w = inside.shape
    # the edge pixels in walking order: top row, right column, bottom row, left column
    walk = ([(x, 0) for x in range(w)] + [(w - 1, y) for y in range(1, h)]
            + [(x, h - 1) for x in range(w - 2, -1, -1)] + [(0, y) for y in range(h - 2, 0, -1)])
    xy = np.asarray(walk, dtype=float)
    ring = inside[xy[:, 1].astype(int), xy[:, 0].astype(int)]
    if not ring.any():
        return []
    if ring.all():
        return [xy]
    shift = int(np.argmin(ring))  # start the walk in a gap: no stretch wraps past its end
    ring, xy = np.roll(ring, -shift), np.roll(xy, -shift, axis=0)
    edges = np.diff(np.concatenate([[0], ring.astype(np.int8), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    stretches = [xy[a:b] for a, b in zip(starts, ends, strict=True)
                 if b - a >= EDGE_STRETCH_MIN_PX]
    return sorted(stretches, key=len, reverse=True)


def _entry_axis(pts: np.ndarray, axis: np.ndarray, entry: np.ndarray) -> np.ndarray:
    """The direction from the tip (the silhouette's point farthest from ``entry``, where it
    enters the frame: the middle of the stretch of the frame's edge it covers) to that entry:
    unlike the principal axis ``axis`` (returned if the two points coincide), not turned by a
    wide body the frame clips on several sides."""
    distance = np.hypot(*(pts - entry).T)
    tip = pts[distance >= distance.max() - 1.5].mean(axis=0)
    d = entry - tip
    n = float(np.hypot(*d))
    return axis if n < 1e-9 else d / n


def _refine(inside: np.ndarray, pts: np.ndarray, axis: np.ndarray,
            entry: np.ndarray) -> tuple[np.ndarray, bool]:
    """The refinement measure_stem uses (see there) of the principal ``axis`` with the
    silhouette entering the frame at ``entry``: the direction and whether the midline refined
    it (False: the coarse tip -> entry direction)."""
    coarse = _entry_axis(pts, axis, entry)
    refined = _midline_direction(inside, pts, coarse)
    return (coarse, False) if refined is None else (refined, True)


def changed_fraction(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of the 8x area-downscaled pixels of two frames differing by more than
    ``UNCHANGED_GREY`` DN (1.0 for frames of different sizes)."""
    return _compared(a, b)[0] if a.shape == b.shape else 1.0


def _compared(a: np.ndarray, b: np.ndarray) -> tuple[float, bool]:
    """(changed fraction, bit-identical) of two images of one shape."""
    if np.array_equal(a, b):
        return 0.0, True
    diff = cv2.absdiff(_small(a), _small(b))
    return float(np.count_nonzero(diff > UNCHANGED_GREY)) / diff.size, False


#: the smallest overlap (px, each side) of two windows that is compared in frame px
MIN_OVERLAP_PX = 64

Window = tuple[int, int, int, int]


def unchanged_measure(a: np.ndarray, a_window: Window | None, b: np.ndarray,
                      b_window: Window | None) -> tuple[float, bool]:
    """(changed fraction, bit-identical) of frame ``b`` against the earlier frame ``a``, each
    the whole frame (window None) or a camera's window (x0, y0, width, height) of it.

    Two ways a camera re-delivers the past, both compared, the more unchanged one counts:
    the same buffer sent again (the arrays compared as they are, whatever window either is
    labelled with: a re-sent buffer of a window that has since moved) and the same exposure
    read out through another window (the region both windows cover, compared in frame px,
    when it is at least MIN_OVERLAP_PX on each side). Frames of different sizes with no such
    overlap: 1.0, not identical (nothing comparable)."""
    compared = [(1.0, False)]
    if a.shape == b.shape:
        compared.append(_compared(a, b))
    ax, ay, aw, ah = a_window if a_window is not None else (0, 0, a.shape[1], a.shape[0])
    bx, by, bw, bh = b_window if b_window is not None else (0, 0, b.shape[1], b.shape[0])
    if (ax, ay) != (bx, by) or a.shape != b.shape:
        x0, y0 = max(ax, bx), max(ay, by)
        x1, y1 = min(ax + aw, bx + bw), min(ay + ah, by + bh)
        if x1 - x0 >= MIN_OVERLAP_PX and y1 - y0 >= MIN_OVERLAP_PX:
            ra = a[y0 - ay:y1 - ay, x0 - ax:x1 - ax]
            rb = b[y0 - by:y1 - by, x0 - bx:x1 - bx]
            if ra.shape == rb.shape:  # windows within their frames
                compared.append(_compared(ra, rb))
    return min(f for f, _ in compared), any(same for _, same in compared)


def angle_difference_deg(a: float, b: float) -> float:
    """a - b wrapped to (-180, 180] deg."""
    d = (a - b + 180.0) % 360.0 - 180.0
    return 180.0 if d == -180.0 else d


def predicted_stem_deg(view: str, azimuth_deg: float, tilt_deg: float, image_y_sign: int = 1,
                       entry_side: str = "right") -> float:
    """The stem direction (tip -> body) predicted in ``view`` for the commanded orientation."""
    angle = projection_angle_deg(view, azimuth_deg, tilt_deg, image_y_sign)
    if entry_side == "left":  # image x follows robot -z: mirror
        angle = 180.0 - angle
    return angle_difference_deg(angle, 0.0)


def reorientation_deg(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Angle between the tool axes of two (azimuth, tilt) orientations (deg)."""
    va, vb = tool_vector(*a), tool_vector(*b)
    return math.degrees(math.acos(max(-1.0, min(1.0, float(va @ vb)))))
