"""The tool-health figures of a job from the circles it measured (the thin shell around
:mod:`pivotd.calibration.tool_health`): every located view of every pose, with the pose's
flange rotation and the cell's nominal camera axes and PPMM."""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable

import numpy as np

from pivotd.calibration.tool_health import HealthView, ToolHealth, tool_health, view_axes
from pivotd.calibration.tool_limits import HealthVerdict, ToolLimits, judge
from pivotd.errors import DegenerateFit
from pivotd.procedure.measure import ViewCircle

log = logging.getLogger("pivotd.procedure")


def _finite(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def health_views(observations: Iterable[tuple[np.ndarray, ViewCircle | None,
                                                ViewCircle | None]],
                 ppmm_x: float, ppmm_y: float, image_y_sign_x: int = 1,
                 image_y_sign_y: int = 1) -> list[HealthView]:
    """HealthViews from (flange pose 4x4 or rotation 3x3, x circle, y circle) per pose."""
    views: list[HealthView] = []
    for pose, cx, cy in observations:
        rotation = np.asarray(pose, dtype=float)[:3, :3]
        for view, circle, ppmm, sign in (("x", cx, ppmm_x, image_y_sign_x),
                                         ("y", cy, ppmm_y, image_y_sign_y)):
            if circle is None or not math.isfinite(circle.radius_px):
                continue
            e_u, e_v = view_axes(view, sign)
            angle = _finite(circle.stem_angle_deg)
            offset = _finite(circle.stem_offset_px)
            views.append(HealthView(
                rotation=rotation, view=view, image_u=e_u, image_v=e_v, ppmm=float(ppmm),
                radius_px=float(circle.radius_px),
                radius_sigma_px=_finite(circle.radius_sigma_px) or 0.0,
                flat_px=_finite(circle.tip_inset_px),
                stem_angle_deg=angle if offset is not None else None,
                stem_angle_sigma_deg=_finite(circle.stem_angle_sigma_deg) or 0.0,
                stem_offset_px=offset if angle is not None else None,
                stem_offset_sigma_px=_finite(circle.stem_offset_sigma_px) or 0.0))
    return views


def measure_health(views: list[HealthView], job: str) -> ToolHealth | None:
    """The figures, or None (logged) when the views cannot give them: a calibration's result
    never depends on its health figures."""
    try:
        return tool_health(views)
    except (DegenerateFit, np.linalg.LinAlgError, ValueError) as exc:
        log.warning("%s: no tool-health figures (%s)", job, exc)
        return None


def verdict_for(health: ToolHealth | None, limits: ToolLimits | None, job: str
                ) -> HealthVerdict | None:
    """The verdict against the tool table's limits (None: no figures or no limits); an
    out-of-specification tool is logged, never a failure of the job."""
    if health is None or limits is None:
        return None
    verdict = judge(health, limits)
    if verdict is not None and not verdict.in_spec:
        log.warning("%s: %s", job, verdict.message)
    return verdict
