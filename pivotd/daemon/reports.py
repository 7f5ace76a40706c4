"""Per-calibration report folders: overlays, a residual plot and a JSON summary.

``write_report(report_dir, record, result)`` makes ``report_dir/<YYYYmmdd-HHMMSS>-<job>-tool<N>/``
with

* one PNG per image of ``JobResult.report_images`` (``<name>.png``): an
  :class:`pivotd.procedure.overlay.OverlayImage` (what the jobs keep: a crop around the tip
  and the measurement on it) is drawn here by :func:`draw_overlay` - the tip-area edge, the
  points each data-selection method kept, a legend with every method's fit value and the
  winner, the winning circle and its bottom, the reference circle and its bottom; a plain
  array (greyscale or BGR) is written as it is;
  with a header (tool, pose, this image's status, PASS / FAIL of the job) and a mm scale bar
  (:mod:`pivotd.daemon.report_context`); a failed job's folder holds the pictures it took
  before it failed;
* ``residuals.png``: the job's figures with their quality limits, labelled
  (:mod:`pivotd.daemon.report_plot`);
* ``summary.json``: the result record (as stored in the history) plus the list of files;
* ``index.html``: one page showing all of it (:mod:`pivotd.daemon.report_html`).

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
from pivotd.daemon.report_context import FIT_EXPLAINED, OverlayContext
from pivotd.procedure.overlay import OverlayImage
from pivotd.procedure.overlay_text import put_text, text_size

log = logging.getLogger("pivotd.reports")

# BGR colours
CONTOUR = (235, 235, 235)
CIRCLE = (0, 200, 0)
REFERENCE = (0, 0, 230)
TEXT = (20, 20, 20)
PANEL_TEXT = (235, 235, 235)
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
    put_text(out, text, (x, y), scale, colour)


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


def draw_overlay(record: OverlayImage, context: OverlayContext | None = None,
                 max_enlarge: float | None = None) -> np.ndarray:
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
    circles), where a sub-pixel residual is visible; what the fit value means
    (:data:`pivotd.daemon.report_context.FIT_EXPLAINED`).

    ``context`` (the report writer's, from the record): a header above both with the tool,
    the pose (azimuth, tilt), what happened with this image and a PASS / FAIL mark of the job,
    and a mm scale bar on the image (from the view's px per mm). The image is enlarged
    (up to ``max_enlarge``, default :data:`MAX_ENLARGE`; 1: never) when it is shorter than the
    panel, so no empty area sits below it.
    """
    crop = np.asarray(record.image)
    if crop.dtype != np.uint8:
        crop = np.clip(crop, 0, 255).astype(np.uint8)
    if crop.ndim == 3:
        crop = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY)
    ch, cw = crop.shape[:2]
    dim = flatten_plateaus(np.clip(crop.astype(np.float32) * DIM, 0, 255).astype(np.uint8))
    zoom = _zoom(record, dim, PANEL_WIDTH - 16)
    ox, oy = record.origin_px

    def draw_view(factor: float) -> tuple[np.ndarray, float]:
        """The crop enlarged by ``factor`` with the measurement drawn; (image, px per frame
        px)."""
        k = float(record.scale) * factor
        if factor != 1.0:
            # nearest: the pixels stay pixels (a person judging an edge sees the real ones;
            # the PNG stays small)
            big = cv2.resize(dim, (int(round(cw * factor)), int(round(ch * factor))),
                             interpolation=cv2.INTER_NEAREST)
        else:
            big = dim
        view = cv2.cvtColor(big, cv2.COLOR_GRAY2BGR)  # frame px -> these px by tf

        def tf(points: Any) -> np.ndarray:
            # frame px -> crop px c = (p - origin) scale -> enlarged (c + 0.5) factor - 0.5
            # (cv2.resize maps pixel centres so)
            p = np.asarray(points, dtype=float).reshape(-1, 2)
            c = np.column_stack([(p[:, 0] - ox), (p[:, 1] - oy)]) * float(record.scale)
            return (c + 0.5) * factor - 0.5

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
                # not anti-aliased: a dot says "kept", its sub-pixel shading says nothing
                # and cost half of a picture's PNG bytes (a shade per dot)
                cv2.circle(view, _fixed(q), radius, colour, -1, cv2.LINE_8, _SHIFT)
        for circle, bottom, colour, tilted, dash in (
                (record.circle_px, record.bottom_px, CIRCLE, False, 0.0),
                (record.reference_px, record.reference_bottom_px, REFERENCE, True, 6.0)):
            if circle is not None:
                _draw_circle(view, tf(circle[:2])[0], float(circle[2]) * k,
                             None if bottom is None else tf(bottom)[0], colour, tilted, 9.0,
                             dash)
        if record.contour_px is not None and len(record.contour_px) >= 2:
            poly = np.round(tf(record.contour_px) * _SCALE).astype(np.int32)
            cv2.polylines(view, [poly.reshape(-1, 1, 2)], False, CONTOUR, 1, cv2.LINE_AA,
                          _SHIFT)
        return view, k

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
        y += 15
        for line in _wrap(FIT_EXPLAINED.get(record.fit_label, ""), 44):
            _text(out, line, 8, y, (210, 200, 150), 0.36)
            y += 13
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
    panel_h = y + 10
    # enlarge a crop shorter than the panel (no empty area below it), at most MAX_ENLARGE x
    limit = MAX_ENLARGE if max_enlarge is None else max(1.0, float(max_enlarge))
    factor = 1.0 if ch >= panel_h else min(limit, panel_h / ch)
    view, k = draw_view(factor)
    vh, vw = view.shape[:2]
    if context is not None and context.ppmm:
        _scale_bar(view, k * float(context.ppmm))
    height = max(vh, panel_h)
    if vh < height:  # only when even MAX_ENLARGE x is too short: fill with the image's edge
        view = cv2.copyMakeBorder(view, 0, height - vh, 0, 0, cv2.BORDER_REPLICATE)
    picture = np.full((height, PANEL_WIDTH + vw, 3), 40, np.uint8)
    picture[:, :PANEL_WIDTH] = out[:height] if out.shape[0] >= height else np.vstack(
        [out, np.full((height - out.shape[0], PANEL_WIDTH, 3), 40, np.uint8)])
    picture[:, PANEL_WIDTH:] = view
    if context is None:
        return picture
    return np.vstack([_header(context, picture.shape[1]), picture])



#: largest enlargement of a crop shorter than the legend panel
MAX_ENLARGE = 4.0
#: height of the header band above a report picture (px)
HEADER_HEIGHT = 84
PASS_COLOUR = (60, 170, 60)
FAIL_COLOUR = (40, 40, 210)


def _wrap(text: str, width: int) -> list[str]:
    import textwrap

    return textwrap.wrap(text, width) if text else []


def _nice_length_mm(max_mm: float) -> float:
    """The longest 1-2-5 length (mm) not above ``max_mm``."""
    if max_mm <= 0:
        return 0.0
    magnitude = 10.0 ** np.floor(np.log10(max_mm))
    for m in (5.0, 2.0, 1.0):
        if m * magnitude <= max_mm:
            return float(m * magnitude)
    return float(magnitude)


def _scale_bar(view: np.ndarray, px_per_mm: float) -> None:
    """A mm scale bar at the view's bottom left: a round length about a quarter of its width,
    white with a dark outline, labelled."""
    h, w = view.shape[:2]
    length_mm = _nice_length_mm(0.3 * w / px_per_mm)
    if length_mm <= 0:
        return
    length_px = int(round(length_mm * px_per_mm))
    x0, y0 = 12, h - 14
    label = f"{length_mm:g} mm"
    tw, th = text_size(label, 0.5)
    cv2.rectangle(view, (x0 - 6, y0 - th - 16), (x0 + max(length_px, tw) + 6, y0 + 8),
                  (30, 30, 30), -1)
    cv2.rectangle(view, (x0, y0 - 3), (x0 + length_px, y0 + 3), (255, 255, 255), -1)
    for x in (x0, x0 + length_px):
        cv2.line(view, (x, y0 - 7), (x, y0 + 7), (255, 255, 255), 1)
    put_text(view, label, (x0, y0 - 10), 0.5, (255, 255, 255))


def _fitted_text(out: np.ndarray, text: str, x: int, y: int, room_px: int, scale: float,
                 colour: tuple[int, int, int]) -> None:
    """``text`` at (x, y), made smaller (down to 0.38) to fit ``room_px``, then shortened."""
    while scale > 0.38 and text_size(text, scale)[0] > room_px:
        scale -= 0.04
    while len(text) > 4 and text_size(text, scale)[0] > room_px:
        text = text[:-4] + "..."
    put_text(out, text, (x, y), scale, colour)


def _header(context: OverlayContext, width: int) -> np.ndarray:
    """The band above a report picture: the tool, the pose, this image's status (up to two
    lines) and PASS / FAIL of the job."""
    band = np.full((HEADER_HEIGHT, width, 3), 250, np.uint8)
    badge_w = 0
    if context.verdict is not None:
        colour = PASS_COLOUR if context.verdict else FAIL_COLOUR
        word = "PASS" if context.verdict else "FAIL"
        badge_w = 160
        x0 = width - badge_w - 8
        cv2.rectangle(band, (x0, 8), (width - 8, HEADER_HEIGHT - 8), colour, -1)
        put_text(band, word, (x0 + 10, 40), 0.9, (255, 255, 255), bold=True)
        _fitted_text(band, context.verdict_text, x0 + 10, HEADER_HEIGHT - 18, badge_w - 16,
                     0.4, (255, 255, 255))
    room = width - badge_w - 24
    _fitted_text(band, context.tool, 10, 20, room, 0.55, TEXT)
    _fitted_text(band, context.pose, 10, 40, room, 0.5, TEXT)
    status = context.status
    chars = max(20, room // 8)
    lines = _wrap(status, chars)[:2] if status else []
    if len(_wrap(status, chars)) > 2:
        lines[-1] += " ..."
    for i, line in enumerate(lines):
        _fitted_text(band, line, 10, 58 + 16 * i, room, 0.42, (70, 70, 70))
    cv2.line(band, (0, HEADER_HEIGHT - 1), (width, HEADER_HEIGHT - 1), (200, 200, 200), 1)
    return band


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-") or "job"


def report_folder_name(when_unix_s: float, job: str, tool_id: int) -> str:
    """``YYYYmmdd-HHMMSS-<job>-tool<N>`` (UTC)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(when_unix_s))
    return f"{stamp}-{_slug(job)}-tool{int(tool_id)}"


#: plateau flattening (:func:`flatten_plateaus`): at most this many plateaus (backlight and
#: the tip's shadow), each at least this share of the crop; pixels within ``GUARD_PX`` of
#: anything else (the tip edge, dust, the drawing) keep their exact values
PLATEAUS = 2
PLATEAU_MIN_SHARE = 0.05
GUARD_PX = 3
#: zlib level of the report PNGs (6: within 5 % of 9's size at a fifth of its time)
PNG_COMPRESSION = 6


def flatten_plateaus(grey: np.ndarray, guard_px: int = GUARD_PX) -> np.ndarray:
    """The crop with its flat areas made exactly flat (uint8 greyscale in, a new array out).

    Most of a tip crop is backlight and the tip's shadow, each a plateau with a grey level's
    worth of sensor noise - noise is what a PNG cannot compress (it was ~60 % of a report's
    bytes). Each plateau (a histogram peak holding >= PLATEAU_MIN_SHARE of the pixels) gets
    a noise band of 3 robust sigma (>= 2 levels) around its level; a pixel within the band
    whose whole (2 guard_px + 1)^2 neighbourhood is within it too becomes the plateau's
    level. Pixels near the edge, dust or a gradient keep their values, so the edge a person
    judges (and the zoom view around the bottom) is the camera's."""
    g = np.asarray(grey)
    if g.dtype != np.uint8 or g.ndim != 2 or g.size == 0:
        return g
    hist = np.bincount(g.ravel(), minlength=256).astype(np.float64)
    out = g.copy()
    kernel = np.ones((2 * guard_px + 1, 2 * guard_px + 1), np.uint8)
    values = g.astype(np.int16)
    for _ in range(PLATEAUS):
        level = int(hist.argmax())
        if hist[level] < PLATEAU_MIN_SHARE * g.size:
            break
        window = np.abs(values - level) <= 20
        mad = float(np.median(np.abs(values[window] - level))) if window.any() else 0.0
        band = max(2, int(np.ceil(3.0 * 1.4826 * mad)))
        near = (np.abs(values - level) <= band).astype(np.uint8)
        inner = cv2.erode(near, kernel, borderType=cv2.BORDER_REPLICATE).astype(bool)
        out[inner] = level
        hist[max(0, level - 2 * band): level + 2 * band + 1] = 0
    return out


def _write_png(path: Path, image: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    if not ok:
        raise ValueError(f"{path.name}: PNG encoding failed")
    path.write_bytes(buf.tobytes())


def write_report(report_dir: str | Path, record: Mapping[str, Any], result: Any = None, *,
                 images: Mapping[str, Any] | None = None,
                 tool_names: Mapping[int, str] | None = None,
                 ppmm: Mapping[str, float] | None = None, pictures: bool = True,
                 plot: bool = True, omitted: str = "", series: str | None = None) -> Path:
    """Write one job's report folder; returns its path.

    ``record``: the result record stored in the history (job, tool_id, time, code, details, ...);
    ``result``: the :class:`pivotd.procedure.base.JobResult` (None for a failed job);
    ``images``: the pictures of a failed job (what it kept until it failed; a result's own
    ``report_images`` are used otherwise); ``tool_names`` (tool id -> name) and ``ppmm`` (view
    -> px per mm, the scale bar) for the pictures' headers. Two reports in the same second get
    ``-2``, ``-3`` suffixes. The folder: one PNG per picture, ``residuals.png``
    (:mod:`pivotd.daemon.report_plot`), ``summary.json`` (with ``uncertainty_budget`` where
    the record has a bound, :mod:`pivotd.daemon.report_budget`) and ``index.html``
    (:mod:`pivotd.daemon.report_html`), which shows all of it in a browser.

    ``pictures`` False: no picture files (``reports.images``, or a low disk); ``plot`` False:
    no residual plot; ``omitted``: why (kept in the summary as ``pictures_omitted``);
    ``series``: the job class's ``report_series`` (None: looked up from the record's job). An
    image whose crop is the same frame as an earlier one's (same pixels, same place) is not
    written again: the summary's ``same_frame`` maps its name to the file that shows it.
    """
    import hashlib

    from pivotd.daemon.report_budget import budget_of
    from pivotd.daemon.report_context import overlay_context
    from pivotd.daemon.report_html import write_index
    from pivotd.daemon.report_plot import residual_figure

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
    same_frame: dict[str, str] = {}
    seen: dict[str, str] = {}
    if images is None:
        images = getattr(result, "report_images", None) or {}
    if not pictures:
        images = {}
    for image_name, image in images.items():
        try:
            source = np.ascontiguousarray(image.image if isinstance(image, OverlayImage)
                                          else image)
            digest = hashlib.blake2b(source.tobytes(), digest_size=16)
            digest.update(repr((source.shape, getattr(image, "origin_px", None),
                                getattr(image, "scale", None))).encode())
            key = digest.hexdigest()
            if key in seen:
                same_frame[str(image_name)] = seen[key]
                continue
            if isinstance(image, OverlayImage):
                context = overlay_context(str(image_name), record, tool_names, ppmm,
                                          image.pose_deg)
                picture = draw_overlay(image, context)
            else:
                picture = np.asarray(image)
            file_name = f"{_slug(str(image_name))}.png"
            _write_png(folder / file_name, picture)
            files.append(file_name)
            seen[key] = file_name
        except (ValueError, cv2.error) as exc:
            log.warning("report %s: image %s not written (%s)", folder.name, image_name, exc)
    figure = None
    if plot:
        try:
            figure = residual_figure(record, series)
        except Exception as exc:  # a plot is secondary: the rest of the report stands
            log.warning("report %s: residuals.png not drawn (%s)", folder.name, exc)
    if figure is not None:
        _write_png(folder / "residuals.png", figure)
        files.append("residuals.png")
    summary = {"report": folder.name, "files": files + ["index.html"], **_jsonable(dict(record))}
    budget = budget_of(summary)
    if budget is not None:
        summary["uncertainty_budget"] = budget
    if same_frame:
        summary["same_frame"] = same_frame
    if omitted:
        summary["pictures_omitted"] = omitted
    atomic_write_text(folder / "summary.json",
                      json.dumps(summary, indent=1, allow_nan=False, default=str) + "\n")
    write_index(folder, summary, tool_names)
    return folder


#: summary.json of a report folder that a killed daemon left unfinished, completed at start-up
INCOMPLETE_MARK = "incomplete"


def _stamp(name: str) -> float:
    """The UTC time of a report folder's name (unix s; 0 when it has none)."""
    import calendar

    try:
        return float(calendar.timegm(time.strptime(name[:15], "%Y%m%d-%H%M%S")))
    except ValueError:
        return 0.0


def recover_incomplete_reports(report_dir: str | Path,
                               records: Iterable[Mapping[str, Any]] = ()) -> list[Path]:
    """Finish or mark the report folders a killed daemon left without ``summary.json``
    (called at start-up). A folder whose job is in the history (``records``,
    newest first - the store's ``newest_first()``, read only as far back as the oldest
    unfinished folder, and not at all when there is none; the same folder name from its
    time, job and tool) gets that record as its summary with ``"recovered": true``; one
    whose job never finished (killed mid-job: no record) gets a summary with
    ``"incomplete": true`` and the files it holds. Returns the folders fixed."""
    base = Path(report_dir)
    if not base.is_dir():
        return []
    unfinished = sorted(p for p in base.iterdir()
                        if p.is_dir() and not (p / "summary.json").exists())
    if not unfinished:
        return []  # the usual start: the history is not read at all
    wanted = {p.name for p in unfinished} | {re.sub(r"-\d+$", "", p.name) for p in unfinished}
    # the oldest time a wanted folder can be of (its name's second); records are newest first
    # when they come from the store, so the walk stops there
    oldest = min(_stamp(p.name) for p in unfinished)
    by_name: dict[str, Mapping[str, Any]] = {}
    for record in records:
        try:
            when = float(record.get("time") or 0)
            name = report_folder_name(when, str(record.get("job", "job")),
                                      int(record.get("tool_id") or 0))
        except (TypeError, ValueError):
            continue
        if when < oldest - 1.0:
            break  # older than every unfinished folder: none of the rest can be one's job
        if name in wanted:
            by_name[name] = record  # newest first: the last seen is the first of that second
    fixed = []
    for folder in unfinished:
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
