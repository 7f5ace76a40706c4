"""The uncertainty budget of one result record, as a calibration certificate tabulates it:
each contribution to the 95 % bound on the TCP error (um), its kind, the key that sets it,
how it is combined, and the one line naming what the bound takes as exact.

Built from the record's ``details.uncertainty`` (pivotd/calibration/uncertainty.py,
pivotd/calibration/budget.py), which a pivot calibration writes on success and, when the
gate refuses the bound (403), with the failure. Used by ``summary.json``
(``uncertainty_budget``), ``index.html`` and ``pivotd results --budget SEQ``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any


def _number(value: Any) -> float | None:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return None


def budget_of(record: Mapping[str, Any]) -> dict[str, Any] | None:
    """The budget table of ``record`` (a results-history record or a report summary), or None
    when it has none (a job that measures no TCP, a failure before the bound, an older
    record). Keys: tcp_u95_um (the bound, None when the record states none), bound_model,
    assumptions (the one line, '' when nothing is assumed), rows (term, kind, key, value,
    u95_um, combined, assumed), and the parts of the bound: statistical_u95_um (the Type A
    rows together), systematic_u95_um, type_b_u95_um (the given Type B inputs together),
    linear_u95_um (the bias terms' sum): u95 = sqrt(stat^2 + sys^2 + B^2) + linear."""
    details = record.get("details")
    if not isinstance(details, Mapping):
        return None
    u = details.get("uncertainty")
    if not isinstance(u, Mapping) or not isinstance(u.get("budget"), list):
        return None
    rows = [dict(r) for r in u["budget"] if isinstance(r, Mapping)]
    sys95 = sum(_number(r.get("u95_um")) or 0.0 for r in rows
                if str(r.get("key") or "").endswith("systematic_u95_mm"))
    u95 = _number(u.get("tcp_u95_mm"))
    stat = _number(u.get("statistical_u95_mm"))
    return {
        "tcp_u95_um": None if u95 is None else round(u95 * 1e3, 4),
        "statistical_u95_um": None if stat is None else round(stat * 1e3, 4),
        "type_b_u95_um": round((_number(u.get("type_b_u95_mm")) or 0.0) * 1e3, 4),
        "linear_u95_um": round((_number(u.get("bias_u95_mm")) or 0.0) * 1e3, 4),
        "systematic_u95_um": round(sys95, 4),
        "bound_model": u.get("bound_model"),
        "assumptions": u.get("assumptions") or "",
        "rows": rows,
    }


def format_budget(table: Mapping[str, Any], title: str = "") -> str:
    """The budget as a text table (``pivotd results --budget``)."""
    rows = table.get("rows") or []
    head = ["term", "kind", "input", "u95 um", "combined", "key"]
    body = [[str(r.get("term", "")), str(r.get("kind", "")), str(r.get("value", "")),
             "n/a" if _number(r.get("u95_um")) is None else f"{float(r['u95_um']):.2f}",
             str(r.get("combined", "")), str(r.get("key") or "-")] for r in rows]
    widths = [max(len(x[i]) for x in [head] + body) for i in range(len(head))]
    lines = [title] if title else []
    for row in [head] + body:
        lines.append("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
    u95 = table.get("tcp_u95_um")
    lines.append("")
    lines.append("95 % bound: " + ("none" if u95 is None else f"{u95:.2f} um") +
                 f" = sqrt({table.get('statistical_u95_um')}^2 + "
                 f"{table.get('systematic_u95_um')}^2 + {table.get('type_b_u95_um')}^2) + "
                 f"{table.get('linear_u95_um')} (um: Type A rows together, vision "
                 "systematic, Type B inputs together; bias terms linearly)")
    lines.append(f"model: {table.get('bound_model')}")
    lines.append(table.get("assumptions") or "bound assumes nothing beyond its model: every "
                 "Type B input is given")
    return "\n".join(lines)
