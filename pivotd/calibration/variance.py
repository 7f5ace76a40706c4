"""The statistics behind the TCP's bound (pivotd/calibration/uncertainty.py has the model):
the Monte-Carlo quantile of the bound's length, the robot's rotary error as a second variance
component (axis seats, REML, generalised least squares), the bound of a linear estimator
under that noise model, and the Cramer-Rao bound the benchmarks compare with. Pure
functions, no I/O; mm and deg.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Monte-Carlo draws for the quantile of the bound (2^17)
BOUND_DRAWS = 1 << 17
#: its seed: the bound is a deterministic function of its inputs
BOUND_SEED = 20261217


@functools.lru_cache(maxsize=1)
def _draws() -> tuple[np.ndarray, np.random.Generator]:
    rng = np.random.default_rng(BOUND_SEED)
    z2 = rng.standard_normal((BOUND_DRAWS, 3)) ** 2
    return z2, rng


@functools.lru_cache(maxsize=256)
def _chi2_over_nu(nu: int) -> np.ndarray:
    rng = np.random.default_rng(BOUND_SEED + nu)
    # float32: 0.5 MB per degree of freedom kept (a quantile needs no more digits)
    return (rng.chisquare(nu, BOUND_DRAWS) / nu).astype(np.float32)


def warm_bound_draws(max_poses: int) -> None:
    """Draw the Monte-Carlo samples the bound of a solve of up to ``max_poses`` poses needs
    (2^17 per degree of freedom, a few ms each on first use), so that the first job's
    bound does not pay for them. Degrees of freedom 3N - 6 (least squares) and 3N - 7 (the
    weighted fit) and, for the bound under the estimated noise model, every Satterthwaite
    degree of freedom below them (linear_estimator_bound: 1 .. 3N - 6)."""
    _draws()
    for nu in range(1, 3 * max(max_poses, 3) - 5):
        _chi2_over_nu(nu)


def norm_bound_factor(eigenvalues: np.ndarray, dof: int | None,
                      confidence: float = 0.95) -> float:
    """q**0.5 with q the ``confidence`` quantile of (sum_k lambda_k z_k^2) / (chi^2_nu / nu)
    (module docstring); dof None or 0: sigma known (no chi-square in the denominator)."""
    lam = np.clip(np.asarray(eigenvalues, dtype=float), 0.0, None)
    if lam.shape != (3,) or not np.all(np.isfinite(lam)):
        raise ValueError(f"expected 3 finite eigenvalues, got {eigenvalues!r}")
    z2, _ = _draws()
    q = z2 @ lam
    if dof:
        q = q / _chi2_over_nu(int(dof))
    return float(math.sqrt(float(np.quantile(q, confidence))))


#: the 95 % quantile of the length of a standard normal 3-vector (chi with 3 dof)
CHI3_95 = 2.7955


# --- the robot's rotary error as a second variance component -------------------------------
#: the weighted fit replaces least squares only when the rotary component is unmistakable:
#: REML likelihood ratio against ratio 0 above the 99.9 % point of the boundary mixture
#: 0.5 chi2_0 + 0.5 chi2_1 (a variance cannot be negative). A systematic error that varies
#: with the orientation (an out-of-round tip seen by the vision) can look like a small rotary
#: noise; weighting by it would amplify that bias (default cell: 1.2 -> 2.0 um), so weak
#: evidence keeps plain least squares as the estimate (its bound still allows for the rotary
#: component, see RATIO_CONFIDENCE_LR)
MIN_LIKELIHOOD_RATIO = 9.55

#: the bound is the largest over the noise ratios the residuals cannot tell apart from the
#: best one: 2 (REML(best) - REML(ratio)) <= 1 (a 68 % profile-likelihood interval). Why: with
#: 8 poses the ratio is poorly determined (REML often says 0 when the rotary error is half the
#: noise); a bound at the best ratio alone covered the truth in 91 % of the realistic cell's
#: runs when some poses share an axis seat, one over this interval in 95-97 % (solve-level
#: Monte-Carlo of the simulated cell's error rules, 400 runs per case)
RATIO_CONFIDENCE_LR = 1.0

#: candidate ratios b/a (mm^2 per deg^2 over mm^2, i.e. deg^-2) of the variance components
RATIO_GRID = np.concatenate([[0.0], np.logspace(-3, 6, 73)])

#: a rotary axis that moved less than this between two consecutive poses (deg, reported
#: joints) is taken as not re-seated: both poses share its positioning error (a robot axis
#: that does not move keeps its backlash and gear seating). The reported joints of a held axis
#: differ by the controller's own noise (~0.001 deg); any real reorientation is far larger.
#: Taking a re-seated axis as shared only adds correlation to the model: a wider bound
SEAT_MOVE_DEG = 0.05


def seat_groups(joints: Any) -> np.ndarray:
    """(N, 2) int: per pose (in measurement order) and rotary axis (azimuth, tilt), the id of
    the axis' seat: consecutive poses whose axis moved less than SEAT_MOVE_DEG share one.
    ``joints``: a sequence of pivotd.joints.Joints or an (N, 5) array (x, y, z mm; az, tilt
    deg). Ids are unique across both axes."""
    q = np.asarray([j.as_array() if hasattr(j, "as_array") else j for j in joints], float)
    n = q.shape[0]
    out = np.zeros((n, 2), dtype=int)
    next_id = 0
    for k in range(2):
        for i in range(n):
            if i > 0 and abs(q[i, 3 + k] - q[i - 1, 3 + k]) < SEAT_MOVE_DEG:
                out[i, k] = out[i - 1, k]
            else:
                out[i, k] = next_id
                next_id += 1
    return out


@dataclass(frozen=True)
class WeightedFit:
    """The TCP from generalised least squares with the estimated pose noise model (flange
    frame mm): tcp_mm, pivot_mm, ratio b/a, the per-coordinate isotropic sigma sqrt(a) (mm),
    M (the TCP block of (A^T V^-1 A)^-1 with V = I + ratio Z Z^T), dof.

    likelihood_ratio: 2 (REML at the ratio - REML at ratio 0); plausible_ratios: the grid
    ratios within RATIO_CONFIDENCE_LR of the best (the bound's range)."""

    tcp_mm: np.ndarray
    pivot_mm: np.ndarray
    ratio: float
    sigma_mm: float
    M: np.ndarray
    dof: int
    likelihood_ratio: float = 0.0
    plausible_ratios: tuple[float, ...] = (0.0,)


def pivot_jacobians(joints: Any, tcp_mm: np.ndarray, geometry: Any) -> np.ndarray:
    """(N, 3, 2): d(pivot position, base mm) / d(azimuth, tilt deg) at each joint position
    (a sequence of pivotd.joints.Joints) for the TCP ``tcp_mm``, by central differences."""
    from pivotd.joints import Joints
    from pivotd.kinematics import forward

    c = np.asarray(tcp_mm, dtype=float)
    out = np.zeros((len(joints), 3, 2))
    h = 1e-3  # deg
    for i, j in enumerate(joints):
        q = j.as_array()
        for k in range(2):
            a, b = q.copy(), q.copy()
            a[3 + k] += h
            b[3 + k] -= h
            Ta = forward(Joints.from_array(a), geometry)
            Tb = forward(Joints.from_array(b), geometry)
            out[i, :, k] = ((Ta[:3, :3] @ c + Ta[:3, 3]) - (Tb[:3, :3] @ c + Tb[:3, 3])) / (2 * h)
    return out


def _stacked(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The stacked system A x = b (3N x 6, x = [tcp; pivot]) of poses P (N, 4, 4)."""
    n = P.shape[0]
    A = np.zeros((3 * n, 6))
    b = np.zeros(3 * n)
    for i, Pi in enumerate(P):
        A[3 * i:3 * i + 3, :3] = Pi[:3, :3]
        A[3 * i:3 * i + 3, 3:] = -np.eye(3)
        b[3 * i:3 * i + 3] = -Pi[:3, 3]
    return A, b


def _rotary_design(J: np.ndarray, seats: np.ndarray) -> np.ndarray:
    """Z (3N x G): the pivot's response to each seat's rotary error (mm per deg); pose i's
    rotary error is J_i u with u's components shared by the poses of one seat."""
    n = J.shape[0]
    Z = np.zeros((3 * n, int(seats.max()) + 1))
    for i in range(n):
        for k in range(2):
            Z[3 * i:3 * i + 3, seats[i, k]] += J[i, :, k]
    return Z


def _gls(A: np.ndarray, b: np.ndarray, ZZ: np.ndarray, ratio: float
         ) -> tuple[np.ndarray, float, float, np.ndarray, np.ndarray]:
    """GLS with V = I + ratio Z Z^T: (x (6,), weighted SS, log det V, the normal matrix
    A^T V^-1 A, V^-1)."""
    V = np.eye(A.shape[0]) + ratio * ZZ
    Vi = np.linalg.inv(V)
    N = A.T @ Vi @ A
    x = np.linalg.solve(N, A.T @ Vi @ b)
    r = b - A @ x
    return x, float(r @ Vi @ r), float(np.linalg.slogdet(V)[1]), N, Vi


def variance_component_fit(poses: np.ndarray, jacobians: np.ndarray,
                           seats: np.ndarray | None = None) -> WeightedFit | None:
    """Fit the TCP with the pose noise a I + b Z Z^T (a: isotropic, mm^2, independent per pose:
    the robot's linear error, the vision; b: the robot's unobserved rotary error, deg^2,
    through each pose's Jacobian J_i, shared by the poses of one axis seat), a and b
    estimated from the residuals by restricted maximum likelihood over the ratio b/a
    (RATIO_GRID). ``poses`` (N, 4, 4): the residual-corrected poses actually used;
    ``seats`` (N, 2): seat_groups of their joints (None: every pose re-seats both axes).

    Why: a robot's unobserved azimuth / tilt error moves the tip by L x angle across the tool
    axis only, much more at large tilts than at the reference pose. Plain least squares
    weights every pose alike and then loses up to half of the achievable accuracy (benchmarks
    /uncertainty.py: ~2x the Cramer-Rao bound on the thesis-like cell); weighting by the
    estimated noise of each pose reaches the bound. A seat shared by several poses is one
    error for all of them: a bias of that group, which only a model that knows the sharing
    can weight and bound. With no rotary error the ratio is 0 and the fit is ordinary least
    squares. None when there are too few poses (3N - 7 < 1).
    """
    P = np.asarray(poses, dtype=float)
    J = np.asarray(jacobians, dtype=float)
    n = P.shape[0]
    dof = 3 * n - 6
    if dof - 1 < 1:
        return None
    if seats is None:
        seats = np.arange(2 * n).reshape(n, 2)
    A, b = _stacked(P)
    Z = _rotary_design(J, np.asarray(seats, dtype=int))
    ZZ = Z @ Z.T
    lls: list[tuple[float, float]] = []
    for ratio in RATIO_GRID:
        try:
            _, ss, logdet, N, _ = _gls(A, b, ZZ, float(ratio))
        except np.linalg.LinAlgError:
            continue
        if not (ss > 0 and math.isfinite(ss)):
            continue
        # REML profile log-likelihood (up to a constant)
        ll = -0.5 * dof * math.log(ss / dof) - 0.5 * logdet - 0.5 * float(np.linalg.slogdet(N)[1])
        lls.append((ll, float(ratio)))
    if not lls:
        return None
    best_ll, ratio = max(lls)
    ll_zero = next((ll for ll, r in lls if r == 0.0), -math.inf)
    plausible = tuple(r for ll, r in lls if 2.0 * (best_ll - ll) <= RATIO_CONFIDENCE_LR)
    x, ss, _, N, _ = _gls(A, b, ZZ, ratio)
    a = ss / (dof - (1 if ratio > 0 else 0))
    M = np.linalg.inv(N)[:3, :3]
    return WeightedFit(tcp_mm=x[:3], pivot_mm=x[3:], ratio=ratio, sigma_mm=math.sqrt(a), M=M,
                       dof=dof - (1 if ratio > 0 else 0),
                       likelihood_ratio=2.0 * (best_ll - ll_zero), plausible_ratios=plausible)


def linear_estimator_bound(L: np.ndarray, A: np.ndarray, b: np.ndarray, ZZ: np.ndarray,
                           ratios: Any, confidence: float = 0.95
                           ) -> tuple[float, np.ndarray, float, int, float]:
    """The bound on the TCP error of the linear estimator x = L b (L A = I; rows 0-2 the TCP)
    when the pose noise is a (I + ratio Z Z^T) for some ratio in ``ratios``: the largest.

    Per ratio: a from the estimator's own residuals r = b - A L b, whose expected square is
    a tr(R V R^T) (R = I - A L), with Satterthwaite's degrees of freedom tr(RVR^T)^2 /
    tr((RVR^T)^2); the TCP covariance a (L V L^T)_tcp; the bound as for least squares
    (norm_bound_factor). Returns (u95 mm, covariance mm^2 (3, 3), noise sigma sqrt(a) mm,
    dof, the ratio that gave it)."""
    n3 = A.shape[0]
    r = b - A @ (L @ b)
    R = np.eye(n3) - A @ L
    best: tuple[float, np.ndarray, float, int, float] | None = None
    for ratio in ratios:
        V = np.eye(n3) + float(ratio) * ZZ
        RV = R @ V @ R.T
        tr = float(np.trace(RV))
        if not tr > 0:
            continue
        a = float(r @ r) / tr
        nu = max(int(round(tr * tr / float(np.trace(RV @ RV)))), 1)
        C = (L @ V @ L.T)[:3, :3]
        C = 0.5 * (C + C.T)
        u = math.sqrt(a) * norm_bound_factor(np.linalg.eigvalsh(C), nu, confidence)
        if best is None or u > best[0]:
            best = (u, a * C, math.sqrt(a), nu, float(ratio))
    if best is None:
        raise np.linalg.LinAlgError("no noise ratio gives a bound")
    return best


def cramer_rao_tcp_mm2(poses: np.ndarray, pose_covariances_mm2: np.ndarray) -> np.ndarray:
    """The Cramer-Rao bound (3x3, mm^2) of the TCP for flange poses ``poses`` (N, 4, 4) whose
    pivot positions carry Gaussian errors of covariance ``pose_covariances_mm2``: (N, 3, 3)
    per pose, independent (base frame), or the whole (3N, 3N) covariance of the stacked
    errors (poses that share an axis seat are correlated). The TCP block of
    (A^T C^-1 A)^-1 with A the stacked [R_i  -I]. For this linear Gaussian model it is the
    covariance of the best (generalised least squares) estimator; used by
    benchmarks/uncertainty.py."""
    P = np.asarray(poses, dtype=float)
    C = np.asarray(pose_covariances_mm2, dtype=float)
    n = P.shape[0]
    if C.shape == (n, 3, 3):
        full = np.zeros((3 * n, 3 * n))
        for i in range(n):
            full[3 * i:3 * i + 3, 3 * i:3 * i + 3] = C[i]
        C = full
    if C.shape != (3 * n, 3 * n):
        raise ValueError(f"pose covariances of shape {C.shape} for {n} poses: expected "
                         f"({n}, 3, 3) or ({3 * n}, {3 * n})")
    A, _ = _stacked(P)
    F = A.T @ np.linalg.solve(C, A)
    return np.linalg.inv(F)[:3, :3]


def rotary_covariance_mm2(jacobians: np.ndarray, seats: np.ndarray,
                          rotary_variance_deg2: float) -> np.ndarray:
    """(3N, 3N): the stacked pivot errors' covariance from rotary errors of variance
    ``rotary_variance_deg2`` per axis seat (one draw per seat, seat_groups), mm^2."""
    Z = _rotary_design(np.asarray(jacobians, dtype=float), np.asarray(seats, dtype=int))
    return rotary_variance_deg2 * (Z @ Z.T)
