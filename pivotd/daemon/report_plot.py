"""``residuals.png``: what a job's figures mean, as a labelled plot with its quality limits.

:func:`residual_panels` turns a history record into one or two :class:`Panel` (pure: a
record in, data out); :func:`draw_panels` draws them with matplotlib (its object API and the
Agg canvas: no pyplot state, safe in the report thread). Every panel has a title that says
what is plotted, labelled axes with units, the quality limits the job was judged by as lines
with their config key, and a legend.

Pivot calibration: (1) the TCP fit - per pose the distance of the pose's pivot from the solved
pivot, |R_i tcp + t_i - pivot| (um), the RMS the PLC reports, the limits
``calibration.quality.max_rms_mm`` and ``max_distance_mm``; (2) the servo residual - the
pivot's offset from the reference left after servoing at each pose (x, y, z, um, base frame),
with the acceptance band +-``calibration.correct_within_mm``. Verify: per orientation the
offset of the pivot with the stored TCP (um) and ``verify.max_offset_mm``. Camera-to-robot:
the affine fit's residual per grid point. Repeatability: per pair the centre's deviation from
the mean (um). A pivot calibration also gets (3) its uncertainty: u95 and the 1-sigma per
axis against ``calibration.quality.max_u95_mm``, the limit it passes on - also for one the
gate refused (403), whose record keeps only the gate's figures. A log scale is used when a
limit is far above the values (the values stay
visible and the margin shows).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Colours (matplotlib names / hex) of x, y, z and of the limit lines.
AXIS_COLOURS = ("#1f77b4", "#2ca02c", "#d62728")
VALUE_COLOUR = "#4c72b0"
LIMIT_COLOUR = "#c0392b"
RMS_COLOUR = "#ff8c00"


@dataclass(frozen=True)
class Limit:
    """A horizontal line: ``value`` in the panel's unit, its ``label`` (legend), ``style``
    ("limit": red, solid; "band": red, dashed, drawn at +-value; "value": orange, dashed)."""

    value: float
    label: str
    style: str = "limit"
    dash: str = "-"


@dataclass(frozen=True)
class Panel:
    """One plot: grouped bars, ``series`` name -> one value per label (None: missing)."""

    title: str
    x_label: str
    y_label: str
    labels: list[str]
    series: dict[str, list[float | None]]
    limits: list[Limit] = field(default_factory=list)
    note: str = ""
    positive: bool = False  # every value >= 0 (distances): a log scale is possible


def _um(v: Any) -> float | None:
    try:
        f = float(v) * 1000.0
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _pivot_panels(record: Mapping[str, Any], details: Mapping[str, Any],
                  poses: list[Mapping[str, Any]]) -> list[Panel]:
    labels = [str(p.get("pose", i + 1)) for i, p in enumerate(poses)]
    panels: list[Panel] = []
    solution = details.get("solution") or {}
    gate = details.get("quality_gate") or {}
    distances = solution.get("distances_mm")
    if isinstance(distances, list) and len(distances) == len(poses):
        limits = []
        rms = _um(gate.get("rms_3d_mm", solution.get("rms_3d_mm")))
        if rms is not None:
            limits.append(Limit(rms, f"RMS of these distances {rms:.2f} µm", "value"))
        max_rms = _um(gate.get("max_rms_mm"))
        if max_rms is not None:
            limits.append(Limit(max_rms, f"RMS limit {max_rms:g} µm "
                                         "(calibration.quality.max_rms_mm)"))
        max_d = _um(gate.get("max_distance_limit_mm"))
        if max_d is not None:
            limits.append(Limit(max_d, f"distance limit {max_d:g} µm "
                                       "(calibration.quality.max_distance_mm)", dash="-."))
        drawn = [lim for lim in limits if lim.style == "limit"]
        note = ("small bars well under the red lines: a good fit" if drawn else
                "no RMS or distance limit is set (calibration.quality.max_rms_mm, "
                "max_distance_mm): the job is judged on u95, in the panel below")
        panels.append(Panel(
            title="TCP fit: distance of each pose's pivot from the solved pivot, "
                  "|R tcp + t - pivot|",
            x_label="pose (1 = reference)", y_label="distance (µm)",
            labels=labels, series={"distance": [_um(d) for d in distances]}, limits=limits,
            note=note, positive=True))
    residuals = {f"{axis}": [None if p.get("residual_mm") is None else _um(p["residual_mm"][k])
                             for p in poses] for k, axis in enumerate("xyz")}
    if any(v is not None for vals in residuals.values() for v in vals):
        band = _um(details.get("correct_within_mm"))
        limits = [] if band is None else [Limit(band, f"accepted within +-{band:g} µm "
                                                      "(calibration.correct_within_mm)", "band")]
        corrected = details.get("residual_correction")
        panels.append(Panel(
            title="servo residual: the pivot's offset from the reference left at each pose",
            x_label="pose (1 = reference)", y_label="offset, robot base frame (µm)",
            labels=labels, series=residuals, limits=limits,
            note=("the TCP solve corrects for these offsets" if corrected else
                  "the TCP solve uses the poses as servoed")))
    gate_panel = _gate_panel(record, gate)
    if gate_panel is not None:
        panels.append(gate_panel)
    return panels


def _gate_panel(record: Mapping[str, Any], gate: Mapping[str, Any]) -> Panel | None:
    """The limit a pivot calibration passes on: its u95 (and 1-sigma per axis) against
    ``calibration.quality.max_u95_mm``; None without a u95 or a gate."""
    u95 = _um(record.get("tcp_u95_mm", gate.get("tcp_u95_mm")))
    if u95 is None:
        u95 = _um(gate.get("tcp_u95_mm"))
    limit = _um(gate.get("max_u95_mm"))
    if u95 is None or limit is None:
        return None
    sigma = record.get("tcp_sigma_mm") or gate.get("tcp_sigma_mm")
    labels, values = [], []
    if isinstance(sigma, list) and len(sigma) == 3:
        for axis, v in zip("xyz", sigma, strict=True):
            labels.append(f"1 sigma {axis}")
            values.append(_um(v))
    labels.append("u95")
    values.append(u95)
    passed = u95 <= limit
    return Panel(
        title=f"uncertainty: u95 {u95:.2f} µm {'<=' if passed else '>'} the quality gate "
              f"{limit:g} µm: {'PASS' if passed else 'FAIL (403)'}",
        x_label="figure", y_label="µm", labels=labels, series={"uncertainty": values},
        limits=[Limit(limit, f"quality gate {limit:g} µm (calibration.quality.max_u95_mm)")],
        note="u95: 95 % bound on the 3-D TCP error; the job passes while u95 <= the gate",
        positive=True)


def _verify_panels(details: Mapping[str, Any]) -> list[Panel]:
    offsets = details.get("offsets_mm") or []
    labels = [str(i + 2) for i in range(len(offsets))]
    limit = _um(details.get("max_offset_limit_mm"))
    limits = [] if limit is None else [Limit(limit, f"limit {limit:g} µm (verify.max_offset_mm)")]
    rms = _um(details.get("rms_offset_mm"))
    if rms is not None:
        limits.insert(0, Limit(rms, f"RMS {rms:.2f} µm", "value"))
    return [Panel(
        title="verify: the pivot's offset from the reference with the stored TCP",
        x_label="orientation (1 = reference)", y_label="offset |pivot - reference| (µm)",
        labels=labels, series={"offset": [_um(v) for v in offsets]}, limits=limits,
        note="every bar under the red line: the stored TCP holds", positive=True)]


def _report_series(record: Mapping[str, Any]) -> str:
    """The job class's ``report_series`` for the record's ``job_id`` ("" if unknown): the
    record says which job it is; the shape of its details does not decide."""
    from pivotd.procedure.jobs import JOB_CLASSES

    try:
        cls = JOB_CLASSES.get(int(record.get("job_id") or 0))
    except (TypeError, ValueError):
        return ""
    return cls.report_series if cls is not None else ""


def residual_panels(record: Mapping[str, Any], series: str | None = None) -> list[Panel]:
    """The panels for a job's record (empty when the record has nothing per pose or its job
    is unknown). The job class's ``report_series`` chooses the plot (``series``: given by
    the caller that has the job classes at hand - the daemon, for the report worker, which
    then never imports the jobs, the vision and scipy: ~50 MB of its memory)."""
    details = record.get("details") or {}
    tool = record.get("tool_id", "")
    series_kind = _report_series(record) if series is None else series
    if series_kind == "pose_residuals" and isinstance(details.get("offsets_mm"), list):
        return _verify_panels(details)
    poses = details.get("poses")
    if series_kind == "pose_residuals" and isinstance(poses, list) and poses:
        return _pivot_panels(record, details, poses)
    gate = details.get("quality_gate")
    if series_kind == "pose_residuals" and isinstance(gate, Mapping):
        # a calibration refused by its quality gate (403) keeps the gate's figures only
        gate_panel = _gate_panel(record, gate)
        return [gate_panel] if gate_panel is not None else []
    points = details.get("points")
    matrix = details.get("matrix")
    if series_kind == "fit_residuals" and isinstance(points, list) and points \
            and matrix is not None:
        m = np.asarray(matrix, dtype=float)
        cam = np.array([p["camera_px"] for p in points], dtype=float)
        rob = np.array([p["robot_mm"] for p in points], dtype=float)
        residual = rob - (cam @ m[:, :3].T + m[:, 3])
        rms = _um(details.get("rms_mm"))
        limits = [] if rms is None else [Limit(rms, f"RMS {rms:.2f} µm", "value")]
        return [Panel(
            title=f"camera-to-robot, tool {tool}: affine fit residual per grid point",
            x_label="grid point", y_label="robot - mapped camera point (µm)",
            labels=[str(i + 1) for i in range(len(points))],
            series={a: [float(v) * 1000.0 for v in residual[:, k]]
                    for k, a in enumerate("xyz")}, limits=limits)]
    pairs = details.get("pairs")
    if series_kind == "centre_deviations" and isinstance(pairs, list) and pairs:
        data = np.asarray(pairs, dtype=float)
        mean = data.mean(axis=0)
        std_um, std_px = details.get("std_um"), details.get("std_px")
        um_per_px = (float(std_um[0]) / float(std_px[0])
                     if std_um and std_px and float(std_px[0]) > 0 else 1.0)
        unit = "µm" if um_per_px != 1.0 else "px"
        names = ["x-image centre x", "x-image centre y", "y-image centre x", "y-image centre y"]
        return [Panel(
            title=f"repeatability, tool {tool}: tip centre minus its mean, per image pair",
            x_label="image pair", y_label=f"deviation ({unit})",
            labels=[str(i + 1) for i in range(len(data))],
            series={n: [float((row[c] - mean[c]) * um_per_px) for row in data]
                    for n, c in zip(names, (0, 1, 3, 4), strict=True)})]
    return []


def draw_panels(panels: Sequence[Panel], title: str = "", width_px: int = 1150) -> np.ndarray:
    """The panels one above the other as a BGR uint8 image (``width_px`` wide, 100 dpi)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dpi = 100
    fig = Figure(figsize=(width_px / dpi, 0.6 + 3.6 * len(panels)), dpi=dpi)
    FigureCanvasAgg(fig)
    if title:
        fig.suptitle(title, fontsize=13, fontweight="bold")
    axes = fig.subplots(len(panels), 1, squeeze=False)[:, 0]
    for ax, panel in zip(axes, panels, strict=True):
        _draw_panel(ax, panel)
    fig.tight_layout(rect=(0, 0, 1, 0.97 if title else 1))
    canvas = fig.canvas
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[:, :, [2, 1, 0]])


def _draw_panel(ax: Any, panel: Panel) -> None:
    names = list(panel.series)
    n = max(len(names), 1)
    x = np.arange(len(panel.labels), dtype=float)
    width = 0.8 / n
    values = [v for vals in panel.series.values() for v in vals if v is not None]
    colours = [VALUE_COLOUR] if n == 1 else list(AXIS_COLOURS) + ["#9467bd", "#8c564b"]
    for i, name in enumerate(names):
        vals = np.array([np.nan if v is None else v for v in panel.series[name]], dtype=float)
        label = name if n > 1 else f"{name} per {panel.x_label.split(' (')[0]}"
        ax.bar(x + (i - (n - 1) / 2) * width, vals, width * 0.95, label=label,
               color=colours[i % len(colours)])
    top = max([abs(v) for v in values] + [1e-9])
    limit_top = max([abs(lim.value) for lim in panel.limits] + [0.0])
    log_scale = panel.positive and values and min(values) > 0 and limit_top > 20 * top
    for lim in panel.limits:
        colour = RMS_COLOUR if lim.style == "value" else LIMIT_COLOUR
        dash = lim.dash if lim.style == "limit" else "--"
        ax.axhline(lim.value, color=colour, linestyle=dash, linewidth=1.5, label=lim.label)
        if lim.style == "band":
            ax.axhline(-lim.value, color=colour, linestyle=dash, linewidth=1.5)
    if log_scale:
        from matplotlib.ticker import FuncFormatter, LogLocator

        ax.set_yscale("log")
        ax.set_ylim(min(values) / 3.0, limit_top * 3.0)
        ax.yaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
        ax.yaxis.set_minor_formatter(FuncFormatter(lambda v, _pos: ""))
    else:
        ax.axhline(0.0, color="#444444", linewidth=0.8)
        span = max(top, limit_top) * 1.15
        if panel.positive:
            ax.set_ylim(0.0, span)
        else:
            ax.set_ylim(-span, span)
    ax.set_xticks(x, panel.labels)
    ax.set_xlabel(panel.x_label)
    ax.set_ylabel(panel.y_label + (", log scale" if log_scale else ""))
    ax.set_title(panel.title, fontsize=11, loc="left")
    ax.grid(axis="y", color="#dddddd", linewidth=0.8, which="both")
    ax.set_axisbelow(True)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9, frameon=False)
    if panel.note:
        ax.text(1.01, 0.02, panel.note, transform=ax.transAxes, fontsize=8.5, color="#555555",
                va="bottom", ha="left", wrap=True)


def residual_figure(record: Mapping[str, Any], series: str | None = None) -> np.ndarray | None:
    """``residuals.png`` of a record (BGR uint8), or None when there is nothing to plot."""
    panels = residual_panels(record, series)
    if not panels:
        return None
    code = record.get("code")
    verdict = "ok" if code == 0 else f"FAILED, error {code}"
    title = (f"{record.get('job', 'job')}, tool {record.get('tool_id', '')}, "
             f"seq {record.get('seq', '')}: {verdict}")
    return draw_panels(panels, title)
