"""What a job does to see: grabbing's counters, the image pipeline on its worker (behind a
move, seeing while moving, or not), the tip window's plan and the measurement of a pair in
it (pivotd/procedure/tip_tracker.py), for :class:`pivotd.procedure.jobs.base.CalibrationJob`.

The mixin reads the job's ``cameras``, ``config``, ``measurer``, ``robot`` (the motion
guard), ``counters``, ``tracker``, ``window_stats``, ``motion`` (the motion checker) and the
overlap counters, all set by the job's constructor. Image px (full frame), joints as the
robot reports them.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import logging
import time
from collections.abc import Awaitable, Callable
from contextlib import suppress
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Any

import numpy as np

from pivotd.joints import Joints
from pivotd.procedure import motion_check
from pivotd.procedure.measure import PairShift, ViewCircle
from pivotd.procedure.tip_tracker import WindowPlan
from pivotd.procedure.worker import run_in_ahead_worker, run_in_vision_worker
from pivotd.protocols import Frame, WindowedCamera
from pivotd.vision.window import Window, WindowMiss

log = logging.getLogger("pivotd.procedure")


class WindowMissedBehindMove(Exception):  # noqa: N818 - a signal to the job, not an error
    """A camera's window missed the tip while the pair was measured behind a move: the
    whole frames must be grabbed where the pair was, so the job brings the robot back first
    (:meth:`MeasuringMixin.measure_whole_again`). ``frames``: the windowed pair."""

    def __init__(self, why: str, frames: tuple[Frame, Frame]) -> None:
        super().__init__(why)
        self.frames = frames


@dataclass
class _Counters:
    """image_pairs grabbed; wall-clock seconds: ``vision_s`` awaiting the image pipeline
    (waiting for computing), ``compute_s`` the pipeline's own run time on its worker,
    ``grab_s`` in grab_pair (frames, the settle wait included), ``settle_s`` of it waiting
    for the instant the frames must be exposed after."""

    image_pairs: int = 0
    vision_s: float = 0.0
    grab_s: float = 0.0
    settle_s: float = 0.0
    compute_s: float = 0.0
    #: poses measured so far (a failed job's record says how far it got)
    poses_done: int = 0

    def phases(self, elapsed_s: float, moving_s: float) -> dict[str, float]:
        """Where a job's time went (s): moving (the guarded moves, their checks included),
        settling, grabbing, computing (the image pipeline's run time), waiting (for the
        pipeline's results: computing not hidden behind a move) and other (the rest:
        planning, solving, reports), ``elapsed`` their wall-clock total."""
        known = moving_s + self.grab_s + self.vision_s
        return {"moving": round(moving_s, 4), "settling": round(self.settle_s, 4),
                "grabbing": round(self.grab_s - self.settle_s, 4),
                "computing": round(self.compute_s, 4), "waiting": round(self.vision_s, 4),
                "other": round(max(elapsed_s - known, 0.0), 4), "elapsed": round(elapsed_s, 4)}


#: True in a measurement running behind a move (CalibrationJob.behind_move): the time the
#: job waits for it is counted there, not in the measurement itself
_BEHIND_A_MOVE: ContextVar[bool] = ContextVar("pivotd_behind_a_move", default=False)


def _timed(fn: Callable[..., Any], counters: _Counters) -> Callable[..., Any]:
    """``fn`` adding its own run time to ``counters.compute_s`` (on the worker)."""
    def run(*args: Any) -> Any:
        started = time.perf_counter()
        try:
            return fn(*args)
        finally:
            counters.compute_s += time.perf_counter() - started
    return run


class MeasuringMixin:
    """The seeing half of a calibration job (module docstring)."""

    # the job's, set by its constructor
    cameras: Any
    config: Any
    measurer: Any
    robot: Any
    counters: Any
    tracker: Any
    window_stats: Any
    motion: Any  # the MotionChecker (pivotd/procedure/motion_check.py)
    name: str
    overlapped: int
    overlap_misses: int
    behind_moves: list[tuple[float, float, int]]
    _window_plan: WindowPlan | None

    async def grab_pair(self) -> tuple[Frame, Frame]:
        """The job's fresh pair: CalibrationJob (jobs/base.py), which mixes this class in,
        defines it; declared here for the methods below."""
        raise NotImplementedError("CalibrationJob.grab_pair overrides this")

    # --- vision, in a worker thread: the event loop (PLC server) must stay responsive --------
    async def _vision(self, fn: Callable[..., Any], frames: tuple[Frame, Frame],
                      azimuth: float, tilt: float) -> Any:
        started = time.perf_counter()
        # behind a move: on the second worker, the move's checks run on the first meanwhile
        run = run_in_ahead_worker if _BEHIND_A_MOVE.get() else run_in_vision_worker
        try:
            return await run(
                _timed(fn, self.counters), frames[0].image, frames[1].image, azimuth, tilt
            )
        finally:
            if not _BEHIND_A_MOVE.get():
                self.counters.vision_s += time.perf_counter() - started

    async def behind_move(self, measurement: Callable[[], Awaitable[Any]],
                          move: Callable[[], Awaitable[Joints]]) -> tuple[Any, Joints]:
        """Run ``measurement()`` (a pair's vision) while ``move()`` moves the robot on:
        (the measurement's result, the joints the move reached). The move is awaited first:
        a measurement that fails raises only once the robot stands at the new pose, so the
        job stops before its next move; a move that fails cancels the measurement. The time
        the job waits for the measurement after the move is its ``waiting``."""
        self.overlapped += 1
        moves_before = getattr(self.robot, "moves_sent", 0)
        began = time.perf_counter()
        finished: list[float] = []

        async def measure() -> Any:
            try:
                return await measurement()
            finally:
                finished.append(time.perf_counter())

        token = _BEHIND_A_MOVE.set(True)
        try:
            task = asyncio.ensure_future(measure())
        finally:
            _BEHIND_A_MOVE.reset(token)
        try:
            reached = await move()
        except BaseException:
            task.cancel()
            with suppress(BaseException):
                await task
            raise
        started = time.perf_counter()
        try:
            return await task, reached
        finally:
            waited = time.perf_counter() - started
            self.counters.vision_s += waited
            # (measurement s, s waited for it after the move, moves sent meanwhile): what a
            # cell with other move times would have waited (benchmarks/calibration.py)
            self.behind_moves.append((round((finished[0] if finished else started) - began, 5),
                                      round(waited, 5),
                                      getattr(self.robot, "moves_sent", 0) - moves_before))

    # --- the tip window -----------------------------------------------------------------------
    def expect_tip(self, joints: Joints, tcp_mm: np.ndarray, tcp_uncertainty_mm: float,
                   azimuth: float, tilt: float) -> None:
        """The next measurement locates each view in a window around the tip predicted at
        ``joints`` (the TCP estimate ``tcp_mm`` good to ``tcp_uncertainty_mm``), from the last
        measured pair; without a call the next measurement takes the full frames."""
        y_scale = getattr(self.mapping, "y_scale", None) or self.cell.y_scale
        self._window_plan = self.tracker.plan(joints, tcp_mm, tcp_uncertainty_mm,
                                              self.mapping, azimuth, tilt, y_scale)

    async def _set_camera_windows(self) -> None:
        """Ask each camera that can for the planned window (the whole frame without one);
        a refused window is cut from the whole frame in memory (counted)."""
        plan = self._window_plan
        for i, camera in enumerate(self.cameras):
            if not isinstance(camera, WindowedCamera):
                continue
            window = plan.windows[i] if plan is not None else None
            want = None if window is None else (window.x0, window.y0, window.width,
                                                 window.height)
            if want is None and getattr(camera, "window", None) is None:
                continue
            got = await camera.set_window(want)
            if want is not None and got is None:
                self.window_stats.camera_refusals += 1
                log.info("%s: camera %r refused the window %s: cut in memory", self.name,
                         camera.name, want)

    def _take_plan(self, frames: tuple[Frame, Frame]) -> WindowPlan | None:
        """The plan for ``frames``: each view's window as its camera delivered it (a camera
        may widen it), or as planned when the frame is whole."""
        plan, self._window_plan = self._window_plan, None
        if plan is None or not plan.any_window:
            return None
        delivered = tuple(f.window is not None for f in frames)
        if not any(delivered):
            return plan
        windows = tuple(Window(*f.window) if f.window is not None else w
                        for f, w in zip(frames, plan.windows, strict=True))
        return dataclasses.replace(plan, windows=windows, delivered=delivered)

    def _frame_shapes(self, frames: tuple[Frame, Frame],
                      plan: WindowPlan | None) -> tuple[tuple[int, int], ...]:
        return tuple(plan.frame_shapes[i] if plan is not None and f.window is not None
                     else np.asarray(f.image).shape[:2] for i, f in enumerate(frames))

    async def _whole_frames_again(self, frames: tuple[Frame, Frame], why: str,
                                  azimuth: float, tilt: float) -> tuple[Frame, Frame]:
        """A camera's window missed the tip: whole frames of the same pose (counted), checked
        by the motion check as the windows were (the commanded ``azimuth`` and ``tilt``,
        deg). Behind a move the robot has left the pose: WindowMissedBehindMove (the job
        brings it back, :meth:`measure_whole_again`)."""
        if _BEHIND_A_MOVE.get():
            raise WindowMissedBehindMove(why, frames)
        self.window_stats.fallbacks += sum(f.window is not None for f in frames)
        self.window_stats.full_frame += sum(f.window is None for f in frames)
        if len(self.window_stats.reasons) < 8:
            self.window_stats.reasons.append(why)
        log.info("%s: %s; grabbing whole frames", self.name, why)
        self._window_plan = None
        pose, name = self.motion.grabbing or (self.counters.poses_done + 1, None)
        return await motion_check.grab_following(self, pose, azimuth, tilt, name, accept=False)

    def _seen(self, frames: tuple[Frame, Frame], circles: tuple[Any, Any],
              outcomes: tuple[Any, Any] | None,
              shapes: tuple[tuple[int, int], ...] | None = None,
              joints: Joints | None = None) -> None:
        if shapes is None:
            shapes = tuple(np.asarray(f.image).shape[:2] for f in frames)
        if outcomes is None:
            self.window_stats.full_frame += 2
            self.window_stats.frame_px += sum(h * w for h, w in shapes)
            self.window_stats.window_px += sum(h * w for h, w in shapes)
        else:
            self.window_stats.record(outcomes, shapes)
        self.tracker.observe(joints, circles, shapes)

    async def take_reference(self, frames: tuple[Frame, Frame], azimuth: float, tilt: float,
                             joints: Joints | None = None) -> tuple[ViewCircle, ViewCircle]:
        """The reference pair's circles; ``joints``: where it was grabbed (default: the
        robot's last known joints, now)."""
        joints = joints if joints is not None else getattr(self.robot, "current", None)
        self._window_plan = None  # a reference is located on the full frames
        circles = await self._vision(self.measurer.set_reference, frames, azimuth, tilt)
        self._seen(frames, circles, None, joints=joints)
        return circles

    async def measure_shift(self, frames: tuple[Frame, Frame], azimuth: float, tilt: float,
                            joints: Joints | None = None) -> PairShift:
        """The pair's shift against the reference; ``joints``: where it was grabbed (default:
        the robot's last known joints, now; give them for a pair measured behind a move)."""
        shift, _ = await self._measure(frames, azimuth, tilt, "shift", joints)
        return shift

    async def measure_whole_again(self, miss: WindowMissedBehindMove, azimuth: float,
                                  tilt: float) -> tuple[PairShift, tuple[Frame, Frame]]:
        """(the shift, the whole frames it is of) after ``miss``, the robot back at the
        pose its windowed pair was grabbed at."""
        frames = await self._whole_frames_again(miss.frames, str(miss), azimuth, tilt)
        return await self._measure(frames, azimuth, tilt, "shift")

    async def locate_pair(self, frames: tuple[Frame, Frame], azimuth: float, tilt: float,
                          joints: Joints | None = None) -> tuple[ViewCircle, ViewCircle]:
        circles, _ = await self._measure(frames, azimuth, tilt, "locate", joints)
        return circles

    async def _measure(self, frames: tuple[Frame, Frame], azimuth: float, tilt: float,
                       kind: str, joints: Joints | None = None
                       ) -> tuple[Any, tuple[Frame, Frame]]:
        """The shift (``kind`` "shift") or the circles ("locate") of ``frames``, in the tip
        windows when planned; (result, the frames it is of: whole frames grabbed again when a
        camera's window missed)."""
        joints = joints if joints is not None else getattr(self.robot, "current", None)
        plan = self._take_plan(frames)
        windowed = getattr(self.measurer, "shift_in_windows" if kind == "shift"
                           else "locate_in_windows", None)
        shapes = self._frame_shapes(frames, plan)
        outcomes = None
        if plan is not None and windowed is not None:
            try:
                result, outcomes = await self._vision(functools.partial(windowed, plan=plan),
                                                      frames, azimuth, tilt)
            except WindowMiss as exc:  # only a camera's window: no whole frame to fall back on
                frames = await self._whole_frames_again(frames, str(exc), azimuth, tilt)
                return await self._measure(frames, azimuth, tilt, kind, joints)
        elif any(f.window is not None for f in frames):
            frames = await self._whole_frames_again(frames, "a window without a plan",
                                                    azimuth, tilt)
            return await self._measure(frames, azimuth, tilt, kind, joints)
        else:
            fn = self.measurer.shift if kind == "shift" else self.measurer.locate
            result = await self._vision(fn, frames, azimuth, tilt)
        circles = (result.x.circle, result.y.circle) if kind == "shift" else result
        self._seen(frames, circles, outcomes, shapes, joints)
        return result, frames

    def _whole_image(self, frame: Frame, view: str) -> np.ndarray:
        """The frame's image in frame px: a camera's window pasted into a blank (white)
        frame, so that the circles (frame px) land on it."""
        if frame.window is None or self.tracker.last is None:
            return np.asarray(frame.image)
        x0, y0, w, h = frame.window
        whole = np.full(self.tracker.last.frame_shapes["xy".index(view)], 255, np.uint8)
        whole[y0:y0 + h, x0:x0 + w] = frame.image
        return whole
