"""The uncertainty budget (pivotd/calibration/budget.py): errors the residuals cannot show are
carried into the 95 % bound once they are configured, and named when they are not; a run
without residual correction gets the bound of its own procedure. Synthetic pose sets whose
errors are known (the ideal robot, the thesis-like plan of test_uncertainty.py)."""

from __future__ import annotations

import numpy as np
import pytest

from pivotd.calibration.budget import (
    TIP_AXIAL_BIAS_PER_ROUNDNESS,
    TypeBInputs,
    assumptions_line,
)
from pivotd.calibration.tcp import solve_tcp
from pivotd.calibration.uncertainty import estimate_with_uncertainty, tcp_uncertainty
from pivotd.joints import Joints
from pivotd.kinematics import IDEAL_GEOMETRY, forward

TCP = np.array([0.23, -0.17, -120.62])
PLAN = [(0.0, 0.0), (-125.0, 0.0), (-30.0, 45.0), (-112.0, 45.0), (60.0, 45.0),
        (150.0, 45.0), (10.0, 22.0), (-170.0, 30.0)]
ROTATIONS = [forward(Joints(0.0, 0.0, 0.0, a, t))[:3, :3] for a, t in PLAN]


def pose(R: np.ndarray, t: np.ndarray, az: float, tilt: float) -> tuple[np.ndarray, Joints]:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T, Joints(float(t[0]), float(t[1]), float(t[2]), az, tilt)


def no_correction_run(rng: np.random.Generator, landing_um: float = 15.0
                      ) -> tuple[np.ndarray, np.ndarray, list[Joints]]:
    """The thesis' procedure without servo: each pose reoriented about a TCP estimate off the
    truth by delta (~``landing_um`` per axis), so the true pivot lands at R_i delta + e_i
    (e_i the robot's unobserved error, 3 um); the cameras measure its offset from the
    reference pose with 1 um noise. Returns (reported poses, measured residuals, joints)."""
    delta = rng.normal(0.0, landing_um * 1e-3, 3)
    estimate = TCP - delta
    poses, joints, seen = [], [], []
    for (az, tilt), R in zip(PLAN, ROTATIONS, strict=True):
        T, j = pose(R, -R @ estimate, az, tilt)
        poses.append(T)
        joints.append(j)
        true_pivot = R @ TCP + T[:3, 3] + rng.normal(0.0, 0.003, 3)
        seen.append(true_pivot + rng.normal(0.0, 0.001, 3))
    residuals = np.stack(seen) - seen[0]
    residuals[0] = 0.0  # the reference pose: 0 by definition
    return np.stack(poses), residuals, joints


def test_without_residual_correction_the_bound_is_that_procedures() -> None:
    """A run that leaves its measured residuals uncorrected: its TCP is off by the landing
    error, which no residual shows (it fits a TCP exactly). The bound of the correction's
    model misses it most of the time; the bound of the procedure's own model (the corrected
    bound plus the known shift) covers it."""
    rng = np.random.default_rng(31)
    new_in = old_in = 0
    trials = 200
    for _ in range(trials):
        P, r, joints = no_correction_run(rng)
        sol = solve_tcp(P)
        err = float(np.linalg.norm(sol.tcp_mm - TCP))
        old = tcp_uncertainty(sol, systematic_u95_mm=0.0)
        assert old is not None
        old_in += err <= old.u95_mm
        refined, u = estimate_with_uncertainty(sol, P, r, joints, IDEAL_GEOMETRY,
                                               weighted=False, residual_correction=False)
        assert u is not None and refined.tcp_mm == pytest.approx(sol.tcp_mm)
        new_in += err <= u.u95_mm
        assert "no residual correction" in u.bound_model
        shift = [t for t in u.budget if t.key == "calibration.residual_correction"]
        assert len(shift) == 1 and shift[0].combined == "linear"
    assert old_in / trials < 0.5
    assert new_in / trials >= 0.95


def test_without_residual_correction_and_residuals_there_is_no_bound() -> None:
    P, _, joints = no_correction_run(np.random.default_rng(2))
    sol = solve_tcp(P)
    _, u = estimate_with_uncertainty(sol, P, None, joints, IDEAL_GEOMETRY,
                                     residual_correction=False)
    assert u is None


def scaled_robot_run(rng: np.random.Generator, scale: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, list[Joints]]:
    """A robot whose linear axes move (1 + scale_k) q_k for a reported q_k holds the true
    pivot at the reference (the residuals see only the 2 um noise)."""
    S = np.diag(1.0 + scale)
    poses, joints = [], []
    for (az, tilt), R in zip(PLAN, ROTATIONS, strict=True):
        q = np.linalg.solve(S, -R @ TCP + rng.normal(0.0, 0.002, 3))
        T, j = pose(R, q, az, tilt)
        poses.append(T)
        joints.append(j)
    return np.stack(poses), np.zeros((len(PLAN), 3)), joints


def test_robot_scale_is_in_the_bound_once_configured() -> None:
    """+0.1 % on every linear axis: ~120 um of TCP no residual shows; with the scale's
    standard uncertainty configured (1000 ppm) the bound covers it, and over scales drawn
    with that standard uncertainty it covers ~95 % (not far more: the term is the
    propagated one, not a worst case)."""
    rng = np.random.default_rng(8)
    P, r, joints = scaled_robot_run(rng, np.full(3, 1e-3))
    sol = solve_tcp(P, r)
    err = float(np.linalg.norm(sol.tcp_mm - TCP))
    assert err > 0.08
    _, bare = estimate_with_uncertainty(sol, P, r, joints, IDEAL_GEOMETRY)
    assert bare is not None and bare.u95_mm < 0.02 and "robot_linear_scale_ppm" in \
        bare.assumptions
    inputs = TypeBInputs(robot_linear_scale_ppm=(1000.0, 1000.0, 1000.0))
    _, u = estimate_with_uncertainty(sol, P, r, joints, IDEAL_GEOMETRY, type_b=inputs)
    assert u is not None and err <= u.u95_mm < 0.5
    assert "robot_linear_scale_ppm" not in u.assumptions
    rows = {t.name: t for t in u.budget}
    # pivoting moves the linear axes by ~L sin(tilt) across: x and y carry the scale
    assert rows["robot linear scale x"].u95_mm > 0.05 and rows["robot linear scale y"].u95_mm \
        > 0.05 and rows["robot linear scale z"].u95_mm < rows["robot linear scale x"].u95_mm
    inside, trials = 0, 300
    for _ in range(trials):
        P, r, joints = scaled_robot_run(rng, rng.normal(0.0, 1e-3, 3))
        sol = solve_tcp(P, r)
        _, u = estimate_with_uncertainty(sol, P, r, joints, IDEAL_GEOMETRY, weighted=False,
                                         type_b=inputs)
        inside += float(np.linalg.norm(sol.tcp_mm - TCP)) <= u.u95_mm
    assert inside / trials == pytest.approx(0.95, abs=0.03)


def test_a_rotary_zero_offset_is_in_the_bound_once_configured() -> None:
    """The tilt axis reads 0.02 deg less than it is at every pose."""
    rng = np.random.default_rng(4)
    poses, joints = [], []
    for az, tilt in PLAN:
        R_true = forward(Joints(0.0, 0.0, 0.0, az, tilt + 0.02))[:3, :3]
        q = -R_true @ TCP + rng.normal(0.0, 0.002, 3)
        R = forward(Joints(0.0, 0.0, 0.0, az, tilt))[:3, :3]
        T, j = pose(R, q, az, tilt)
        poses.append(T)
        joints.append(j)
    P, r = np.stack(poses), np.zeros((len(PLAN), 3))
    sol = solve_tcp(P, r)
    err = float(np.linalg.norm(sol.tcp_mm - TCP))
    _, bare = estimate_with_uncertainty(sol, P, r, joints, IDEAL_GEOMETRY)
    _, u = estimate_with_uncertainty(sol, P, r, joints, IDEAL_GEOMETRY,
                                     type_b=TypeBInputs(robot_rotary_zero_deg=(None, 0.02)))
    assert err > bare.u95_mm  # what the residuals cannot see
    assert err <= u.u95_mm
    assert "robot_tilt_zero_deg" not in u.assumptions and "robot_azimuth_zero_deg" in \
        u.assumptions


def test_tip_roundness_is_a_linear_bias_limit() -> None:
    rng = np.random.default_rng(9)
    P, r, joints = scaled_robot_run(rng, np.zeros(3))
    sol = solve_tcp(P, r)
    _, round_tip = estimate_with_uncertainty(sol, P, r, joints, IDEAL_GEOMETRY)
    _, worn = estimate_with_uncertainty(
        sol, P, r, joints, IDEAL_GEOMETRY,
        type_b=TypeBInputs(tip_roundness_mm=0.03, tip_roundness_key="tools.3.tip_roundness_mm"))
    assert worn.u95_mm == pytest.approx(round_tip.u95_mm + TIP_AXIAL_BIAS_PER_ROUNDNESS * 0.03,
                                        abs=1e-9)
    assert worn.budget[-1].key == "tools.3.tip_roundness_mm"
    assert worn.budget[-1].combined == "linear" and worn.bias_u95_mm == pytest.approx(
        TIP_AXIAL_BIAS_PER_ROUNDNESS * 0.03)
    assert "tip round" in round_tip.assumptions and "tip round" not in worn.assumptions


def test_assumptions_line_names_every_term_not_given() -> None:
    rng = np.random.default_rng(1)
    P, r, joints = scaled_robot_run(rng, np.zeros(3))
    sol = solve_tcp(P, r)
    _, u = estimate_with_uncertainty(sol, P, r, joints, IDEAL_GEOMETRY)
    line = u.assumptions
    assert "\n" not in line
    for key in ("robot_linear_scale_ppm", "robot_azimuth_zero_deg", "robot_tilt_zero_deg",
                "robot_backlash_mm", "robot_backlash_deg", "camera_scale_ppm",
                "tip_roundness_mm"):
        assert key in line
    given = TypeBInputs(robot_linear_scale_ppm=(0.0, 0.0, 0.0), robot_rotary_zero_deg=(0, 0),
                        camera_scale_ppm=0.0, tip_roundness_mm=0.0,
                        robot_backlash_mm=(0.0, 0.0, 0.0), robot_backlash_deg=(0.0, 0.0),
                        rest_side=np.zeros((len(PLAN), 5)))
    _, u = estimate_with_uncertainty(sol, P, r, joints, IDEAL_GEOMETRY, type_b=given)
    assert u.assumptions == "" and assumptions_line(u.budget) == ""
    # a calibrated camera mapping: the camera scale is measured, not a term
    _, u = estimate_with_uncertainty(sol, P, r, joints, IDEAL_GEOMETRY,
                                     type_b=TypeBInputs(mapping_nominal=False))
    assert "camera_scale_ppm" not in u.assumptions


def test_backlash_is_corrected_once_its_play_is_given() -> None:
    """Each pose's linear axes rest half their play short of where they last moved to (the
    side is the plan's, the same in every run: a fixed bias the residuals show only in part).
    With the play given, the poses are corrected and a quarter of the correction stays in the
    budget; without it the bias is the TCP's and the line names the key."""
    rng = np.random.default_rng(3)
    play = np.array([0.003, 0.003, 0.003])
    signs = np.zeros((len(PLAN), 5))
    signs[:, :3] = rng.choice([-1.0, 1.0], size=(len(PLAN), 3))
    poses, joints, seen = [], [], []
    for (az, tilt), R, s in zip(PLAN, ROTATIONS, signs, strict=True):
        T, j = pose(R, -R @ TCP, az, tilt)
        poses.append(T)
        joints.append(j)
        seen.append(-0.5 * play * s[:3] + rng.normal(0.0, 0.00005, 3))  # the true pivot
    P = np.stack(poses)
    r = np.stack(seen) - seen[0]
    r[0] = 0.0
    sol = solve_tcp(P, r)
    bias = float(np.linalg.norm(sol.tcp_mm - TCP))
    assert bias > 0.001
    refined, u = estimate_with_uncertainty(
        sol, P, r, joints, IDEAL_GEOMETRY,
        type_b=TypeBInputs(robot_backlash_mm=tuple(play), rest_side=signs))
    assert float(np.linalg.norm(refined.tcp_mm - TCP)) < 0.1 * bias
    assert refined.method.endswith("+backlash")
    row = next(t for t in u.budget if t.name.startswith("robot backlash"))
    assert not row.assumed and row.u95_mm == pytest.approx(1.96 * 0.25 * bias, rel=0.2)
    assert "robot_backlash_mm" not in u.assumptions
    _, bare = estimate_with_uncertainty(sol, P, r, joints, IDEAL_GEOMETRY)
    assert "robot_backlash_mm" in bare.assumptions


def test_rotary_backlash_is_corrected_through_the_jacobians() -> None:
    """The rotary axes rest half their play (0.03 deg) short of their last move: at 120 mm
    ~30 um per pose, a few um of it a fixed TCP bias; given the play, the poses are corrected
    through each pose's pivot Jacobian (the rotation itself exact, the linearisation's
    second-order rest only)."""
    rng = np.random.default_rng(6)
    play = np.array([0.03, 0.03])
    signs = np.zeros((len(PLAN), 5))
    signs[:, 3:] = rng.choice([-1.0, 1.0], size=(len(PLAN), 2))
    poses, joints, seen = [], [], []
    for (az, tilt), R, s in zip(PLAN, ROTATIONS, signs, strict=True):
        T, j = pose(R, -R @ TCP, az, tilt)
        true = forward(Joints(0.0, 0.0, 0.0, az - 0.5 * play[0] * s[3],
                              tilt - 0.5 * play[1] * s[4]))[:3, :3]
        poses.append(T)
        joints.append(j)
        seen.append(true @ TCP + T[:3, 3])
    P = np.stack(poses)
    r = np.stack(seen) - seen[0]
    r[0] = 0.0
    sol = solve_tcp(P, r)
    bias = float(np.linalg.norm(sol.tcp_mm - TCP))
    assert bias > 0.002
    refined, u = estimate_with_uncertainty(
        sol, P, r, joints, IDEAL_GEOMETRY,
        type_b=TypeBInputs(robot_backlash_deg=tuple(play), rest_side=signs))
    assert float(np.linalg.norm(refined.tcp_mm - TCP)) < 0.1 * bias
    assert "robot_backlash_deg" not in u.assumptions and "robot_backlash_mm" in u.assumptions
