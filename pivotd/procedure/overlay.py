"""Report overlays, the job's part: a crop around the tip and what the vision did on it.

The job only crops and collects (cheap, during the job); :func:`pivotd.daemon.reports.draw_overlay`
draws the record when the report folder is written. An :class:`OverlayImage` holds a greyscale
crop around the tip (one per grabbed image: a report of 20 images stays small; a
scaled-down frame when no circle is known) and, in frame px (x right, y down), the tip-area
edge points, the points each data-selection method kept with its fit value, the winning circle
with its bottom point and the reference circle with its bottom point.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from pivotd.procedure.measure import ViewCircle

_NO_POINTS = np.empty((0, 2))


@dataclass(frozen=True)
class MethodOverlay:
    """One data-selection method: its name, fit value (NaN: the method failed) and the points
    it kept (M x 2, frame px)."""

    name: str
    fit: float
    selected_px: np.ndarray = field(default_factory=lambda: _NO_POINTS, repr=False,
                                    compare=False)


@dataclass(frozen=True)
class OverlayImage:
    """One report image. ``image``: uint8 greyscale crop; a frame point p (px) is at
    ``(p - origin_px) * scale`` in it. Everything else is in frame px: ``contour_px`` the
    tip-area edge points (N x 2), ``methods`` in the vision config's order, ``winner`` the
    winning method, ``circle_px`` / ``bottom_px`` its circle (cx, cy, r) and bottom point,
    ``reference_px`` / ``reference_bottom_px`` the reference's. ``fit_label`` says what the
    fit values are ("own fit": of the tip area against the method's circle; "fit vs
    reference": of the translated contour against the reference, which picks the winner of a
    difference). ``pose_deg``: the robot's (azimuth, tilt) in deg when it was taken."""

    image: np.ndarray = field(repr=False, compare=False)
    origin_px: tuple[float, float] = (0.0, 0.0)
    scale: float = 1.0
    title: str = ""
    contour_px: np.ndarray | None = field(default=None, repr=False, compare=False)
    methods: tuple[MethodOverlay, ...] = ()
    winner: str | None = None
    circle_px: tuple[float, float, float] | None = None
    bottom_px: tuple[float, float] | None = None
    reference_px: tuple[float, float, float] | None = None
    reference_bottom_px: tuple[float, float] | None = None
    fit_label: str = "own fit"
    #: (azimuth, tilt) deg of the robot when the image was taken (None: unknown)
    pose_deg: tuple[float, float] | None = None


def _grey(image: np.ndarray) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype != np.uint8:
        a = np.clip(a, 0, 255).astype(np.uint8)
    return cv2.cvtColor(a, cv2.COLOR_BGR2GRAY) if a.ndim == 3 else a


def crop_box(shape: tuple[int, ...], circle: ViewCircle, margin_px: float = 60.0
             ) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) px, the crop of a report image: the tip-area edge points, the
    circle's centre and bottom, ``margin_px`` around them (room for the method lanes);
    without edge points the square 1.4 radii around the centre. Clamped to the frame."""
    h, w = shape[:2]
    cx, cy = circle.centre_px
    if circle.tip_points_px is not None and len(circle.tip_points_px):
        pts = np.vstack([np.asarray(circle.tip_points_px, float).reshape(-1, 2),
                         [circle.centre_px, circle.bottom_px]])
        lo, hi = pts.min(axis=0) - margin_px, pts.max(axis=0) + margin_px
    else:
        half = 1.4 * circle.radius_px
        lo, hi = np.array([cx - half, cy - half]), np.array([cx + half, cy + half])
    x0, y0 = max(0, int(np.floor(lo[0]))), max(0, int(np.floor(lo[1])))
    x1, y1 = min(w, int(np.ceil(hi[0])) + 1), min(h, int(np.ceil(hi[1])) + 1)
    return x0, y0, x1, y1


def make_overlay(image: np.ndarray, circle: ViewCircle | None,
                 reference: ViewCircle | None = None, title: str = "",
                 thumbnail_scale: float = 0.25) -> OverlayImage:
    """The report record of one frame: the crop of :func:`crop_box` and ``circle``'s
    measurement (the winner, every method's fit and kept points when the measurer provides
    them). ``reference``: the reference pair's circle of this view; its circle of the same
    method as ``circle``'s winner is drawn when known (the one the difference compared), else
    its own winner's. The fit values are labelled "fit vs reference" when a reference is
    given. With neither circle: the frame scaled by ``thumbnail_scale``."""
    grey = _grey(image)
    anchor = circle or reference
    if anchor is None:
        small = cv2.resize(grey, None, fx=thumbnail_scale, fy=thumbnail_scale,
                           interpolation=cv2.INTER_AREA)
        return OverlayImage(small, (0.0, 0.0), thumbnail_scale, title)
    x0, y0, x1, y1 = crop_box(grey.shape, anchor)
    crop = np.array(grey[y0:y1, x0:x1], dtype=np.uint8, copy=True)  # the frame is released
    methods: tuple[MethodOverlay, ...] = ()
    ref_circle = ref_bottom = None
    if reference is not None:
        ref_circle = (*reference.centre_px, reference.radius_px)
        ref_bottom = reference.bottom_px
    if circle is not None:
        methods = tuple(
            MethodOverlay(name, float(fit), circle.detail[name].selected_px
                          if name in circle.detail else _NO_POINTS)
            for name, fit in circle.methods.items())
        same = reference.detail.get(circle.method) if reference is not None else None
        if same is not None and same.circle_px is not None and same.bottom_px is not None:
            ref_circle, ref_bottom = same.circle_px, same.bottom_px
    return OverlayImage(
        crop, (float(x0), float(y0)), 1.0, title,
        None if circle is None else circle.tip_points_px, methods,
        None if circle is None else circle.method,
        None if circle is None else (*circle.centre_px, circle.radius_px),
        None if circle is None else circle.bottom_px,
        ref_circle, ref_bottom,  # type: ignore[arg-type]
        "fit vs reference" if reference is not None else "own fit")
