"""Pure image measurements of the image-follows-the-motion checks
(pivotd/procedure/motion_check.py): the tool's stem direction in a backlit frame, the
fraction of a frame that changed, the predicted stem direction and the reorientation between
two commanded orientations.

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
    silhouette's centroid (full-frame px)."""

    angle_deg: float
    length_px: float
    centroid_px: tuple[float, float]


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
    largest is taken. Its principal axis, oriented from the centroid towards where it enters
    the frame, is a first direction; a wide body clipped by the frame (a cone) biases it by
    up to ~13 deg, so it is refined on rings around the tip: the silhouette of a body of
    revolution is symmetric about the projected axis (telecentric), so the middle of the arc
    a ring centred on the tip cuts from it lies on the axis. Rings of 0.6 and 0.85 times the
    tip's distance to the frame edge (wholly inside the frame), the tip re-found along the
    refined direction, twice."""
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
    on_border = (xs == 0) | (ys == 0) | (xs == w - 1) | (ys == h - 1)
    entry = pts[on_border].mean(axis=0) - centroid
    if float(axis @ entry) < 0:
        axis = -axis
    for _ in range(2):
        refined = _ring_direction(inside, pts, axis)
        if refined is None:
            break
        axis = refined
    along = centred @ axis
    length = float(along.max() - along.min()) * scale
    angle = math.degrees(math.atan2(axis[1], axis[0]))
    return StemMeasurement(angle, length, (float(centroid[0] * scale + scale / 2 - 0.5),
                                           float(centroid[1] * scale + scale / 2 - 0.5)))


_RING_ANGLES = np.radians(np.arange(0.0, 360.0, 0.25))


def _ring_direction(inside: np.ndarray, pts: np.ndarray, axis: np.ndarray) -> np.ndarray | None:
    """The stem direction from rings around the tip (see measure_stem), None if the tip is
    too close to the frame edge for a ring or a ring does not cut one clear arc."""
    h, w = inside.shape
    along = pts @ axis
    tip = pts[along <= along.min() + 1.5].mean(axis=0)  # the middle of the tip's cap
    room = min(tip[0], tip[1], w - 1 - tip[0], h - 1 - tip[1])
    if room < 12:
        return None
    cos, sin = np.cos(_RING_ANGLES), np.sin(_RING_ANGLES)
    directions = []
    for fraction in (0.6, 0.85):
        r = fraction * room
        xs = np.clip(np.rint(tip[0] + r * cos).astype(int), 0, w - 1)
        ys = np.clip(np.rint(tip[1] + r * sin).astype(int), 0, h - 1)
        on = inside[ys, xs]
        if on.all() or not on.any():
            return None
        # the longest circular run of samples inside the silhouette
        start = int(np.argmin(on))  # an outside sample: runs do not wrap past it
        rolled = np.roll(on, -start)
        best_len, best_mid, run = 0, 0.0, 0
        for i, v in enumerate(np.append(rolled, False)):
            if v:
                run += 1
            elif run:
                if run > best_len:
                    best_len, best_mid = run, i - (run + 1) / 2.0
                run = 0
        if best_len * 0.25 > 180.0:
            return None
        mid = _RING_ANGLES[0] + (best_mid + start) * math.radians(0.25)
        directions.append(np.array([math.cos(mid), math.sin(mid)]))
    d = directions[0] + directions[1]
    n = float(np.hypot(*d))
    if n < 1e-9 or float(d @ axis) <= 0:
        return None
    return d / n


def changed_fraction(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of the 8x area-downscaled pixels of two frames differing by more than
    ``UNCHANGED_GREY`` DN (1.0 for frames of different sizes)."""
    if a.shape != b.shape:
        return 1.0
    if np.array_equal(a, b):
        return 0.0
    diff = cv2.absdiff(_small(a), _small(b))
    return float(np.count_nonzero(diff > UNCHANGED_GREY)) / diff.size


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
