"""The PairMeasurer over the real image pipeline (:mod:`pivotd.vision`).

The reference pair is located once and turned into reusable :class:`pivotd.vision.Reference`
objects (with their fit targets); each later pair is located view by view (the two views in
parallel threads: OpenCV and numpy release the GIL) and differenced against them
(thesis Program 5). The vision reports reference - current; the procedure works with
current - reference (the pivot's displacement), so the shifts are negated here.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Literal

import numpy as np

from pivotd.errors import VisionError
from pivotd.procedure.measure import MethodDetail, PairShift, ViewCircle, ViewShift
from pivotd.threads import name_os_thread
from pivotd.vision import (
    Reference,
    ViewDifference,
    ViewMeasurement,
    VisionConfig,
    difference,
    locate,
    reference_from_measurement,
)
from pivotd.vision.window import WindowedResult, locate_window_only, locate_with_fallback


def _detail(m: ViewMeasurement) -> dict[str, MethodDetail]:
    """Every method's circle, bottom and selected points (for the report overlay)."""
    out = {}
    for name, r in m.methods.items():
        c = r.circle
        out[name] = MethodDetail(
            None if c is None else (float(c.cx), float(c.cy), float(c.r)),
            None if r.bottom_px is None else (float(r.bottom_px[0]), float(r.bottom_px[1])),
            r.selected_px)
    return out


def _circle(m: ViewMeasurement, winner: str | None = None,
            fits: dict[str, float] | None = None) -> ViewCircle:
    """The ViewCircle of ``winner``'s circle (default: the located winner) with ``fits``
    (default: every method's own fit value)."""
    if fits is None:
        fits = {name: (float(r.score) if r.circle is not None else math.nan)
                for name, r in m.methods.items()}
    won = m.methods.get(winner or m.method)
    if won is None or won.circle is None or won.bottom_px is None:
        won = m.methods[m.method]
    assert won.circle is not None and won.bottom_px is not None
    stem = m.stem_axis
    nan = math.nan
    return ViewCircle((float(won.circle.cx), float(won.circle.cy)),
                      (float(won.bottom_px[0]), float(won.bottom_px[1])), float(won.circle.r),
                      won.name, fits, m.tip_points_px, _detail(m), m.arcs_deg,
                      radius_sigma_px=float(m.radius_sigma_px),
                      tip_inset_px=float(m.tip_inset_px),
                      stem_angle_deg=nan if stem is None else float(stem.angle_deg),
                      stem_angle_sigma_deg=nan if stem is None else float(stem.angle_sigma_deg),
                      stem_offset_px=nan if stem is None else float(stem.offset_px),
                      stem_offset_sigma_px=nan if stem is None else float(stem.offset_sigma_px))


def _view_shift(d: ViewDifference) -> ViewShift:
    methods = {name: (float(s.fit) if s.shift_px is not None else math.nan)
               for name, s in d.methods.items()}
    return ViewShift((-float(d.shift_px[0]), -float(d.shift_px[1])), d.method, float(d.fit),
                     methods, _circle(d.current, d.method, methods))


#: the daemon's view worker processes (pivotd.processes.WorkerProcesses, set by the service
#: when ``worker_processes`` is on): every VisionMeasurer without its own locates there
_view_workers: Any = None


def set_view_workers(workers: Any) -> None:
    """Locate every view in ``workers`` (a WorkerProcesses; None: in threads, the default)."""
    global _view_workers
    _view_workers = workers


class VisionMeasurer:
    """PairMeasurer on pivotd.vision with ``config`` (VisionConfig; None = defaults) and the
    difference ``mode`` ("bottom" or "centre")."""

    def __init__(self, config: VisionConfig | None = None,
                 mode: Literal["bottom", "centre"] = "bottom", workers: Any = None) -> None:
        """``workers``: a pivotd.processes.WorkerProcesses to locate the views in (default:
        the daemon's, set_view_workers; else two threads of this process)."""
        self.config = config or VisionConfig()
        self.workers = workers
        self.mode = mode
        self.references: tuple[Reference, Reference] | None = None
        self.reference_angles = (0.0, 0.0)
        self._pool: ThreadPoolExecutor | None = None

    def _locate_pair(self, x_image: np.ndarray, y_image: np.ndarray, azimuth_deg: float,
                     tilt_deg: float) -> tuple[ViewMeasurement, ViewMeasurement]:
        return self._run_pair(locate, ((x_image, "x", azimuth_deg, tilt_deg, self.config),
                                       (y_image, "y", azimuth_deg, tilt_deg, self.config)))

    def _locate_windowed(self, x_image: np.ndarray, y_image: np.ndarray, azimuth_deg: float,
                         tilt_deg: float, plan: Any
                         ) -> tuple[WindowedResult, WindowedResult]:
        """Each view in its window of ``plan`` (a pivotd.procedure.tip_tracker.WindowPlan),
        the full frame where the window's result is refused; a view whose image is the
        window itself (``plan.delivered``: the camera cut it) raises WindowMiss instead."""
        jobs = []
        for image, window, prediction, view, shape, delivered in zip(
                (x_image, y_image), plan.windows, plan.predictions, "xy", plan.frame_shapes,
                plan.delivered, strict=True):
            if delivered:
                jobs.append((image, window, shape, view, azimuth_deg, tilt_deg, self.config,
                             prediction))
            else:
                jobs.append((image, window, view, azimuth_deg, tilt_deg, self.config,
                             prediction))
        if plan.delivered[0] == plan.delivered[1]:
            fn = locate_window_only if plan.delivered[0] else locate_with_fallback
            return self._run_pair(fn, (tuple(jobs[0]), tuple(jobs[1])))
        x = (locate_window_only if plan.delivered[0] else locate_with_fallback)(*jobs[0])
        y = (locate_window_only if plan.delivered[1] else locate_with_fallback)(*jobs[1])
        return x, y

    def _run_pair(self, fn: Any, args: tuple[tuple[Any, ...], tuple[Any, ...]]) -> Any:
        workers = self.workers or _view_workers
        if workers is not None and not workers.closed:
            # locate is a pure function of the frame: in the worker processes it takes CPU
            # but not the interpreter the daemon's event loop answers the PLC with. A
            # process that dies raises WorkerProcessDied: an internal error (code 1) of the
            # job, not a measurement of the tip
            fx = workers.submit(fn, *args[0])
            fy = workers.submit(fn, *args[1])
            return workers.result(fx), workers.result(fy)
        if self._pool is None:  # created on first use, again after close()
            self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="pivotd-view",
                                            initializer=name_os_thread)
        fx = self._pool.submit(fn, *args[0])
        fy = self._pool.submit(fn, *args[1])
        return fx.result(), fy.result()

    def set_reference(self, x_image: np.ndarray, y_image: np.ndarray, azimuth_deg: float,
                      tilt_deg: float) -> tuple[ViewCircle, ViewCircle]:
        mx, my = self._locate_pair(x_image, y_image, azimuth_deg, tilt_deg)
        self.references = (reference_from_measurement(mx, self.config),
                           reference_from_measurement(my, self.config))
        self.reference_angles = (float(azimuth_deg), float(tilt_deg))
        return _circle(mx), _circle(my)

    def shift(self, x_image: np.ndarray, y_image: np.ndarray, azimuth_deg: float,
              tilt_deg: float) -> PairShift:
        if self.references is None:
            raise VisionError("no reference pair taken before a difference")
        mx, my = self._locate_pair(x_image, y_image, azimuth_deg, tilt_deg)
        return self._shift(mx, my, azimuth_deg, tilt_deg)

    def shift_in_windows(self, x_image: np.ndarray, y_image: np.ndarray, azimuth_deg: float,
                         tilt_deg: float, plan: Any
                         ) -> tuple[PairShift, tuple[WindowedResult, WindowedResult]]:
        """:meth:`shift` with each view located in its window of ``plan`` (a WindowPlan;
        the full frame where the window's result is refused), and how each view was got."""
        if self.references is None:
            raise VisionError("no reference pair taken before a difference")
        rx, ry = self._locate_windowed(x_image, y_image, azimuth_deg, tilt_deg, plan)
        return self._shift(rx.measurement, ry.measurement, azimuth_deg, tilt_deg), (rx, ry)

    def locate_in_windows(self, x_image: np.ndarray, y_image: np.ndarray, azimuth_deg: float,
                          tilt_deg: float, plan: Any
                          ) -> tuple[tuple[ViewCircle, ViewCircle],
                                     tuple[WindowedResult, WindowedResult]]:
        """:meth:`locate` with each view in its window of ``plan`` (see
        :meth:`shift_in_windows`)."""
        rx, ry = self._locate_windowed(x_image, y_image, azimuth_deg, tilt_deg, plan)
        return (_circle(rx.measurement), _circle(ry.measurement)), (rx, ry)

    def _shift(self, mx: ViewMeasurement, my: ViewMeasurement, azimuth_deg: float,
               tilt_deg: float) -> PairShift:
        assert self.references is not None
        ref_az, ref_tilt = self.reference_angles
        d = difference(self.references, (mx, my), azimuth_deg, tilt_deg, ref_az, ref_tilt,
                       self.config, self.mode)
        return PairShift(_view_shift(d.x), _view_shift(d.y), 1.0 if d.z_view == "x" else 0.0)

    def locate(self, x_image: np.ndarray, y_image: np.ndarray, azimuth_deg: float,
               tilt_deg: float) -> tuple[ViewCircle, ViewCircle]:
        mx, my = self._locate_pair(x_image, y_image, azimuth_deg, tilt_deg)
        return _circle(mx), _circle(my)

    def close(self) -> None:
        """Release the worker threads (a later call creates them again)."""
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=False)
