"""Plausibility of a TCP solution and the quality gate on its uncertainty.
Pure functions over a :class:`pivotd.calibration.tcp.TcpSolution`; mm, deg.

A solution that fails raises the documented error with the reason; none is ever a success:

* 405 :class:`ImplausiblePoses`: rotation spread below ``min_rotation_spread_deg`` or the
  stacked system's condition number above ``max_condition_number`` (Schroer's rule of thumb:
  below 100; the 8-pose plan gives about 3).
* 406 :class:`ImplausibleResiduals`: the measured per-pose residuals (the pivot's offset from
  the reference pair after each reorientation) are all the same to within
  ``min_residual_spread_mm`` over poses that are at least ``reorientation_deg`` apart. A real
  tip imaged afresh after a reorientation never gives the same offset twice to 50 nm: the
  camera's noise alone moves it by ~0.1 um or more. Identical offsets mean the frames did not
  follow the robot (a stale or frozen frame, a dummy image) - a 0.67 mm wrong "success"
  once came from this. Also any two reoriented poses with residuals equal to 1 nm (the same frame
  measured twice: a frozen camera from some pose on) and an exact fit (RMS 0 over more poses
  than unknowns) are refused.
* 407 :class:`UncertaintyUnknown`: no uncertainty can be computed.
* 403 :class:`QualityGateFailed`: the 95 % bound on the TCP error is above ``max_u95_mm``
  (what the process needs), or an optional RMS / distance limit is exceeded.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pivotd.calibration.tcp import TcpSolution, rotation_angles_deg
from pivotd.calibration.uncertainty import TcpUncertainty
from pivotd.errors import (
    ImplausiblePoses,
    ImplausibleResiduals,
    QualityGateFailed,
    UncertaintyUnknown,
)

#: residuals closer than this to their mean on every pose are "all equal" (mm): 50 nm
DEFAULT_MIN_RESIDUAL_SPREAD_MM = 5e-5
#: poses this far apart in rotation (deg) count as a large reorientation
DEFAULT_REORIENTATION_DEG = 10.0
#: two reoriented poses whose residuals agree to this (mm, 1 nm) saw the same frame: a real
#: camera's noise (~0.1 um per coordinate) gives such a pair once in ~10^7
IDENTICAL_RESIDUAL_MM = 1e-6


def residual_spread_mm(residuals_mm: np.ndarray) -> float:
    """Largest distance of any residual vector from their mean (mm)."""
    r = np.asarray(residuals_mm, dtype=float).reshape(-1, 3)
    if r.shape[0] == 0:
        return 0.0
    return float(np.linalg.norm(r - r.mean(axis=0), axis=1).max())


def _identical_pair(P: np.ndarray, res: np.ndarray, min_deg: float) -> tuple[int, int] | None:
    """The first pair of poses (not the reference) at least ``min_deg`` apart whose residuals
    agree to IDENTICAL_RESIDUAL_MM, or None."""
    n = P.shape[0]
    for i in range(1, n):
        if not np.any(res[i]):
            continue  # an exact zero is the reference convention, not a measurement
        angles = rotation_angles_deg(P[i, :3, :3], P[i + 1:, :3, :3])
        for k, j in enumerate(range(i + 1, n)):
            if angles[k] >= min_deg and np.linalg.norm(res[i] - res[j]) < IDENTICAL_RESIDUAL_MM:
                return i, j
    return None


def check_solution(solution: TcpSolution, poses: np.ndarray, residuals_mm: np.ndarray | None,
                   uncertainty: TcpUncertainty | None, gate: Any) -> dict[str, Any]:
    """Check ``solution`` (solved from ``poses`` (N, 4, 4), with the measured ``residuals_mm``
    (N, 3) of every pose, the reference pose first) against ``gate`` (a
    :class:`pivotd.procedure.config.QualityGate`); return the figures for the record or raise.
    """
    P = np.asarray(poses, dtype=float)
    figures: dict[str, Any] = {
        "rotation_spread_deg": round(solution.rotation_spread_deg, 4),
        "min_rotation_spread_deg": gate.min_rotation_spread_deg,
        "condition_number": round(solution.condition_number, 4),
        "max_condition_number": gate.max_condition_number,
        "smallest_singular_value": round(float(solution.singular_values[-1]), 6),
        "singular_value_threshold": gate.singular_value_threshold,
        "rms_3d_mm": round(solution.rms_3d_mm, 6),
        "max_rms_mm": gate.max_rms_mm,
        "max_distance_mm": round(solution.max_distance_mm, 6),
        "max_distance_limit_mm": gate.max_distance_mm,
        "max_u95_mm": gate.max_u95_mm,
    }
    # 405: the pose set
    if solution.rotation_spread_deg < gate.min_rotation_spread_deg:
        raise ImplausiblePoses(
            f"implausible poses: rotation spread {solution.rotation_spread_deg:.2f} deg is "
            f"below quality.min_rotation_spread_deg {gate.min_rotation_spread_deg:g}",
            details={"quality_gate": figures})
    if not np.isfinite(solution.condition_number) or \
            solution.condition_number > gate.max_condition_number:
        raise ImplausiblePoses(
            f"implausible poses: condition number {solution.condition_number:.3g} of the "
            f"stacked system is above quality.max_condition_number "
            f"{gate.max_condition_number:g} (orientations too alike)",
            details={"quality_gate": figures})
    # 406: residual structure
    if residuals_mm is not None and P.shape[0] >= 3:
        res = np.asarray(residuals_mm, dtype=float)
        reoriented = rotation_angles_deg(P[0, :3, :3], P[1:, :3, :3]) >= gate.reorientation_deg
        moved = res[1:][reoriented]
        if moved.shape[0] >= 2:
            spread = residual_spread_mm(moved)
            figures["residual_spread_mm"] = round(spread, 9)
            figures["min_residual_spread_mm"] = gate.min_residual_spread_mm
            if spread < gate.min_residual_spread_mm:
                mean = moved.mean(axis=0) * 1000.0
                raise ImplausibleResiduals(
                    f"implausible residuals: the {moved.shape[0]} poses reoriented by "
                    f">= {gate.reorientation_deg:g} deg all measured the same offset "
                    f"({mean[0]:.2f}, {mean[1]:.2f}, {mean[2]:.2f}) um to within "
                    f"{spread * 1e6:.1f} nm: the images do not follow the robot (stale or "
                    "frozen frames?)", details={"quality_gate": figures})
        pair = _identical_pair(P, res, gate.reorientation_deg)
        if pair is not None:
            i, j = pair
            raise ImplausibleResiduals(
                f"implausible residuals: poses {i + 1} and {j + 1}, "
                f">= {gate.reorientation_deg:g} deg apart, measured the same offset to 1 nm "
                f"({', '.join(f'{v * 1000:.3f}' for v in res[i])} um): the same frame twice, "
                "the images do not follow the robot", details={"quality_gate": figures})
    if solution.poses_used * 3 > 6 and solution.rms_3d_mm <= 0.0:
        raise ImplausibleResiduals(
            f"implausible residuals: an exact fit (RMS 0) of {solution.poses_used} poses",
            details={"quality_gate": figures})
    # 407 / 403: the uncertainty
    if uncertainty is None:
        figures["tcp_u95_mm"] = None
        figures["bound_model"] = None
        raise UncertaintyUnknown(
            f"no uncertainty can be given for a TCP from {solution.poses_used} poses "
            "(no degrees of freedom left, non-finite figures, or no measured residuals to "
            "model a run without residual correction): no bound, no result",
            details={"quality_gate": figures})
    figures["tcp_u95_mm"] = round(uncertainty.u95_mm, 6)
    figures["tcp_sigma_mm"] = [round(v, 6) for v in uncertainty.sigma_mm]
    # what the bound is the bound of, and what it takes as exact (the budget)
    figures["bound_model"] = uncertainty.bound_model
    figures["bound_assumes"] = uncertainty.assumptions
    if uncertainty.u95_mm > gate.max_u95_mm:
        # the budget goes with the refusal: which term made the bound too wide
        largest = max(uncertainty.budget, key=lambda t: t.u95_mm, default=None)
        why = (f" (largest term: {largest.name}, {largest.u95_mm * 1000:.1f} um)"
               if largest is not None and largest.u95_mm > 0 else "")
        raise QualityGateFailed(
            f"quality gate: 95 % bound on the TCP error {uncertainty.u95_mm * 1000:.1f} um is "
            f"above quality.max_u95_mm {gate.max_u95_mm * 1000:g} um{why}",
            details={"quality_gate": figures, "uncertainty": uncertainty.to_json_dict()})
    if gate.max_rms_mm is not None and solution.rms_3d_mm > gate.max_rms_mm:
        raise QualityGateFailed(
            f"quality gate: RMS {solution.rms_3d_mm * 1000:.2f} um is above quality.max_rms_mm "
            f"{gate.max_rms_mm * 1000:g} um", details={"quality_gate": figures})
    if gate.max_distance_mm is not None and solution.max_distance_mm > gate.max_distance_mm:
        raise QualityGateFailed(
            f"quality gate: largest pose distance {solution.max_distance_mm * 1000:.2f} um is "
            f"above quality.max_distance_mm {gate.max_distance_mm * 1000:g} um",
            details={"quality_gate": figures})
    return figures
