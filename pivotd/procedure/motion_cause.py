"""Which side is wrong when the images disagree with the commanded motion: the robot or a
camera (pivotd/procedure/motion_check.py). Pure functions over the checks' figures; mm, deg.

A violation says only that image and command disagree. What each side can get wrong differs,
and the two cameras are independent witnesses of one tool:

* a camera fault is one camera's: a stale or frozen frame (unchanged after a move while the
  other camera's changed), a frame of another moment or scene (its stem direction off while
  the other camera's follows the command), its vision measuring a jump (the two cameras
  disagree on robot z, the one axis both see);
* a robot fault moves the one tool both cameras see: both frames are fresh and show the
  commanded orientation, both cameras agree on the shared z, yet the tool is not where the
  command put it (its unobserved positioning error far off its model, backlash, a lost
  step) - or both cameras see the tool at another orientation than commanded.

The judgment names the likelier side with its evidence; where the evidence does not decide
(both cameras unchanged: the robot did not move, or both deliver old frames), it says so.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

#: the two cameras' z shifts "agree" when they differ by at most this share of the servo
#: discrepancy |measured - commanded| (a camera that measured a jump carries all of it alone)
Z_AGREEMENT_FRACTION = 0.5
#: ... or by at most this (mm): the vision's noise on the z of one camera's shift (~1 um)
Z_AGREEMENT_MIN_MM = 0.005
#: a view's share of a servo correction (mm) below which an unchanged frame is not evidence
#: (a few um move an edge by about a pixel, which the 8x downscale may not show)
MIN_VISIBLE_MOVE_MM = 0.010

ROBOT = "robot"
UNDECIDED = "undecided"


@dataclass(frozen=True)
class Cause:
    """The likelier side of a violation: ``side`` robot, camera x, camera y or undecided;
    ``reason``: the evidence, one sentence."""

    side: str
    reason: str

    def as_record(self) -> dict[str, Any]:
        return {"likely_cause": self.side, "cause_reason": self.reason}


def judge_servo(commanded_mm: Any, measured_mm: Any, z_views_mm: tuple[float, float] | None,
                stems_follow: tuple[bool | None, bool | None],
                changed: tuple[bool | None, bool | None],
                methods_changed: tuple[bool, bool] = (False, False)) -> Cause:
    """A servo move's measured shift ``measured_mm`` disagrees with the commanded correction
    ``commanded_mm`` (base mm). ``z_views_mm``: the z of the measured shift as each camera
    alone sees it (x-camera, y-camera); ``stems_follow``: per camera whether the frame shows
    the commanded orientation (None: not judged); ``changed``: per camera whether its frame
    changed over the move (None: not known); ``methods_changed``: per camera whether the
    vision's selected method differs before and after (a jump of the measurement)."""
    c = np.asarray(commanded_mm, dtype=float)
    m = np.asarray(measured_mm, dtype=float)
    discrepancy = float(np.linalg.norm(m - c))
    # the x-camera sees base x and z, the y-camera base y and z
    visible = (float(np.hypot(c[0], c[2])), float(np.hypot(c[1], c[2])))
    for view, ch, seen in zip("xy", changed, visible, strict=True):
        if ch is False and seen >= MIN_VISIBLE_MOVE_MM:
            return Cause(f"camera {view}", f"the {view}-camera's frame did not change over a "
                         f"{seen * 1000:.1f} um move it sees while the other's did: a stale "
                         "or frozen camera")
    if z_views_mm is not None:
        zx, zy = (float(v) for v in z_views_mm)
        dz = abs(zx - zy)
        if dz > max(Z_AGREEMENT_FRACTION * discrepancy, Z_AGREEMENT_MIN_MM):
            view = "x" if abs(zx - c[2]) > abs(zy - c[2]) else "y"
            jump = " (its vision switched method)" if methods_changed["xy".index(view)] else ""
            return Cause(f"camera {view}", f"the cameras disagree on the z of the shift, the "
                         f"axis both see (x-camera {zx * 1000:.1f}, y-camera {zy * 1000:.1f} "
                         f"um, commanded {c[2] * 1000:.1f} um): the {view}-camera's "
                         f"measurement is the one off{jump}")
    if stems_follow == (True, True) and (z_views_mm is not None):
        return Cause(ROBOT, f"both cameras show the commanded orientation and agree on the "
                     f"shared z: the tool moved by ({m[0] * 1000:.1f}, {m[1] * 1000:.1f}, "
                     f"{m[2] * 1000:.1f}) um, not by the commanded ({c[0] * 1000:.1f}, "
                     f"{c[1] * 1000:.1f}, {c[2] * 1000:.1f}) um: the robot's positioning "
                     "(error beyond its model, backlash, a lost step) is the likelier cause")
    return Cause(UNDECIDED, "the evidence does not decide between the robot and a camera")


def judge_stem(differences_deg: tuple[float | None, float | None],
               tolerances_deg: tuple[float, float],
               previous_differences_deg: tuple[float | None, float | None] = (None, None)
               ) -> Cause:
    """A stem direction off the commanded orientation: ``differences_deg`` seen minus
    predicted per camera (None: not measurable), against each camera's tolerance;
    ``previous_differences_deg``: the same against the previous pose's orientation (both
    cameras showing that one: old frames, or a robot that did not move - undecided)."""
    off = [d is not None and abs(d) > t
           for d, t in zip(differences_deg, tolerances_deg, strict=True)]
    follows = [d is not None and abs(d) <= t
               for d, t in zip(differences_deg, tolerances_deg, strict=True)]
    old = [d is not None and abs(d) <= t
           for d, t in zip(previous_differences_deg, tolerances_deg, strict=True)]
    if off[0] and off[1] and old[0] and old[1]:
        return Cause(UNDECIDED, "both cameras show the previous pose's orientation: old frames "
                     "from both (a shared trigger or acquisition fault) or a robot that did "
                     "not move")
    if off[0] and off[1]:
        return Cause(ROBOT, "both cameras see the tool's stem off the commanded orientation "
                     f"(x {differences_deg[0]:+.1f}, y {differences_deg[1]:+.1f} deg) and off "
                     "the previous pose's: the tool is at another orientation, the robot's "
                     "rotary axes are the likelier cause")
    for i, view in enumerate("xy"):
        if off[i] and follows[1 - i]:
            return Cause(f"camera {view}", f"only the {view}-camera sees the stem off the "
                         f"commanded orientation ({differences_deg[i]:+.1f} deg) while the "
                         f"other follows it: the {view}-camera's frame is of another moment "
                         "or scene")
    return Cause(UNDECIDED, "only one camera could measure the stem direction")


def judge_unchanged(unchanged: tuple[bool, bool]) -> Cause:
    """Frames unchanged after a reorientation, per camera."""
    if unchanged[0] and unchanged[1]:
        return Cause(UNDECIDED, "both cameras' frames are unchanged: either the robot did not "
                     "move or both cameras deliver old frames")
    view = "x" if unchanged[0] else "y"
    return Cause(f"camera {view}", f"the {view}-camera's frame is unchanged while the other's "
                 "changed with the reorientation: a stale or frozen camera")
