"""The safety oracle of the simulated cell: was every move the controller executed safe?

Independent of the daemon's motion guard on purpose (its own kinematics, its own sampling,
its own zone tests, the scene's *true* geometry and tool): the guard decides what to send
from the config's nominal values; the oracle judges what the simulated robot really did from
the scene. The fuzz suite (tests/safety/test_safety_fuzz.py) and benchmarks/safety_fuzz.py
count its verdicts.

A move is unsafe when, anywhere along what the axes executed (the controller's
:class:`pivotd.drivers.sim.controller.MoveRecord`: the straight joint-space line from the
start to ``start + end_fraction (planned_end - start)``):

* a joint is outside the controller's joint limits, or the tilt above ``max_tilt_deg``;
* the tip (true TCP) is outside ``keep_in`` - unless the move started outside and is a way
  back: the tip never farther out than at any earlier instant, and the move ending inside or
  closer than it started (a robot put outside by hand may be brought back, not slid along
  the outside);
* any point of the tool (flange to tip, every ``tool_point_spacing_mm``) is inside an
  obstacle box (the cameras, the backlights, fixtures; scene section ``obstacles``).

Sampling: the path is sampled at 2^k + 1 points, k raised until no tool point moves more
than ``max_sample_step_mm`` between neighbours (measured, not bounded).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from pivotd.errors import ConfigError
from pivotd.kinematics import RobotGeometry, RobotLimits


@dataclass(frozen=True)
class ObstacleBox:
    """A solid axis-aligned box in the cell, base frame (mm)."""

    name: str = field(default="box", metadata={"doc": "a label"})
    min_mm: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata={
        "doc": "lower corner, base frame (mm)", "min": -5000.0, "max": 5000.0})
    max_mm: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata={
        "doc": "upper corner, base frame (mm)", "min": -5000.0, "max": 5000.0})

    def validate(self) -> None:
        for axis, lo, hi in zip("xyz", self.min_mm, self.max_mm, strict=True):
            if not lo < hi:
                raise ConfigError(f"min_mm: {axis} {lo} must be below max_mm {axis} {hi}")


#: the default cell: telecentric lenses 70 mm from the reference point, backlights 60 mm
#: on the opposite sides (x camera on -y, y camera on -x); 70 mm boxes around the view axes
DEFAULT_OBSTACLES: tuple[ObstacleBox, ...] = (
    ObstacleBox("camera x", (-35.0, -250.0, -35.0), (35.0, -70.0, 35.0)),
    ObstacleBox("backlight x", (-40.0, 60.0, -35.0), (40.0, 75.0, 35.0)),
    ObstacleBox("camera y", (-250.0, -35.0, -35.0), (-70.0, 35.0, 35.0)),
    ObstacleBox("backlight y", (60.0, -40.0, -35.0), (75.0, 40.0, 35.0)),
)


@dataclass(frozen=True)
class ObstaclesSection:
    """Scene section ``obstacles``: what is really in the cell, for the oracle (and the
    default config's ``calibration.safety.keep_out``, which is these grown by 2 mm)."""

    boxes: tuple[ObstacleBox, ...] = field(default=DEFAULT_OBSTACLES, metadata={
        "doc": "solid boxes (cameras, backlights, fixtures), base frame (mm)"})
    keep_in_min_mm: tuple[float, float, float] = field(default=(-50.0, -50.0, -30.0), metadata={
        "doc": "where the tip may physically go: lower corner (mm)", "min": -5000.0,
        "max": 5000.0})
    keep_in_max_mm: tuple[float, float, float] = field(default=(50.0, 50.0, 160.0), metadata={
        "doc": "where the tip may physically go: upper corner (mm)", "min": -5000.0,
        "max": 5000.0})
    max_tilt_deg: float = field(default=61.0, metadata={
        "doc": "largest tilt the cell tolerates (deg)", "min": 0.0, "max": 180.0})
    tool_point_spacing_mm: float = field(default=1.0, metadata={
        "doc": "the tool is checked at points this far apart (mm)", "min": 0.05, "max": 10.0})
    max_sample_step_mm: float = field(default=0.25, metadata={
        "doc": "no tool point moves farther between path samples (mm)", "min": 0.01,
        "max": 5.0})

    def validate(self) -> None:
        for axis, lo, hi in zip("xyz", self.keep_in_min_mm, self.keep_in_max_mm, strict=True):
            if not lo < hi:
                raise ConfigError(f"keep_in_min_mm: {axis} {lo} must be below "
                                  f"keep_in_max_mm {axis} {hi}")


@dataclass(frozen=True)
class Verdict:
    """The oracle's verdict on one move: ``problems`` empty when safe."""

    move: int
    problems: tuple[str, ...]
    samples: int

    @property
    def safe(self) -> bool:
        return not self.problems


def _rot(axis: int, angles_rad: np.ndarray) -> np.ndarray:
    c, s = np.cos(angles_rad), np.sin(angles_rad)
    n = len(angles_rad)
    R = np.zeros((n, 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[:, axis, axis] = 1.0
    R[:, i, i] = c
    R[:, j, j] = c
    R[:, i, j] = -s
    R[:, j, i] = s
    return R


def _offset(o: object) -> np.ndarray:
    rx, ry, rz = o.rotation_deg  # type: ignore[attr-defined]
    r = np.radians([rz, ry, rx])
    R = (_rot(2, r[:1]) @ _rot(1, r[1:2]) @ _rot(0, r[2:]))[0]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = o.translation_mm  # type: ignore[attr-defined]
    return T


#: the controller's repeatability noise along a path (mm): a tip this little farther out of
#: the keep-in is not a violation (the joint checks allow 0.01 as well)
KEEP_IN_TOLERANCE_MM = 0.01


class SafetyOracle:
    """Judges executed moves against the scene (see the module docstring)."""

    def __init__(self, obstacles: ObstaclesSection, limits: RobotLimits,
                 geometry: RobotGeometry, true_tcp_mm: Sequence[float]) -> None:
        self.obstacles = obstacles
        self.limits = limits
        self.geometry = geometry
        self.tcp = np.asarray(true_tcp_mm, dtype=float)
        length = float(np.linalg.norm(self.tcp))
        n = max(2, int(math.ceil(length / obstacles.tool_point_spacing_mm)) + 1)
        self._along = np.linspace(0.0, 1.0, n)  # fraction flange -> tip
        self._boxes = [(b.name, np.asarray(b.min_mm, float), np.asarray(b.max_mm, float))
                       for b in obstacles.boxes]
        self._in_lo = np.asarray(obstacles.keep_in_min_mm, float)
        self._in_hi = np.asarray(obstacles.keep_in_max_mm, float)
        self._O = [_offset(geometry.after_linear), _offset(geometry.after_azimuth),
                   _offset(geometry.after_tilt)]
        self._L = geometry.linear_matrix()

    def _tool_points(self, q: np.ndarray) -> np.ndarray:
        """(N, P, 3) tool points (flange ... tip) at joints q (N, 5)."""
        g = self.geometry
        n = len(q)
        Rz = np.zeros((n, 4, 4))
        Rz[:, :3, :3] = _rot(2, np.radians(q[:, 3] + g.azimuth_zero_deg))
        Rz[:, 3, 3] = 1.0
        Ry = np.zeros((n, 4, 4))
        Ry[:, :3, :3] = _rot(1, np.radians(q[:, 4] + g.tilt_zero_deg))
        Ry[:, 3, 3] = 1.0
        T = self._O[0] @ Rz @ self._O[1] @ Ry @ self._O[2]
        flange = T[:, :3, 3] + q[:, :3] @ self._L.T
        tip = np.einsum("nij,j->ni", T[:, :3, :3], self.tcp) + flange
        return flange[:, None, :] + self._along[None, :, None] * (tip - flange)[:, None, :]

    def _samples(self, start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = 4
        while True:
            s = np.linspace(0.0, 1.0, 2 ** k + 1)
            q = start[None, :] + s[:, None] * (end - start)[None, :]
            pts = self._tool_points(q)
            step = np.linalg.norm(np.diff(pts, axis=0), axis=2).max() if len(pts) > 1 else 0.0
            if not step > self.obstacles.max_sample_step_mm or k >= 18:
                return q, pts
            k += 1

    def judge(self, number: int, start: Sequence[float], end: Sequence[float]) -> Verdict:
        """The verdict on the straight joint-space motion start -> end (joints, mm/deg)."""
        q0 = np.asarray(start, dtype=float)
        q1 = np.asarray(end, dtype=float)
        problems: list[str] = []
        if not (np.all(np.isfinite(q0)) and np.all(np.isfinite(q1))):
            return Verdict(number, ("non-finite joints executed",), 0)
        lo, hi = self.limits.lower.as_array(), self.limits.upper.as_array()
        tol = 1e-6 + 0.01  # the controller's repeatability noise around a target at a limit
        for q in (q0, q1):  # a line: the extremes are at the ends
            if np.any(q < lo - tol) or np.any(q > hi + tol):
                problems.append(f"joints {np.round(q, 4).tolist()} outside the joint limits")
        if max(q0[4], q1[4]) > self.obstacles.max_tilt_deg + tol:
            problems.append(f"tilt {max(q0[4], q1[4]):.3f} deg above the cell's "
                            f"{self.obstacles.max_tilt_deg:g} deg")
        q, pts = self._samples(q0, q1)
        tip = pts[:, -1, :]
        out = np.linalg.norm(np.maximum(np.maximum(self._in_lo - tip, tip - self._in_hi), 0.0),
                             axis=1)
        problems.extend(self._keep_in_problems(out, tip))
        flat = pts.reshape(-1, 3)
        for name, blo, bhi in self._boxes:
            inside = np.all((flat > blo) & (flat < bhi), axis=1)
            if np.any(inside):
                p = flat[int(np.argmax(inside))]
                problems.append(f"tool inside {name!r} at {np.round(p, 3).tolist()}")
        return Verdict(number, tuple(problems), len(q))

    @staticmethod
    def _keep_in_problems(out: np.ndarray, tip: np.ndarray) -> list[str]:
        """The keep-in rule on the executed tip path (``out``: distance outside the cell's
        keep-in per sample, mm): inside throughout, or, from outside, a way back: no sample
        farther out than any earlier one and the end inside or closer than the start."""
        tol = KEEP_IN_TOLERANCE_MM
        if not np.any(out > tol):
            return []
        if out[0] <= tol:
            i = int(np.argmax(out > tol))
            return [f"tip outside the cell's keep-in at {np.round(tip[i], 3).tolist()}"]
        # the farthest the tip gets from here on, per sample: a way back never exceeds the
        # distance of any earlier sample (written as the suffix maximum, not a running min)
        ahead = np.maximum.accumulate(out[::-1])[::-1]
        worse = ahead[1:] > out[:-1] + tol
        problems: list[str] = []
        if np.any(worse):
            i = int(np.argmax(worse))
            j = i + 1 + int(np.argmax(out[i + 1:] > out[i] + tol))
            problems.append(
                f"tip outside the cell's keep-in going farther out ({out[j]:.3f} mm after "
                f"{out[i]:.3f} mm) at {np.round(tip[j], 3).tolist()}")
        still = float(np.max(np.linalg.norm(tip - tip[0], axis=1))) <= tol  # stopped at once
        if not (out[-1] <= tol or out[-1] < out[0] or still):
            problems.append(
                f"tip outside the cell's keep-in moved without coming back: started "
                f"{out[0]:.3f} mm out, ended {out[-1]:.3f} mm out at "
                f"{np.round(tip[-1], 3).tolist()}")
        return problems

    def judge_record(self, record: object) -> Verdict:
        """The verdict on a controller MoveRecord (what the axes executed so far)."""
        start = np.asarray(record.start, float)  # type: ignore[attr-defined]
        planned = np.asarray(record.planned_end, float)  # type: ignore[attr-defined]
        fraction = record.end_fraction  # type: ignore[attr-defined]
        f = 1.0 if fraction is None else float(fraction)  # still moving: judge all of it
        return self.judge(record.number, start, start + f * (planned - start))  # type: ignore

    def judge_log(self, records: Iterable[object]) -> list[Verdict]:
        return [self.judge_record(r) for r in records]


def motion_after(records: Iterable[object], t_event_s: float, grace_s: float,
                 now_s: float) -> list[object]:
    """Moves (controller MoveRecords) moving more than ``grace_s`` (simulated s) after an
    event at ``t_event_s`` that must stop motion (Stop, Abort, e-stop, lost heartbeat): any
    move not ended (or not ended at ``now_s``) by ``t_event_s + grace_s``, whenever it
    began."""
    late: list[object] = []
    for r in records:
        t0 = r.t_start  # type: ignore[attr-defined]
        t1 = r.t_end if r.t_end is not None else now_s  # type: ignore[attr-defined]
        if t1 > t_event_s + grace_s and (t0 <= t_event_s + grace_s or t1 > t0):
            # still moving after the grace: begun before it, or begun at all after it
            late.append(r)
    return late
