"""An honest uncertainty of a solved TCP (issue 13.4). Pure functions, no I/O; mm unless a
name says otherwise; flange frame.

Model. The stacked solve (pivotd/calibration/tcp.py) is linear least squares: each pose gives
R_i c + t_i - p = e_i with e_i the pose's unexplained error (the robot's unobserved positioning
error, the vision's noise, backlash, drift). With the e_i independent, zero-mean and of equal
variance sigma^2 per coordinate, the TCP estimate has covariance sigma^2 M, M the TCP block of
(A^T A)^-1 (Gauss-Markov). sigma is not known in advance: it is estimated from the observed
residuals, s^2 = sum |r_i|^2 / (3N - 6) with nu = 3N - 6 degrees of freedom, the scaling the
solver already applies to ``tcp_covariance_um``. Where a job repeats poses (the same pose
measured more than once), their spread gives a second estimate of the per-coordinate noise;
the larger of the two is used (a spread larger than the residuals say means noise the
residuals average away; a smaller one cannot lower what the residuals show).

Bound. The 3-D TCP error d has |d|^2 = sigma^2 sum_k lambda_k z_k^2 (lambda_k the eigenvalues
of M, z_k standard normal). Using the estimate s instead of sigma, the pivotal quantity
|d|^2 / s^2 = (sum_k lambda_k z_k^2) / (chi^2_nu / nu) has a distribution that depends on the
lambda_k and nu only; its 95 % quantile q gives ``u95 = s sqrt(q)``, a bound that holds with
95 % probability whatever the true sigma (the small-sample analogue of the chi-square
ellipsoid, for the length of the error rather than a region). q has no closed form (a
weighted sum of chi-squares over a chi-square); it is computed here by a seeded Monte-Carlo
over 2^17 draws (quantile error < 0.5 %), deterministic for the same input. A per-axis sigma
is s sqrt(M_kk) (1 sigma, no small-sample widening: it is a standard deviation, not a bound).

Pose noise with structure (``estimate_with_uncertainty``, the pivot job's path). The e_i are
not alike: the robot's unobserved rotary error moves the pivot by J_i u (J_i the pose's
Jacobian in mm per deg, large at large tilts), and an axis that does not move between two
poses keeps its error, so those poses share u (an axis "seat", seat_groups). The stacked
errors then have covariance a (I + rho Z Z^T), Z the seats' Jacobian columns; rho is
estimated by REML (variance_component_fit). The estimate is generalised least squares at
that rho when the rotary part is beyond doubt, otherwise least squares; in both cases the
bound is that of the linear estimator under the noise model (linear_estimator_bound: a from
its own residuals, Satterthwaite's degrees of freedom), taken at the largest of the rho the
residuals cannot rule out (RATIO_CONFIDENCE_LR): with 8 poses rho is poorly known, and a
bound at the best rho alone under-covers. The pose planner avoids shared seats
(pivotd/calibration/planner.py); the model keeps the bound honest where a plan has them.

The budget (pivotd/calibration/budget.py, docs/uncertainty.md). What no residual can show
(the robot's scale and zero offsets, its backlash, the cameras' nominal scale, the tip's
shape) enters as GUM Type B terms propagated through the estimator actually used; a run
without residual correction gets the bound of its own procedure (the corrected poses' bound
plus the known shift of leaving the residuals out), never the correction's.

Why not the chi-square ellipsoid radius sqrt(lambda_max chi^2_3(0.95)) or s * 2.8: the first
covers far more than 95 % when M is elongated, the second ignores that s is itself uncertain
with 18 degrees of freedom (8 poses), which alone makes a 2-sigma-like bound cover ~91 %.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pivotd.calibration.budget import (
    BudgetTerm,
    TypeBInputs,
    assumptions_line,
    backlash_offsets_mm,
    backlash_terms,
    type_b_terms,
    uncorrected_residual_shift_mm,
)

#: Monte-Carlo draws for the quantile of the bound (2^17)
BOUND_DRAWS = 1 << 17
#: its seed: the bound is a deterministic function of its inputs
BOUND_SEED = 20261217


@dataclass(frozen=True)
class TcpUncertainty:
    """The uncertainty of one TCP solution (flange frame, mm).

    sigma_mm: 1-sigma per axis x, y, z; covariance_mm2: 3x3; u95_mm: 95 % bound on the 3-D
    error |tcp - true|; noise_sigma_mm: the per-coordinate pose noise estimate used (s);
    dof: its degrees of freedom; source: "residuals" or "repeats" (which estimate was the
    larger); residual_sigma_mm / repeat_sigma_mm: both estimates (None if not available).
    """

    sigma_mm: tuple[float, float, float]
    covariance_mm2: tuple[tuple[float, ...], ...]
    u95_mm: float
    confidence: float
    noise_sigma_mm: float
    dof: int
    source: str
    residual_sigma_mm: float
    repeat_sigma_mm: float | None = None
    systematic_u95_mm: float = 0.0
    statistical_u95_mm: float = 0.0
    estimator: str = "least squares"
    rotary_ratio: float = 0.0
    type_b_u95_mm: float = 0.0
    bias_u95_mm: float = 0.0
    budget: tuple[BudgetTerm, ...] = ()
    assumptions: str = ""
    bound_model: str = "least squares: the solve's residuals"

    def to_json_dict(self) -> dict[str, Any]:
        return {
            "tcp_sigma_mm": [round(v, 9) for v in self.sigma_mm],
            "tcp_u95_mm": round(self.u95_mm, 9),
            "confidence": self.confidence,
            "tcp_covariance_mm2": [[float(f"{v:.6e}") for v in row]
                                   for row in self.covariance_mm2],
            "noise_sigma_mm": round(self.noise_sigma_mm, 9),
            "dof": self.dof,
            "source": self.source,
            "residual_sigma_mm": round(self.residual_sigma_mm, 9),
            "statistical_u95_mm": round(self.statistical_u95_mm, 9),
            "systematic_u95_mm": self.systematic_u95_mm,
            "estimator": self.estimator,
            "rotary_variance_ratio_mm2_per_deg2": float(f"{self.rotary_ratio:.4g}"),
            "repeat_sigma_mm": (None if self.repeat_sigma_mm is None
                                else round(self.repeat_sigma_mm, 9)),
            "type_b_u95_mm": round(self.type_b_u95_mm, 9),
            "bias_u95_mm": round(self.bias_u95_mm, 9),
            "budget": [t.to_json_dict() for t in self.budget],
            "assumptions": self.assumptions,
            "bound_model": self.bound_model,
            "definition": "u95: 95 % bound on the 3-D TCP error: the solve's covariance scaled "
                          "by the residuals (weighted chi-square over chi-square quantile), "
                          "combined in quadrature with the systematic allowance and the Type B "
                          "terms, bias limits and known uncorrected biases added linearly "
                          "(budget)",
        }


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


def tcp_uncertainty(solution: Any, repeat_sigma_mm: float | None = None,
                    repeat_dof: int = 0, confidence: float = 0.95,
                    systematic_u95_mm: float = 0.0) -> TcpUncertainty | None:
    """The uncertainty of a :class:`pivotd.calibration.tcp.TcpSolution` (least squares).

    ``repeat_sigma_mm`` (per coordinate, mm) with ``repeat_dof`` degrees of freedom: the
    spread of repeated poses where the job has any. ``systematic_u95_mm``: a 95 % bound of
    the error no residual can show (GUM type B: the imaging pipeline's validated bias),
    combined in quadrature. Returns None when it cannot be known (no degrees of freedom
    left, non-finite figures): the caller must then not claim a bound.
    """
    dof = int(3 * solution.poses_used - 6)
    if dof <= 0:
        return None
    cov_um2 = np.asarray(solution.tcp_covariance_um, dtype=float)
    if cov_um2.shape != (3, 3) or not np.all(np.isfinite(cov_um2)):
        return None
    ss_mm2 = float(solution.rms_per_coordinate_mm) ** 2 * 3 * solution.poses_used
    s2 = ss_mm2 / dof
    if not math.isfinite(s2) or s2 <= 0:
        return None
    # M = (A^T A)^-1 TCP block: the solver's covariance divided by its own s^2
    M = cov_um2 * 1e-6 / s2
    return _bound(M, math.sqrt(s2), dof, repeat_sigma_mm, repeat_dof, confidence,
                  systematic_u95_mm, "least squares", 0.0)


def _bound(M: np.ndarray, s_res: float, dof: int, repeat_sigma: float | None,
           repeat_dof: int, confidence: float, systematic_u95_mm: float, estimator: str,
           ratio: float) -> TcpUncertainty:
    source, s, nu = "residuals", s_res, dof
    if repeat_sigma is not None and math.isfinite(repeat_sigma) and repeat_dof > 0 \
            and repeat_sigma > s:
        source, s, nu = "repeats", float(repeat_sigma), int(repeat_dof)
    M = 0.5 * (M + M.T)
    stat = float(s * norm_bound_factor(np.linalg.eigvalsh(M), nu, confidence))
    return _with_systematic(stat, s * s * M, s, nu, source, s_res, confidence,
                            systematic_u95_mm, estimator, ratio, repeat_sigma)


def _with_systematic(stat: float, cov_stat: np.ndarray, s: float, nu: int, source: str,
                     s_res: float, confidence: float, systematic_u95_mm: float,
                     estimator: str, ratio: float,
                     repeat_sigma: float | None = None) -> TcpUncertainty:
    """The TcpUncertainty of a statistical bound ``stat`` (mm) and covariance ``cov_stat``
    (mm^2) with the systematic allowance combined in quadrature."""
    sys95 = max(float(systematic_u95_mm), 0.0)
    # the systematic allowance as an isotropic per-axis sigma with the same 95 % length
    cov = cov_stat + np.eye(3) * (sys95 / CHI3_95) ** 2
    sigma = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return TcpUncertainty(
        sigma_mm=tuple(float(v) for v in sigma),  # type: ignore[arg-type]
        covariance_mm2=tuple(tuple(float(v) for v in row) for row in cov),
        u95_mm=float(math.hypot(stat, sys95)), confidence=confidence, noise_sigma_mm=float(s),
        dof=int(nu), source=source, residual_sigma_mm=float(s_res),
        repeat_sigma_mm=None if repeat_sigma is None else float(repeat_sigma),
        systematic_u95_mm=sys95, statistical_u95_mm=float(stat), estimator=estimator,
        rotary_ratio=float(ratio))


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


def _combined(L: np.ndarray, A: np.ndarray, b: np.ndarray, ZZ: np.ndarray, ratios: Any,
              estimator: str, confidence: float, systematic_u95_mm: float,
              terms: list[BudgetTerm], type_b_cov: np.ndarray, bias_mm: float,
              shift_mm: np.ndarray | None, bound_model: str) -> TcpUncertainty:
    """The bound of the estimator L (rows 0-2 the TCP) of the corrected system A x = b under
    the noise a (I + ratio Z Z^T) (linear_estimator_bound), with the Type B budget: the
    standard-uncertainty terms (``type_b_cov``, mm^2) and the vision's systematic allowance
    in quadrature, the bias limits (``bias_mm``) and a known uncorrected shift (``shift_mm``,
    the estimate reported minus that of L on b) linearly."""
    stat, cov_stat, s, nu, ratio = linear_estimator_bound(L, A, b, ZZ, ratios, confidence)
    # the statistical part split for the budget: the independent pose noise and the rotary
    # component, each as its own 95 % length (their combination is ``stat``, not their sum)
    C_iso = (L @ L.T)[:3, :3]
    C_rot = ratio * (L @ ZZ @ L.T)[:3, :3]
    parts = [("pose noise (vision, robot repeatability)", C_iso)]
    if ratio > 0.0:
        parts.append(("robot rotary error (unobserved)", C_rot))
    rows = [BudgetTerm(name, "type A", None, f"s = {s * 1e3:.3g} um, {nu} dof",
                       s * norm_bound_factor(np.linalg.eigvalsh(0.5 * (C + C.T)), nu,
                                             confidence), "quadrature")
            for name, C in parts]
    sys95 = max(float(systematic_u95_mm), 0.0)
    rows.append(BudgetTerm("vision systematic (validated)", "type B",
                           "calibration.uncertainty.systematic_u95_mm",
                           f"{sys95 * 1e3:g} um (95 %)", sys95, "quadrature"))
    cov_b = 0.5 * (type_b_cov + type_b_cov.T)
    b95 = (norm_bound_factor(np.clip(np.linalg.eigvalsh(cov_b), 0.0, None), None, confidence)
           if np.any(cov_b) else 0.0)
    rows.extend(terms)
    linear = float(bias_mm)
    if shift_mm is not None:
        shift = float(np.linalg.norm(shift_mm))
        linear += shift
        rows.append(BudgetTerm("measured residuals not corrected (known bias)", "bias",
                               "calibration.residual_correction", "false", shift, "linear",
                               sensitivity_mm=tuple(float(v) for v in shift_mm)))
    random95 = math.sqrt(stat * stat + sys95 * sys95 + b95 * b95)
    u = _with_systematic(stat, cov_stat + cov_b, s, nu, "residuals", s, confidence,
                         systematic_u95_mm, estimator, ratio)
    return dataclasses.replace(u, u95_mm=random95 + linear, type_b_u95_mm=b95,
                               bias_u95_mm=linear, budget=tuple(rows),
                               assumptions=assumptions_line(rows), bound_model=bound_model)


def estimate_with_uncertainty(solution: Any, poses: np.ndarray, residuals_mm: np.ndarray | None,
                              joints: Any, geometry: Any, weighted: bool = True,
                              confidence: float = 0.95, systematic_u95_mm: float = 0.0,
                              residual_correction: bool = True,
                              type_b: TypeBInputs | None = None
                              ) -> tuple[Any, TcpUncertainty | None]:
    """The TCP solution to report and its uncertainty with its budget (pivotd/calibration/
    budget.py).

    ``solution``: the least-squares TcpSolution of ``poses`` (N, 4, 4, uncorrected, in
    measurement order), solved with the measured ``residuals_mm`` (N, 3) subtracted when
    ``residual_correction``, from the poses as they are otherwise; ``joints``: the N
    reported joint positions (for the rotary Jacobians and the axis seats, seat_groups;
    ``geometry`` the daemon's kinematics). With ``weighted``, the pose noise is modelled as
    isotropic plus the rotary axes' error (variance_component_fit): with the correction on,
    the variance-component fit replaces the TCP and pivot when it finds a rotary component
    beyond doubt (MIN_LIKELIHOOD_RATIO; the solution's other figures stay those of least
    squares, ``method`` says so), and the bound of the estimate reported is the largest over
    the noise ratios the residuals allow (linear_estimator_bound, RATIO_CONFIDENCE_LR).
    Without ``weighted``: independent isotropic pose noise.

    The statistical bound is always that of the residual-corrected poses: their residuals
    are what the model's noise is. Without the correction (``residual_correction`` false,
    the thesis' procedure) the reported least-squares TCP is the corrected one shifted by
    the known -L r, which the bound adds linearly; without measured residuals such a run
    has no model and gets no bound (None). ``type_b``: the budget's Type B inputs (None:
    none given, every one assumed zero and named).
    """
    type_b = type_b or TypeBInputs(residual_correction=residual_correction)
    if residuals_mm is None:
        if not residual_correction:
            return solution, None  # no measured residuals: nothing to model the run by
        residuals = np.zeros((len(poses), 3))
    else:
        residuals = np.asarray(residuals_mm, dtype=float)
    P = np.array(poses, dtype=float)
    P[:, :3, 3] -= residuals
    used = np.asarray(solution.used_mask, dtype=bool)
    if used.shape != (P.shape[0],):
        used = np.ones(P.shape[0], dtype=bool)
    if int(used.sum()) * 3 - 6 <= 0:
        return solution, None
    joints = list(joints)
    used_joints = [j for j, u in zip(joints, used, strict=True) if u]
    # seats over the whole sequence (a rejected pose between two others still moved them)
    seats = seat_groups(joints)[used]
    J_all = pivot_jacobians(joints, solution.tcp_mm, geometry)
    J = J_all[used]
    # the robot's backlash, where its play is given: each pose's true pivot position
    backlash = backlash_offsets_mm(type_b, J_all)
    if backlash is not None:
        P[:, :3, 3] += backlash
    A, b = _stacked(P[used])
    fit = None
    if weighted:
        try:
            fit = variance_component_fit(P[used], J, seats)
        except np.linalg.LinAlgError:
            fit = None
        if fit is not None and not np.all(np.isfinite(fit.M)):
            fit = None
    if fit is not None:
        Z = _rotary_design(J, seats)
        ZZ = Z @ Z.T
        ratios: Any = fit.plausible_ratios
    else:
        ZZ = np.zeros((A.shape[0], A.shape[0]))
        ratios = (0.0,)
    refined, estimator = solution, "least squares"
    try:
        if residual_correction and fit is not None and fit.ratio > 0.0 \
                and fit.likelihood_ratio >= MIN_LIKELIHOOD_RATIO:
            Vi = np.linalg.inv(np.eye(A.shape[0]) + fit.ratio * ZZ)
            L = np.linalg.solve(A.T @ Vi @ A, A.T @ Vi)
            refined = dataclasses.replace(solution, tcp_mm=fit.tcp_mm, pivot_mm=fit.pivot_mm,
                                          method=f"{solution.method}+weighted")
            estimator = "weighted least squares (variance components)"
        else:
            L = np.linalg.solve(A.T @ A, A.T)
    except np.linalg.LinAlgError:
        return solution, None
    if backlash is not None:
        # the estimate of the backlash-corrected poses (the residuals applied or not)
        x = L @ (b if residual_correction else b - residuals[used].reshape(-1))
        refined = dataclasses.replace(refined, tcp_mm=x[:3], pivot_mm=x[3:],
                                      method=f"{refined.method}+backlash")
    q = np.asarray([j.as_array()[:3] for j in used_joints], dtype=float)
    terms, cov_b, bias = type_b_terms(L[:3], q, J, residuals[used], type_b)
    rows, cov_backlash = backlash_terms(L[:3], None if backlash is None else backlash[used],
                                        type_b)
    terms[3:3] = rows
    cov_b = cov_b + cov_backlash
    shift = None
    if residual_correction:
        model = ("residual-corrected poses: the solve's residuals (weighted chi-square over "
                 "chi-square quantile), Type B terms in quadrature, bias limits linearly")
    else:
        shift = uncorrected_residual_shift_mm(L[:3], residuals[used])
        model = ("no residual correction: the bound of the residual-corrected poses plus the "
                 "known shift of leaving the measured residuals uncorrected (linearly)")
    try:
        u = _combined(L, A, b, ZZ, ratios, estimator, confidence, systematic_u95_mm, terms,
                      cov_b, bias, shift, model)
    except np.linalg.LinAlgError:
        return solution, None
    if not (math.isfinite(u.u95_mm) and u.u95_mm > 0):
        return solution, None
    return refined, u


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
