"""The safety checks of every move (pure): what :class:`pivotd.procedure.motion.MotionGuard`
asks before it sends anything. docs/safety.md lists them with their defaults.

Checks, in this order (each a :class:`pivotd.errors.SafetyError` subclass with its 5xx code):

===  ==========================  ======================================================
506  JobTimeout                  the job running longer than ``safety.job_timeout_s``
507  NonFiniteValue              a NaN/inf in the target or the start joints
501  JointLimitExceeded          a target axis outside the joint limits (config intersected
                                 with the controller's own)
502  TiltLimitExceeded           a target tilt above ``safety.max_tilt_deg`` (job moves)
503  StepLimitExceeded           a servo correction longer than ``safety.max_step_mm``
508  MoveTooLong                 longer than ``safety.max_move.<kind>`` (mm or deg)
504  DeviationLimitExceeded      the tool's nominal pivot at the target farther than
                                 ``safety.max_deviation_mm`` from the reference point
                                 (moves at the reference: reorient, servo, grid)
509  KeepInViolation             the tip (nominal TCP) leaving ``safety.keep_in`` anywhere
                                 on the joint-space path; from outside, a path that is not
                                 a way back (its distance to the keep-in growing anywhere,
                                 or not ending inside or closer)
510  KeepOutViolation            the flange or the tool segment touching a
                                 ``safety.keep_out`` box (grown by ``clearance_mm``)
505  ServoIterationsExceeded     more than ``safety.max_servo_iterations`` servo moves at
                                 one pose (checked by the job before the move)
===  ==========================  ======================================================

Every comparison is written ``not (value <= limit)`` so that NaN and +-inf fail it.

The path checks are made for every *candidate* tool of the tool table until the job has
confirmed the mounted tool (pivotd/procedure/tool_table.py, tool_check.py): a wrong tool
number cannot drive the real tip anywhere the guard did not check.

The deviation check uses the tool's *nominal* TCP, a fixed physical point on the tool: the
true tip is within a millimetre or so of it, so a ball about the reference point bounds where
the tip can go whatever the running TCP estimate says. The path checks use it for the same
reason.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from pivotd.errors import (
    DeviationLimitExceeded,
    JobTimeout,
    JointLimitExceeded,
    KeepInViolation,
    KeepOutViolation,
    MoveTooLong,
    NonFiniteValue,
    ServoIterationsExceeded,
    StepLimitExceeded,
    TiltLimitExceeded,
)
from pivotd.joints import AXIS_NAMES, Joints
from pivotd.kinematics import IDEAL_GEOMETRY, RobotGeometry, RobotLimits, pivot_position
from pivotd.procedure.config import (
    DEFAULT_FLOOR_BELOW_REFERENCE_MM,
    SafetyLimits,
    keep_in_about,
)
from pivotd.procedure.path import (
    MAX_SAMPLE_STEP_MM,
    PathSamples,
    distance_outside_box,
    distance_outside_sphere,
    first_true,
    sample_path,
    segments_hit_box,
)
from pivotd.procedure.tool_table import ToolGeometry, tool_table

log = logging.getLogger("pivotd.procedure")

#: a way back into the keep-in may not go farther out than its closest point so far by more
#: than this, and must end at least this much closer than it starts (mm; float noise of the
#: forward kinematics, far below the half-sample margin)
WAY_BACK_TOLERANCE_MM = 1e-6

MoveKind = Literal["approach", "reorient", "servo", "grid", "retreat", "manual"]
#: kinds that move the tool about the reference point: the deviation limit applies
AT_REFERENCE_KINDS = frozenset({"reorient", "servo", "grid"})
#: kinds a calibration job sends: the imaging tilt limit applies (manual: joint limits only)
JOB_KINDS = frozenset({"approach", "reorient", "servo", "grid", "retreat"})


@dataclass(frozen=True)
class MoveCheck:
    """What the guard computed for an accepted move (for logs and tests).

    step_mm: 3-D length of the linear part of the move (mm); rotation_deg: |d azimuth| +
    |d tilt| (deg); deviation_mm: distance of the nominal pivot at the target from the
    reference point (mm); samples: path samples checked; near_mm: closest approach of the tip
    to the reference point along the path (mm).
    """

    step_mm: float
    deviation_mm: float
    rotation_deg: float = 0.0
    samples: int = 0
    near_mm: float = math.inf


def finite_joints(joints: Joints, what: str) -> Joints:
    """``joints`` if every axis is finite, else NonFiniteValue naming the axes."""
    bad = [n for n, v in zip(AXIS_NAMES, joints.as_array(), strict=True) if not math.isfinite(v)]
    if bad:
        raise NonFiniteValue(f"{what}: {', '.join(f'{n}={getattr(joints, n)}' for n in bad)} "
                             "is not a finite number")
    return joints


def finite_vector(values: np.ndarray | tuple[float, ...] | list[float], what: str
                  ) -> np.ndarray:
    """``values`` as a float array if every element is finite, else NonFiniteValue."""
    arr = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise NonFiniteValue(f"{what}: {np.array2string(arr, precision=4)} holds a NaN or an "
                             "infinity")
    return arr


def intersect_limits(a: RobotLimits, b: RobotLimits | None) -> RobotLimits:
    """The tighter of two joint limit boxes per axis (``b`` None: ``a``)."""
    if b is None:
        return a
    lo = np.maximum(a.lower.as_array(), b.lower.as_array())
    hi = np.minimum(a.upper.as_array(), b.upper.as_array())
    if not np.all(lo <= hi):
        raise JointLimitExceeded("the configured joint limits and the controller's do not "
                                 "overlap on every axis")
    return RobotLimits(Joints.from_array(lo), Joints.from_array(hi))


class SafetyGuard:
    """Checks moves against the joint limits, the procedure's limits and the zones.

    reference_point_mm: the cell's reference point (base frame, mm); nominal_tcp_mm: the
    named tool's nominal TCP (flange frame, mm); clock: seconds, monotonic (injectable for
    tests). ``tools``: the tool table (:class:`ToolGeometry`; the named tool ``tool_id`` is
    added with ``nominal_tcp_mm`` and ``tip_radius_mm``). Until :meth:`confirm_tool`, every
    path is checked for every *candidate* tool of the table (module pivotd.procedure.
    tool_table); :meth:`rule_out` drops candidates the approach has seen are not mounted.
    ``joint_limits`` may be narrowed later to the controller's (:meth:`narrow_limits`).
    """

    def __init__(
        self,
        limits: SafetyLimits,
        joint_limits: RobotLimits,
        reference_point_mm: np.ndarray | tuple[float, float, float],
        nominal_tcp_mm: np.ndarray | tuple[float, float, float],
        geometry: RobotGeometry = IDEAL_GEOMETRY,
        clock: Callable[[], float] = time.monotonic,
        tools: Sequence[ToolGeometry] = (),
        tool_id: int = 0,
        tip_radius_mm: float | None = None,
    ) -> None:
        self.limits = limits
        self.joint_limits = joint_limits
        self.reference_point_mm = finite_vector(reference_point_mm, "reference point")
        self.nominal_tcp_mm = finite_vector(nominal_tcp_mm, "nominal TCP")
        self.geometry = geometry
        self.clock = clock
        self.started_at: float | None = None
        self.keep_in = limits.keep_in or keep_in_about(tuple(self.reference_point_mm))
        self.paths_checked = 0
        self.samples_checked = 0
        named_radius = tip_radius_mm
        if named_radius is None:
            named_radius = next((t.tip_radius_mm for t in tools if t.tool_id == tool_id), 0.0)
        self.tool_id = tool_id
        self.tools = tool_table(
            ToolGeometry(tool_id, tuple(float(v) for v in self.nominal_tcp_mm),  # type: ignore
                         float(named_radius)), tools)
        for tool in self.tools.values():
            finite_vector(tool.nominal_tcp_mm, f"tool {tool.tool_id}'s nominal TCP")
        self.candidates: tuple[int, ...] = tuple(self.tools)
        floor = limits.floor_z_mm
        if floor is None:
            floor = float(self.reference_point_mm[2]) - DEFAULT_FLOOR_BELOW_REFERENCE_MM
        self.floor_z_mm = float(floor)
        self._zones = [(b.name, np.asarray(b.min_mm, float), np.asarray(b.max_mm, float))
                       for b in limits.keep_out]

    # --- the mounted tool -------------------------------------------------------------------
    @property
    def confirmed(self) -> bool:
        """True once the candidates are the named tool alone."""
        return self.candidates == (self.tool_id,)

    def reset_tool(self) -> None:
        """Every tool of the table a candidate again (a job's start: a tool may have been
        changed since the last job)."""
        self.candidates = tuple(self.tools)

    def confirm_tool(self) -> None:
        """The named tool is mounted (seen): its geometry alone from now on."""
        self.candidates = (self.tool_id,)

    def rule_out(self, tool_ids: Sequence[int]) -> None:
        """Tools seen not to be mounted: no longer checked (never the named tool)."""
        self.candidates = tuple(k for k in self.candidates
                                if k == self.tool_id or k not in tool_ids)

    def _grow_for(self, tool: ToolGeometry) -> float:
        """How much the keep-outs and the floor grow for ``tool`` (mm): the clearance, half a
        sample step and the tool's tip radius (the segment test is of the tool's axis)."""
        return self.limits.clearance_mm + MAX_SAMPLE_STEP_MM / 2 + tool.tip_radius_mm

    def _check_floor(self, path: PathSamples, tool: ToolGeometry, who: str) -> None:
        """The cell floor, a keep-out below ``floor_z_mm`` (grown like the boxes), for the
        whole tool (its lowest point is the flange or the tip). A tool found in it (a long
        tool of the table not confirmed yet, low) may only come out: the same way-back rule
        as the keep-in's, on how deep the tool is in."""
        top = self.floor_z_mm + self._grow_for(tool)
        lowest = np.minimum(path.flange[:, 2], path.tip[:, 2])
        depth = np.where(np.isfinite(lowest), np.maximum(top - lowest, 0.0), np.inf)
        name = f"keep-out 'cell floor' (safety.floor_z_mm {self.floor_z_mm:g} mm, with " \
               f"{self.limits.clearance_mm:g} mm clearance)"
        start = float(depth[0])
        if start <= 0.0:
            i = first_true(~(depth <= 0.0))
            if i is not None:
                raise KeepOutViolation(
                    f"{who}: the tool would touch {name} {100 * path.s[i]:.0f} % along the "
                    f"path, its lowest point at z {float(lowest[i]):.2f} mm")
            return
        closest = np.minimum.accumulate(depth)
        i = first_true(~(depth <= closest + WAY_BACK_TOLERANCE_MM))
        end = float(depth[-1])
        if i is not None or not (end <= 0.0 or end < start - WAY_BACK_TOLERANCE_MM):
            raise KeepOutViolation(
                f"{who}: the tool starts {start:.2f} mm into {name} and would not come "
                "straight out of it: from there only a way up is allowed")

    def narrow_limits(self, controller_limits: RobotLimits | None) -> None:
        """Use the intersection of the configured and the controller's joint limits."""
        self.joint_limits = intersect_limits(self.joint_limits, controller_limits)

    def start(self) -> None:
        """Start the job clock (the timeout counts from here)."""
        self.started_at = self.clock()

    def elapsed_s(self) -> float:
        """Seconds since start() (0 before)."""
        return 0.0 if self.started_at is None else self.clock() - self.started_at

    def check_time(self) -> None:
        """JobTimeout if the job has run longer than its timeout."""
        elapsed = self.elapsed_s()
        if not elapsed <= self.limits.job_timeout_s:
            raise JobTimeout(
                f"job timeout: running {elapsed:.1f} s, longer than safety.job_timeout_s "
                f"{self.limits.job_timeout_s:g} s")

    def check_iterations(self, pose_index: int, servo_moves: int) -> None:
        """ServoIterationsExceeded if servo move number ``servo_moves`` (1-based) at pose
        ``pose_index`` (1-based) would exceed the limit; call before sending it."""
        if not servo_moves <= self.limits.max_servo_iterations:
            raise ServoIterationsExceeded(
                f"servo at pose {pose_index}: move {servo_moves} would exceed "
                f"safety.max_servo_iterations {self.limits.max_servo_iterations}")

    # --- the checks -------------------------------------------------------------------------
    def check_target(self, target: Joints, current: Joints | None, kind: MoveKind) -> MoveCheck:
        """Raise the first violated limit's error for a move from ``current`` to ``target``
        (``current`` None: only the end point is checked: a job never moves without knowing
        where it starts; see MotionGuard)."""
        lim = self.limits
        self.check_time()
        finite_joints(target, f"{kind} move target")
        if current is not None:
            finite_joints(current, f"{kind} move: the robot's reported joints")
        problems = self.joint_limits.violations(target)
        if problems:
            raise JointLimitExceeded(f"{kind} move refused, joint limit: " + "; ".join(problems))
        if kind in JOB_KINDS and not target.tilt <= lim.max_tilt_deg:
            raise TiltLimitExceeded(
                f"{kind} move refused: tilt {target.tilt:.3f} deg is above the imaging limit "
                f"safety.max_tilt_deg {lim.max_tilt_deg:g} deg")
        step = rotation = 0.0
        if current is not None:
            dq = target.as_array() - current.as_array()
            step = float(np.linalg.norm(self.geometry.linear_matrix() @ dq[:3]))
            rotation = float(abs(dq[3]) + abs(dq[4]))
        if kind == "servo" and not step <= lim.max_step_mm:
            raise StepLimitExceeded(
                f"servo move refused: correction step {step:.4f} mm is longer than "
                f"safety.max_step_mm {lim.max_step_mm:g} mm")
        longest = getattr(lim.max_move, kind)
        if not step <= longest.mm:
            raise MoveTooLong(f"{kind} move refused: {step:.3f} mm of linear travel is more "
                              f"than safety.max_move.{kind}.mm {longest.mm:g} mm")
        if not rotation <= longest.deg:
            raise MoveTooLong(f"{kind} move refused: {rotation:.3f} deg of rotation is more "
                              f"than safety.max_move.{kind}.deg {longest.deg:g} deg")
        tip = pivot_position(target, self.nominal_tcp_mm, self.geometry)
        deviation = float(np.linalg.norm(tip - self.reference_point_mm))
        if kind in AT_REFERENCE_KINDS and not deviation <= lim.max_deviation_mm:
            raise DeviationLimitExceeded(
                f"{kind} move refused: the nominal pivot would be {deviation:.4f} mm from the "
                f"reference point, more than safety.max_deviation_mm "
                f"{lim.max_deviation_mm:g} mm")
        samples, near = self.check_path(target, current if current is not None else target,
                                        kind)
        return MoveCheck(step, deviation, rotation, samples, near)

    @staticmethod
    def _check_way_back(outside: np.ndarray, tip: np.ndarray, s: np.ndarray, who: str
                        ) -> None:
        """KeepInViolation unless the path keeps to the keep-in rule (docs/safety.md).

        ``outside``: the tip's distance outside the (shrunk) keep-in at every sample (mm).
        A path that starts inside stays inside. A path that starts outside (power-on, moved
        by hand) is a way back: the distance never grows above the closest it has been so
        far (a running minimum: no creeping back out by a tolerance per sample), and the
        move ends inside or strictly closer than it started - a slide along the outside at
        a constant distance is not a way back."""
        start = float(outside[0])
        if start <= 0.0:
            i = first_true(~(outside <= 0.0))
            if i is not None:
                p = tip[i]
                raise KeepInViolation(
                    f"{who}: the tip would leave safety.keep_in at "
                    f"({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) mm, {100 * s[i]:.0f} % along the "
                    "path")
            return
        closest = np.minimum.accumulate(outside)
        i = first_true(~(outside <= closest + WAY_BACK_TOLERANCE_MM))
        if i is not None:
            p = tip[i]
            raise KeepInViolation(
                f"{who}: the tip starts {start:.2f} mm outside safety.keep_in "
                f"and would go farther from it ({float(outside[i]):.2f} mm, after "
                f"{float(closest[i]):.2f} mm) at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) mm, "
                f"{100 * s[i]:.0f} % along the path: from outside only a way back is allowed")
        end = float(outside[-1])
        if not (end <= 0.0 or end < start - WAY_BACK_TOLERANCE_MM):
            raise KeepInViolation(
                f"{who}: the tip starts {start:.2f} mm outside safety.keep_in "
                f"and would end {end:.2f} mm outside, not inside and not closer: from outside "
                "only a way back is allowed")

    def check_path(self, target: Joints, current: Joints, kind: str) -> tuple[int, float]:
        """Keep-in and keep-out along the joint-space line current -> target, for every
        candidate tool (the named one first); returns the number of samples and the named
        tool's tip's closest approach to the reference point (mm)."""
        near = math.inf
        samples = 0
        for tool_id in (self.tool_id, *(k for k in self.candidates if k != self.tool_id)):
            tool = self.tools[tool_id]
            who = f"{kind} move refused" if tool_id == self.tool_id else (
                f"{kind} move refused as if tool {tool_id} were mounted (the mounted tool is "
                "not confirmed yet)")
            try:
                path = sample_path(current, target, tool.tcp, self.geometry)
            except ValueError as exc:
                raise MoveTooLong(f"{kind} move refused: {exc}") from exc
            self.paths_checked += 1
            self.samples_checked += len(path.s)
            self._check_zones(path, tool, who)
            if tool_id == self.tool_id:
                samples = len(path.s)
                near = float(np.min(np.linalg.norm(path.tip - self.reference_point_mm,
                                                   axis=1)))
        return samples, near

    def _check_zones(self, path: PathSamples, tool: ToolGeometry, who: str) -> None:
        keep = self.keep_in
        margin = MAX_SAMPLE_STEP_MM / 2
        if keep.shape == "sphere":
            outside = distance_outside_sphere(path.tip, np.asarray(keep.centre_mm, float),
                                              keep.radius_mm - margin)
        else:
            outside = distance_outside_box(path.tip, np.asarray(keep.min_mm, float) + margin,
                                           np.asarray(keep.max_mm, float) - margin)
        self._check_way_back(outside, path.tip, path.s, who)
        self._check_floor(path, tool, who)
        grow = self._grow_for(tool)
        for name, lo, hi in ((n, a - grow, b + grow) for n, a, b in self._zones):
            hit = segments_hit_box(path.flange, path.tip, lo, hi)
            i = first_true(hit)
            if i is not None:
                p = path.flange[i]
                raise KeepOutViolation(
                    f"{who}: the tool would touch keep-out {name!r} (with "
                    f"{self.limits.clearance_mm:g} mm clearance) {100 * path.s[i]:.0f} % "
                    f"along the path, flange at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) mm")
