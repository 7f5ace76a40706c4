"""What the jobs need from the vision: a reference pair, then shifts of later pairs against it.

The jobs talk to the image pipeline only through :class:`PairMeasurer`, so the procedure can
be tested with a measurer of known behaviour and the pipeline can change underneath.
:class:`VisionMeasurer` is the real one, over :mod:`pivotd.vision`.

Conventions: image pixels, x right, y down. A *shift* here is current - reference (px) per
image, the displacement of the tip in the image since the reference pair (the thesis'
difference, reference - current, negated), so that
``mapping.camera_to_robot_delta(x.shift_px, y.shift_px, z_weight_x)`` is the pivot's
displacement in robot mm (pivotd.calibration.camera_transform).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

DifferenceMode = Literal["bottom", "centre"]


@dataclass(frozen=True)
class MethodDetail:
    """What one data-selection method did on one image, for the report overlay (px):
    its fitted circle (cx, cy, r) and bottom (None if it failed) and the points it kept
    (M x 2)."""

    circle_px: tuple[float, float, float] | None
    bottom_px: tuple[float, float] | None
    selected_px: np.ndarray = field(repr=False, compare=False)


@dataclass(frozen=True)
class ViewCircle:
    """The located tip circle in one image (px), the data-selection method that won and every
    method's fit value (NaN for a method that failed): against its own circle for a located
    image, against the reference for the current circle of a :class:`ViewShift`.

    For the report overlay, when the measurer has them: ``tip_points_px`` (the tip-area edge
    points the methods chose from, N x 2) and ``detail`` (every method's circle and points).
    Neither goes into the history record.
    """

    centre_px: tuple[float, float]
    bottom_px: tuple[float, float]
    radius_px: float
    method: str
    methods: dict[str, float] = field(default_factory=dict)  # every method's fit value
    tip_points_px: np.ndarray | None = field(default=None, repr=False, compare=False)
    detail: dict[str, MethodDetail] = field(default_factory=dict, repr=False, compare=False)
    # the sphere arc(s) the methods chose from, (start, end) deg from the tip
    # direction (pivotd.vision.ViewMeasurement.arcs_deg); in the history record
    arcs_deg: tuple[tuple[float, float], ...] = ()
    # the tool-health inputs (pivotd/calibration/tool_health.py): the radius' 1-sigma, the
    # tip point's inset into the circle (px) and the body's axis (image direction deg, the
    # centre's offset from it px, their 1-sigma); NaN when not measured
    radius_sigma_px: float = float("nan")
    tip_inset_px: float = float("nan")
    stem_angle_deg: float = float("nan")
    stem_angle_sigma_deg: float = float("nan")
    stem_offset_px: float = float("nan")
    stem_offset_sigma_px: float = float("nan")


@dataclass(frozen=True)
class ViewShift:
    """One image's shift, current - reference (px), by the winning method.

    fit: the winning method's fit value (thesis Eq. 102); methods: every method's fit value
    (NaN for a method that failed); circle: the current tip circle of the winning method, with
    these fit values (for overlays).
    """

    shift_px: tuple[float, float]
    method: str
    fit: float
    methods: dict[str, float] = field(default_factory=dict)
    circle: ViewCircle | None = None


@dataclass(frozen=True)
class PairShift:
    """Both images' shifts. z_weight_x: weight of the x-image's z (image x) in the robot z
    (1: the x-image had the better normalised fit, 0: the y-image; thesis Program 5)."""

    x: ViewShift
    y: ViewShift
    z_weight_x: float = 0.5

    def as_record(self) -> dict[str, Any]:
        """JSON-ready: per view the shift, the winner and every method's fit value."""
        def view(v: ViewShift) -> dict[str, Any]:
            out = {"shift_px": [round(float(s), 4) for s in v.shift_px], "method": v.method,
                   "fit": finite_or_none(v.fit),
                   "methods": {k: finite_or_none(f) for k, f in sorted(v.methods.items())}}
            if v.circle is not None and v.circle.arcs_deg:  # the arc(s) used
                out["arcs_deg"] = [[round(float(a), 2), round(float(b), 2)]
                                   for a, b in v.circle.arcs_deg]
            return out
        return {"x": view(self.x), "y": view(self.y), "z_weight_x": float(self.z_weight_x)}


def finite_or_none(value: float) -> float | None:
    v = float(value)
    return round(v, 6) if np.isfinite(v) else None


class PairMeasurer(Protocol):
    """The image measurements a job needs. Images are uint8 greyscale; angles in deg."""

    def set_reference(self, x_image: np.ndarray, y_image: np.ndarray,
                      azimuth_deg: float, tilt_deg: float) -> tuple[ViewCircle, ViewCircle]:
        """Take this pair as the reference (VisionError if the tip is not measurable)."""

    def shift(self, x_image: np.ndarray, y_image: np.ndarray,
              azimuth_deg: float, tilt_deg: float) -> PairShift:
        """The pair's shift against the reference (VisionError if not measurable)."""

    def locate(self, x_image: np.ndarray, y_image: np.ndarray,
               azimuth_deg: float, tilt_deg: float) -> tuple[ViewCircle, ViewCircle]:
        """The tip circle in each image (VisionError if not measurable)."""
