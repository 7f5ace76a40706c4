"""What a report picture says besides the measurement: tool, pose, verdict, scale.

:func:`overlay_context` reads it from the history record and the image's name (the jobs name
their images ``pose03_it1_x``, ``pose01_reference_y``, ``verify04_x``, ``grid07_y``,
``repeatability02_x``), pure: no drawing here. :class:`OverlayContext` is what
:func:`pivotd.daemon.reports.draw_overlay` puts in the picture's header and scale bar.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

_NAME = re.compile(r"^(?P<kind>pose|verify|grid|repeatability)(?P<index>\d+)?"
                   r"(?:_it(?P<iteration>\d+))?(?P<reference>_reference)?_(?P<view>[xy])$")

#: What the fit value is, in words a reader of the picture needs (shown on every overlay).
FIT_EXPLAINED = {
    "fit vs reference": (
        "fit vs reference: how well this tip edge, shifted by the method's offset, lies on "
        "the reference edge. 1 = exactly on it; 0.9-1 on the reference pair itself, "
        "0.4-0.95 is usual after a move (the edge falls on other pixels), < 0: mostly off "
        "it. It only ranks the methods; the measurement is bottom - reference."),
    "own fit": (
        "own fit: how well the tip edge lies on the method's own circle. 1 = exactly; "
        "0.95-1 is usual for a clean tip; clearly lower: the edge is not a clean circle "
        "(dust, wear, the wrong tool?)."),
}


@dataclass(frozen=True)
class OverlayContext:
    """The header of one report picture. ``verdict``: True the job passed, False it failed,
    None unknown; ``ppmm``: px per mm of the picture's source frame (scale bar; None: none)."""

    tool: str = ""
    pose: str = ""
    status: str = ""
    verdict: bool | None = None
    verdict_text: str = ""
    ppmm: float | None = None


def _f(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _um3(v: Any) -> str:
    try:
        return "(" + ", ".join(f"{float(c) * 1000.0:+.1f}" for c in v) + ") µm"
    except (TypeError, ValueError):
        return "n/a"


def tool_text(record: Mapping[str, Any], tool_names: Mapping[int, str] | None = None) -> str:
    tool_id = record.get("tool_id")
    name = (tool_names or {}).get(int(tool_id)) if isinstance(tool_id, int) else None
    return f"tool {tool_id}" + (f" '{name}'" if name else "")


def verdict_of(record: Mapping[str, Any]) -> tuple[bool | None, str]:
    code = record.get("code")
    if code is None:
        return None, ""
    if int(code) == 0:
        rms = _f(record.get("rms_mm"))
        return True, "job ok" + (f", RMS {rms * 1000.0:.2f} µm" if rms is not None else "")
    return False, f"job failed, error {int(code)}"


def _pose_entry(details: Mapping[str, Any], index: int) -> Mapping[str, Any] | None:
    poses = details.get("poses")
    if not isinstance(poses, list):
        return None
    for p in poses:
        if isinstance(p, Mapping) and p.get("pose") == index:
            return p
    return None


def overlay_context(image_name: str, record: Mapping[str, Any],
                    tool_names: Mapping[int, str] | None = None,
                    ppmm: Mapping[str, float] | None = None,
                    pose_deg: tuple[float, float] | None = None) -> OverlayContext:
    """The header of image ``image_name`` of the job ``record``.

    ``pose_deg``: (azimuth, tilt) deg the robot was at when the image was taken (kept with the
    image by the job; used when the record has no pose list, e.g. a failed job); ``ppmm``:
    px per mm per view ("x", "y")."""
    verdict, verdict_text = verdict_of(record)
    m = _NAME.match(image_name)
    view = m.group("view") if m else (image_name[-1] if image_name[-1:] in "xy" else "")
    details = record.get("details") or {}
    pose = status = ""
    if m and m.group("index"):
        index = int(m.group("index"))
        kind = m.group("kind")
        entry = _pose_entry(details, index) if kind in ("pose", "verify") else None
        az = _f(entry.get("azimuth_deg")) if entry else None
        tilt = _f(entry.get("tilt_deg")) if entry else None
        if (az is None or tilt is None) and pose_deg is not None:
            az, tilt = pose_deg
        count = len(details.get("orientations_deg") or details.get("poses") or [])
        label = {"pose": "pose", "verify": "orientation", "grid": "grid point",
                 "repeatability": "pair"}[kind]
        pose = f"{label} {index}" + (f" of {count}" if count and kind != "grid" else "")
        if az is not None and tilt is not None:
            pose += f": azimuth {az:.2f} deg, tilt {tilt:.2f} deg"
        status = _status(kind, index, m, entry, details)
    elif pose_deg is not None:
        pose = f"azimuth {pose_deg[0]:.2f} deg, tilt {pose_deg[1]:.2f} deg"
    if m and m.group("reference") and not status:
        status = "reference image: the later images are measured against it"
    if not status and verdict is False:
        status = ("taken before the job failed: " + str(record.get("message") or "")).strip()
    return OverlayContext(tool=tool_text(record, tool_names), pose=pose, status=status,
                          verdict=verdict, verdict_text=verdict_text,
                          ppmm=(ppmm or {}).get(view))


def _status(kind: str, index: int, m: re.Match[str], entry: Mapping[str, Any] | None,
            details: Mapping[str, Any]) -> str:
    if m.group("reference"):
        return "reference image: the later images are measured against it"
    if entry is None:
        return ""
    band = _f(details.get("correct_within_mm"))
    if kind == "pose" and m.group("iteration") is not None:
        iteration = int(m.group("iteration"))
        for earlier in entry.get("servo_iterations") or []:
            if earlier.get("iteration") == iteration:
                return (f"servo iteration {iteration}: offset {_um3(earlier.get('residual_mm'))}"
                        + (f", outside +-{band * 1000.0:g} µm: moved again" if band else
                           ": moved again"))
        return (f"servo iteration {iteration}: offset {_um3(entry.get('residual_mm'))}"
                + (f", within +-{band * 1000.0:g} µm: accepted" if band else ": accepted"))
    if kind == "verify":
        limit = _f(details.get("max_offset_limit_mm"))
        offsets = details.get("offsets_mm") or []
        if 2 <= index <= len(offsets) + 1:
            value = float(offsets[index - 2]) * 1000.0
            ok = limit is None or value <= limit * 1000.0
            return (f"offset {value:.1f} µm" + (f" {'<=' if ok else '>'} limit "
                                                 f"{limit * 1000.0:g} µm" if limit else ""))
    return ""
