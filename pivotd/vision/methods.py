"""The six data-selection methods (thesis 7.1, Program 9) and their registry.

Each method takes the tip-area edge points and returns a boolean mask of the points that
define the pivot. The three regressions model the radius of the points about the raw
circle's centre as a function of the polar angle (a circle is a constant there, a wear flat,
dust or a bump are deviations) and keep the points within ``selection_k`` prediction standard
deviations of the curve (ridge: from its hat matrix; Bayesian ridge: its predictive std; SVR:
its held-out residual std); RANSAC keeps the inliers of the best 3-point circle; curvature
thresholding keeps runs of points of plausible signed Menger curvature; raw keeps all.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pivotd.vision.config import ALL_METHODS, VisionConfig
from pivotd.vision.robust import median, robust_sigma
from pivotd.vision.types import Circle


@dataclass(frozen=True)
class TipData:
    """Tip-area edge points of one view (image px) and what the methods need about them.

    ``points``: N x 2, ordered along the contour. ``body_dir``: unit vector tip -> body.
    ``rough``: the geometric circle fit to all points. ``inside``: maps N x 2 points to a
    bool array, True inside the tool silhouette. ``pixel_edges``: the points are the pixel
    contour (thesis) rather than sub-pixel edges. ``outline`` (M x 2 px, ordered) and
    ``outline_index`` (N indices of ``points`` into it): the whole searched outline, for the
    curvature over the whole outline (Program 9); None: the points are all there is.
    """

    points: np.ndarray
    body_dir: tuple[float, float]
    rough: Circle
    inside: Callable[[np.ndarray], np.ndarray]
    pixel_edges: bool = False
    outline: np.ndarray | None = None
    outline_index: np.ndarray | None = None


def _polar(tip: TipData) -> tuple[np.ndarray, np.ndarray]:
    """(polar angle scaled to about [-1, 1], radius in px) about the rough centre."""
    dx = tip.points[:, 0] - tip.rough.cx
    dy = tip.points[:, 1] - tip.rough.cy
    tx, ty = -tip.body_dir[0], -tip.body_dir[1]  # towards the tip
    phi = np.arctan2(tx * dy - ty * dx, tx * dx + ty * dy)
    return phi / (math.pi / 2), np.hypot(dx, dy)




def _accept(res: np.ndarray, sigma: np.ndarray | float, cfg: VisionConfig) -> np.ndarray:
    return np.abs(res) <= np.maximum(cfg.selection_k * sigma, cfg.selection_floor_px)


def select_poly(tip: TipData, cfg: VisionConfig) -> np.ndarray:
    """Regularised (ridge) polynomial regression of radius over angle; the acceptance
    distance at point i is the prediction standard deviation ``sigma sqrt(1 + h_ii)``, with
    ``h_ii`` the diagonal of the ridge hat matrix X (X'X + P)^-1 X' (the uncertainty of the
    curve at that angle plus the noise) and ``sigma`` the robust (MAD) residual std."""
    s, rho = _polar(tip)
    design = np.vander(s, cfg.poly_degree + 1, increasing=True)
    mean = rho.mean()
    penalty = cfg.poly_alpha * len(s) * np.eye(design.shape[1])
    penalty[0, 0] = 0.0  # the intercept is not shrunk
    gram_inv = np.linalg.inv(design.T @ design + penalty)  # (degree + 1)^2: cheap
    proj = design @ gram_inv  # N x (degree + 1); the hat matrix is proj @ design.T
    res = rho - mean - proj @ (design.T @ (rho - mean))
    leverage = (proj * design).sum(axis=1)  # h_ii, without forming the N x N hat matrix
    return _accept(res, robust_sigma(res) * np.sqrt(1.0 + leverage), cfg)


def bayesian_ridge(design: np.ndarray, y: np.ndarray, max_iter: int = 300, tol: float = 1e-3,
                   prior: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """(prediction, predictive std) at the rows of ``design`` (N x F) of a Bayesian ridge
    regression of ``y`` (N) with an intercept: MacKay's evidence iteration for the noise
    precision alpha and the weight precision lambda (Gamma(``prior``, ``prior``) hyper-priors
    on both), as scikit-learn's ``BayesianRidge`` with its defaults computes it - the same
    steps in the same order, without its per-call validation (about 0.5 ms per view, a third
    of a locate's whole budget above the OpenCV floor)."""
    x_offset = design.mean(axis=0)
    y_offset = y.mean()
    x = design - x_offset
    yc = y - y_offset
    n, f = x.shape
    eps = np.finfo(np.float64).eps
    alpha = 1.0 / (y.var() + eps)
    lam = 1.0
    xt_y = x.T @ yc
    u, s, vh_full = np.linalg.svd(x, full_matrices=n < f)
    eig = s ** 2
    eig_full = np.zeros(f)
    eig_full[:len(s)] = eig
    vh = vh_full[:len(s)]

    def posterior_mean(alpha: float, lam: float) -> tuple[np.ndarray, float]:
        if n > f:
            coef = np.linalg.multi_dot([vh.T, vh / (eig + lam / alpha)[:, None], xt_y])
        else:
            coef = np.linalg.multi_dot([x.T, u / (eig + lam / alpha)[None, :], u.T, yc])
        return coef, float(np.sum((yc - x @ coef) ** 2))

    coef_old = None
    for it in range(max_iter):
        coef, sse = posterior_mean(alpha, lam)
        gamma = np.sum((alpha * eig) / (lam + alpha * eig))
        lam = (gamma + 2 * prior) / (np.sum(coef ** 2) + 2 * prior)
        alpha = (n - gamma + 2 * prior) / (sse + 2 * prior)
        if it != 0 and np.sum(np.abs(coef_old - coef)) < tol:
            break
        coef_old = coef
    coef, _ = posterior_mean(alpha, lam)
    sigma = vh_full.T @ (vh_full / (alpha * eig_full + lam)[:, None])
    std = np.sqrt(((x @ sigma) * x).sum(axis=1) + 1.0 / alpha)
    return x @ coef + y_offset, std


def select_bayes(tip: TipData, cfg: VisionConfig) -> np.ndarray:
    """Bayesian ridge regression of radius over angle (:func:`bayesian_ridge`); the
    acceptance distance is the predictive standard deviation (noise plus weight
    uncertainty) at each point."""
    s, rho = _polar(tip)
    design = np.vander(s, cfg.poly_degree + 1, increasing=True)[:, 1:]
    y = rho - rho.mean()
    pred, std = bayesian_ridge(design, y)
    res = y - pred
    return _accept(res, std, cfg)


def select_svr(tip: TipData, cfg: VisionConfig) -> np.ndarray:
    """Support vector regression (RBF) of radius over angle, trained on an even subsample
    (libsvm cost grows faster than quadratically with the points).

    An SVR has no predictive variance; the acceptance distance is its out-of-sample
    prediction error: the robust (MAD) std of the residuals at the points it was not trained
    on (every other point is held out when the subsample would be the whole tip area), the
    same for every point - the analogue of ``sigma sqrt(1 + h_ii)`` with a flat leverage."""
    import sklearn
    from sklearn.svm import SVR

    s, rho = _polar(tip)
    n = len(s)
    if n >= cfg.svr_max_points + _SVR_MIN_HELD_OUT:
        take = np.linspace(0, n - 1, cfg.svr_max_points).round().astype(int)
    else:
        take = np.arange(0, n, 2)
    held_out = np.ones(n, dtype=bool)
    held_out[take] = False
    mean = median(rho)
    model = SVR(kernel="rbf", C=cfg.svr_c, gamma=cfg.svr_gamma, epsilon=cfg.svr_epsilon_px)
    # the inputs are finite floats built here: scikit-learn's per-call checks (a third of
    # the fit's time on 80 points) are skipped
    with warnings.catch_warnings(), sklearn.config_context(assume_finite=True,
                                                           skip_parameter_validation=True):
        warnings.simplefilter("ignore")
        model.fit(s[take, None], rho[take] - mean)
    # the RBF expansion evaluated directly (cheaper than SVR.predict's validation)
    sv = model.support_vectors_[:, 0]
    kernel = np.exp(-cfg.svr_gamma * (s[:, None] - sv[None, :]) ** 2)
    pred = kernel @ model.dual_coef_[0] + model.intercept_[0]
    res = rho - mean - pred
    sigma = robust_sigma(res[held_out]) if held_out.sum() >= 4 else robust_sigma(res)
    return _accept(res, sigma, cfg)


_SVR_MIN_HELD_OUT = 20  # held-out points needed to train on ``svr_max_points`` only


def _circles_through(p1: np.ndarray, p2: np.ndarray, p3: np.ndarray):
    """Centres and radii of the circles through point triples (K x 2 each)."""
    ax, ay = p1[:, 0], p1[:, 1]
    bx, by = p2[:, 0], p2[:, 1]
    cx, cy = p3[:, 0], p3[:, 1]
    d = 2 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    ok = np.abs(d) > 1e-9
    d = np.where(ok, d, 1.0)
    a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
    ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d
    uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d
    return ux, uy, np.hypot(ax - ux, ay - uy), ok


def ransac_consensus(pts: np.ndarray, threshold_px: float, cfg: VisionConfig
                     ) -> tuple[np.ndarray, int, bool]:
    """Program 4: (inliers of the best 3-point circle, trials drawn, consensus reached).

    Trials are drawn in batches of ``ransac_batch`` until the best circle has at least
    t = ceil((1 - ``ransac_outlier_fraction``) n) inliers (the consensus stop: t is "a function
    of the estimate of the number of gross errors") or ``ransac_iterations`` trials are spent;
    then, as Program 4 line 18 allows, the largest inlier set found is used. Deliberate
    differences: each triple takes one point from each third of the arc (well-conditioned
    circles; the thesis draws any three), and the sampling is seeded (deterministic)."""
    n = len(pts)
    rng = np.random.default_rng(cfg.ransac_seed)
    thirds = np.array_split(np.arange(n), 3)
    need = math.ceil((1.0 - cfg.ransac_outlier_fraction) * n)
    best_count, best_inl = -1, np.zeros(n, dtype=bool)
    drawn = 0
    while drawn < cfg.ransac_iterations:
        k = min(cfg.ransac_batch, cfg.ransac_iterations - drawn)
        drawn += k
        idx = [t[rng.integers(0, len(t), k)] for t in thirds]
        ux, uy, r, ok = _circles_through(pts[idx[0]], pts[idx[1]], pts[idx[2]])
        dist = np.abs(np.hypot(pts[None, :, 0] - ux[:, None], pts[None, :, 1] - uy[:, None])
                      - r[:, None])
        counts = np.where(ok, (dist <= threshold_px).sum(axis=1), -1)
        b = int(np.argmax(counts))
        if counts[b] > best_count:
            best_count, best_inl = int(counts[b]), dist[b] <= threshold_px
        if best_count >= need:
            return best_inl, drawn, True
    return best_inl, drawn, False


def select_ransac(tip: TipData, cfg: VisionConfig) -> np.ndarray:
    """RANSAC circle (Program 4, see :func:`ransac_consensus`), refined once by a geometric
    fit to its inliers with the band tightened to ``selection_k`` robust std."""
    pts = tip.points
    thr = cfg.ransac_threshold_pixel_edges_px if tip.pixel_edges else cfg.ransac_threshold_px
    if len(pts) < 6:
        return np.ones(len(pts), dtype=bool)
    inliers, _, _ = ransac_consensus(pts, thr, cfg)
    # refine: refit on the inliers and tighten the band to 3 robust std of their residuals
    # (a 3-point circle is noisy; a tangent flank stays within a fixed band for a while)
    if inliers.sum() >= 4:
        from pivotd.errors import DegenerateFit
        from pivotd.vision.circlefit import geometric_fit

        try:
            refined = geometric_fit(pts[inliers], start=tip.rough, max_iterations=10)
        except DegenerateFit:
            return inliers
        res = np.hypot(pts[:, 0] - refined.cx, pts[:, 1] - refined.cy) - refined.r
        band = min(thr, max(cfg.selection_k * robust_sigma(res[inliers]),
                            cfg.selection_floor_px))
        inliers = np.abs(res) <= band
    return inliers


def signed_menger_curvature(pts: np.ndarray, step: int,
                            inside: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """Signed Menger curvature (1/px) of every point of an ordered outline from the triple
    (i - step, i, i + step); negative when the triple's centroid lies outside the tool
    (Program 9 lines 1-7, the sign made robust, see the comment); NaN where the triple leaves
    the outline."""
    n = len(pts)
    out = np.full(n, np.nan)
    if n < 2 * step + 1:
        return out
    a = pts[: n - 2 * step]
    b = pts[step: n - step]
    c = pts[2 * step:]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    lab = np.hypot(*(b - a).T)
    lbc = np.hypot(*(c - b).T)
    lca = np.hypot(*(a - c).T)
    curvature = 2.0 * np.abs(cross) / np.maximum(lab * lbc * lca, 1e-12)
    # Program 9's sign: negative when the triple's centroid is outside the tool. On sub-pixel
    # edges a flat triple's centroid lies a fraction of a pixel from the edge, where a
    # pixel-mask lookup is a coin toss; so the inside test only decides the outline's
    # orientation (a vote of the clearly curved triples, sagitta > 1 px), and each triple's
    # sign is its turn against that orientation: the same sign wherever the test is clear.
    centroid = (a + b + c) / 3.0
    turn = np.sign(cross)
    sagitta = np.abs(cross) / np.maximum(lca, 1e-12)
    clear = sagitta > 1.0
    if clear.any():
        votes = np.where(inside(centroid[clear]), 1.0, -1.0) * turn[clear]
        orientation = 1.0 if votes.sum() >= 0 else -1.0
    else:
        orientation = 1.0 if float(np.where(inside(centroid), 1.0, -1.0) @ turn) >= 0 else -1.0
    out[step: n - step] = curvature * turn * orientation
    return out


def select_curvature(tip: TipData, cfg: VisionConfig) -> np.ndarray:
    """Curvature thresholding (Program 9) over the whole searched outline: signed Menger
    curvature of (i - n, i, i + n) along the outline, so the triples of the arc's first and
    last points reach into the body beyond it (computed on the arc alone, the first and last
    n points could never be selected); a point is kept if its curvature and that of its k
    outline neighbours on each side lie in ``curvature_range`` / r, and it is one of the
    arc's points (Program 9 line 23's tip-area test)."""
    lo, hi = cfg.curvature_range_pixel_edges if tip.pixel_edges else cfg.curvature_range
    inv_r = 1.0 / tip.rough.r
    if tip.outline is not None and tip.outline_index is not None:
        outline, index = tip.outline, tip.outline_index
    else:
        outline, index = tip.points, np.arange(len(tip.points))
    n = len(outline)
    step = min(cfg.curvature_step, max((n - 1) // 4, 1))
    curvature = signed_menger_curvature(outline, step, tip.inside)
    with np.errstate(invalid="ignore"):
        good = (curvature > lo * inv_r) & (curvature < hi * inv_r)
    kk = cfg.curvature_neighbours
    if kk > 0:
        # a point is kept only if its k neighbours on each side are good too
        run = np.convolve(good.astype(int), np.ones(2 * kk + 1, dtype=int), mode="same")
        good = run == 2 * kk + 1
    return good[index]


def select_raw(tip: TipData, cfg: VisionConfig) -> np.ndarray:
    """Raw tip data: every tip-area point."""
    return np.ones(len(tip.points), dtype=bool)


SelectionMethod = Callable[[TipData, VisionConfig], np.ndarray]

REGISTRY: dict[str, SelectionMethod] = {
    "poly": select_poly,
    "bayes": select_bayes,
    "svr": select_svr,
    "ransac": select_ransac,
    "curvature": select_curvature,
    "raw": select_raw,
}
# the config's vocabulary and the implementations are one list
if set(REGISTRY) != set(ALL_METHODS):
    raise ImportError(f"pivotd.vision.methods.REGISTRY {sorted(REGISTRY)} differs from "
                      f"pivotd.vision.config.ALL_METHODS {sorted(ALL_METHODS)}")
