"""The tip window: locate the tip in a rectangle of the frame around where it is expected.

A calibration knows where the tip will be in the next image (the last measurement plus the
commanded move). :func:`tip_window` sizes a window (image px, full-frame coordinates) that
holds everything :func:`pivotd.vision.locate` looks at on the full frame - the coarse tip
area, the searched outline's region of interest with its margin - for every tip position
within the prediction's uncertainty, and leaves the stem room to cross the window's edge on
the side the entry-side check expects. :func:`locate_in_window` runs the same pipeline on the
window's pixels (cut by the camera or in memory) and returns the result in full-frame
coordinates; it raises :class:`WindowMiss` when the result might differ from the full
frame's: the tip region reaches a cut edge of the window (a prediction off by more than the
window, a window cut by nothing but the frame edge is fine), or the circle found is not the
predicted tip (another dark object inside the window, a radius off the previous one). The
caller then processes the full frame (:func:`locate_with_fallback`).

The coarse grid (``decimation``) of the window is aligned with the frame's, so the window
sees the same coarse pixels. Cut from a whole frame in memory, the tool is searched with the
whole frame's coarse threshold (:func:`pivotd.vision.tiparea.coarse_threshold`, a 1/16 of the
frame): the coarse tip, the region of interest and everything in it are the frame's, and so
is the result (to the float rounding of OpenCV's vectorised blur, ~1e-8 px). A camera's
window alone has only its own histogram: its Otsu threshold differs a little, the coarse tip
and the region may move by a pixel, and the centre by ~1e-3 px - more where two methods' fit
values are that close and the winner changes (benchmarks/vision.py (i)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from pivotd.errors import DegenerateFit, VisionError
from pivotd.vision.config import VisionConfig
from pivotd.vision.locate import locate
from pivotd.vision.preprocess import to_grey
from pivotd.vision.projection import body_direction
from pivotd.vision.tiparea import OpenEdges, WindowMiss, coarse_threshold, roi_box, search_extent
from pivotd.vision.types import Circle, ViewMeasurement

__all__ = ["TipPrediction", "Window", "WindowMiss", "WindowedResult", "locate_in_window",
           "locate_with_fallback", "tip_window"]

#: a window covering more of the frame than this is not worth it: the full frame instead
MAX_WINDOW_FRACTION = 0.6
#: the coarse tip estimate's hint radius may exceed the circle's (a stem joins the tip area)
HINT_FACTOR = 1.25
#: the circle found in a window is the predicted tip when its radius is within this fraction
#: of the predicted radius (a sphere images as the same circle at every orientation)
RADIUS_TOLERANCE = 0.1


@dataclass(frozen=True)
class Window:
    """A rectangle of the frame: top-left pixel (``x0``, ``y0``) and size (px)."""

    x0: int
    y0: int
    width: int
    height: int

    @property
    def x1(self) -> int:
        return self.x0 + self.width

    @property
    def y1(self) -> int:
        return self.y0 + self.height

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    def crop(self, image: np.ndarray) -> np.ndarray:
        """The window's pixels of a full frame (a view, no copy)."""
        return image[self.y0:self.y1, self.x0:self.x1]

    def open_edges(self, frame_shape: tuple[int, int]) -> OpenEdges:
        """(left, top, right, bottom): True where the window cuts the frame."""
        h, w = frame_shape
        return (self.x0 > 0, self.y0 > 0, self.x1 < w, self.y1 < h)

    def is_full(self, frame_shape: tuple[int, int]) -> bool:
        return not any(self.open_edges(frame_shape))

    def as_dict(self) -> dict[str, int]:
        return {"x0": self.x0, "y0": self.y0, "width": self.width, "height": self.height}


@dataclass(frozen=True)
class TipPrediction:
    """Where the tip circle is expected in one view: its centre (image px, full frame), its
    radius (px) and the uncertainty of the centre (px: the window holds every centre within
    it)."""

    centre_px: tuple[float, float]
    radius_px: float
    uncertainty_px: float


def _aligned(lo: float, hi: float, step: int, size: int) -> tuple[int, int]:
    """[lo, hi) widened to multiples of ``step`` and clipped to [0, size)."""
    a = max(int(math.floor(lo / step)) * step, 0)
    b = min(int(math.ceil(hi / step)) * step, size)
    return a, b


def tip_window(prediction: TipPrediction, view: str, azimuth_deg: float, tilt_deg: float,
               frame_shape: tuple[int, int], config: VisionConfig | None = None,
               align: int = 16, stem_px: float = 0.0) -> Window | None:
    """The window (full-frame px) to locate the predicted tip in, or None when it would cover
    more than :data:`MAX_WINDOW_FRACTION` of the frame (or the prediction is unusable).
    ``stem_px``: how much farther (px) the window reaches along the body direction, past
    what the vision needs (a camera's window holding some stem beside a large ball, for the
    motion check's stem direction).

    Its edges are multiples of ``align`` px from the frame's top-left corner (the tool's entry
    side: from the right edge for ``entry_side: left``) - a multiple of the decimation, so the
    coarse grid is the frame's, and of the offset increments cameras have (16 px covers
    Basler and GenICam devices that need 2, 4, 8 or 16).
    """
    cfg = config or VisionConfig()
    h, w = frame_shape
    (cx, cy), r, u = prediction.centre_px, prediction.radius_px, prediction.uncertainty_px
    if not all(math.isfinite(v) for v in (cx, cy, r, u)) or r <= 0 or u < 0:
        return None
    f = cfg.decimation
    step = int(np.lcm(max(int(align), 1), f))
    flip = cfg.entry_side == "left"
    if flip:
        cx = w - 1 - cx
    try:
        bx, by = body_direction(view, azimuth_deg, tilt_deg, cfg.image_y_sign(view))
    except ValueError:
        return None
    hint = HINT_FACTOR * r
    if cfg.tip_radius_px is not None:
        hint = max(hint, cfg.tip_radius_px)
    along, across = search_extent(hint, cfg)
    tip = np.array([cx - r * bx, cy - r * by])
    x0, y0, x1, y1 = roi_box(tip, (bx, by), along + f, across + f, cfg.roi_margin_px + f,
                              None, None)
    # every centre within the uncertainty, the coarse tip point's error (a coarse pixel and
    # the blur), and the stem's way out past the region along the body direction
    pad = u + 3 * f + cfg.border_margin_px
    stem = 4 * f + max(float(stem_px), 0.0)
    x0, x1 = x0 - pad + min(bx, 0.0) * stem, x1 + pad + max(bx, 0.0) * stem
    y0, y1 = y0 - pad + min(by, 0.0) * stem, y1 + pad + max(by, 0.0) * stem
    ax0, ax1 = _aligned(x0, x1, step, w)
    ay0, ay1 = _aligned(y0, y1, step, h)
    if flip:
        ax0, ax1 = w - ax1, w - ax0
    if ax1 - ax0 < 32 or ay1 - ay0 < 32:
        return None
    window = Window(ax0, ay0, ax1 - ax0, ay1 - ay0)
    if window.width * window.height > MAX_WINDOW_FRACTION * w * h:
        return None
    return window


def _moved(m: ViewMeasurement, dx: float, dy: float,
           frame_shape: tuple[int, int]) -> ViewMeasurement:
    """``m`` (window px) in frame px."""
    shift = np.array([dx, dy])

    def point(p: tuple[float, float] | None) -> tuple[float, float] | None:
        return None if p is None else (p[0] + dx, p[1] + dy)

    def circle(c: Circle | None) -> Circle | None:
        return None if c is None else Circle(c.cx + dx, c.cy + dy, c.r)

    methods = {name: replace(r, circle=circle(r.circle), bottom_px=point(r.bottom_px),
                             selected_px=r.selected_px + shift if len(r.selected_px)
                             else r.selected_px)
               for name, r in m.methods.items()}
    centre = point(m.centre_px)
    bottom = point(m.bottom_px)
    assert centre is not None and bottom is not None
    return replace(m, centre_px=centre, bottom_px=bottom, methods=methods,
                   tip_points_px=m.tip_points_px + shift, image_shape=tuple(frame_shape))


def not_the_predicted_tip(m: ViewMeasurement, prediction: TipPrediction) -> str | None:
    """Why the circle found (frame px) cannot be the predicted tip, or None."""
    off = math.hypot(m.centre_px[0] - prediction.centre_px[0],
                     m.centre_px[1] - prediction.centre_px[1])
    if off > prediction.uncertainty_px + 2.0:
        return (f"centre {off:.1f} px from the prediction (uncertainty "
                f"{prediction.uncertainty_px:.1f} px)")
    if abs(m.radius_px / prediction.radius_px - 1.0) > RADIUS_TOLERANCE:
        return (f"radius {m.radius_px:.1f} px, {prediction.radius_px:.1f} px predicted "
                f"(> {100 * RADIUS_TOLERANCE:.0f} % off)")
    return None


def locate_in_window(image: np.ndarray, window: Window, frame_shape: tuple[int, int],
                     view: str, azimuth_deg: float, tilt_deg: float,
                     config: VisionConfig | None = None,
                     prediction: TipPrediction | None = None) -> ViewMeasurement:
    """Locate the tip in ``window`` of a frame of ``frame_shape`` (H, W); ``image`` is the
    window's pixels (as a camera delivers them) or the whole frame (cut here: then the
    tool is searched with the whole frame's coarse threshold, and the result is the frame's).
    The result is in frame px. Raises :class:`WindowMiss` when the frame's result could
    differ (see the module docstring) and the pipeline's own errors otherwise."""
    cfg = config or VisionConfig()
    threshold = None
    if image.shape[:2] == tuple(frame_shape) and window.shape != tuple(frame_shape):
        grey = to_grey(image)
        threshold = coarse_threshold(grey[:, ::-1] if cfg.entry_side == "left" else grey, cfg)
        image = window.crop(image)
    if image.shape[:2] != window.shape:
        raise VisionError(f"window image is {image.shape[1]} x {image.shape[0]} px, the "
                          f"window {window.width} x {window.height} px")
    m = locate(image, view, azimuth_deg, tilt_deg, cfg, window.open_edges(frame_shape),
               threshold)
    m = _moved(m, float(window.x0), float(window.y0), frame_shape)
    if prediction is not None:
        why = not_the_predicted_tip(m, prediction)
        if why is not None:
            raise WindowMiss(f"not the predicted tip: {why}")
    return m


def locate_window_only(image: np.ndarray, window: Window, frame_shape: tuple[int, int],
                       view: str, azimuth_deg: float, tilt_deg: float,
                       config: VisionConfig | None = None,
                       prediction: TipPrediction | None = None) -> WindowedResult:
    """:func:`locate_in_window` on a window a camera delivered (no full frame to fall back
    on): any refusal, the pipeline's errors there included, is a :class:`WindowMiss` (the
    caller grabs the whole frame)."""
    try:
        return WindowedResult(locate_in_window(image, window, frame_shape, view, azimuth_deg,
                                               tilt_deg, config, prediction), window)
    except WindowMiss:
        raise
    except (VisionError, DegenerateFit) as exc:
        raise WindowMiss(f"in the camera's window: {str(exc).splitlines()[0]}") from exc


@dataclass(frozen=True)
class WindowedResult:
    """One view's measurement and how it was got: ``window`` (None: the full frame was
    processed from the start), ``fallback`` (the window's result was refused: why; None when
    the window's result is the measurement or no window was used)."""

    measurement: ViewMeasurement
    window: Window | None
    fallback: str | None = None


def locate_with_fallback(frame: np.ndarray, window: Window | None, view: str,
                         azimuth_deg: float, tilt_deg: float,
                         config: VisionConfig | None = None,
                         prediction: TipPrediction | None = None) -> WindowedResult:
    """Locate in ``window`` of the full ``frame``; if the window's result is refused (a
    window miss, or any error of the pipeline there), the full frame (whose error, if any, is
    the answer)."""
    if window is None or window.is_full(frame.shape[:2]):
        return WindowedResult(locate(frame, view, azimuth_deg, tilt_deg, config), None)
    try:
        m = locate_in_window(frame, window, frame.shape[:2], view, azimuth_deg, tilt_deg,
                             config, prediction)
        return WindowedResult(m, window)
    except (VisionError, DegenerateFit) as exc:
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return WindowedResult(locate(frame, view, azimuth_deg, tilt_deg, config), window, why)

