"""The one journal line that ends every job: its result and where its report is.

A person reading ``journalctl -u pivotd`` sees, per job, one line such as::

    job pivot-calibration tool 1 (seq 3) ok: TCP (0.2301, -0.1699, -120.6198) mm, u95 n/a,
    RMS 0.17 um, max 0.41 um, 8 poses, 41.2 s; report /var/lib/pivotd/reports/2026...

or, for a failure, ``job verify tool 1 (seq 4) FAILED with error 402: <why>; report ...``.
The figures come from the history record (the same one ``results.jsonl`` holds), so the
journal, the PLC registers and the report never disagree. Lengths in the record are mm; RMS
and max are shown in um (the scale the quality limits live on).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any


def _num(value: Any) -> float | None:
    try:
        f = float(value)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _um(value: Any) -> str:
    f = _num(value)
    return "n/a" if f is None else f"{f * 1000.0:.2f} um"


def job_result_line(record: dict[str, Any], report: Path | str | None) -> str:
    """The final line of one job (see the module docstring); ``report`` None: not written."""
    job = record.get("job") or f"job {record.get('job_id')}"
    head = f"job {job} tool {record.get('tool_id')} (seq {record.get('seq')})"
    code = int(record.get("code") or 0)
    parts: list[str] = []
    tcp = record.get("tcp_mm")
    if isinstance(tcp, (list, tuple)) and len(tcp) == 3 and all(_num(v) is not None
                                                                for v in tcp):
        parts.append("TCP (" + ", ".join(f"{float(v):.4f}" for v in tcp) + ") mm")
        u95 = _num(record.get("tcp_u95_mm"))
        parts.append("u95 " + ("n/a" if u95 is None else f"{u95 * 1000.0:.2f} um"))
    if record.get("rms_mm") is not None or code == 0:
        parts.append(f"RMS {_um(record.get('rms_mm'))}")
    if record.get("max_mm") is not None:
        parts.append(f"max {_um(record.get('max_mm'))}")
    if record.get("poses_used"):
        parts.append(f"{int(record['poses_used'])} poses")
    duration = _num(record.get("duration_s"))
    if duration is not None:
        parts.append(f"{duration:.1f} s")
    where = f"report {report}" if report is not None else "no report (see the error above)"
    if code == 0:
        return f"{head} ok: {', '.join(parts)}; {where}"
    message = str(record.get("message") or "").strip() or "no message"
    extra = f" ({', '.join(parts)})" if parts else ""
    return f"{head} FAILED with error {code}: {message}{extra}; {where}"
