"""The report's "Tool health" section: the figures of the record's ``health`` (um, deg),
each with its 95 % bound, its change since the tool's first calibration, its limit from the
tool table and whether it is out (pivotd/calibration/tool_health.py, tool_limits.py)."""

from __future__ import annotations

import html
import math
from collections.abc import Mapping
from typing import Any

#: (figure key, label, unit, u95 key, limit key of the verdict)
ROWS = (
    ("tip_radius_um", "tip radius", "um", "tip_radius_u95_um", "tip_radius_um"),
    ("out_of_roundness_um", "out-of-roundness", "um", "out_of_roundness_u95_um",
     "out_of_roundness_um"),
    ("ball_offset_um", "ball offset from the stem axis", "um", "ball_offset_u95_um",
     "ball_offset_um"),
    ("stem_angle_deg", "stem angle to the flange axis", "deg", "stem_angle_u95_deg",
     "stem_angle_deg"),
)


def _num(value: Any, digits: int) -> str:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
            value):
        return '<span class="muted">n/a</span>'
    return f'<span class="num">{value:.{digits}f}</span>'


def health_section(summary: Mapping[str, Any]) -> str:
    """The section's HTML ("" when the record has no health figures)."""
    health = summary.get("health")
    if not isinstance(health, Mapping):
        return ""
    verdict = health.get("verdict") if isinstance(health.get("verdict"), Mapping) else None
    change = health.get("change_since_first")
    change = change if isinstance(change, Mapping) else {}
    limits = verdict.get("limits", {}) if verdict else {}
    out = {o.get("figure"): o for o in (verdict.get("out", []) if verdict else [])
           if isinstance(o, Mapping)}
    rows = []
    for key, label, unit, u_key, limit_key in ROWS:
        digits = 4 if unit == "deg" else 2
        c = change.get(key) if isinstance(change.get(key), Mapping) else None
        change_text = ('<span class="muted">first calibration</span>'
                       if not change else
                       (f"{_num(c.get('change'), digits)} &plusmn; {_num(c.get('u95'), digits)}"
                        if c else '<span class="muted">n/a</span>'))
        limit = limits.get(limit_key)
        limit_text = html.escape(str(limit)) if limit is not None else \
            '<span class="muted">none</span>'
        state = ('<span class="badge fail">OUT</span>' if key in out else
                 ("ok" if limit is not None else '<span class="muted">-</span>'))
        rows.append(f"<tr><th>{label} ({unit})</th><td>{_num(health.get(key), digits)} "
                    f"&plusmn; {_num(health.get(u_key), digits)}</td><td>{change_text}</td>"
                    f"<td>{limit_text}</td><td>{state}</td></tr>")
    if verdict is None:
        head = '<p class="muted">No limits in the tool table: figures only.</p>'
    elif verdict.get("in_spec"):
        head = '<p><span class="badge pass">TOOL IN SPECIFICATION</span></p>'
    else:
        head = (f'<p><span class="badge fail">TOOL OUT OF SPECIFICATION, code '
                f'{html.escape(str(verdict.get("code")))}</span> '
                f'{html.escape(str(verdict.get("message", "")))}</p>')
    return ("<h2>Tool health</h2>" + head + "<table><tr><th>figure</th><th>value &plusmn; "
            "95 %</th><th>change since the first calibration</th><th>limit</th>"
            "<th>verdict</th></tr>" + "".join(rows) + "</table>")
