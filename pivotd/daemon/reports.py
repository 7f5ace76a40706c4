"""Per-calibration report folders: overlays, a residual plot and a JSON summary.

``write_report(report_dir, record, result)`` makes ``report_dir/<YYYYmmdd-HHMMSS>-<job>-tool<N>/``
with

* one PNG per image of ``JobResult.report_images`` (``<name>.png``): an
  :class:`pivotd.procedure.overlay.OverlayImage` (what the jobs keep: a crop around the tip
  and the measurement on it) is drawn here by :func:`draw_overlay` - the tip-area edge, the
  points each data-selection method kept, a legend with every method's fit value and the
  winner, the winning circle and its bottom, the reference circle and its bottom; a plain
  array (greyscale or BGR) is written as it is;
* ``residuals.png``: per pose the residual components (um) and, for a TCP solve, the per-pose
  3-D distance (:func:`residual_series` picks them from the record, :func:`residual_plot`
  draws them with OpenCV);
* ``summary.json``: the result record (as stored in the history) plus the list of files.

Drawing helpers are pure: numpy arrays in, a new BGR uint8 array out. Image coordinates are
px, x right, y down (OpenCV).
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pivotd.daemon.persistence import _jsonable, atomic_write_text
from pivotd.procedure.overlay import OverlayImage

log = logging.getLogger("pivotd.reports")

# BGR colours
CONTOUR = (235, 235, 235)
CIRCLE = (0, 200, 0)
REFERENCE = (0, 0, 230)
TEXT = (20, 20, 20)
PANEL_TEXT = (235, 235, 235)
SERIES_COLOURS: tuple[tuple[int, int, int], ...] = (
    (200, 80, 0), (0, 150, 0), (0, 0, 200), (0, 140, 220), (160, 0, 160), (120, 120, 0),
)
#: each data-selection method's colour on the overlays (a method not listed: FALLBACK_COLOURS)
METHOD_COLOURS: dict[str, tuple[int, int, int]] = {
    "poly": (255, 0, 255), "bayes": (0, 230, 255), "svr": (255, 255, 0),
    "ransac": (0, 140, 255), "curvature": (255, 120, 0), "raw": (180, 130, 255),
}
FALLBACK_COLOURS: tuple[tuple[int, int, int], ...] = ((128, 255, 255), (255, 128, 128))

_SHIFT = 4  # fixed-point bits for sub-pixel drawing
_SCALE = 1 << _SHIFT
#: overlay layout (px): the legend panel's width, the image's brightness factor (so that the
#: colours stand out on the backlit background), the first method lane's distance outside the
#: tip edge and the distance between lanes, the radius of a kept point's dot
PANEL_WIDTH = 250
DIM = 0.55
LANE_FIRST_PX = 5.0
LANE_STEP_PX = 5.0
DOT_RADIUS_PX = 1.5
#: magnification of the panel's view around the bottom point
ZOOM = 8


def method_colour(name: str, index: int = 0) -> tuple[int, int, int]:
    """The overlay colour of a data-selection method (BGR)."""
    return METHOD_COLOURS.get(name, FALLBACK_COLOURS[index % len(FALLBACK_COLOURS)])


def lane_offset_px(index: int) -> float:
    """How far outside the tip edge (overlay px) the ``index``-th method's points are drawn."""
    return LANE_FIRST_PX + LANE_STEP_PX * index


def _fixed(point: Sequence[float] | np.ndarray) -> tuple[int, int]:
    return int(round(float(point[0]) * _SCALE)), int(round(float(point[1]) * _SCALE))


def _cross(out: np.ndarray, p: np.ndarray, half: float, colour: tuple[int, int, int],
           tilted: bool = False) -> None:
    """A sub-pixel cross (``tilted``: an x) of ``half`` px arms at ``p``."""
    arms = ((half, half), (half, -half)) if tilted else ((half, 0.0), (0.0, half))
    for dx, dy in arms:
        cv2.line(out, _fixed((p[0] - dx, p[1] - dy)), _fixed((p[0] + dx, p[1] + dy)), colour, 1,
                 cv2.LINE_AA, _SHIFT)


def _text(out: np.ndarray, text: str, x: int, y: int, colour: tuple[int, int, int] = PANEL_TEXT,
          scale: float = 0.45) -> None:
    cv2.putText(out, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _fit_text(fit: float) -> str:
    return "failed" if not np.isfinite(fit) else f"{fit:.4f}"


def _draw_circle(out: np.ndarray, centre: np.ndarray, radius: float, bottom: np.ndarray | None,
                 colour: tuple[int, int, int], tilted: bool, marks: float,
                 dash_px: float = 0.0) -> None:
    """A sub-pixel circle (``dash_px`` > 0: dashed, so that a circle under it still shows)
    with a cross at its centre and a bigger one at ``bottom``."""
    if dash_px > 0:
        n = max(16, 2 * int(np.pi * radius / dash_px))
        t = np.linspace(0.0, 2 * np.pi, 4 * n + 1)
        ring = np.column_stack([centre[0] + radius * np.cos(t), centre[1] + radius * np.sin(t)])
        fixed = np.round(ring * _SCALE).astype(np.int32)
        dashes = [fixed[k: k + 5].reshape(-1, 1, 2) for k in range(0, 4 * n, 8)]
        cv2.polylines(out, dashes, False, colour, 1, cv2.LINE_AA, _SHIFT)
    else:
        cv2.circle(out, _fixed(centre), int(round(radius * _SCALE)), colour, 1, cv2.LINE_AA,
                   _SHIFT)
    _cross(out, centre, 4.0, colour, tilted)
    if bottom is not None:
        _cross(out, bottom, marks, colour, tilted)


def _zoom(record: OverlayImage, dim: np.ndarray, size: int) -> np.ndarray | None:
    """The ``ZOOM`` x magnified region around the bottom point (BGR, about ``size`` px
    square): the pixels, the tip-edge points as dots, both circles and bottoms, sub-pixel;
    None when the bottom is too close to the crop's border or the image is scaled."""
    at = record.bottom_px or record.reference_bottom_px
    if at is None or record.scale != 1.0:
        return None
    half = size // (2 * ZOOM)
    bx = int(round(at[0] - record.origin_px[0]))
    by = int(round(at[1] - record.origin_px[1]))
    if not (half <= bx < dim.shape[1] - half and half <= by < dim.shape[0] - half):
        return None
    src = dim[by - half: by + half + 1, bx - half: bx + half + 1]
    out = cv2.cvtColor(cv2.resize(src, None, fx=ZOOM, fy=ZOOM, interpolation=cv2.INTER_NEAREST),
                       cv2.COLOR_GRAY2BGR)
    x0 = record.origin_px[0] + bx - half
    y0 = record.origin_px[1] + by - half

    def tf(p: Any) -> np.ndarray:  # frame px -> zoom px (pixel centres at (i + 0.5) Z - 0.5)
        q = np.asarray(p, dtype=float).reshape(-1, 2)
        return np.column_stack([(q[:, 0] - x0 + 0.5) * ZOOM - 0.5,
                                (q[:, 1] - y0 + 0.5) * ZOOM - 0.5])

    if record.contour_px is not None:
        for q in tf(record.contour_px):
            if -4 <= q[0] < out.shape[1] + 4 and -4 <= q[1] < out.shape[0] + 4:
                cv2.circle(out, _fixed(q), 2 * _SCALE, CONTOUR, -1, cv2.LINE_AA, _SHIFT)
    for circle, bottom, colour, tilted, dash in (
            (record.circle_px, record.bottom_px, CIRCLE, False, 0.0),
            (record.reference_px, record.reference_bottom_px, REFERENCE, True, 12.0)):
        if circle is not None:
            _draw_circle(out, tf(circle[:2])[0], float(circle[2]) * ZOOM,
                         None if bottom is None else tf(bottom)[0], colour, tilted, 12.0, dash)
    return out


def draw_overlay(record: OverlayImage) -> np.ndarray:
    """The report picture of one image (BGR uint8), pure: a legend panel on the left, then the
    crop, dimmed (``DIM``, so that the colours stand out on the backlit background), with what
    the vision did drawn on it sub-pixel (cv2 shift):

    * the points each data-selection method kept, dots in the method's colour
      (:data:`METHOD_COLOURS`), one lane per method just outside the tip edge (radially from
      the winning circle's centre, ``lane_offset_px(i)`` for the i-th method), so that the
      methods do not hide each other: a gap in a lane is a point the method rejected;
    * the winning circle (green) with its centre and bottom point (a cross);
    * the reference circle (red, dashed: it is often within a pixel of the green one) with its
      centre and bottom point (an x);
    * the tip-area edge points (``contour_px``), a thin near-white line on top.

    The panel: the title; per method its colour, fit value (``fit_label``) and kept points,
    the winner marked; the line styles; the radius, the bottom and bottom - reference (px);
    and a ``ZOOM`` x magnified view around the bottom point (pixels, edge points, both
    circles), where a sub-pixel residual is visible.
    """
    crop = np.asarray(record.image)
    if crop.dtype != np.uint8:
        crop = np.clip(crop, 0, 255).astype(np.uint8)
    if crop.ndim == 3:
        crop = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY)
    ch, cw = crop.shape[:2]
    dim = np.clip(crop.astype(np.float32) * DIM, 0, 255).astype(np.uint8)
    zoom = _zoom(record, dim, PANEL_WIDTH - 16)
    view = cv2.cvtColor(dim, cv2.COLOR_GRAY2BGR)  # frame px -> these px by tf
    ox, oy = record.origin_px
    k = float(record.scale)

    def tf(points: Any) -> np.ndarray:
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        return np.column_stack([(p[:, 0] - ox) * k, (p[:, 1] - oy) * k])

    centre = None if record.circle_px is None else tf(record.circle_px[:2])[0]
    radius = int(round(DOT_RADIUS_PX * _SCALE))
    for i, m in enumerate(record.methods):
        pts = tf(m.selected_px)
        if not len(pts):
            continue
        if centre is not None:
            d = pts - centre
            norm = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
            pts = pts + d / norm[:, None] * lane_offset_px(i)
        colour = method_colour(m.name, i)
        for q in pts:
            cv2.circle(view, _fixed(q), radius, colour, -1, cv2.LINE_AA, _SHIFT)
    for circle, bottom, colour, tilted, dash in (
            (record.circle_px, record.bottom_px, CIRCLE, False, 0.0),
            (record.reference_px, record.reference_bottom_px, REFERENCE, True, 6.0)):
        if circle is not None:
            _draw_circle(view, tf(circle[:2])[0], float(circle[2]) * k,
                         None if bottom is None else tf(bottom)[0], colour, tilted, 9.0, dash)
    if record.contour_px is not None and len(record.contour_px) >= 2:
        poly = np.round(tf(record.contour_px) * _SCALE).astype(np.int32)
        cv2.polylines(view, [poly.reshape(-1, 1, 2)], False, CONTOUR, 1, cv2.LINE_AA, _SHIFT)
    # the legend panel
    out = np.full((1000 + (0 if zoom is None else zoom.shape[0]), PANEL_WIDTH, 3), 40, np.uint8)
    grey_text = (180, 180, 180)
    y = 22
    if record.title:
        _text(out, record.title, 8, y, scale=0.55)
    y += 24
    if record.methods:
        _text(out, "method", 26, y, grey_text, 0.4)
        _text(out, record.fit_label, 104, y, grey_text, 0.4)
        _text(out, "kept", 204, y, grey_text, 0.4)
        y += 20
    for i, m in enumerate(record.methods):
        colour = method_colour(m.name, i)
        cv2.rectangle(out, (8, y - 10), (20, y + 2), colour, -1)
        winner = m.name == record.winner
        _text(out, m.name + (" *" if winner else ""), 26, y, CIRCLE if winner else PANEL_TEXT)
        _text(out, _fit_text(m.fit), 104, y)
        _text(out, str(len(m.selected_px)), 204, y)
        y += 20
    if record.winner is not None and record.methods:
        _text(out, "* winner; dots outside the edge: kept", 8, y, grey_text, 0.38)
        y += 15
        _text(out, "points, one lane per method (first: inner)", 8, y, grey_text, 0.38)
        y += 12
    y += 14
    styles = []
    if record.contour_px is not None:
        styles.append((f"tip edge ({len(record.contour_px)} points)", CONTOUR))
    if record.circle_px is not None:
        styles.append(("fitted circle, bottom +", CIRCLE))
    if record.reference_px is not None:
        styles.append(("reference (dashed), bottom x", REFERENCE))
    for name, colour in styles:
        cv2.line(out, (8, y - 4), (20, y - 4), colour, 2)
        _text(out, name, 26, y)
        y += 20
    if record.circle_px is not None:
        y += 4
        _text(out, f"r {record.circle_px[2]:.2f} px", 8, y, CIRCLE, 0.42)
        y += 18
        if record.bottom_px is not None:
            _text(out, f"bottom ({record.bottom_px[0]:.2f}, {record.bottom_px[1]:.2f}) px", 8,
                  y, CIRCLE, 0.42)
            y += 18
            if record.reference_bottom_px is not None:
                dx = record.bottom_px[0] - record.reference_bottom_px[0]
                dy = record.bottom_px[1] - record.reference_bottom_px[1]
                _text(out, f"bottom - reference ({dx:+.3f}, {dy:+.3f}) px", 8, y, PANEL_TEXT,
                      0.42)
                y += 18
    if zoom is not None:
        y += 8
        _text(out, f"around the bottom, {ZOOM}x", 8, y, grey_text, 0.42)
        y += 8
        zh, zw = zoom.shape[:2]
        out[y:y + zh, 8:8 + zw] = zoom
        y += zh
    height = max(ch, y + 10)
    picture = np.full((height, PANEL_WIDTH + cw, 3), 40, np.uint8)
    picture[:, :PANEL_WIDTH] = out[:height]
    picture[:ch, PANEL_WIDTH:] = view
    return picture


def _nice_step(span: float, ticks: int = 5) -> float:
    raw = span / max(ticks, 1)
    magnitude = 10 ** np.floor(np.log10(raw)) if raw > 0 else 1.0
    for m in (1, 2, 2.5, 5, 10):
        if raw <= m * magnitude:
            return float(m * magnitude)
    return float(10 * magnitude)


def residual_plot(
    labels: Sequence[str],
    series: Mapping[str, Sequence[float | None]],
    title: str = "",
    unit: str = "um",
    size: tuple[int, int] = (900, 480),
) -> np.ndarray:
    """A grouped bar chart (BGR uint8, ``size`` = (width, height) px) drawn with OpenCV.

    ``labels``: one per group (pose); ``series``: name -> one value per group (None: missing),
    in ``unit``. The value axis spans 0 and every value, with round tick steps.
    """
    width, height = size
    out = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 70, 20, 40, 50
    names = list(series)
    values = np.array([[np.nan if v is None else float(v) for v in series[n]] for n in names],
                      dtype=float).reshape(len(names), -1)
    n_groups = max(len(labels), values.shape[1] if values.size else 0)
    finite = values[np.isfinite(values)]
    lo = min(0.0, float(finite.min())) if finite.size else 0.0
    hi = max(0.0, float(finite.max())) if finite.size else 1.0
    if hi - lo < 1e-12:
        hi = lo + 1.0
    step = _nice_step(hi - lo)
    lo = np.floor(lo / step) * step
    hi = np.ceil(hi / step) * step
    plot_h = height - top - bottom
    plot_w = width - left - right

    def y_of(v: float) -> int:
        return int(round(top + (hi - v) / (hi - lo) * plot_h))

    # grid and value axis
    for k in range(int(round((hi - lo) / step)) + 1):
        v = lo + k * step
        y = y_of(v)
        cv2.line(out, (left, y), (width - right, y), (225, 225, 225), 1)
        cv2.putText(out, f"{v:g}", (5, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, TEXT, 1,
                    cv2.LINE_AA)
    cv2.line(out, (left, y_of(0.0)), (width - right, y_of(0.0)), (90, 90, 90), 1)
    cv2.line(out, (left, top), (left, height - bottom), (90, 90, 90), 1)
    cv2.putText(out, unit, (5, top - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, TEXT, 1, cv2.LINE_AA)
    if title:
        cv2.putText(out, title, (left, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, TEXT, 1, cv2.LINE_AA)
    # bars
    if n_groups:
        group_w = plot_w / n_groups
        bar_w = max(1.0, 0.8 * group_w / max(len(names), 1))
        for g in range(n_groups):
            x0 = left + g * group_w + 0.1 * group_w
            for s in range(len(names)):
                v = values[s, g] if g < values.shape[1] else np.nan
                if not np.isfinite(v):
                    continue
                xa = int(round(x0 + s * bar_w))
                xb = max(xa + 1, int(round(x0 + (s + 1) * bar_w)) - 1)
                ya, yb = sorted((y_of(0.0), y_of(float(v))))
                colour = SERIES_COLOURS[s % len(SERIES_COLOURS)]
                cv2.rectangle(out, (xa, ya), (xb, max(yb, ya + 1)), colour, -1)
            if g < len(labels):
                cx = int(round(left + (g + 0.5) * group_w))
                text = str(labels[g])
                (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
                cv2.putText(out, text, (cx - tw // 2, height - bottom + 16),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.4, TEXT, 1, cv2.LINE_AA)
    # legend
    x = left
    for s, name in enumerate(names):
        colour = SERIES_COLOURS[s % len(SERIES_COLOURS)]
        cv2.rectangle(out, (x, height - 20), (x + 12, height - 8), colour, -1)
        cv2.putText(out, name, (x + 16, height - 9), cv2.FONT_HERSHEY_SIMPLEX, 0.45, TEXT, 1,
                    cv2.LINE_AA)
        x += 30 + 9 * len(name)
    return out


def residual_series(record: Mapping[str, Any]) -> tuple[list[str], dict[str, list[float | None]],
                                                        str]:
    """(labels, series in um, title) for a job's record, from its ``details``.

    Pivot calibration / verify: per pose the residual x, y, z (the pivot's remaining offset
    from the reference, base frame) and, when a TCP solve is present, its per-pose 3-D
    distance. Camera-to-robot: per grid point the affine fit's residual (robot - mapped camera
    point). Repeatability: per pair the centre deviations from the mean. Empty when the record
    has nothing per pose.
    """
    details = record.get("details") or {}
    series_kind = _report_series(record)
    poses = details.get("poses")
    if series_kind == "pose_residuals" and isinstance(poses, list) and poses:
        labels = [str(p.get("pose", i + 1)) for i, p in enumerate(poses)]
        series: dict[str, list[float | None]] = {}
        for k, axis in enumerate("xyz"):
            series[f"residual {axis}"] = [
                None if p.get("residual_mm") is None else 1000.0 * float(p["residual_mm"][k])
                for p in poses
            ]
        distances = (details.get("solution") or {}).get("distances_mm")
        if isinstance(distances, list) and len(distances) == len(poses):
            series["solve distance"] = [1000.0 * float(d) for d in distances]
        title = f"{record.get('job', '')} tool {record.get('tool_id', '')}: residual per pose"
        return labels, series, title
    points = details.get("points")
    matrix = details.get("matrix")
    if series_kind == "fit_residuals" and isinstance(points, list) and points \
            and matrix is not None:
        m = np.asarray(matrix, dtype=float)
        cam = np.array([p["camera_px"] for p in points], dtype=float)
        rob = np.array([p["robot_mm"] for p in points], dtype=float)
        residual = rob - (cam @ m[:, :3].T + m[:, 3])
        series = {f"fit residual {axis}": [1000.0 * float(v) for v in residual[:, k]]
                  for k, axis in enumerate("xyz")}
        return ([str(i + 1) for i in range(len(points))], series,
                f"camera-to-robot tool {record.get('tool_id', '')}: affine fit residual")
    pairs = details.get("pairs")
    if series_kind == "centre_deviations" and isinstance(pairs, list) and pairs:
        data = np.asarray(pairs, dtype=float)
        mean = data.mean(axis=0)
        std_um = details.get("std_um")
        std_px = details.get("std_px")
        um_per_px = 1.0
        if std_um and std_px and float(std_px[0]) > 0:
            um_per_px = float(std_um[0]) / float(std_px[0])
        names = ["x-image cx", "x-image cy", "y-image cx", "y-image cy"]
        cols = [0, 1, 3, 4]
        series = {n: [float((row[c] - mean[c]) * um_per_px) for row in data]
                  for n, c in zip(names, cols, strict=True)}
        return ([str(i + 1) for i in range(len(data))], series,
                f"repeatability tool {record.get('tool_id', '')}: centre - mean")
    return [], {}, ""


def _report_series(record: Mapping[str, Any]) -> str:
    """The job class's ``report_series`` for the record's ``job_id`` ("" if unknown): the
    record says which job it is; the shape of its details does not decide."""
    from pivotd.procedure.jobs import JOB_CLASSES

    try:
        cls = JOB_CLASSES.get(int(record.get("job_id") or 0))
    except (TypeError, ValueError):
        return ""
    return cls.report_series if cls is not None else ""


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-") or "job"


def report_folder_name(when_unix_s: float, job: str, tool_id: int) -> str:
    """``YYYYmmdd-HHMMSS-<job>-tool<N>`` (UTC)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(when_unix_s))
    return f"{stamp}-{_slug(job)}-tool{int(tool_id)}"


def _write_png(path: Path, image: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ValueError(f"{path.name}: PNG encoding failed")
    path.write_bytes(buf.tobytes())


def write_report(report_dir: str | Path, record: Mapping[str, Any], result: Any = None) -> Path:
    """Write one calibration's report folder; returns its path.

    ``record``: the result record stored in the history (job, tool_id, time, code, details, ...);
    ``result``: the :class:`pivotd.procedure.base.JobResult` (None for a failed job: then the
    folder holds the summary only). Two reports in the same second get ``-2``, ``-3`` suffixes.
    """
    base = Path(report_dir)
    base.mkdir(parents=True, exist_ok=True)
    name = report_folder_name(float(record.get("time") or time.time()),
                              str(record.get("job", "job")), int(record.get("tool_id") or 0))
    folder = base / name
    n = 2
    while True:
        try:
            folder.mkdir()
            break
        except FileExistsError:
            folder = base / f"{name}-{n}"
            n += 1
    files: list[str] = []
    images = getattr(result, "report_images", None) or {}
    for image_name, image in images.items():
        try:
            if isinstance(image, OverlayImage):
                picture = draw_overlay(image)
            else:
                picture = np.asarray(image)
            file_name = f"{_slug(str(image_name))}.png"
            _write_png(folder / file_name, picture)
            files.append(file_name)
        except (ValueError, cv2.error) as exc:
            log.warning("report %s: image %s not written (%s)", folder.name, image_name, exc)
    labels, series, title = residual_series(record)
    if series:
        _write_png(folder / "residuals.png", residual_plot(labels, series, title))
        files.append("residuals.png")
    summary = {"report": folder.name, "files": files, **_jsonable(dict(record))}
    atomic_write_text(folder / "summary.json",
                      json.dumps(summary, indent=1, allow_nan=False, default=str) + "\n")
    return folder


#: summary.json of a report folder that a killed daemon left unfinished, completed at start-up
INCOMPLETE_MARK = "incomplete"


def recover_incomplete_reports(report_dir: str | Path,
                               records: Iterable[Mapping[str, Any]] = ()) -> list[Path]:
    """Finish or mark the report folders a killed daemon left without ``summary.json``
    (called at start-up; issue 13.7). A folder whose job is in the history (``records``:
    the same folder name from its time, job and tool) gets that record as its summary with
    ``"recovered": true``; one whose job never finished (killed mid-job: no record) gets a
    summary with ``"incomplete": true`` and the files it holds. Returns the folders fixed."""
    base = Path(report_dir)
    if not base.is_dir():
        return []
    by_name: dict[str, Mapping[str, Any]] = {}
    for record in records:
        try:
            name = report_folder_name(float(record.get("time") or 0),
                                      str(record.get("job", "job")),
                                      int(record.get("tool_id") or 0))
        except (TypeError, ValueError):
            continue
        by_name.setdefault(name, record)  # the first job of that second: reports get -2, -3
    fixed = []
    for folder in sorted(p for p in base.iterdir() if p.is_dir()):
        if (folder / "summary.json").exists():
            continue
        files = sorted(f.name for f in folder.iterdir()
                       if f.is_file() and not f.name.startswith("."))
        stem = re.sub(r"-\d+$", "", folder.name) if folder.name not in by_name else folder.name
        record = by_name.get(folder.name) or by_name.get(stem)
        if record is not None:
            summary = {"report": folder.name, "files": files, "recovered": True,
                       **_jsonable(dict(record))}
        else:
            summary = {"report": folder.name, "files": files, INCOMPLETE_MARK: True,
                       "code": None, "message": "the daemon stopped before this job ended "
                       "(killed or power lost): no result; the images it had are kept"}
        try:
            atomic_write_text(folder / "summary.json",
                              json.dumps(summary, indent=1, allow_nan=False) + "\n")
        except OSError as exc:
            log.warning("report %s: cannot finish it at start-up (%s)", folder.name, exc)
            continue
        log.warning("report %s: %s at start-up", folder.name,
                    "finished from the history" if record is not None else "marked incomplete")
        fixed.append(folder)
    return fixed
