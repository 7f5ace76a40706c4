"""Plausibility checks and the quality gate on u95 (pivotd/calibration/plausibility.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pivotd.calibration.plausibility import check_solution, residual_spread_mm
from pivotd.calibration.tcp import TcpOptions, solve_tcp
from pivotd.calibration.uncertainty import tcp_uncertainty
from pivotd.errors import (
    ImplausiblePoses,
    ImplausibleResiduals,
    QualityGateFailed,
    UncertaintyUnknown,
)
from pivotd.joints import Joints
from pivotd.kinematics import forward
from pivotd.procedure.config import QualityGate

TCP = np.array([0.23, -0.17, -120.62])
PLAN = [(0.0, 0.0), (-125.0, 0.0), (-30.0, 45.0), (-112.0, 45.0), (60.0, 45.0),
        (150.0, 45.0), (10.0, 22.0), (-170.0, 30.0)]


def poses(plan=PLAN, tcp=TCP) -> np.ndarray:
    out = []
    for az, tilt in plan:
        T = forward(Joints(0.0, 0.0, 0.0, az, tilt))
        T[:3, 3] = -(T[:3, :3] @ tcp)
        out.append(T)
    return np.stack(out)


def noisy(P: np.ndarray, sigma: float, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Reported poses with true-tip noise, and the residuals a camera would measure."""
    rng = np.random.default_rng(seed)
    res = rng.normal(0.0, sigma, (len(P), 3))
    res[0] = 0.0
    return P, res


def check(P, res, gate=QualityGate(), **solve):
    sol = solve_tcp(P, res, options=TcpOptions(min_rotation_spread_deg=0.0), **solve)
    return check_solution(sol, P, res, tcp_uncertainty(sol), gate)


def test_a_good_solution_passes_with_its_figures() -> None:
    P, res = noisy(poses(), 0.003)
    figures = check(P, res)
    assert 0 < figures["tcp_u95_mm"] < 0.05
    assert figures["condition_number"] < 10
    assert figures["residual_spread_mm"] > 1e-3


def test_identical_residuals_after_reorientation_are_refused() -> None:
    """A stale-frame case: every pose measured (3.2, -3.1, 1.6) um."""
    P = poses(tcp=np.array([0.0, 0.0, -120.0]))  # the nominal TCP: what a stale frame gives
    res = np.tile([0.0032, -0.0031, 0.0016], (8, 1))
    res[0] = 0.0
    with pytest.raises(ImplausibleResiduals, match="do not follow the robot") as exc:
        check(P, res)
    assert exc.value.code == 406
    assert exc.value.details["quality_gate"]["residual_spread_mm"] < 1e-9


def test_residuals_that_differ_by_camera_noise_pass() -> None:
    P = poses()
    res = np.tile([0.0032, -0.0031, 0.0016], (8, 1)) + np.random.default_rng(3).normal(
        0.0, 1e-4, (8, 3))  # 0.1 um of camera noise
    res[0] = 0.0
    check(P, res)


def test_too_small_rotation_spread_is_405() -> None:
    plan = [(0.0, 0.0), (0.0, 4.0), (5.0, 4.0), (10.0, 2.0), (-5.0, 3.0)]
    P, res = noisy(poses(plan), 0.001)
    with pytest.raises(ImplausiblePoses, match="rotation spread") as exc:
        check(P, res)
    assert exc.value.code == 405


def test_poor_conditioning_is_405() -> None:
    P, res = noisy(poses(), 0.001)
    with pytest.raises(ImplausiblePoses, match="condition number"):
        check(P, res, dataclasses.replace(QualityGate(), max_condition_number=1.5))


def test_u95_above_the_process_limit_is_403_with_the_figure() -> None:
    P, res = noisy(poses(), 0.030)
    with pytest.raises(QualityGateFailed, match="95 % bound") as exc:
        check(P, res, dataclasses.replace(QualityGate(), max_u95_mm=0.010))
    assert exc.value.code == 403
    assert exc.value.details["quality_gate"]["tcp_u95_mm"] > 0.010


def test_optional_rms_limit_still_works() -> None:
    P, res = noisy(poses(), 0.005)
    with pytest.raises(QualityGateFailed, match="max_rms_mm"):
        check(P, res, dataclasses.replace(QualityGate(), max_rms_mm=0.001))


def test_no_uncertainty_is_407() -> None:
    P, res = noisy(poses(), 0.005)
    sol = solve_tcp(P, res)
    with pytest.raises(UncertaintyUnknown) as exc:
        check_solution(sol, P, res, None, QualityGate())
    assert exc.value.code == 407


def test_residual_spread() -> None:
    assert residual_spread_mm(np.array([[1.0, 0, 0], [1.0, 0, 0]])) == 0.0
    assert residual_spread_mm(np.array([[0.0, 0, 0], [2.0, 0, 0]])) == pytest.approx(1.0)


def test_a_frozen_camera_from_some_pose_on_is_refused() -> None:
    """From pose 5 on every frame is pose 4's: residuals 5.. equal pose 4's exactly."""
    P, res = noisy(poses(), 0.003)
    res[4:] = res[3]
    with pytest.raises(ImplausibleResiduals, match="poses 4 and 5") as exc:
        check(P, res)
    assert exc.value.code == 406
