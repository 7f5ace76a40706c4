"""Robot positioning error the encoders do not see: what makes a real cell worse than its
reported joints.

A real robot's pose error is mostly *not* in its encoders: backlash in the gears, compliance,
thermal growth of the structure. The simulated controller's own ``repeatability_*`` noise is
seen by its encoders (the reported joints are the true ones rounded to the encoder step), so a
solve from the reported joints sees the exact flange pose. This module adds the error the
controller does *not* report; the simulated cell (drivers/sim/world.py) renders the
tool at the joints this error gives, while the controller keeps reporting its encoders.

The error is expressed per joint (x, y, z mm; azimuth, tilt deg), on top of the controller's
true joints:

* ``unobserved_repeatability_mm`` / ``_deg``: every time an axis moves (its commanded goal
  changes; for the rotary axes by more than 0.01 deg, see MOVE_THRESHOLD), that axis gets a
  fresh N(0, sigma) positioning error. An axis that
  does not move keeps its error: a servo move of the linear axes does not change the rotary
  axes' error (as on a real robot, whose resting axes stay where they are).
* ``backlash_mm`` / ``_deg``: the full play of each axis: an axis that last moved in the +
  direction stops ``backlash / 2`` short (true = commanded - b/2), one that last moved in the
  - direction ``b/2`` short the other way. Before the first move of an axis: no offset.
* ``thermal_drift_um_per_min`` along ``thermal_drift_direction`` (base frame): the flange
  translates steadily with simulated time since the cell started (warming up), converted to
  linear-axis offsets through the true linear stage. The drift is applied in steps of
  ``DRIFT_STEP_MM`` (0.1 um) so a robot at rest shows the same image between steps (the
  renderer caches a frame per true pose).

The error of a move applies from the moment the move starts (the cameras of the simulated
cell only grab at rest). Draws are seeded (the scene's seed), so a run is reproducible.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pivotd.errors import ConfigError
from pivotd.joints import Joints
from pivotd.kinematics import RobotGeometry

LINEAR_AXES = 3
#: the drift is applied in steps of this length (mm): 0.1 um
DRIFT_STEP_MM = 1e-4
#: a goal change at most this large (x, y, z mm; azimuth, tilt deg) is not a move of that
#: axis: the daemon's servo moves re-command the rotary axes where the encoders say they are
#: (the controller's own observed noise, ~0.001 deg), which on a real robot does not re-seat
#: the gears; a servo correction of the linear axes (>= 0.5 um) is a move
MOVE_THRESHOLD = np.array([1e-7, 1e-7, 1e-7, 0.01, 0.01])


def _f(default: Any, doc: str, **meta: Any) -> Any:
    meta["doc"] = doc
    if isinstance(default, (list, tuple)):
        return field(default=default, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class UnobservedRobotError:
    """Scene keys ``robot.unobserved_*``, ``robot.backlash_*`` and ``robot.thermal_drift_*``:
    the simulated robot's positioning error its encoders do not report (module docstring).
    All zero by default (the encoders see everything, as before)."""

    unobserved_repeatability_mm: float = _f(
        0.0, "1-sigma per-move positioning error of x, y, z the encoders do not see (mm)",
        min=0.0, max=1.0)
    unobserved_repeatability_deg: float = _f(
        0.0, "1-sigma per-move positioning error of azimuth, tilt the encoders do not see "
        "(deg)", min=0.0, max=1.0)
    backlash_mm: float = _f(
        0.0, "full backlash of x, y, z: the true stop depends on the approach direction (mm)",
        min=0.0, max=1.0)
    backlash_deg: float = _f(
        0.0, "full backlash of azimuth, tilt (deg)", min=0.0, max=1.0)
    thermal_drift_um_per_min: float = _f(
        0.0, "steady thermal drift of the flange, simulated time (um per minute)",
        min=0.0, max=1000.0)
    thermal_drift_direction: tuple[float, float, float] = _f(
        (0.0, 0.0, 1.0), "direction of the thermal drift, base frame (normalised)",
        min=-1.0, max=1.0)

    def validate(self) -> None:
        if self.thermal_drift_um_per_min > 0 and not any(self.thermal_drift_direction):
            raise ConfigError("thermal_drift_direction: must not be (0, 0, 0) when "
                              "thermal_drift_um_per_min is set")

    @property
    def is_zero(self) -> bool:
        return not (self.unobserved_repeatability_mm or self.unobserved_repeatability_deg
                    or self.backlash_mm or self.backlash_deg or self.thermal_drift_um_per_min)

    @classmethod
    def from_section(cls, section: Any) -> UnobservedRobotError:
        """The error settings held by a scene's robot section (which subclasses this)."""
        names = [f for f in cls.__dataclass_fields__]
        return cls(**{n: getattr(section, n) for n in names if hasattr(section, n)})


class UnobservedErrorModel:
    """The state of the unobserved error of one simulated robot (module docstring).

    ``on_move(number, start, goal)`` is called by the controller when a move starts (start:
    its true joints, goal: the commanded target after rounding, (5,) arrays); an axis moves
    when its goal differs from its previous goal (the controller's own observed noise does not
    count as a move); :meth:`offset` gives the joint offset (5,) to add to the controller's
    true joints now. Thread-safe.
    """

    def __init__(self, settings: UnobservedRobotError, geometry: RobotGeometry,
                 clock_now: Any, seed: int | np.random.SeedSequence | None) -> None:
        self.settings = settings
        self._now = clock_now
        self._t0 = float(clock_now())
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        s = settings
        self._sigma = np.array([s.unobserved_repeatability_mm] * LINEAR_AXES
                               + [s.unobserved_repeatability_deg] * 2, dtype=float)
        self._half_backlash = 0.5 * np.array([s.backlash_mm] * LINEAR_AXES
                                             + [s.backlash_deg] * 2, dtype=float)
        self._random = np.zeros(5)
        self._direction = np.zeros(5)  # -1, 0, +1: how each axis last moved
        self._last_goal: np.ndarray | None = None
        direction = np.asarray(s.thermal_drift_direction, dtype=float)
        norm = float(np.linalg.norm(direction))
        self._drift_dir = direction / norm if norm > 0 else np.zeros(3)
        self._drift_rate_mm_s = s.thermal_drift_um_per_min * 1e-3 / 60.0
        # base displacement -> linear-axis offsets through the TRUE linear stage
        self._linear_inverse = np.linalg.inv(np.asarray(geometry.linear_matrix(), dtype=float))
        self.moves_seen = 0

    def on_move(self, number: int, start: np.ndarray, goal: np.ndarray) -> None:
        """A move starts: redraw the error of every axis that moves, note its direction."""
        goal = np.asarray(goal, dtype=float)
        with self._lock:
            previous = self._last_goal if self._last_goal is not None else np.asarray(start)
            delta = goal - previous
            # an axis that did not move keeps its previous goal as the reference
            self._last_goal = np.where(np.abs(delta) > MOVE_THRESHOLD, goal, previous)
            moved = np.abs(delta) > MOVE_THRESHOLD
            self.moves_seen += 1
            draw = self._rng.standard_normal(5) * self._sigma  # always draw: reproducible
            self._random = np.where(moved, draw, self._random)
            self._direction = np.where(moved, np.sign(delta), self._direction)

    def drift_mm(self) -> np.ndarray:
        """The thermal drift of the flange now, base frame (mm, (3,)), in DRIFT_STEP_MM steps."""
        if self._drift_rate_mm_s <= 0.0:
            return np.zeros(3)
        elapsed = max(float(self._now()) - self._t0, 0.0)
        length = math.floor(elapsed * self._drift_rate_mm_s / DRIFT_STEP_MM) * DRIFT_STEP_MM
        return self._drift_dir * length

    def offset(self) -> np.ndarray:
        """Joint offset (x, y, z mm; azimuth, tilt deg) of the true flange from the
        controller's true joints now."""
        with self._lock:
            out = self._random - self._direction * self._half_backlash
        out[:LINEAR_AXES] += self._linear_inverse @ self.drift_mm()
        return out

    def apply(self, joints: Joints) -> Joints:
        """``joints`` (the controller's true joints) plus the unobserved offset."""
        if self.settings.is_zero:
            return joints
        return Joints.from_array(joints.as_array() + self.offset())
