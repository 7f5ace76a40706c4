"""Job 1, the pivot calibration: the thesis procedure (7.2, Fig. 11) with residual correction
and an early TCP re-estimate; ``ProcedureConfig.thesis_baseline()`` gives the plain thesis
procedure with the same code.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pivotd.calibration.budget import TypeBInputs
from pivotd.calibration.planner import plan_orientations
from pivotd.calibration.plausibility import check_solution
from pivotd.calibration.tcp import TcpOptions, TcpSolution, solve_tcp
from pivotd.calibration.uncertainty import TcpUncertainty, estimate_with_uncertainty
from pivotd.errors import DegenerateFit
from pivotd.joints import Joints
from pivotd.kinematics import (
    RobotGeometry,
    forward,
    pivot_position,
)
from pivotd.procedure import motion_check
from pivotd.procedure.base import JobResult
from pivotd.procedure.config import ProcedureConfig
from pivotd.procedure.health import health_views, measure_health, verdict_for
from pivotd.procedure.jobs.base import (
    CalibrationJob,
    _vec,
)
from pivotd.procedure.jobs.measuring import WindowMissedBehindMove
from pivotd.procedure.measure import PairShift, ViewCircle, finite_or_none
from pivotd.procedure.worker import run_in_vision_worker

log = logging.getLogger("pivotd.procedure")


@functools.lru_cache(maxsize=8)
def _planned_orientations(k: int, azimuth_range_deg: tuple[float, float],
                          tilt_range_deg: tuple[float, float], max_tilt_deg: float,
                          reference_azimuth_deg: float, geometry: RobotGeometry
                          ) -> tuple[tuple[float, float], ...]:
    """plan_orientations for a pivot calibration, cached: it depends on the config only."""
    return plan_orientations(k, azimuth_range_deg, tilt_limits_deg=tilt_range_deg,
                             imaging_tilt_max_deg=max_tilt_deg,
                             reference=(reference_azimuth_deg, 0.0), geometry=geometry)


def pivot_plan(config: ProcedureConfig, geometry: RobotGeometry
               ) -> tuple[tuple[float, float], ...]:
    """The (azimuth, tilt) orientations (deg) of a pivot calibration with ``config`` in a cell
    of ``geometry``: the reference first; cached per configuration (CPU heavy: call it off
    the event loop)."""
    return _planned_orientations(
        config.poses, tuple(float(v) for v in config.planner.azimuth_range_deg),
        tuple(float(v) for v in config.planner.tilt_range_deg),
        float(config.safety.max_tilt_deg), float(config.planner.reference_azimuth_deg),
        geometry)


@dataclass
class _PoseRecord:
    index: int
    azimuth_deg: float
    tilt_deg: float
    joints: Joints
    pose: np.ndarray
    residual_mm: np.ndarray
    servo_moves: int
    image_pairs: int
    shift: PairShift | None
    reference: tuple[ViewCircle, ViewCircle] | None = None
    # the pairs grabbed before the accepted one (servo iterations 0 .. servo_moves - 1)
    earlier: list[dict[str, Any]] = field(default_factory=list)
    # per axis (x, y, z, azimuth, tilt) the sign of its last commanded move before the pose
    # was measured (the side it rests from: the backlash pattern of the pose set)
    rest_side: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def as_record(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "pose": self.index, "azimuth_deg": self.azimuth_deg, "tilt_deg": self.tilt_deg,
            "joints": _vec(self.joints.as_array()), "residual_mm": _vec(self.residual_mm),
            "servo_moves": self.servo_moves, "image_pairs": self.image_pairs,
            "rest_side": [int(v) for v in self.rest_side],
        }
        if self.earlier:
            d["servo_iterations"] = self.earlier
        if self.shift is not None:
            d["vision"] = self.shift.as_record()
        elif self.reference is not None:  # the reference pose: the located circles
            d["vision"] = {
                view: {"method": c.method, "radius_px": round(c.radius_px, 4),
                       "methods": {k: finite_or_none(f) for k, f in sorted(c.methods.items())}}
                for view, c in zip("xy", self.reference, strict=True)}
        return d


#: the least error (mm) the tip windows assume of a solved TCP estimate
TCP_ERROR_FLOOR_MM = 0.03

#: smallest singular value (of the stacked R_i - R_ref) the minimum-norm TCP update uses
MIN_UPDATE_SINGULAR_VALUE = 0.05


def _pairwise_update(poses: Sequence[_PoseRecord], tcp_mm: np.ndarray,
                     use_residuals: bool) -> np.ndarray:
    """Minimum-norm update of the TCP estimate from the poses so far (fewer than a full solve
    needs): (R_i - R_0) c = -(t_i - r_i - t_0) for every pose i against the reference pose 0.
    The components the poses do not constrain stay at the current estimate."""
    R0, t0 = poses[0].pose[:3, :3], poses[0].pose[:3, 3]
    rows, rhs = [], []
    for p in poses[1:]:
        r = p.residual_mm if use_residuals else np.zeros(3)
        A = p.pose[:3, :3] - R0
        rows.append(A)
        rhs.append(-(p.pose[:3, 3] - r - t0) - A @ tcp_mm)
    A = np.vstack(rows)
    b = np.concatenate(rhs)
    # Directions with a singular value below 0.05 (rotations under about 3 deg) are left
    # alone: there the measurement noise would be amplified twentyfold or more.
    u, sv, vt = np.linalg.svd(A, full_matrices=False)
    keep = sv >= MIN_UPDATE_SINGULAR_VALUE
    dc = vt[keep].T @ ((u[:, keep].T @ b) / sv[keep])
    return tcp_mm + dc


class PivotCalibrationJob(CalibrationJob):
    """Job 1: the pivot (TCP) calibration.

    1. Reference pose: tilt 0 at the planner's reference azimuth with the first TCP estimate
       (``start_tcp``: the tool's last calibration, else its nominal TCP) at the cell's
       reference point; the reference pair (pose 1 of K, residual 0 by definition).
    2. For each further planned orientation: reorient about the current TCP estimate; grab;
       the shift against the reference -> residual (base mm) through the camera-to-robot
       mapping. While any axis is beyond ``correct_within_mm``, move the linear axes by
       -residual and grab again (at most ``safety.max_servo_iterations`` moves). Record the
       flange pose from the REPORTED joints and the remaining residual.
    3. TCP estimate: minimum-norm update after every pose until ``reestimate_after_poses``
       poses are recorded, then a full solve after each pose; later poses land closer, so
       they need no servo move at all.
    4. Final solve of the residual-corrected poses; quality gate (rank and rotation spread in
       the solver: 402; RMS and max distance: 403).

    Why most poses need no move: the pose is reoriented about the current TCP estimate, which
    after the first poses is good to well under 10 um, so the pivot usually lands within the
    servo tolerance (``correct_within_mm``, 10 um by default, as the thesis) at once; the
    remaining residual, measured to about a micrometre, then corrects the pose in the solve,
    so accuracy is not limited by the tolerance. A larger residual is servoed, because the
    nominal mapping's scale and axis errors (about 1-2 %) make large residuals less
    trustworthy as corrections.
    """

    number = 1
    name = "pivot-calibration"
    report_series = "pose_residuals"
    sets_tool_tcp = True
    measures_health = True

    async def _run(self) -> JobResult:
        cfg = self.config
        k_total = cfg.poses
        # ~0.2 s of scipy (L-BFGS-B) per plan: off the event loop, which serves the PLC,
        # and computed once per configuration (the plan is deterministic; the daemon plans
        # its configuration at start-up already, pivotd/daemon/warmup.py)
        plan = await run_in_vision_worker(pivot_plan, cfg, self.cell.geometry)
        # a re-calibration starts from the tool's last result: its reorientations then land
        # within the accept band, where the nominal TCP's 0.2-1 mm error needs servo moves
        # (the start only places the poses; the solve uses their measured residuals)
        nominal = np.asarray(self.tool.nominal_tcp_mm, dtype=float)
        start = "calibrated" if cfg.start_tcp == "calibrated" and self.tool.tcp_mm is not None \
            else "nominal"
        tcp = self.tool.best_tcp_mm if start == "calibrated" else nominal
        off = float(np.linalg.norm(tcp - nominal))
        if off > cfg.tip_window.tcp_uncertainty_mm:
            # farther from the tool table's TCP than any tool of that entry can be: the
            # stored result belongs to another geometry (the entry was changed since)
            log.warning("%s: tool %d's stored calibration is %.3f mm from its nominal TCP "
                        "(> tip_window.tcp_uncertainty_mm %.3g mm): starting from the nominal",
                        self.name, self.tool.tool_id, off, cfg.tip_window.tcp_uncertainty_mm)
            start, tcp = "nominal", nominal
        ref_point = np.asarray(self.cell.reference_point_mm, dtype=float)
        accept = cfg.correct_within_mm
        use_residuals = cfg.residual_correction
        log.info("%s: %d poses %s, accept residual <= %.4f mm per axis, residual correction "
                 "%s, start from the %s TCP (%.4f, %.4f, %.4f) mm", self.name, k_total,
                 [tuple(o) for o in plan], accept, "on" if use_residuals else "off", start, *tcp)

        # 1. reference pose and pair
        ref_az, ref_tilt = plan[0]
        self.report(2, 1, k_total, message="moving to the reference pose")
        j_ref = await self.approach(tcp, ref_point, ref_az, ref_tilt)
        frames = await motion_check.grab_following(self, 1, ref_az, ref_tilt)
        # the sides the axes came to rest from, for this pair (the move to pose 2 may start
        # before it is measured)
        ref_rest = self._rest_side()
        # the pivot's base position at the reference pose, by the current estimate
        pivot = pivot_position(j_ref, tcp, self.cell.geometry)
        # the joints of the next pose when the move there ran while measuring this one
        moved: Joints | None = None
        if self._sees_while_moving():
            # the frames go into the report now: a move that fails cancels their measurement
            # (replaced by the measured overlay below)
            self.keep_overlay("pose01_reference", frames, (None, None), (None, None), j_ref)
            # the move to pose 2 needs the nominal TCP and the reference joints only
            ref_circles, moved = await self.behind_move(
                functools.partial(self.take_reference, frames, ref_az, ref_tilt, j_ref),
                functools.partial(self.move_to_pivot, tcp, pivot, *plan[1], "reorient"))
        else:
            ref_circles = await self.take_reference(frames, ref_az, ref_tilt)
        self.keep_overlay("pose01_reference", frames, ref_circles, (None, None), j_ref)
        records = [_PoseRecord(1, ref_az, ref_tilt, j_ref, forward(j_ref, self.cell.geometry),
                               np.zeros(3), 0, 1, None, ref_circles, rest_side=ref_rest)]
        self.counters.poses_done = 1
        estimates: list[dict[str, Any]] = [{"after_pose": 1, "how": f"start: {start}",
                                            "tcp_mm": _vec(tcp)}]
        # how far the TCP estimate may be off (mm): sizes the tip windows (tip_tracker.py)
        tcp_error = cfg.tip_window.tcp_uncertainty_mm
        self.report(100 // k_total, 1, k_total, message="reference pair taken")

        # 2. the other orientations
        for k, (az, tilt) in enumerate(plan[1:], start=2):
            pairs_before = self.counters.image_pairs
            if moved is None:
                joints = await self.move_to_pivot(tcp, pivot, az, tilt, "reorient")
            else:  # moved here while the previous pose was measured
                joints, moved = moved, None
            self.expect_tip(joints, tcp, tcp_error, az, tilt)
            servo_moves = 0
            earlier: list[dict[str, Any]] = []
            last_residual = np.zeros(3)  # the residual before a servo move
            last_shift: PairShift | None = None  # and its image shift (which side is wrong)
            # the next pose's move needs this pose's images only through a servo move or the
            # estimate; when the last pose needed no servo move and landed well inside the
            # band, this one is expected to need none, and the move to the next pose starts
            # as soon as its pair is grabbed, with the estimate of the poses before
            ahead = k < k_total and self._sees_while_moving(records[-1])
            while True:
                frames = await motion_check.grab_following(self, k, az, tilt)
                rest = self._rest_side()  # of this pair, before any move ahead
                if ahead and not servo_moves:
                    # in the report even if the move ahead fails (replaced once measured)
                    self.keep_overlay(f"pose{k:02d}_it0", frames, (None, None), ref_circles,
                                      joints)
                    miss: WindowMissedBehindMove | None = None
                    try:
                        shift, moved = await self.behind_move(
                            functools.partial(self.measure_shift, frames, az, tilt, joints),
                            functools.partial(self.move_to_pivot, tcp, pivot, *plan[k],
                                              "reorient"))
                        residual = self.residual_mm(shift)
                    except WindowMissedBehindMove as exc:
                        miss = exc
                    if miss is not None or not np.all(np.abs(residual) <= accept):
                        # it needs a servo move after all, or a camera's window missed the
                        # tip: back to the joints the pair was grabbed at (the servo starts
                        # there, the whole frames are of this pose), the next move later
                        why = (f"a camera's window missed the tip at pose {k} ({miss})"
                               if miss is not None else
                               f"pose {k} needs a servo move (residual ("
                               + ", ".join(f"{v:.4f}" for v in residual) + ") mm)")
                        log.info("%s: %s: back to it from pose %d", self.name, why, k + 1)
                        moved = None
                        ahead = False
                        self.overlap_misses += 1
                        joints = await self.robot.move(joints, "reorient")
                        if miss is not None:
                            shift, frames = await self.measure_whole_again(miss, az, tilt)
                            rest = self._rest_side()  # the whole frames' rest sides
                            residual = self.residual_mm(shift)
                else:
                    shift = await self.measure_shift(frames, az, tilt)
                    residual = self.residual_mm(shift)
                if servo_moves:  # the shift must follow the servo move
                    retried = await motion_check.check_servo_shift(
                        self, k, servo_moves, -last_residual, last_residual, residual, frames,
                        functools.partial(self._regrab_shift, az, tilt), (az, tilt),
                        functools.partial(self._z_views, last_shift))
                    if retried is not None:
                        frames, shift, residual = retried
                last_residual = residual
                last_shift = shift
                # every pair's overlay: pose02_it0_x, pose02_it1_x, ...
                self.keep_overlay(f"pose{k:02d}_it{servo_moves}", frames,
                                  (shift.x.circle, shift.y.circle), ref_circles, joints)
                self.report(int(100 * (k - 1) / k_total), k, k_total, servo_moves, residual)
                log.info("%s: pose %d/%d (az %.2f, tilt %.2f) iteration %d residual "
                         "(%.4f, %.4f, %.4f) mm; methods x %s, y %s", self.name, k, k_total,
                         az, tilt, servo_moves, *residual, shift.x.method, shift.y.method)
                if np.all(np.abs(residual) <= accept):
                    break
                earlier.append({"iteration": servo_moves, "residual_mm": _vec(residual),
                                "vision": shift.as_record()})
                servo_moves += 1
                self.guard.check_iterations(k, servo_moves)
                joints = await self.robot.move(self.linear_move(joints, -residual), "servo")
                self.expect_tip(joints, tcp, tcp_error, az, tilt)
            rec = _PoseRecord(k, az, tilt, joints, forward(joints, self.cell.geometry),
                              residual, servo_moves, self.counters.image_pairs - pairs_before,
                              shift, earlier=earlier, rest_side=rest)
            records.append(rec)
            self.counters.poses_done = len(records)
            # 3. a better estimate: later poses then land closer to the reference (a solve
            # with outlier tests, ~10 ms of numpy: on the worker, the loop serves the PLC)
            previous_tcp = tcp
            tcp, pivot, how = await run_in_vision_worker(
                self._update_estimate, tuple(records), tcp, pivot, use_residuals)
            if how == "solve":
                # a full solve: its error is well below its change since the last estimate
                # (x4, and at least 30 um: the windows stay generous)
                tcp_error = min(tcp_error, max(4.0 * float(np.linalg.norm(tcp - previous_tcp)),
                                               TCP_ERROR_FLOOR_MM))
            if how:
                estimates.append({"after_pose": k, "how": how, "tcp_mm": _vec(tcp)})
                log.info("%s: TCP estimate after pose %d (%s): (%.4f, %.4f, %.4f) mm",
                         self.name, k, how, *tcp)

        # 4. final solve and quality gate; uncertainty (the variance
        # component fit, the Monte-Carlo bound: tens of ms), plausibility and the gate on its
        # 95 % bound - on the worker, off the event loop
        solution, uncertainty, gate = await run_in_vision_worker(
            self._final_solution, tuple(records), use_residuals)
        health = measure_health(self.health_views(records), self.name)
        details = {
            "mode": cfg.difference_mode,
            "residual_correction": use_residuals,
            "correct_within_mm": accept,
            "start_tcp": start,
            "orientations_deg": [list(o) for o in plan],
            "poses": [r.as_record() for r in records],
            "estimates": estimates,
            "solution": solution.to_json_dict(),
            "quality_gate": gate,
            "uncertainty": uncertainty.to_json_dict(),
            "mapping": "calibrated" if self.stored_transform is not None else "nominal",
        }
        return JobResult(
            job=self.name, tool_id=self.tool.tool_id,
            tcp_mm=tuple(float(v) for v in solution.tcp_mm),  # type: ignore[arg-type]
            pivot_mm=tuple(float(v) for v in solution.pivot_mm),  # type: ignore[arg-type]
            rms_mm=float(solution.rms_3d_mm), max_mm=float(solution.max_distance_mm),
            poses_used=solution.poses_used, image_pairs=self.counters.image_pairs,
            robot_moves=self.robot.moves_sent, details=details,
            tcp_sigma_mm=uncertainty.sigma_mm, tcp_u95_mm=uncertainty.u95_mm,
            report_images=self.report_images, health=health,
            health_verdict=verdict_for(health, self.tool.limits, self.name))

    def health_views(self, records: Sequence[_PoseRecord]) -> list:
        """The tool-health inputs: both views of every pose (the reference pose's located
        circles, the others' current circles) with the pose's flange rotation."""
        mapping = self.cell.mapping
        observations = []
        for r in records:
            if r.reference is not None:
                observations.append((r.pose, *r.reference))
            elif r.shift is not None:
                observations.append((r.pose, r.shift.x.circle, r.shift.y.circle))
        ppmm = float(mapping.ppmm)
        return health_views(observations, ppmm, ppmm / float(self.cell.y_scale),
                            int(getattr(mapping, "image_y_sign_x", 1)),
                            int(getattr(mapping, "image_y_sign_y", 1)))

    def _sees_while_moving(self, last: _PoseRecord | None = None) -> bool:
        """Whether the next move may start before this pose's pair is measured: configured,
        and after a pose (``last``) accepted without a servo move within half the band (a
        pose that needs one after all, or whose camera window misses the tip, brings the
        robot back)."""
        cfg = self.config
        if not cfg.see_while_moving:
            return False
        if last is None:
            return True
        return (last.servo_moves == 0 and last.shift is not None
                and bool(np.all(np.abs(last.residual_mm) <= 0.5 * cfg.correct_within_mm)))

    async def _regrab_shift(self, az: float, tilt: float) -> tuple[Any, PairShift, np.ndarray]:
        """grab and measure again (the servo check's one retry)."""
        frames = await self.grab_pair()
        shift = await self.measure_shift(frames, az, tilt)
        return frames, shift, self.residual_mm(shift)

    def _rest_side(self) -> np.ndarray:
        return np.array(getattr(self.robot, "rest_side", np.zeros(5)), dtype=float)

    def _z_views(self, before: PairShift | None, again: tuple[Any, PairShift, np.ndarray]
                 ) -> tuple[tuple[float, float] | None, tuple[bool, bool]]:
        """The servo check's evidence of which side is wrong: the change of robot z (mm) as
        the x-camera alone and the y-camera alone see it, from the pair before the move to
        ``again`` (regrab()'s frames, shift, residual), and whether each camera's vision
        switched its method."""
        after = again[1]
        if before is None:
            return None, (False, False)
        y_scale = getattr(self.mapping, "y_scale", None) or self.cell.y_scale

        def z(shift: PairShift, weight_x: float) -> float:
            return float(self.mapping.camera_to_robot_delta(
                shift.x.shift_px, shift.y.shift_px, weight_x, y_scale)[2])

        views = (z(after, 1.0) - z(before, 1.0), z(after, 0.0) - z(before, 0.0))
        return views, (after.x.method != before.x.method, after.y.method != before.y.method)

    def _options(self, final: bool = False) -> TcpOptions:
        q = self.config.quality
        # the final solve leaves the rotation spread to the plausibility check (error 405)
        return TcpOptions(singular_value_threshold=q.singular_value_threshold,
                          min_rotation_spread_deg=0.0 if final else q.min_rotation_spread_deg)

    def _solve(self, records: Sequence[_PoseRecord], use_residuals: bool,
               reject: str | None = None, final: bool = False) -> TcpSolution:
        poses = np.stack([r.pose for r in records])
        residuals = np.stack([r.residual_mm for r in records]) if use_residuals else None
        return solve_tcp(poses, residuals, method=self.config.tcp_method,
                         reject=reject or self.config.outlier_rejection,
                         options=self._options(final))

    def _update_estimate(self, records: Sequence[_PoseRecord], tcp: np.ndarray,
                         pivot: np.ndarray, use_residuals: bool
                         ) -> tuple[np.ndarray, np.ndarray, str]:
        cfg = self.config
        n = len(records)
        if cfg.reestimate_after_poses and n >= cfg.reestimate_after_poses:
            try:
                sol = self._solve(records, use_residuals, reject="none")
                return sol.tcp_mm, sol.pivot_mm, "solve"
            except DegenerateFit as exc:
                log.info("%s: no re-estimate after %d poses yet (%s)", self.name, n, exc)
        if cfg.update_before_reestimate and n >= 2:
            new_tcp = _pairwise_update(records, tcp, use_residuals)
            ref = records[0]
            new_pivot = ref.pose[:3, :3] @ new_tcp + ref.pose[:3, 3]
            return new_tcp, new_pivot, "update"
        return tcp, pivot, ""

    def _final_solution(self, records: Sequence[_PoseRecord], use_residuals: bool
                        ) -> tuple[TcpSolution, TcpUncertainty, dict[str, Any]]:
        """The final solve and its quality gate (raises the gate's error); reads the job's
        config only, so it may run on a worker thread."""
        return self._quality_gate(self._solve(records, use_residuals, final=True), records)

    def _type_b_inputs(self, records: Sequence[_PoseRecord] = ()) -> TypeBInputs:
        """The budget's Type B inputs of this job: the config's ``uncertainty.budget``, the
        tool table's tip roundness, whether the camera mapping is the nominal one."""
        b = self.config.uncertainty.budget
        tcp = np.asarray(self.tool.nominal_tcp_mm, dtype=float)
        norm = float(np.linalg.norm(tcp))
        axis = -tcp / norm if norm > 0 else np.array([0.0, 0.0, 1.0])
        return TypeBInputs(
            robot_linear_scale_ppm=(None if b.robot_linear_scale_ppm is None
                                    else tuple(float(v) for v in b.robot_linear_scale_ppm)),
            robot_rotary_zero_deg=(b.robot_azimuth_zero_deg, b.robot_tilt_zero_deg),
            camera_scale_ppm=b.camera_scale_ppm,
            mapping_nominal=self.stored_transform is None,
            tip_roundness_mm=self.tool.tip_roundness_mm,
            tip_roundness_key=f"tools.{self.tool.tool_id}.tip_roundness_mm",
            tool_axis=tuple(float(v) for v in axis),  # type: ignore[arg-type]
            residual_correction=self.config.residual_correction,
            robot_backlash_mm=(None if b.robot_backlash_mm is None
                               else tuple(float(v) for v in b.robot_backlash_mm)),
            robot_backlash_deg=(None if b.robot_backlash_deg is None
                                else tuple(float(v) for v in b.robot_backlash_deg)),
            rest_side=np.stack([r.rest_side for r in records]) if records else None)

    def _quality_gate(self, sol: TcpSolution, records: Sequence[_PoseRecord]
                      ) -> tuple[TcpSolution, TcpUncertainty, dict[str, Any]]:
        """Hook into pivotd/calibration: the uncertainty of the solution (weighted by
        the estimated pose noise, pivotd/calibration/uncertainty.py), then the plausibility
        checks and the gate on its 95 % bound (403/405/406/407 with reasons)."""
        u = self.config.uncertainty
        poses = np.stack([r.pose for r in records])
        residuals = np.stack([r.residual_mm for r in records])
        sol, uncertainty = estimate_with_uncertainty(
            sol, poses, residuals, [r.joints for r in records], self.cell.geometry,
            u.weighted, u.confidence, u.systematic_u95_mm,
            residual_correction=self.config.residual_correction,
            type_b=self._type_b_inputs(records))
        gate = check_solution(sol, poses, residuals, uncertainty, self.config.quality)
        assert uncertainty is not None  # check_solution raises 407 otherwise
        return sol, uncertainty, gate
