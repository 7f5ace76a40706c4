"""The TCP's uncertainty (pivotd/calibration/uncertainty.py): the 95 % bound must
cover the truth 95 % of the time on synthetic pose sets whose noise is known, and the
weighted fit must reach the Cramer-Rao bound when the noise comes from the rotary axes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pivotd.calibration.tcp import solve_tcp
from pivotd.calibration.uncertainty import (
    CHI3_95,
    cramer_rao_tcp_mm2,
    estimate_with_uncertainty,
    norm_bound_factor,
    pivot_jacobians,
    rotary_covariance_mm2,
    seat_groups,
    tcp_uncertainty,
    variance_component_fit,
)
from pivotd.joints import Joints
from pivotd.kinematics import IDEAL_GEOMETRY, forward

TCP = np.array([0.23, -0.17, -120.62])
PLAN = [(0.0, 0.0), (-125.0, 0.0), (-30.0, 45.0), (-112.0, 45.0), (60.0, 45.0),
        (150.0, 45.0), (10.0, 22.0), (-170.0, 30.0)]


def joints_for(az: float, tilt: float) -> Joints:
    """Joints putting TCP at the origin with the ideal robot."""
    T = forward(Joints(0.0, 0.0, 0.0, az, tilt))
    t = -(T[:3, :3] @ TCP)
    return Joints(float(t[0]), float(t[1]), float(t[2]), az, tilt)


JOINTS = [joints_for(a, t) for a, t in PLAN]
POSES = np.stack([forward(j) for j in JOINTS])


def noisy_poses(rng: np.random.Generator, sigma_mm: float, rot_sigma_deg: float = 0.0,
                seats: np.ndarray | None = None) -> np.ndarray:
    """Reported poses whose true pivot is off by isotropic noise plus a rotary error: one draw
    per axis seat (``seats`` (N, 2) ids; default seat_groups(JOINTS): an axis that does not
    move between poses keeps its error, as on the robot)."""
    P = POSES.copy()
    J = pivot_jacobians(JOINTS, TCP, IDEAL_GEOMETRY) if rot_sigma_deg else None
    seats = seat_groups(JOINTS) if seats is None else seats
    u = rng.normal(0.0, rot_sigma_deg or 1.0, int(seats.max()) + 1)
    for i in range(len(P)):
        e = rng.normal(0.0, sigma_mm, 3)
        if J is not None:
            e = e + J[i] @ u[seats[i]]
        # the reported pose puts the tip at -e when the true tip is at the pivot
        P[i, :3, 3] -= e
    return P


def test_bound_factor_known_cases() -> None:
    # sigma known, isotropic: the chi(3) quantile
    assert norm_bound_factor(np.ones(3), None) == pytest.approx(CHI3_95, rel=5e-3)
    # one direction only: the normal's two-sided 95 % point
    assert norm_bound_factor(np.array([1.0, 0.0, 0.0]), None) == pytest.approx(1.96, rel=5e-3)
    # an estimated sigma with few degrees of freedom widens the bound (Student-like)
    assert norm_bound_factor(np.ones(3), 6) > 1.2 * norm_bound_factor(np.ones(3), None)
    # deterministic
    assert norm_bound_factor(np.array([1.0, 2.0, 3.0]), 18) == \
        norm_bound_factor(np.array([1.0, 2.0, 3.0]), 18)


def test_coverage_of_the_bound_is_95_percent_for_isotropic_noise() -> None:
    rng = np.random.default_rng(11)
    inside = 0
    trials = 1500
    for _ in range(trials):
        sol = solve_tcp(noisy_poses(rng, 0.005))
        u = tcp_uncertainty(sol)
        assert u is not None
        inside += np.linalg.norm(sol.tcp_mm - TCP) <= u.u95_mm
    # binomial sd at 1500 trials: 0.56 %
    assert inside / trials == pytest.approx(0.95, abs=0.02)


def test_bound_factor_with_estimated_sigma_matches_the_f_distribution() -> None:
    """Isotropic M: |d|^2 / s^2 = chi2_3 / (chi2_nu / nu) = 3 F(3, nu): an exact oracle."""
    from scipy.stats import f

    for nu in (6, 18, 60):
        exact = math.sqrt(3 * f.ppf(0.95, 3, nu))
        assert norm_bound_factor(np.ones(3), nu) == pytest.approx(exact, rel=5e-3)


def test_systematic_allowance_is_added_in_quadrature() -> None:
    sol = solve_tcp(noisy_poses(np.random.default_rng(1), 0.001))
    a = tcp_uncertainty(sol)
    b = tcp_uncertainty(sol, systematic_u95_mm=0.002)
    assert b.u95_mm == pytest.approx(math.hypot(a.u95_mm, 0.002))
    assert all(y > x for x, y in zip(a.sigma_mm, b.sigma_mm, strict=True))


def test_no_uncertainty_without_degrees_of_freedom() -> None:
    class Fake:  # 2 poses: 3N - 6 = 0
        poses_used = 2
        tcp_covariance_um = np.eye(3)
        rms_per_coordinate_mm = 0.001
    assert tcp_uncertainty(Fake()) is None


def test_repeats_raise_the_noise_when_they_scatter_more() -> None:
    sol = solve_tcp(noisy_poses(np.random.default_rng(2), 0.001))
    base = tcp_uncertainty(sol)
    more = tcp_uncertainty(sol, repeat_sigma_mm=base.noise_sigma_mm * 3, repeat_dof=9)
    less = tcp_uncertainty(sol, repeat_sigma_mm=base.noise_sigma_mm / 3, repeat_dof=9)
    assert more.source == "repeats" and more.u95_mm > 2.5 * base.u95_mm
    assert less.source == "residuals" and less.u95_mm == base.u95_mm


def test_weighted_fit_finds_rotary_noise_and_beats_least_squares() -> None:
    rng = np.random.default_rng(5)
    J = pivot_jacobians(JOINTS, TCP, IDEAL_GEOMETRY)
    seats = seat_groups(JOINTS)
    cov = 0.002 ** 2 * np.eye(3 * len(J)) + rotary_covariance_mm2(J, seats, 0.03 ** 2)
    crb = math.sqrt(np.trace(cramer_rao_tcp_mm2(POSES, cov)))
    ols, wls, inside = [], [], 0
    for _ in range(300):
        P = noisy_poses(rng, 0.002, 0.03)
        sol = solve_tcp(P)
        fit = variance_component_fit(P, J, seats)
        assert fit is not None
        ols.append(np.sum((sol.tcp_mm - TCP) ** 2))
        wls.append(np.sum((fit.tcp_mm - TCP) ** 2))
        refined, u = estimate_with_uncertainty(sol, P, None, JOINTS, IDEAL_GEOMETRY)
        inside += np.linalg.norm(refined.tcp_mm - TCP) <= u.u95_mm
    rms_ols, rms_wls = math.sqrt(np.mean(ols)), math.sqrt(np.mean(wls))
    assert rms_wls < 0.85 * rms_ols
    assert rms_wls < 1.2 * crb
    assert inside / 300 == pytest.approx(0.95, abs=0.04)


def test_weighted_fit_is_least_squares_without_rotary_noise() -> None:
    rng = np.random.default_rng(6)
    zero = 0
    for _ in range(40):
        P = noisy_poses(rng, 0.003)
        fit = variance_component_fit(P, pivot_jacobians(JOINTS, TCP, IDEAL_GEOMETRY))
        zero += fit.ratio == 0.0
    assert zero >= 20


def test_cramer_rao_equals_the_least_squares_covariance_for_isotropic_noise() -> None:
    sol = solve_tcp(noisy_poses(np.random.default_rng(3), 0.004))
    s2 = (sol.rms_per_coordinate_mm ** 2 * 3 * 8) / (3 * 8 - 6)
    M = np.asarray(sol.tcp_covariance_um) * 1e-6 / s2
    crb = cramer_rao_tcp_mm2(POSES, np.array([np.eye(3) * 0.004 ** 2] * 8))
    assert crb == pytest.approx(M * 0.004 ** 2, rel=1e-6)


def test_seats_follow_the_axes_that_do_not_move() -> None:
    # PLAN: tilt 0, 0, 45, 45, 45, 45, 22, 30; every azimuth differs from the previous one
    seats = seat_groups(JOINTS)
    tilt = seats[:, 1]
    assert tilt[0] == tilt[1] and len(set(tilt[2:6])) == 1 and tilt[1] != tilt[2]
    assert len(set(tilt)) == 4 and len(set(seats[:, 0])) == 8
    assert not set(seats[:, 0]) & set(tilt)  # ids unique across the two axes
    # a held axis' reported joints differ by the controller's noise only: still one seat
    wobble = [Joints(j.x, j.y, j.z, j.azimuth, j.tilt + 0.001 * (-1) ** i)
              for i, j in enumerate(JOINTS)]
    assert (seat_groups(wobble) == seats).all()


def test_shared_seats_are_in_the_bound(monkeypatch: pytest.MonkeyPatch) -> None:
    """Poses that share a tilt share its error (a bias of the group, not scatter): the bound
    that models the seats covers the truth ~95 % of the time; the same bound with every pose
    taken as re-seated (the model before) covers far less."""
    import pivotd.calibration.uncertainty as unc

    def coverage(trials: int, seed: int) -> float:
        rng = np.random.default_rng(seed)
        inside = 0
        for _ in range(trials):
            P = noisy_poses(rng, 0.002, 0.01)
            sol = solve_tcp(P)
            refined, u = estimate_with_uncertainty(sol, P, None, JOINTS, IDEAL_GEOMETRY)
            inside += np.linalg.norm(refined.tcp_mm - TCP) <= u.u95_mm
        return inside / trials

    modelled = coverage(300, 21)
    monkeypatch.setattr(unc, "seat_groups",
                        lambda joints: np.arange(2 * len(joints)).reshape(-1, 2))
    blind = coverage(300, 21)
    assert modelled == pytest.approx(0.955, abs=0.035)
    assert blind < modelled - 0.08
