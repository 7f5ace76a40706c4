"""A history record as the page, the API and MQTT show it (schema ``pivotd.result/1``)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from pivotd.web.errortable import error_info

RESULT_SCHEMA = "pivotd.result/1"


def _finite(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _triple(value: Any) -> list[float | None] | None:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        return None
    out = [_finite(v) for v in value]
    return out if any(v is not None for v in out) else None


def result_summary(record: Mapping[str, Any], report: str | None = None) -> dict[str, Any]:
    """The JSON-ready summary of one history record (schema ``pivotd.result/1``; lengths mm,
    time unix s). ``tcp_sigma_mm`` / ``tcp_u95_mm`` are None when the record has none."""
    details = record.get("details") if isinstance(record.get("details"), Mapping) else {}
    code = int(record.get("code") or 0)
    tcp = _triple(record.get("tcp_mm"))
    if tcp is None and record.get("job_id") == 2:
        tcp = _triple(details.get("measured_tcp_mm"))  # a failed verify still measured it
    u95 = _finite(record.get("tcp_u95_mm"))
    return {
        "schema": RESULT_SCHEMA,
        "id": record.get("id"),  # the history's line number (unique over restarts)
        "seq": int(record.get("seq") or 0),
        "tool_id": int(record.get("tool_id") or 0),
        "job_id": int(record.get("job_id") or 0),
        "job": str(record.get("job") or ""),
        "code": code,
        "ok": code == 0,
        "message": str(record.get("message") or ""),
        "error": None if code == 0 else {"code": code, **error_info(code)},
        "time": _finite(record.get("time")),
        "duration_s": _finite(record.get("duration_s")),
        "tcp_mm": tcp,
        "tcp_sigma_mm": _triple(record.get("tcp_sigma_mm")),
        "tcp_u95_mm": u95,
        "pivot_mm": _triple(record.get("pivot_mm")),
        "rms_mm": _finite(record.get("rms_mm")),
        "max_mm": _finite(record.get("max_mm")),
        "max_offset_mm": _finite(details.get("max_offset_mm")),
        "poses_used": int(record.get("poses_used") or 0),
        "image_pairs": int(record.get("image_pairs") or 0),
        "robot_moves": int(record.get("robot_moves") or 0),
        "simulated": bool(record.get("simulated")),
        "report": report,
        # how the views were located (tip windows) and where the job's time went; None for
        # a job without them (a failure, an older record)
        "tip_window": _mapping_or_none(details.get("tip_window")),
        "phase_s": _mapping_or_none(details.get("phase_s")),
        "health": health_summary(record),
    }


def _mapping_or_none(value: Any) -> dict[str, Any] | None:
    return dict(value) if isinstance(value, Mapping) else None


#: the tool-health figures a summary carries (um, deg; docs/tool-health.md)
HEALTH_FIGURES = ("tip_radius_um", "tip_radius_u95_um", "out_of_roundness_um",
                  "out_of_roundness_u95_um", "ball_offset_um", "ball_offset_u95_um",
                  "stem_angle_deg", "stem_angle_u95_deg")


def health_summary(record: Mapping[str, Any]) -> dict[str, Any] | None:
    """The record's tool-health figures (um, deg), their change since the tool's first
    calibration (``{figure: change}``, None for that first one) and the verdict
    (``in_spec``: True / False, None without limits; ``code`` 0 / 420; ``message``; ``out``:
    the figures beyond their limit; ``limits``); None when the record has no figures."""
    health = record.get("health")
    if not isinstance(health, Mapping):
        return None
    out: dict[str, Any] = {k: _finite(health.get(k)) for k in HEALTH_FIGURES}
    change = health.get("change_since_first")
    out["change_since_first"] = ({k: _finite(v.get("change")) for k, v in change.items()
                                  if isinstance(v, Mapping)}
                                 if isinstance(change, Mapping) else None)
    verdict = health.get("verdict") if isinstance(health.get("verdict"), Mapping) else None
    out["in_spec"] = None if verdict is None else bool(verdict.get("in_spec"))
    out["code"] = 0 if verdict is None else int(verdict.get("code") or 0)
    out["message"] = "" if verdict is None else str(verdict.get("message") or "")
    out["out"] = [] if verdict is None else [str(o.get("figure")) for o in
                                             verdict.get("out") or [] if isinstance(o, Mapping)]
    out["limits"] = None if verdict is None else verdict.get("limits")
    return out
