"""Result types of the vision pipeline (frozen; image px, x right, y down)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np


def json_safe(value):
    """``value`` with every non-finite float replaced by None, tuples and numpy arrays as
    lists and numpy scalars as Python numbers, for strict JSON (``allow_nan=False``)."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return [json_safe(v) for v in value.tolist()]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


@dataclass(frozen=True)
class Circle:
    """A circle in image px: centre (cx, cy) and radius r."""

    cx: float
    cy: float
    r: float

    @property
    def centre_px(self) -> tuple[float, float]:
        return (self.cx, self.cy)


_NO_POINTS = np.empty((0, 2))
_NO_POINTS.flags.writeable = False


@dataclass(frozen=True)
class MethodResult:
    """One data-selection method's result on one view.

    ``circle``: the geometric fit to the selected points (None if the method failed, then
    ``error`` says why). ``n_points``: selected points. ``rms_px``: RMS geometric residual of
    the selected points. ``score``: the method's normalised fit value (-1..1): without a
    reference, the agreement of the whole tip area with its circle; in a difference, the fit
    of the translated contour against the reference target. ``selected_px``: the points the
    method kept (M x 2 image px, M = ``n_points``; empty if it failed), for report overlays;
    not in :meth:`ViewMeasurement.as_dict`.
    """

    name: str
    circle: Circle | None
    n_points: int
    rms_px: float
    score: float
    bottom_px: tuple[float, float] | None = None
    error: str | None = None
    selected_px: np.ndarray = field(default_factory=lambda: _NO_POINTS, repr=False,
                                    compare=False)

    @property
    def centre_px(self) -> tuple[float, float] | None:
        return None if self.circle is None else self.circle.centre_px


@dataclass(frozen=True)
class ViewMeasurement:
    """The located tip in one view.

    ``centre_px``, ``bottom_px``, ``radius_px``: the winning method's circle; the bottom is
    the circle's extreme point towards the tip along image x ((cx - r, cy) for a tool entering
    from the right). ``method``: the winner; ``methods``: every method's result by name.
    ``tip_points_px``: the tip-area edge points (N x 2, image px) the methods chose from.
    ``arcs_deg``: the spherical arc(s) between the tangent points the methods chose from,
    (start, end) deg from the tip direction, positive from image +x towards image +y;
    ``arc_ends``: per arc how its ends were found ("tangent": the foot of a tangent flank,
    "corner": a stem, flat or junction, "search": the searched outline ended, "tip-area": no
    arc found, the tip area was used). ``edge_profile``: the view's fitted edge model
    (:class:`pivotd.vision.edgeprofile.EdgeProfile`; None for the mid-level or pixel edges).
    ``stem_axis``: the body's axis and the centre's offset from it
    (:class:`pivotd.vision.stemaxis.StemAxis`; None when off or not measurable).
    ``radius_sigma_px``: 1-sigma of the winner's radius from its fit; ``tip_inset_px``: how
    far the silhouette's extreme point towards the tip lies inside the circle (px, ~0 for a
    sphere, the depth of a worn flat).
    """

    view: str
    centre_px: tuple[float, float]
    bottom_px: tuple[float, float]
    radius_px: float
    method: str
    methods: dict[str, MethodResult]
    tip_points_px: np.ndarray = field(repr=False, compare=False)
    image_shape: tuple[int, int] = (0, 0)
    entry_side: str = "right"
    arcs_deg: tuple[tuple[float, float], ...] = ()
    arc_ends: tuple[tuple[str, str], ...] = ()
    edge_profile: object | None = field(default=None, compare=False)
    stem_axis: object | None = field(default=None, compare=False)
    radius_sigma_px: float = math.nan
    tip_inset_px: float = math.nan

    @property
    def arc_deg(self) -> tuple[float, float] | None:
        """(start, end) polar angle (deg) about the centre, from the tip direction (positive
        from image +x towards image +y), of the arc the methods chose from: the first arc's
        start to the last arc's end (a wear flat splits the arc in two, see ``arcs_deg``)."""
        if not self.arcs_deg:
            return None
        return (self.arcs_deg[0][0], self.arcs_deg[-1][1])

    def as_dict(self) -> dict:
        """JSON-ready form: centre_px, bottom_px, radius_px, method and every method;
        non-finite numbers (a failed method's rms_px) are None."""
        return json_safe({
            "centre_px": list(self.centre_px),
            "bottom_px": list(self.bottom_px),
            "radius_px": self.radius_px,
            "method": self.method,
            "arc_deg": self.arc_deg,
            "arcs_deg": [list(a) for a in self.arcs_deg],
            "arc_ends": [list(e) for e in self.arc_ends],
            "edge_profile": (None if self.edge_profile is None
                             else dataclasses.asdict(self.edge_profile)),
            "stem_axis": None if self.stem_axis is None else self.stem_axis.as_dict(),
            "radius_sigma_px": self.radius_sigma_px,
            "tip_inset_px": self.tip_inset_px,
            "methods": {
                name: {
                    "centre_px": None if m.circle is None else [m.circle.cx, m.circle.cy],
                    "bottom_px": None if m.bottom_px is None else list(m.bottom_px),
                    "radius_px": None if m.circle is None else m.circle.r,
                    "n_points": m.n_points,
                    "rms_px": m.rms_px,
                    "score": m.score,
                    "error": m.error,
                }
                for name, m in self.methods.items()
            },
        })
