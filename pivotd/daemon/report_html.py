"""``index.html``: one page per report folder that shows everything in a browser.

Built from the report's ``summary.json`` alone (the history record plus the file list), so a
field another part of pivotd adds to the record or its ``details`` appears here without a
change: the headline figures are picked by name (with "n/a" for an absent or null one, e.g.
``tcp_u95_mm`` / ``tcp_sigma_mm`` before the uncertainty exists), every other top-level key
and the whole ``details`` tree are rendered generically as nested tables. No script, no
external file: the page opens from the folder (``file://``) and every text is HTML-escaped.
"""

from __future__ import annotations

import html
import json
import math
import re
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pivotd.daemon.persistence import atomic_write_text
from pivotd.daemon.report_health import health_section

#: Top-level record keys shown in the headline table (the rest: "other fields").
HEADLINE = ("code", "message", "tcp_mm", "tcp_u95_mm", "tcp_sigma_mm", "pivot_mm", "rms_mm",
            "max_mm", "poses_used", "image_pairs", "robot_moves", "duration_s", "simulated")
_SKIP = {"report", "files", "details", "job", "job_id", "tool_id", "seq", "time",
         "uncertainty_budget", "health"}

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:1.5em;color:#222}
h1{font-size:1.4em;margin:0 0 .2em} h2{font-size:1.15em;margin:1.4em 0 .5em}
.badge{display:inline-block;padding:.2em .7em;border-radius:.3em;color:#fff;font-weight:bold}
.pass{background:#2e8b3e} .fail{background:#c0392b}
table{border-collapse:collapse;margin:.3em 0} td,th{border:1px solid #ddd;padding:.25em .6em;
text-align:left;vertical-align:top;font-size:.92em} th{background:#f4f4f4;font-weight:600}
.num{font-family:ui-monospace,Menlo,Consolas,monospace}
.failure{border-left:.4em solid #c0392b;background:#fdf0ee;padding:.6em 1em;margin:1em 0}
.pair{display:grid;grid-template-columns:repeat(2,minmax(0,1fr));gap:.8em;margin-bottom:1em;
max-width:1400px}
.pair figure{margin:0;min-width:0} .pair img{max-width:100%;height:auto;border:1px solid #ccc}
figcaption{font-size:.85em;color:#555} .muted{color:#777}
details summary{cursor:pointer;font-weight:600}
"""


def _e(text: Any) -> str:
    return html.escape(str(text), quote=True)


def _fmt_number(v: float) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, int):
        return str(v)
    if not math.isfinite(v):
        return "n/a"
    return f"{v:.6g}"


def _value(v: Any, depth: int = 0) -> str:
    """Any JSON value as HTML: mappings as nested tables, number lists inline."""
    if v is None:
        return '<span class="muted">n/a</span>'
    if isinstance(v, (bool, int, float)):
        return f'<span class="num">{_e(_fmt_number(v))}</span>'
    if isinstance(v, str):
        return _e(v)
    if isinstance(v, Mapping):
        if not v:
            return '<span class="muted">(empty)</span>'
        rows = "".join(f"<tr><th>{_e(k)}</th><td>{_value(x, depth + 1)}</td></tr>"
                       for k, x in v.items())
        return f"<table>{rows}</table>"
    if isinstance(v, Sequence):
        if all(isinstance(x, (int, float)) and not isinstance(x, bool) or x is None for x in v):
            return '<span class="num">[' + ", ".join(
                "n/a" if x is None else _e(_fmt_number(x)) for x in v) + "]</span>"
        if v and all(isinstance(x, Mapping) for x in v):
            keys: list[str] = []
            for x in v:
                keys += [k for k in x if k not in keys]
            head = "".join(f"<th>{_e(k)}</th>" for k in keys)
            body = "".join("<tr>" + "".join(f"<td>{_value(x.get(k), depth + 1)}</td>"
                                            for k in keys) + "</tr>" for x in v)
            return f"<table><tr>{head}</tr>{body}</table>"
        return "<ol>" + "".join(f"<li>{_value(x, depth + 1)}</li>" for x in v) + "</ol>"
    return _e(v)


def _um(v: Any) -> str:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return '<span class="muted">n/a</span>'
    return f'<span class="num">{f * 1000.0:.3f} µm</span>' if math.isfinite(f) else "n/a"


def _mm3(v: Any) -> str:
    if isinstance(v, Sequence) and not isinstance(v, str) and len(v) == 3:
        try:
            return '<span class="num">(' + ", ".join(f"{float(x):.4f}" for x in v) + ") mm</span>"
        except (TypeError, ValueError):
            pass
    return '<span class="muted">n/a</span>'


def _windows(details: Any) -> str:
    stats = details.get("tip_window") if isinstance(details, Mapping) else None
    if not isinstance(stats, Mapping):
        return '<span class="muted">n/a</span>'
    return ('<span class="num">' + " / ".join(
        html.escape(str(stats.get(k, "n/a"))) for k in ("windowed", "fallbacks", "full_frame"))
        + "</span>")


def _delivered(details: Any) -> str:
    stats = details.get("tip_window") if isinstance(details, Mapping) else None
    mpx = stats.get("delivered_mpx") if isinstance(stats, Mapping) else None
    fraction = stats.get("delivered_fraction") if isinstance(stats, Mapping) else None
    if not isinstance(mpx, (int, float)) or not isinstance(fraction, (int, float)):
        return '<span class="muted">n/a</span>'
    return f'<span class="num">{float(mpx):.1f} Mpx ({100.0 * float(fraction):.0f} %)</span>'


def _phases(details: Any) -> str:
    phases = details.get("phase_s") if isinstance(details, Mapping) else None
    if not isinstance(phases, Mapping):
        return '<span class="muted">n/a</span>'
    parts = []
    for key in ("moving", "settling", "grabbing", "computing", "waiting", "other"):
        v = phases.get(key)
        parts.append(f"{float(v):.3f}" if isinstance(v, (int, float)) else "n/a")
    return '<span class="num">' + " / ".join(parts) + " s</span>"


def _headline(summary: Mapping[str, Any]) -> str:
    sigma = summary.get("tcp_sigma_mm")
    sigma_text = ('<span class="num">(' + ", ".join(f"{float(x) * 1000.0:.3f}" for x in sigma)
                  + ") µm</span>") if isinstance(sigma, list) and len(sigma) == 3 and all(
        isinstance(x, (int, float)) for x in sigma) else '<span class="muted">n/a</span>'
    rows = [
        ("result code", _value(summary.get("code"))),
        ("message", _value(summary.get("message"))),
        ("TCP (flange frame)", _mm3(summary.get("tcp_mm"))),
        ("TCP uncertainty, 95 % (tcp_u95_mm)", _um(summary.get("tcp_u95_mm"))),
        ("TCP 1-sigma x, y, z (tcp_sigma_mm)", sigma_text),
        ("pivot (robot base frame)", _mm3(summary.get("pivot_mm"))),
        ("RMS", _um(summary.get("rms_mm"))),
        ("max", _um(summary.get("max_mm"))),
        ("poses used", _value(summary.get("poses_used"))),
        ("image pairs", _value(summary.get("image_pairs"))),
        ("robot moves", _value(summary.get("robot_moves"))),
        ("duration", _value(summary.get("duration_s")) + " s"),
        ("time: moving / settling / grabbing / computing / waiting for computing / other",
         _phases(summary.get("details"))),
        ("views: in a tip window / fallbacks to the full frame / full frame",
         _windows(summary.get("details"))),
        ("pixels the cameras delivered (of whole frames)", _delivered(summary.get("details"))),
        ("simulated cell", _value(summary.get("simulated"))),
    ]
    return "<table>" + "".join(f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in rows) + \
        "</table>"


_IMAGE = re.compile(r"^(?P<stem>.+)_(?P<view>[xy])\.png$")


def _budget(budget: Mapping[str, Any]) -> str:
    """The budget table: each contribution to the 95 % bound (um), then how they combine and
    the line naming what the bound takes as exact."""
    head = ("term", "kind", "input", "95 % contribution", "combined", "config key")
    rows = []
    for r in budget.get("rows") or []:
        if not isinstance(r, Mapping):
            continue
        style = ' class="muted"' if r.get("assumed") else ""
        um = r.get("u95_um")
        um_text = _fmt_number(um) if isinstance(um, (int, float)) else "n/a"
        rows.append(f"<tr{style}><td>{_e(r.get('term'))}</td><td>{_e(r.get('kind'))}</td>"
                    f"<td>{_e(r.get('value'))}</td><td class=\"num\">{_e(um_text)} um</td>"
                    f"<td>{_e(r.get('combined'))}</td><td>{_e(r.get('key') or '-')}</td></tr>")
    u95 = budget.get("tcp_u95_um")
    total = "none" if not isinstance(u95, (int, float)) else f"{_fmt_number(u95)} um"
    parts = ["<table><tr>" + "".join(f"<th>{h}</th>" for h in head) + "</tr>",
             *rows,
             f'<tr><th colspan="3">95 % bound (tcp_u95_mm)</th><th class="num">{_e(total)}'
             f'</th><th colspan="2">sqrt(statistical^2 + systematic^2 + Type B^2) + bias'
             "</th></tr></table>",
             f"<p>{_e(budget.get('bound_model') or '')}</p>"]
    line = budget.get("assumptions")
    if line:
        parts.append(f'<p class="failure">{_e(line)}</p>')
    return "".join(parts)


def _images(files: Sequence[str]) -> str:
    """The pictures as x/y pairs in the order the job took them."""
    pairs: dict[str, dict[str, str]] = {}
    singles: list[str] = []
    for name in files:
        if not name.endswith(".png") or name == "residuals.png":
            continue
        m = _IMAGE.match(name)
        if m:
            pairs.setdefault(m.group("stem"), {})[m.group("view")] = name
        else:
            singles.append(name)
    out = []
    for stem, views in pairs.items():
        figs = "".join(
            f'<figure><a href="{_e(views[v])}"><img src="{_e(views[v])}" loading="lazy" '
            f'alt="{_e(stem)} {v}-image"></a><figcaption>{_e(stem)}, {v}-image</figcaption>'
            f"</figure>" for v in ("x", "y") if v in views)
        out.append(f'<div class="pair">{figs}</div>')
    for name in singles:
        out.append(f'<div class="pair"><figure><a href="{_e(name)}"><img src="{_e(name)}" '
                   f'alt="{_e(name)}"></a><figcaption>{_e(name)}</figcaption></figure></div>')
    return "".join(out) or '<p class="muted">No pictures were taken.</p>'


def render_index(summary: Mapping[str, Any], tool_names: Mapping[int, str] | None = None) -> str:
    """The page (a str) for a report's summary."""
    code = summary.get("code")
    ok = code == 0
    job = summary.get("job", "job")
    tool_id = summary.get("tool_id")
    tool_name = (tool_names or {}).get(tool_id) if isinstance(tool_id, int) else None
    tool = f"tool {tool_id}" + (f" '{tool_name}'" if tool_name else "")
    when = summary.get("time")
    stamp = (time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(float(when)))
             if isinstance(when, (int, float)) else "time n/a")
    badge = ('<span class="badge pass">PASS</span>' if ok else
             f'<span class="badge fail">FAIL, error {_e(code)}</span>')
    files = [f for f in summary.get("files") or [] if isinstance(f, str)]
    parts = [
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\">",
        f"<title>{_e(job)} {_e(tool)} - pivotd report</title><style>{_CSS}</style></head><body>",
        f"<h1>{_e(job)}, {_e(tool)}, seq {_e(summary.get('seq'))} {badge}</h1>",
        f'<p class="muted">{_e(stamp)} &middot; folder {_e(summary.get("report", ""))} '
        f'&middot; <a href="summary.json">summary.json</a></p>',
    ]
    if not ok:
        parts.append(f'<div class="failure"><b>Why it failed (error {_e(code)}):</b> '
                     f'{_e(summary.get("message", ""))}')
        details = summary.get("details")
        if details:
            parts.append("<p>The figures behind it:</p>" + _value(details))
        parts.append("</div>")
    parts.append("<h2>Result</h2>" + _headline(summary))
    budget = summary.get("uncertainty_budget")
    if isinstance(budget, Mapping):
        parts.append("<h2>Uncertainty budget</h2>" + _budget(budget))
    parts.append(health_section(summary))
    if "residuals.png" in files:
        parts.append('<h2>Residuals and quality limits</h2><a href="residuals.png">'
                     '<img src="residuals.png" alt="residual plot" style="max-width:100%">'
                     "</a>")
    parts.append("<h2>What the cameras saw</h2>" + _images(files))
    other = {k: v for k, v in summary.items() if k not in _SKIP and k not in HEADLINE}
    if other:
        parts.append("<h2>Other fields</h2>" + _value(other))
    details = summary.get("details")
    if details:
        parts.append("<h2>All details</h2><details><summary>the job's details "
                     f"({len(details)} keys)</summary>{_value(details)}</details>")
    parts.append("</body></html>\n")
    return "\n".join(parts)


def write_index(folder: Path, summary: Mapping[str, Any],
                tool_names: Mapping[int, str] | None = None) -> Path:
    """Write ``folder/index.html`` for ``summary`` (atomically); returns its path."""
    # round-trip through JSON: what the page shows is exactly what summary.json holds
    data = json.loads(json.dumps(summary, allow_nan=False, default=str))
    path = Path(folder) / "index.html"
    atomic_write_text(path, render_index(data, tool_names))
    return path
