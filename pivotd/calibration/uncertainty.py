"""An honest uncertainty of a solved TCP. Pure functions, no I/O; mm unless a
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
from pivotd.calibration.variance import (  # noqa: F401 - re-exported: the bound's API
    BOUND_DRAWS,
    BOUND_SEED,
    CHI3_95,
    MIN_LIKELIHOOD_RATIO,
    RATIO_CONFIDENCE_LR,
    RATIO_GRID,
    SEAT_MOVE_DEG,
    WeightedFit,
    _chi2_over_nu,
    _draws,
    _gls,
    _rotary_design,
    _stacked,
    cramer_rao_tcp_mm2,
    linear_estimator_bound,
    norm_bound_factor,
    pivot_jacobians,
    rotary_covariance_mm2,
    seat_groups,
    variance_component_fit,
    warm_bound_draws,
)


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
