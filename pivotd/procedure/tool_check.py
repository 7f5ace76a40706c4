"""Confirming the mounted tool at the stops of an approach (pure, but for the job hook at the
end): the tip seen where the named tool's nominal TCP puts it, of the table's radius.

At every stop of :func:`pivotd.procedure.tool_table.approach_stops` the job grabs a pair
(not counted as a calibration pair) and :func:`look` turns it into a :class:`Sighting`:

* a tip located in both views: where it is (base frame mm: the reference point plus the
  circle centres' offsets from the image centres through the camera mapping) and its radius
  (mm: px over the PPMM);
* no tip: whether both views are *empty* (almost no dark pixel in a backlit frame: no tool in
  view at all) - only an empty view rules a tool out; a view with something dark in it but no
  measurable tip proves nothing.

:func:`judge_stop` decides: at a stop before the first pose, an empty view rules out the
tools whose tips would be at the first pose's point there; anything seen stops the job. At the
first pose the tip must be within ``tool_check.max_tip_error_mm`` of the named tool's nominal
TCP and its radius within ``tool_check.radius_tolerance`` of ``tip_radius_mm``: the tool is
confirmed; no tip at all there is the vision's own error (401, as at a reference pair: every
tool still possible has its tip at or above the point). Everything else raises
:class:`pivotd.errors.ToolMismatch` (511) naming what was seen and the tool of the table that
fits it, and the job moves no further.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from pivotd.errors import CalibrationError, ToolMismatch
from pivotd.joints import Joints
from pivotd.kinematics import IDEAL_GEOMETRY, RobotGeometry, pivot_position
from pivotd.procedure.config import ToolCheck
from pivotd.procedure.tool_table import ApproachStop, ToolGeometry

#: a pixel darker than this fraction of the frame's bright level counts as dark (a backlit
#: tool's silhouette; the motion check's stem uses the same contrast)
DARK_FRACTION_OF_BRIGHT = 0.6


@dataclass(frozen=True)
class Sighting:
    """What one pair shows: ``position_mm`` of the tip's pivot (base frame, mm; None: no tip
    located), ``radius_mm`` (None: unknown), ``empty`` (no tool in either view), ``circles``
    (the located ViewCircles, for the report), ``note`` and ``error`` (why no tip: the vision's
words and error)."""

    position_mm: np.ndarray | None
    radius_mm: float | None
    empty: bool
    circles: tuple[Any, Any] = (None, None)
    note: str = ""
    error: CalibrationError | None = None


def dark_fraction(image: np.ndarray) -> float:
    """The fraction of a backlit frame's pixels darker than DARK_FRACTION_OF_BRIGHT of its
    bright level (the 95th percentile), on an 8x area-downscaled copy (dust specks fade)."""
    img = np.asarray(image)
    h, w = img.shape[:2]
    if h >= 16 and w >= 16:
        img = cv2.resize(img, (max(w // 8, 1), max(h // 8, 1)), interpolation=cv2.INTER_AREA)
    bright = float(np.percentile(img, 95))
    if bright <= 0.0:
        return 1.0  # a black frame: no backlight, nothing can be shown absent
    return float(np.mean(img < DARK_FRACTION_OF_BRIGHT * bright))


def look(frames: tuple[Any, Any], measurer: Any, azimuth_deg: float, tilt_deg: float,
         reference_point_mm: np.ndarray, mapping: Any, ppmm: float | None, y_scale: float,
         settings: ToolCheck) -> Sighting:
    """The :class:`Sighting` of a grabbed pair (CPU: run it on the vision worker)."""
    images = (np.asarray(frames[0].image), np.asarray(frames[1].image))
    try:
        circles = measurer.locate(images[0], images[1], azimuth_deg, tilt_deg)
    except CalibrationError as exc:  # the vision found no tip (401)
        empty = all(dark_fraction(i) <= settings.empty_dark_fraction for i in images)
        return Sighting(None, None, empty, note=str(exc), error=exc)
    shifts = []
    for image, circle in zip(images, circles, strict=True):
        h, w = image.shape[:2]
        shifts.append((circle.centre_px[0] - (w - 1) / 2.0, circle.centre_px[1] - (h - 1) / 2.0))
    offset = np.asarray(mapping.camera_to_robot_delta(shifts[0], shifts[1], 0.5, y_scale), float)
    radius = None
    if ppmm is not None and ppmm > 0:
        radius = 0.5 * (circles[0].radius_px / ppmm + circles[1].radius_px * y_scale / ppmm)
    return Sighting(np.asarray(reference_point_mm, float) + offset, radius, False,
                    tuple(circles), "")  # type: ignore[arg-type]


def _radius_fits(tool: ToolGeometry, radius_mm: float | None, settings: ToolCheck) -> bool:
    if radius_mm is None or tool.tip_radius_mm <= 0.0:
        return True
    return abs(radius_mm - tool.tip_radius_mm) <= settings.radius_tolerance * tool.tip_radius_mm


def _fitting_tool(seen: np.ndarray, radius_mm: float | None, predicted: dict[int, np.ndarray],
                  tools: dict[int, ToolGeometry], settings: ToolCheck) -> int | None:
    """The tool of the table whose nominal TCP puts its tip nearest to ``seen`` (within the
    tolerance) and whose radius fits; None if none does."""
    fits = [(float(np.linalg.norm(predicted[k] - seen)), k) for k in tools
            if float(np.linalg.norm(predicted[k] - seen)) <= settings.max_tip_error_mm
            and _radius_fits(tools[k], radius_mm, settings)]
    return min(fits)[1] if fits else None


def judge_stop(sighting: Sighting, stop: ApproachStop, joints: Joints,
               tools: dict[int, ToolGeometry], named: int, settings: ToolCheck,
               geometry: RobotGeometry = IDEAL_GEOMETRY) -> tuple[int, ...]:
    """The tools ruled out at ``stop`` (the robot at ``joints``); ``()`` at the first pose:
    the named tool is confirmed. ToolMismatch (the job stops here) otherwise."""
    last = named in stop.expected
    where = ("at its first pose" if stop.lift_mm == 0.0 else
             f"with the flange {stop.lift_mm:.1f} mm above its first pose")
    head = f"the mounted tool is not tool {named}"
    predicted = {k: pivot_position(joints, t.tcp, geometry) for k, t in tools.items()}
    seen = sighting.position_mm
    if seen is None or not np.all(np.isfinite(seen)):
        if not last and sighting.empty:
            return stop.expected
        why = sighting.note or "a tip measured as NaN"
        if last and sighting.error is not None:
            # no tip at the first pose is no danger (every tool still possible has its tip
            # at or above the point): the vision's own error, as at a reference pair
            hint = " (nothing in view: a shorter tool or none mounted?)" if sighting.empty else ""
            raise type(sighting.error)(f"{sighting.error}{hint}") from sighting.error
        if last:
            raise ToolMismatch(f"{head}: no measurable tip {where}, where tool {named}'s TCP "
                               f"puts it: {why}")
        others = ", ".join(str(k) for k in stop.expected)
        raise ToolMismatch(
            f"{head}: {where}, where tool {others}'s tip would be at the first pose's point, "
            f"something is in view but no tip can be measured ({why}): a longer tool may be "
            "mounted; not moving further")
    radius = sighting.radius_mm
    error = seen - predicted[named]
    distance = float(np.linalg.norm(error))
    radius_text = "" if radius is None else f", radius {radius:.2f} mm"
    if last and distance <= settings.max_tip_error_mm and _radius_fits(tools[named], radius,
                                                                       settings):
        return ()
    fit = _fitting_tool(seen, radius, predicted, tools, settings)
    guess = f"is tool {fit} mounted?" if fit is not None and fit != named else (
        "no tool of the table fits it")
    if distance <= settings.max_tip_error_mm:  # in place, but the wrong radius
        raise ToolMismatch(
            f"{head}: the tip is where tool {named}'s TCP puts it ({distance:.2f} mm off) but "
            f"its radius is {radius:.2f} mm, not tool {named}'s tip_radius_mm "
            f"{tools[named].tip_radius_mm:g} mm (+-{100 * settings.radius_tolerance:g} %): "
            f"{guess}")
    vertical = float(error[2])
    side = "lower" if vertical < 0 else "higher"
    raise ToolMismatch(
        f"{head}: a tip seen {where} at {_fmt(seen)} mm{radius_text}, "
        f"{abs(vertical):.1f} mm {side} than tool {named}'s TCP predicts ({distance:.1f} mm "
        f"away): {guess}")


def _fmt(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{float(a):.2f}" if math.isfinite(a) else str(a) for a in v) + ")"
