"""Where the tip will be in the next image pair: the window plan of a grab.

After every measured pair the tracker keeps the robot's joints and each view's tip circle.
Before the next grab it predicts each view's circle: the last centre plus the image shift of
the commanded pivot displacement (the pivot estimate's base position at the new joints minus
at the old ones, through the kinematics and the camera-to-robot mapping - the calibrated
transform when stored, the nominal geometry otherwise). Its uncertainty (px) bounds what the
prediction does not know:

* the TCP estimate's error e (mm) turned by the reorientation: |(R_new - R_old) e| <=
  ||R_new - R_old|| e (``tcp_uncertainty_mm`` until the job knows better);
* the mapping's scale and axis error on the commanded displacement (``mapping_error``);
* the robot's repeatability and the vision's own noise (``min_uncertainty_px``).

:func:`pivotd.vision.window.tip_window` turns each prediction into a window, or into None
(the full frame) when the window would hold most of the frame anyway. Frames: base mm,
flange mm, image px (full frame).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pivotd.joints import Joints
from pivotd.kinematics import RobotGeometry, forward
from pivotd.procedure.config import TipWindowSettings
from pivotd.vision import VisionConfig
from pivotd.vision.window import TipPrediction, Window, tip_window

#: the robot's repeatability and backlash the prediction cannot know (mm)
ROBOT_REPEATABILITY_MM = 0.005


@dataclass(frozen=True)
class WindowPlan:
    """Per view (x, y): the window to locate in (None: the full frame), the predicted tip
    (None: no prediction), the frame's shape (H, W px) and whether the image handed over is
    the window itself (the camera delivered it) rather than the whole frame."""

    windows: tuple[Window | None, Window | None]
    predictions: tuple[TipPrediction | None, TipPrediction | None]
    frame_shapes: tuple[tuple[int, int], tuple[int, int]] = ((0, 0), (0, 0))
    delivered: tuple[bool, bool] = (False, False)

    @property
    def any_window(self) -> bool:
        return any(w is not None for w in self.windows)


@dataclass
class WindowStats:
    """How a job's views were located: ``windowed`` (the window's result kept),
    ``fallbacks`` (a window's result refused, the full frame processed; ``reasons`` the first
    few why), ``full_frame`` (no window: no prediction yet or a window too large); and the
    pixels the cameras delivered (Mono8: bytes), against whole frames."""

    windowed: int = 0
    fallbacks: int = 0
    full_frame: int = 0
    camera_refusals: int = 0  # windows a camera refused (cut from whole frames instead)
    window_px: int = 0  # pixels of the windows located in (the full frame's for a fallback)
    frame_px: int = 0
    reasons: list[str] = field(default_factory=list)
    # what crossed the cameras' cables: the pixels of every frame grabbed (a camera's window
    # or the whole frame), and those of the whole frames the same grabs would have been
    delivered_px: int = 0
    whole_px: int = 0

    def grabbed(self, image_px: int, whole_px: int) -> None:
        """Count one grabbed frame of ``image_px`` pixels (a whole frame ``whole_px``)."""
        self.delivered_px += int(image_px)
        self.whole_px += int(whole_px)

    def record(self, outcomes: Sequence[Any], frame_shapes: Sequence[tuple[int, int]]) -> None:
        """Count one pair's :class:`pivotd.vision.window.WindowedResult` per view."""
        for outcome, shape in zip(outcomes, frame_shapes, strict=True):
            frame_px = int(shape[0]) * int(shape[1])
            self.frame_px += frame_px
            if outcome.window is None:
                self.full_frame += 1
                self.window_px += frame_px
            elif outcome.fallback is not None:
                self.fallbacks += 1
                self.window_px += frame_px + outcome.window.width * outcome.window.height
                if len(self.reasons) < 8:
                    self.reasons.append(outcome.fallback)
            else:
                self.windowed += 1
                self.window_px += outcome.window.width * outcome.window.height

    def as_dict(self) -> dict[str, Any]:
        return {"windowed": self.windowed, "fallbacks": self.fallbacks,
                "full_frame": self.full_frame, "camera_refusals": self.camera_refusals,
                "pixels_fraction": (round(self.window_px / self.frame_px, 4)
                                    if self.frame_px else None),
                "fallback_reasons": list(self.reasons),
                "delivered_mpx": round(self.delivered_px / 1e6, 3),
                "delivered_fraction": (round(self.delivered_px / self.whole_px, 4)
                                       if self.whole_px else None)}


@dataclass(frozen=True)
class _Seen:
    joints: Joints
    centres_px: tuple[tuple[float, float], tuple[float, float]]
    radii_px: tuple[float, float]
    frame_shapes: tuple[tuple[int, int], tuple[int, int]]


def _px_per_mm(mapping: Any) -> float:
    """The largest image px per base mm of the mapping (its linear part's pseudo-inverse)."""
    return float(np.linalg.norm(np.linalg.pinv(np.asarray(mapping.matrix)[:, :3]), 2))


class TipTracker:
    """Predicts each view's tip circle for the next grab (module docstring)."""

    def __init__(self, settings: TipWindowSettings, geometry: RobotGeometry,
                 vision: VisionConfig | None = None) -> None:
        self.settings = settings
        self.geometry = geometry
        self.vision = vision or VisionConfig()
        self.last: _Seen | None = None

    def reset(self) -> None:
        self.last = None

    def observe(self, joints: Joints | None, circles: Sequence[Any],
                frame_shapes: Sequence[tuple[int, int]]) -> None:
        """Remember a measured pair: the joints it was grabbed at and each view's circle (a
        ViewCircle: ``centre_px``, ``radius_px``); None joints forget (no prediction)."""
        if joints is None or any(c is None for c in circles):
            self.last = None
            return
        self.last = _Seen(joints, tuple((float(c.centre_px[0]), float(c.centre_px[1]))
                                        for c in circles),  # type: ignore[arg-type]
                          tuple(float(c.radius_px) for c in circles),  # type: ignore[arg-type]
                          tuple((int(s[0]), int(s[1])) for s in frame_shapes))  # type: ignore

    def predict(self, joints: Joints, tcp_mm: np.ndarray, tcp_uncertainty_mm: float,
                mapping: Any, y_scale: float = 1.0
                ) -> tuple[TipPrediction, TipPrediction] | None:
        """Each view's predicted circle at ``joints`` with the TCP estimate ``tcp_mm``
        (flange mm, good to ``tcp_uncertainty_mm``); None before the first observation."""
        last = self.last
        if last is None or not self.settings.enabled:
            return None
        tcp = np.asarray(tcp_mm, dtype=float)
        before, after = forward(last.joints, self.geometry), forward(joints, self.geometry)
        delta_mm = (after[:3, :3] @ tcp + after[:3, 3]) - (before[:3, :3] @ tcp + before[:3, 3])
        turn = float(np.linalg.norm(after[:3, :3] - before[:3, :3], 2))
        # camera coordinates (v_x, v_y * y_scale, z) px of the displacement (camera_points)
        cam = np.asarray(mapping.robot_to_camera_delta(delta_mm), dtype=float)
        shifts = ((cam[2], cam[0]), (cam[2] / y_scale, cam[1] / y_scale))
        s = self.settings
        error_mm = (turn * tcp_uncertainty_mm + s.mapping_error * float(np.linalg.norm(delta_mm))
                    + ROBOT_REPEATABILITY_MM)
        u_px = _px_per_mm(mapping) * error_mm * max(1.0, 1.0 / y_scale) + s.min_uncertainty_px
        out = []
        for (cx, cy), r, (du, dv) in zip(last.centres_px, last.radii_px, shifts, strict=True):
            out.append(TipPrediction((cx + float(du), cy + float(dv)), r, u_px))
        return out[0], out[1]

    def plan(self, joints: Joints, tcp_mm: np.ndarray, tcp_uncertainty_mm: float,
             mapping: Any, azimuth_deg: float, tilt_deg: float,
             y_scale: float = 1.0) -> WindowPlan | None:
        """The windows for a grab at ``joints`` (None: the full frames, no prediction)."""
        predictions = self.predict(joints, tcp_mm, tcp_uncertainty_mm, mapping, y_scale)
        if predictions is None or self.last is None:
            return None
        # a window the camera cuts is all the motion check sees: some stem past the ball (a
        # larger ball hides more of it)
        stem_radii = self.settings.camera_stem_radii if self.settings.on_camera else 0.0
        windows = tuple(
            tip_window(p, view, azimuth_deg, tilt_deg, shape, self.vision,
                       self.settings.align_px, stem_radii * p.radius_px)
            for p, view, shape in zip(predictions, "xy", self.last.frame_shapes, strict=True))
        return WindowPlan(windows, predictions, self.last.frame_shapes)  # type: ignore[arg-type]
