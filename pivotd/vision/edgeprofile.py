"""Where the geometric edge lies in a blurred, possibly haloed edge profile.

The mid-level iso-contour (:mod:`pivotd.vision.subpixel`) is the geometric edge only for a
symmetric step: a bright fringe outside the silhouette (the diffraction fringe of a backlit
edge, light scattered by the tool) lifts the outer half of the profile and moves the mid level
towards the tool, by a fraction of a pixel that depends on the fringe, not on the tool. The
model fitted here is the same along the whole silhouette (one optical system), so it is fitted
once per view to every pixel near the edge (the oversampled edge-spread function, as in the
slanted-edge method of ISO 12233):

    v(u) = t + (b - t) Phi(u / sigma) + b h E(u; w, sigma),     u = s - e

with ``s`` the signed distance (px, > 0 outside the tool) of a pixel from the mid-level edge
along the edge normal, ``t`` / ``b`` the normalised tool and background levels, ``sigma`` the
Gaussian blur of the profile (optics and the analysis blur), and ``E`` a fringe ``h exp(-u / w)``
starting at the geometric edge (``u >= 0``) blurred by the same Gaussian:
``E = exp(-u^2 / (2 sigma^2)) erfcx((sigma / w - u / sigma) / sqrt 2) / 2``. ``e`` (px) is then
where the geometric edge lies relative to the mid-level edge. With no fringe ``h`` fits to 0 and
``e`` to the blurred step's own offset (0 for a straight edge).

On a curved edge the Gaussian-blurred disc crosses any level slightly inside the circle
(a convex silhouette covers less than half of the PSF at its edge): the iso-contour's radius
is about ``sigma^2 / (2 R)`` too small, the centre unbiased. The straight-edge model cannot see
that (the profile has the same shape, only shifted), so it is added to a fitted circle's
radius: :meth:`EdgeProfile.curvature_correction_px`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import leastsq
from scipy.special import erfcx, ndtr

from pivotd.errors import VisionError

_SQRT2 = math.sqrt(2.0)
_SQRT2PI = math.sqrt(2.0 * math.pi)
# parameter order: e (px), sigma (px), t, b, h0, h1, w (px); the fits' free parameters
_FREE_H0 = np.array([True, True, True, True, True, False, True])
_FREE_H1 = np.array([True, True, True, True, False, True, True])
# the fringe is kept when it explains the profile much better than the plain step (see
# fit_edge_profile): on the renderer's views the statistic is <= 120 without a fringe (a
# spurious fringe there moves the edge by < 0.02 px) and >= 4000 with the faintest one tried
# (15 %, 0.8 px under a 1.6 px blur)
FRINGE_MIN_LIKELIHOOD_RATIO = 500.0
# the rising fringe term is used when it improves on the edge-attached one by this much (a
# fringe peaking away from the edge, e.g. a ring 1.5 px out: ~200-250)
RISING_MIN_LIKELIHOOD_RATIO = 100.0


@dataclass(frozen=True)
class EdgeProfile:
    """The fitted edge-spread model of one view (see the module docstring).

    ``offset_px``: geometric edge minus the mid-level edge along the outward normal (px);
    ``blur_px``: Gaussian sigma of the profile (px); ``tool_level`` / ``background_level``:
    normalised levels; ``halo_amplitude`` (relative to the background) and ``halo_width_px``
    (decay length, px) of the fringe; ``offset_sigma_px``: 1-sigma uncertainty of the offset
    from the fit's covariance (px); ``samples``: pixels fitted; ``fringe_likelihood_ratio``:
    how much better the model with the fringe fits than the plain step (chi^2 drop).
    """

    offset_px: float
    blur_px: float
    tool_level: float
    background_level: float
    halo_amplitude: float
    halo_rise: float
    halo_width_px: float
    offset_sigma_px: float
    samples: int
    fringe_likelihood_ratio: float = 0.0

    def curvature_correction_px(self, radius_px: float) -> float:
        """How much (px) the edge of a circle of ``radius_px`` lies outside the iso-contour of
        the blurred disc: ``blur_px^2 / (2 R)``; added to a fitted circle's radius."""
        if not radius_px > 0:
            return 0.0
        return self.blur_px * self.blur_px / (2.0 * radius_px)


def _terms(params: np.ndarray, s: np.ndarray):
    e, sigma, _, _, _, _, w = params
    u = s - e
    x = u / sigma
    z = np.clip((sigma / w - x) / _SQRT2, -25.0, None)
    gauss = np.exp(-0.5 * x * x)
    pdf = gauss / _SQRT2PI
    f0 = 0.5 * gauss * erfcx(z)  # the blurred exp(-u / w), u >= 0
    shape1 = u / w - (sigma / w) ** 2
    f1 = f0 * shape1 + pdf * sigma / w  # the blurred (u / w) exp(-u / w), u >= 0
    return u, x, ndtr(x), pdf, f0, f1, shape1


def _step_terms(params: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the blurred step's cdf, the Gaussian density) at ``s``: what the model needs without
    a fringe (h0 = h1 = 0), the common case, without the fringe's erfcx terms."""
    e, sigma = params[0], params[1]
    x = (s - e) / sigma
    return ndtr(x), np.exp(-0.5 * x * x) / _SQRT2PI


def profile_model(params: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The model's normalised grey value at signed distances ``s`` (px, > 0 outside)."""
    _, _, t, b, h0, h1, _ = params
    if h0 == 0.0 and h1 == 0.0:
        return t + (b - t) * _step_terms(params, s)[0]
    _, _, cdf, _, f0, f1, _ = _terms(params, s)
    return t + (b - t) * cdf + b * (h0 * f0 + h1 * f1)


def step_jacobian(params: np.ndarray, s: np.ndarray) -> np.ndarray:
    """d model / d (e, sigma, t, b) at ``s`` (N x 4) with no fringe (h0 = h1 = 0): the
    first four columns of :func:`profile_jacobian` there."""
    _, sigma, t, b = params[:4]
    cdf, pdf = _step_terms(params, s)
    jac = np.empty((s.size, 4))
    jac[:, 0] = -(b - t) * pdf / sigma
    jac[:, 1] = jac[:, 0] * ((s - params[0]) / sigma)
    jac[:, 2] = 1.0 - cdf
    jac[:, 3] = cdf
    return jac


def profile_jacobian(params: np.ndarray, s: np.ndarray) -> np.ndarray:
    """d model / d (e, sigma, t, b, h0, h1, w) at ``s`` (N x 7), in closed form. With phi the
    Gaussian density of x = u / sigma, F0 the blurred exp(-u / w) and A = u / w - sigma^2 /
    w^2: dF0/du = phi / sigma - F0 / w, dF0/dsigma = F0 sigma / w^2 - phi (u / sigma^2 +
    1 / w), dF0/dw = F0 (u / w^2 - sigma^2 / w^3) + phi sigma / w^2; F1 = w dF0/dw =
    F0 A + phi sigma / w and its derivatives by the product rule."""
    _, sigma, t, b, h0, h1, w = params
    u, x, cdf, pdf, f0, f1, shape1 = _terms(params, s)
    d0_du = pdf / sigma - f0 / w
    d0_ds = f0 * sigma / (w * w) - pdf * (u / (sigma * sigma) + 1.0 / w)
    d0_dw = f1 / w
    d1_du = d0_du * shape1 + f0 / w - x * pdf / w
    d1_ds = d0_ds * shape1 - 2.0 * sigma * f0 / (w * w) + pdf * (1.0 + x * x) / w
    d1_dw = d0_dw * shape1 + f0 * (-u / (w * w) + 2.0 * sigma * sigma / w ** 3) \
        - sigma * pdf / (w * w)
    jac = np.empty((s.size, 7))
    jac[:, 0] = -(b - t) * pdf / sigma - b * (h0 * d0_du + h1 * d1_du)
    jac[:, 1] = -(b - t) * pdf * x / sigma + b * (h0 * d0_ds + h1 * d1_ds)
    jac[:, 2] = 1.0 - cdf
    jac[:, 3] = cdf + h0 * f0 + h1 * f1
    jac[:, 4] = b * f0
    jac[:, 5] = b * f1
    jac[:, 6] = b * (h0 * d0_dw + h1 * d1_dw)
    return jac


def _to_params(q: np.ndarray) -> np.ndarray:
    """Model parameters from the unconstrained fit variables (e, ln sigma, t, b, sqrt h0,
    sqrt h1, ln w): the blur and the fringe width stay positive, the fringe bright."""
    return np.array([q[0], math.exp(q[1]), q[2], q[3], q[4] * q[4], q[5] * q[5],
                     math.exp(q[6])])


def _to_free(p: np.ndarray) -> np.ndarray:
    return np.array([p[0], math.log(p[1]), p[2], p[3], math.sqrt(max(p[4], 0.0)),
                     math.sqrt(max(p[5], 0.0)), math.log(p[6])])


def _fit(s: np.ndarray, values: np.ndarray, weight: np.ndarray, start: np.ndarray,
         free: np.ndarray):
    """Weighted least squares (MINPACK Levenberg-Marquardt, analytic Jacobian) of the
    parameters flagged ``free`` (the rest fixed at ``start``): (parameters, 1-sigma of each
    from the covariance, chi^2)."""
    q_start = _to_free(start)

    def unpack(q: np.ndarray) -> np.ndarray:
        full = q_start.copy()
        full[free] = q
        return full

    def residual(q: np.ndarray) -> np.ndarray:
        return (profile_model(_to_params(unpack(q)), s) - values) * weight

    step_only = not free[4:].any() and start[4] == 0.0 and start[5] == 0.0

    def jacobian(q: np.ndarray) -> np.ndarray:
        full = unpack(q)
        p = _to_params(full)
        if step_only:  # the plain blurred step: its four parameters only
            jac = step_jacobian(p, s)
            jac[:, 1] *= p[1]
            return jac[:, free[:4]] * weight[:, None]
        jac = profile_jacobian(p, s)
        jac[:, 1] *= p[1]
        jac[:, 4] *= 2.0 * full[4]
        jac[:, 5] *= 2.0 * full[5]
        jac[:, 6] *= p[6]
        return jac[:, free] * weight[:, None]

    # MINPACK's lmder as least_squares(method="lm") calls it (its tolerances, 40 evaluations,
    # automatic scaling), through leastsq: least_squares' function wrappers cost ~0.3 ms a
    # fit, half of it, for the same iterations and the same result
    x, _, info, _, _ = leastsq(residual, q_start[free], Dfun=jacobian, full_output=True,
                               ftol=1e-8, xtol=1e-8, gtol=1e-8, maxfev=40)
    full = unpack(np.atleast_1d(x))
    p = _to_params(full)
    sig = np.full(p.size, np.nan)
    chi2 = float(np.sum(info["fvec"] ** 2))
    jac_x = jacobian(np.atleast_1d(x))
    try:
        cov = np.linalg.pinv(jac_x.T @ jac_x)
        dof = max(s.size - int(free.sum()), 1)
        # the bins' medians are correlated by the blur: scale by the fit's own chi^2
        sig_q = np.sqrt(np.maximum(np.diag(cov), 0.0) * max(chi2 / dof, 1.0))
        sig[np.flatnonzero(free)] = sig_q
        sig[1] *= p[1]  # back to px (the offset, the one reported, needs no change)
    except np.linalg.LinAlgError:
        pass
    return p, sig, chi2


def fit_edge_profile(s: np.ndarray, medians: np.ndarray, counts: np.ndarray, noise: float,
                     tool_level: float, blur_px: float) -> EdgeProfile:
    """Fit the edge model to a sampled profile: at signed distances ``s`` (px from the
    mid-level edge, > 0 outside) the median normalised grey level ``medians`` of ``counts``
    samples whose single-sample noise is ``noise``. ``tool_level`` and ``blur_px`` start the
    fit.

    Medians keep dust, a corner or a second object near the edge out; each distance is
    weighted by its number of samples over the noise. First the plain blurred step (h = 0),
    then with the fringe; the fringe is kept when the likelihood ratio of the two nested fits
    (the drop of chi^2) is at least ``FRINGE_MIN_LIKELIHOOD_RATIO``: a profile with no fringe
    does not get a spurious one (a fringe much narrower than the blur trades against the edge
    offset, the one direction the profile cannot resolve well). Raises VisionError with too
    few samples.
    """
    s = np.asarray(s, dtype=float)
    medians = np.asarray(medians, dtype=float)
    counts = np.asarray(counts, dtype=float)
    ok = np.isfinite(medians) & (counts > 0)
    if ok.sum() < 20 or counts[ok].sum() < 200:
        raise VisionError(f"edge profile: only {int(counts[ok].sum())} samples near the edge")
    s, medians, counts = s[ok], medians[ok], counts[ok]
    sigma0 = float(np.clip(blur_px, 0.5, 6.0))
    start = np.array([0.0, sigma0, float(np.clip(tool_level, -0.4, 1.1)), 1.0, 0.0, 0.0,
                      max(sigma0, 1.5)])
    # the variance of a median is pi / 2 that of a mean
    weight = np.sqrt(counts / (0.5 * math.pi)) / max(noise, 1e-3)
    step_free = np.array([True, True, True, True, False, False, False])
    p, sig, chi2_step = _fit(s, medians, weight, start, step_free)
    # the edge-attached fringe first; the rising term only when it explains the profile much
    # better still (the two trade against the offset when both fit about equally well: on
    # the renderer's halos the rising term gains <= 25, and moves the edge by up to 0.15 px)
    pf, sigf, chi2_fringe = p, sig, chi2_step
    # the likelihood ratio cannot exceed the step's own chi^2: a profile the step explains
    # that well needs no fringe fit (the common case, no halo: it costs ~1.5 ms)
    if chi2_step >= FRINGE_MIN_LIKELIHOOD_RATIO:
        start_fringe = p.copy()
        start_fringe[4], start_fringe[6] = 0.1, max(p[1], 1.0)
        pf, sigf, chi2_fringe = _fit(s, medians, weight, start_fringe, _FREE_H0)
        if chi2_step - chi2_fringe >= FRINGE_MIN_LIKELIHOOD_RATIO:
            start_rising = p.copy()
            start_rising[5], start_rising[6] = 0.1, max(p[1], 1.0)
            rising = _fit(s, medians, weight, start_rising, _FREE_H1)
            if chi2_fringe - rising[2] >= RISING_MIN_LIKELIHOOD_RATIO:
                pf, sigf, chi2_fringe = rising
    ratio = chi2_step - chi2_fringe
    fringe = ratio >= FRINGE_MIN_LIKELIHOOD_RATIO and abs(pf[0]) < 4.0
    if fringe:
        p, sig = pf, sigf
    return EdgeProfile(offset_px=float(p[0]), blur_px=float(p[1]), tool_level=float(p[2]),
                       background_level=float(p[3]),
                       halo_amplitude=float(p[4]) if fringe else 0.0,
                       halo_rise=float(p[5]) if fringe else 0.0,
                       halo_width_px=float(p[6]) if fringe else 0.0,
                       offset_sigma_px=float(sig[0]), samples=int(counts.sum()),
                       fringe_likelihood_ratio=float(ratio))
