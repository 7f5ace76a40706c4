"""The image must follow the motion: checks of every grabbed pair against what the robot was
commanded to do, independent of the cameras' timestamps.

A camera can deliver a perfectly sharp frame of the wrong moment: a queued stream buffer, a
trigger fired before the axes moved, a frozen pipeline, a camera looking at a dummy image. The
timestamps cannot always tell (drivers/camera/base.py does what they can); the image can.
Per pose and view:

1. **Stem direction.** The tool's stem direction in the image (tip -> body, measured here from
   the silhouette: the principal axis of the dark region entering the frame) must match the
   direction predicted from the commanded azimuth and tilt
   (:func:`pivotd.vision.projection.projection_angle_deg`) within
   ``stem_tolerance_deg`` (default 10 deg: the measurement is good to 1.2 deg on every
   simulated tool of config/scenes/tip-shapes.yaml on 2448 x 2048, 2448 x 1024 and 1024 x 1024
   frames with the tip centred or off-centre, up to tilt 45 deg, camera misalignment included
   (benchmarks/stem.py); a real tool that is not quite a body of revolution, reflections and
   the robot's angular errors add to that; a frame from a pose 10 deg of projected angle away
   is refused, and the plan's reorientations change the projected angle by far more).
   The measurement needs ``min_stem_length_px`` of visible stem; a shorter one is not judged.
2. **Unchanged frame.** After a commanded reorientation of the tool axis of at least
   ``min_reorientation_deg`` (a spin about the tool's own axis, a change of azimuth at tilt
   0, is not one: a symmetric tool looks the same), a frame bit-identical or nearly
   identical to the previous pose's frame of the same camera is refused: nearly identical =
   fewer than
   ``unchanged_max_fraction`` of the pixels of the 8x area-downscaled frames differ by more
   than ``UNCHANGED_GREY`` DN (sensor noise averages out in the downscale; a tool rotated by a
   degree moves the silhouette's edge over thousands of such pixels). A camera's window of
   the tip (``tip_window.on_camera``) is compared as delivered and, where it and the
   previous frame cover the same region of the sensor, there in frame px (an old exposure
   read out through a moved window); the stem is measured in the window.
3. **Servo shift.** After a servo move commanding a correction ``c`` (base mm) the measured
   change of the residual ``m`` must agree in size
   (``|m - c| <= servo_rel_tolerance |c| + servo_abs_tolerance_mm``, the absolute part the
   robot's move-to-move scatter) and, for corrections larger than that scatter, in sign
   (``m . c > 0``); corrections below ``servo_min_correction_mm`` are not judged.

A violation waits ``retry_wait_s`` and grabs once more; if the new pair violates too, the job
fails with :class:`pivotd.errors.ImageDoesNotFollowRobot` (305) naming the pose and view, with
the predicted and seen stem angles and the figures in its ``details`` and the offending image
pair (the previous pose's frame and this one, per offending view) in its ``report_images``
(and in the job's report images).

The measurement functions (pivotd/procedure/stem.py) are pure (numpy arrays in, frozen
dataclasses / floats out).
Angles deg, image px (x right, y down), lengths mm.
"""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from pivotd.errors import ImageDoesNotFollowRobot, PivotdError, RobotDoesNotFollowCommand
from pivotd.procedure.motion_cause import (
    ROBOT,
    UNDECIDED,
    Cause,
    judge_servo,
    judge_stem,
    judge_unchanged,
)
from pivotd.procedure.stem import (
    StemMeasurement,
    angle_difference_deg,
    changed_fraction,
    measure_stem,
    predicted_stem_deg,
    reorientation_deg,
    unchanged_measure,
)

__all__ = [
    "MotionCheckConfig", "MotionChecker", "StemMeasurement", "Violation", "changed_fraction",
    "check_servo_shift", "grab_following", "measure_stem", "predicted_stem_deg",
]

log = logging.getLogger("pivotd.procedure.motion")

#: a coarse stem direction (StemMeasurement.refined False) is judged at this many times
#: ``stem_tolerance_deg``
COARSE_STEM_TOLERANCE_FACTOR = 2.0


def _f(default: Any, doc: str, **meta: Any) -> Any:
    meta["doc"] = doc
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class MotionCheckConfig:
    """``calibration.motion_check``: the image-follows-the-motion checks (module docstring)."""

    enabled: bool = _f(True, "check that every grabbed image follows the commanded motion")
    settle_s: float = _f(0.0, "extra wait after the robot reports in position before the "
                         "trigger (s); frames must be exposed after it", min=0.0, max=10.0)
    stem_tolerance_deg: float = _f(
        10.0, "largest difference between the predicted and seen stem direction (deg)",
        min=0.5, max=45.0)
    min_stem_length_px: float = _f(
        150.0, "shortest visible stem the direction is judged on (px, full frame)",
        min=10.0, max=10000.0)
    min_reorientation_deg: float = _f(
        1.0, "smallest commanded reorientation after which an unchanged frame is refused "
        "(deg)", min=0.01, max=90.0)
    unchanged_max_fraction: float = _f(
        0.0005, "a frame with fewer changed (downscaled) pixels than this fraction is "
        "unchanged", min=0.0, max=0.5)
    servo_rel_tolerance: float = _f(
        0.5, "servo check: relative tolerance on the measured vs commanded correction",
        min=0.01, max=1.0)
    # why 30 um: the robot's positioning error that its encoders do not see is drawn afresh
    # by every move, so the measured shift of a servo move differs from the commanded one by
    # the difference of two such errors: with 5 um per axis (a small 5-axis test robot,
    # config/scenes/realistic.yaml) 7 um per axis, 28 um at the 99.9 % point of its 3-D
    # length. 3 um refused fresh frames of that robot (benchmarks/uncertainty.py). A frame
    # that did not move at all is still caught for corrections above ~60 um; smaller ones are
    # left to the unchanged-frame and stem checks and the residual plausibility (406)
    servo_abs_tolerance_mm: float = _f(
        0.03, "servo check: absolute tolerance (mm): the robot's move-to-move scatter",
        min=0.0, max=1.0)
    servo_min_correction_mm: float = _f(
        0.005, "servo check: smaller commanded corrections are not judged (mm)",
        min=0.0, max=1.0)
    retry_wait_s: float = _f(0.5, "wait before the one retry of a violating grab (s)",
                             min=0.0, max=30.0)


# --- the checker a job holds ---------------------------------------------------------------
@dataclass(frozen=True)
class Violation:
    """Why a pair does not follow the motion: the check, the view and its figures."""

    check: str
    view: str
    message: str
    figures: dict[str, Any]


class MotionChecker:
    """Per job: the previous pose's frames and the checks of the module docstring."""

    def __init__(self, config: MotionCheckConfig, image_y_signs: tuple[int, int] = (1, 1),
                 entry_side: str = "right") -> None:
        self.config = config
        self.image_y_signs = {"x": int(image_y_signs[0]), "y": int(image_y_signs[1])}
        self.entry_side = entry_side
        self.previous: tuple[Any, Any] | None = None  # frames of the previous accepted pair
        self.before_previous: tuple[Any, Any] | None = None  # and the one before it
        self.previous_orientation: tuple[float, float] | None = None
        self.checks_run = 0
        # (pose number, report name) of the pose being grabbed (grab_following): a second
        # look at it is named as it is
        self.grabbing: tuple[int, str] | None = None

    def reset(self) -> None:
        self.previous = None
        self.previous_orientation = None
        self.grabbing = None

    def check_pair(self, frames: tuple[Any, Any], azimuth_deg: float,
                   tilt_deg: float) -> Violation | None:
        """Stem direction and unchanged-frame checks of a freshly grabbed pair (pure CPU;
        run it on the vision worker)."""
        cfg = self.config
        self.checks_run += 1
        turned = (0.0 if self.previous_orientation is None else
                  reorientation_deg(self.previous_orientation, (azimuth_deg, tilt_deg)))
        moved = turned >= cfg.min_reorientation_deg
        for view, frame, index in (("x", frames[0], 0), ("y", frames[1], 1)):
            image = np.asarray(frame.image)
            if moved and self.previous is not None:
                fraction, identical = _unchanged(self.previous[index], frame)
                if identical or fraction <= cfg.unchanged_max_fraction:
                    return Violation(
                        "unchanged_frame", view,
                        f"the {view}-image is "
                        f"{'bit-identical' if identical else 'nearly identical'} to the "
                        f"previous pose's after a {turned:.1f} deg reorientation "
                        f"({fraction:.2%} of the pixels changed)",
                        {"changed_fraction": round(fraction, 6), "bit_identical": identical,
                         "reorientation_deg":
                         round(turned, 3),
                         "unchanged_max_fraction": cfg.unchanged_max_fraction})
            stem = measure_stem(image)
            if stem is None or stem.length_px < cfg.min_stem_length_px:
                continue
            predicted = predicted_stem_deg(view, azimuth_deg, tilt_deg,
                                           self.image_y_signs[view], self.entry_side)
            diff = angle_difference_deg(stem.angle_deg, predicted)
            # a coarse direction (the frame clips the edges near the tip: ~15 deg) is
            # judged at twice the tolerance: a frame of another pose or scene is still
            # refused, a fresh one with the tip near the frame edge is not
            tolerance = cfg.stem_tolerance_deg * (1.0 if stem.refined
                                                  else COARSE_STEM_TOLERANCE_FACTOR)
            if abs(diff) > tolerance:
                return Violation(
                    "stem_direction", view,
                    f"the tool's stem in the {view}-image points at {stem.angle_deg:.1f} deg, "
                    f"the commanded orientation (azimuth {azimuth_deg:.1f}, tilt "
                    f"{tilt_deg:.1f} deg) predicts {predicted:.1f} deg (tolerance "
                    f"{tolerance:g} deg{'' if stem.refined else ', coarse direction'})",
                    {"predicted_stem_deg": round(predicted, 3),
                     "seen_stem_deg": round(stem.angle_deg, 3),
                     "difference_deg": round(diff, 3),
                     "stem_tolerance_deg": tolerance,
                     "stem_direction_refined": stem.refined})
        return None

    def stem_difference(self, frame: Any, view: str, azimuth_deg: float, tilt_deg: float
                        ) -> tuple[float | None, float]:
        """(seen minus predicted stem direction, deg, None when the stem is not measurable;
        the tolerance it is judged at) of one camera's frame."""
        cfg = self.config
        stem = measure_stem(np.asarray(frame.image))
        if stem is None or stem.length_px < cfg.min_stem_length_px:
            return None, cfg.stem_tolerance_deg
        predicted = predicted_stem_deg(view, azimuth_deg, tilt_deg, self.image_y_signs[view],
                                       self.entry_side)
        tolerance = cfg.stem_tolerance_deg * (1.0 if stem.refined
                                              else COARSE_STEM_TOLERANCE_FACTOR)
        return angle_difference_deg(stem.angle_deg, predicted), tolerance

    def judge_pair(self, violation: Violation, frames: tuple[Any, Any], azimuth_deg: float,
                   tilt_deg: float) -> Cause:
        """The likelier side of a stem or unchanged-frame violation of ``frames``
        (pivotd/procedure/motion_cause.py): both cameras' evidence."""
        if violation.check == "unchanged_frame" and self.previous is not None:
            unchanged = tuple(
                _unchanged(self.previous[i], frames[i])[0] <= self.config.unchanged_max_fraction
                for i in (0, 1))
            return judge_unchanged(unchanged)  # type: ignore[arg-type]
        x = self.stem_difference(frames[0], "x", azimuth_deg, tilt_deg)
        y = self.stem_difference(frames[1], "y", azimuth_deg, tilt_deg)
        previous: tuple[float | None, float | None] = (None, None)
        if self.previous_orientation is not None:
            previous = (self.stem_difference(frames[0], "x", *self.previous_orientation)[0],
                        self.stem_difference(frames[1], "y", *self.previous_orientation)[0])
        return judge_stem((x[0], y[0]), (x[1], y[1]), previous)

    def judge_servo_pair(self, violation: Violation, frames: tuple[Any, Any],
                         orientation_deg: tuple[float, float] | None,
                         z_views_mm: tuple[float, float] | None,
                         methods_changed: tuple[bool, bool] = (False, False)) -> Cause:
        """The likelier side of a servo-shift violation: ``frames`` the pair after the move,
        compared with the pair before it (the servo loop grabs through grab_following, which
        accepted the first pair after the move: the one before it is ``before_previous``)."""
        before = self.before_previous
        changed: list[bool | None] = [None, None]
        if before is not None:
            for i in (0, 1):
                changed[i] = _unchanged(before[i], frames[i])[0] \
                    > self.config.unchanged_max_fraction
        stems: list[bool | None] = [None, None]
        if orientation_deg is not None:
            for i, view in enumerate("xy"):
                diff, tolerance = self.stem_difference(frames[i], view, *orientation_deg)
                stems[i] = None if diff is None else abs(diff) <= tolerance
        f = violation.figures
        return judge_servo(f["commanded_mm"], f["measured_mm"], z_views_mm,
                           (stems[0], stems[1]), (changed[0], changed[1]), methods_changed)

    def accept(self, frames: tuple[Any, Any], azimuth_deg: float, tilt_deg: float) -> None:
        """Remember an accepted pair as the previous pose's."""
        self.before_previous = self.previous
        self.previous = frames
        self.previous_orientation = (float(azimuth_deg), float(tilt_deg))

    def check_servo(self, commanded_mm: np.ndarray, before_mm: np.ndarray,
                    after_mm: np.ndarray) -> Violation | None:
        """The residual's change after a servo move against the commanded correction."""
        cfg = self.config
        c = np.asarray(commanded_mm, float)
        m = np.asarray(after_mm, float) - np.asarray(before_mm, float)
        size = float(np.linalg.norm(c))
        if size < cfg.servo_min_correction_mm:
            return None
        error = float(np.linalg.norm(m - c))
        limit = cfg.servo_rel_tolerance * size + cfg.servo_abs_tolerance_mm
        # the sign is judged only where the correction stands out of the robot's scatter
        # (a wrong-signed shift of a larger correction is |m - c| > |c| > limit anyway)
        if error <= limit and (float(m @ c) > 0 or size <= cfg.servo_abs_tolerance_mm):
            return None
        return Violation(
            "servo_shift", "x+y",
            f"after a servo move of ({c[0] * 1000:.1f}, {c[1] * 1000:.1f}, {c[2] * 1000:.1f}) "
            f"um the images moved by ({m[0] * 1000:.1f}, {m[1] * 1000:.1f}, "
            f"{m[2] * 1000:.1f}) um (off by {error * 1000:.1f} um, limit {limit * 1000:.1f} um)",
            {"commanded_mm": [round(float(v), 6) for v in c],
             "measured_mm": [round(float(v), 6) for v in m],
             "error_mm": round(error, 6), "limit_mm": round(limit, 6)})


def _unchanged(before: Any, after: Any) -> tuple[float, bool]:
    """(changed fraction, bit-identical) of the frame ``after`` against ``before``, whole
    frames or cameras' windows (:func:`pivotd.procedure.stem.unchanged_measure`)."""
    return unchanged_measure(np.asarray(before.image), getattr(before, "window", None),
                             np.asarray(after.image), getattr(after, "window", None))


def _stem_picture(image: np.ndarray, label: str, predicted: float | None) -> np.ndarray:
    """A 4x downscaled BGR copy of ``image`` with the seen (green) and predicted (red) stem
    directions drawn from the silhouette's centroid."""
    small = cv2.resize(image, (max(image.shape[1] // 4, 1), max(image.shape[0] // 4, 1)),
                       interpolation=cv2.INTER_AREA)
    out = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
    stem = measure_stem(image)
    if stem is not None:
        c = np.array(stem.centroid_px) / 4
        length = max(out.shape[:2]) / 3
        for angle, colour in ((stem.angle_deg, (0, 200, 0)), (predicted, (0, 0, 255))):
            if angle is None:
                continue
            d = np.array([math.cos(math.radians(angle)), math.sin(math.radians(angle))])
            p0 = tuple(int(v) for v in c)
            p1 = tuple(int(v) for v in c + d * length)
            cv2.line(out, p0, p1, colour, 2, cv2.LINE_AA)
    from pivotd.procedure.overlay_text import put_text

    put_text(out, label, (8, 24), 0.6, (255, 128, 0))
    return out


def violation_images(violation: Violation, pose_name: str, previous: tuple[Any, Any] | None,
                     frames: tuple[Any, Any]) -> dict[str, np.ndarray]:
    """The offending image pair for the report: the previous pose's frame and this one, of
    the offending view (both views for a servo violation)."""
    views = ("x", "y") if violation.view not in ("x", "y") else (violation.view,)
    predicted = violation.figures.get("predicted_stem_deg")
    out: dict[str, np.ndarray] = {}
    for view in views:
        i = 0 if view == "x" else 1
        if previous is not None:
            out[f"motion_{pose_name}_{view}_previous"] = _stem_picture(
                np.asarray(previous[i].image), f"{pose_name} {view}: previous pose", None)
        out[f"motion_{pose_name}_{view}_current"] = _stem_picture(
            np.asarray(frames[i].image), f"{pose_name} {view}: this grab", predicted)
    return out


def _error(job: Any, violation: Violation, pose: int, pose_name: str,
           previous: tuple[Any, Any] | None, frames: tuple[Any, Any],
           cause: Cause | None = None) -> PivotdError:
    """The error of a violation that the retry confirmed: 210 when the robot is the likelier
    side (``cause``, pivotd/procedure/motion_cause.py), 305 otherwise, naming the side."""
    images = violation_images(violation, pose_name, previous, frames)
    job.report_images.update(images)
    details = {"pose": pose, "view": violation.view, "check": violation.check,
               "predicted_stem_deg": violation.figures.get("predicted_stem_deg"),
               "seen_stem_deg": violation.figures.get("seen_stem_deg"),
               "figures": violation.figures, "report_images": sorted(images)}
    cause = cause or Cause(UNDECIDED, "not judged")
    details.update(cause.as_record())
    if cause.side == ROBOT:
        exc: PivotdError = RobotDoesNotFollowCommand(
            f"{job.name}: the robot does not follow its command at pose {pose}: "
            f"{violation.message} (after one retry); likelier cause the robot: {cause.reason}",
            details=details)
    else:
        exc = ImageDoesNotFollowRobot(
            f"{job.name}: image does not follow the robot at pose {pose}, "
            f"{violation.view}-camera: {violation.message} (after one retry); likelier cause: "
            f"{cause.side}: {cause.reason}", details=details)
    exc.report_images = images  # type: ignore[attr-defined]
    return exc


# --- the hooks the jobs call -----------------------------------------------------------------
async def grab_following(job: Any, pose: int, azimuth_deg: float, tilt_deg: float,
                         pose_name: str | None = None, accept: bool = True
                         ) -> tuple[Any, Any]:
    """``job.grab_pair()`` checked against the commanded orientation (retry once, then 305).

    ``job``: a procedure job (pivotd/procedure/jobs/base.py) with ``motion`` (MotionChecker),
    ``grab_pair`` and ``report_images``. ``accept`` False: a second look at a pose whose
    first pair was accepted (whole frames after a camera's window missed): checked, and that
    first pair stays the one the next pose is compared with."""
    from pivotd.procedure.worker import run_in_vision_worker

    checker: MotionChecker = job.motion
    name = pose_name or f"pose{pose:02d}"
    checker.grabbing = (pose, name)
    frames = await job.grab_pair()
    if not checker.config.enabled:
        return frames
    violation = await run_in_vision_worker(checker.check_pair, frames, azimuth_deg, tilt_deg)
    if violation is not None:
        log.warning("%s: %s; grabbing again in %g s", job.name, violation.message,
                    checker.config.retry_wait_s)
        await asyncio.sleep(checker.config.retry_wait_s)
        frames = await job.grab_pair()
        violation = await run_in_vision_worker(checker.check_pair, frames, azimuth_deg,
                                               tilt_deg)
        if violation is not None:
            cause = await run_in_vision_worker(checker.judge_pair, violation, frames,
                                               azimuth_deg, tilt_deg)
            raise _error(job, violation, pose, name, checker.previous, frames, cause)
    if accept:
        checker.accept(frames, azimuth_deg, tilt_deg)
    return frames


async def check_servo_shift(job: Any, pose: int, iteration: int, commanded_mm: np.ndarray,
                            before_mm: np.ndarray, after_mm: np.ndarray,
                            frames: tuple[Any, Any], regrab: Any,
                            orientation_deg: tuple[float, float] | None = None,
                            z_views: Any = None) -> tuple[Any, Any] | None:
    """The servo check after a servo move; on a violation wait, call ``regrab()`` (an async
    callable returning a tuple whose first item is the frames and last the residual, mm)
    once and check again; 305 (a camera likelier or undecided) or 210 (the robot likelier)
    if it still fails. ``orientation_deg``: the commanded (azimuth, tilt) and ``z_views``: a
    callable of regrab()'s tuple giving ((z of the shift by the x-camera alone, by the
    y-camera alone) mm, (whether each camera's vision method changed)), the evidence of the
    judgment (pivotd/procedure/motion_cause.py). Returns regrab()'s tuple after a successful
    retry, None when the first check passed."""
    checker: MotionChecker = job.motion
    if not checker.config.enabled:
        return None
    violation = checker.check_servo(commanded_mm, before_mm, after_mm)
    if violation is None:
        return None
    log.warning("%s: pose %d servo %d: %s; grabbing again in %g s", job.name, pose, iteration,
                violation.message, checker.config.retry_wait_s)
    await asyncio.sleep(checker.config.retry_wait_s)
    again = await regrab()
    violation = checker.check_servo(commanded_mm, before_mm, again[-1])
    if violation is not None:
        from pivotd.procedure.worker import run_in_vision_worker

        z_mm, methods = z_views(again) if z_views is not None else (None, (False, False))
        cause = await run_in_vision_worker(checker.judge_servo_pair, violation, again[0],
                                           orientation_deg, z_mm, methods)
        raise _error(job, violation, pose, f"pose{pose:02d}_it{iteration}", (frames[0], frames[1]),
                     again[0], cause)
    return again
