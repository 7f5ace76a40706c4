"""Circle fits: the algebraic Hyper fit and the geometric fit by Levenberg-Marquardt.

The geometric fit minimises sum d_i^2, d_i = |x_i - z| - r (thesis Eq. 47-48) with the
Jacobian of Eq. 49, started from Hyper (Al-Sharadqah & Chernov 2009), which is essentially
unbiased on short arcs; Kasa is never used (biased by -0.8 px on 60 deg arcs at 0.5 px noise).
Coordinates are image px.
"""

from __future__ import annotations

import math

import numpy as np

from pivotd.errors import DegenerateFit
from pivotd.vision.types import Circle


def _check_points(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise DegenerateFit(f"circle fit needs an N x 2 array of points, got shape {pts.shape}")
    if pts.shape[0] < 4:
        raise DegenerateFit(f"circle fit refused: {pts.shape[0]} points, at least 4 needed")
    if not np.all(np.isfinite(pts)):
        raise DegenerateFit("circle fit refused: non-finite point coordinates")
    centred = pts - pts.mean(axis=0)
    (sxx, sxy), (_, syy) = (centred.T @ centred).tolist()
    # the 2 x 2 scatter matrix's eigenvalues (squared singular values) in closed form: the
    # larger from the trace, the smaller as det / larger (no cancellation when they differ
    # by orders of magnitude); np.linalg.eigvalsh costs ~15 us a call, on every fit
    big = 0.5 * (sxx + syy) + math.hypot(0.5 * (sxx - syy), sxy)
    small = (sxx * syy - sxy * sxy) / big if big > 0 else 0.0
    if big <= 0 or small / big < 1e-12:
        raise DegenerateFit("circle fit refused: the points are collinear (or coincide)")
    return pts


def _solve3(a: list[list[float]], b: list[float]) -> tuple[float, float, float] | None:
    """x with a x = b for a 3 x 3 system (Cramer's rule in Python floats), or None when a
    is singular: the LM step of :func:`geometric_fit`, where np.linalg.solve's ~15 us a call
    was a fifth of the fit."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a
    c00 = a11 * a22 - a12 * a21
    c01 = a12 * a20 - a10 * a22
    c02 = a10 * a21 - a11 * a20
    det = a00 * c00 + a01 * c01 + a02 * c02
    if det == 0.0 or not math.isfinite(det):
        return None
    b0, b1, b2 = b
    x0 = (b0 * c00 + b1 * (a02 * a21 - a01 * a22) + b2 * (a01 * a12 - a02 * a11)) / det
    x1 = (b0 * c01 + b1 * (a00 * a22 - a02 * a20) + b2 * (a02 * a10 - a00 * a12)) / det
    x2 = (b0 * c02 + b1 * (a01 * a20 - a00 * a21) + b2 * (a00 * a11 - a01 * a10)) / det
    return x0, x1, x2


def hyper_fit(points: np.ndarray) -> Circle:
    """Algebraic Hyper circle fit (Chernov's HyperSVD); raises DegenerateFit on bad input."""
    pts = _check_points(points)
    centroid = pts.mean(axis=0)
    xy = pts - centroid
    scale = float(np.sqrt((xy * xy).sum(axis=1).mean()))  # conditioning: unit RMS radius
    xy = xy / scale
    z = (xy * xy).sum(axis=1)
    zxy1 = np.column_stack([z, xy, np.ones(len(z))])
    _, s, vt = np.linalg.svd(zxy1, full_matrices=False)
    if s[3] / s[0] < 1e-12:
        a = vt[3]
    else:
        r = zxy1.mean(axis=0)
        n_mat = np.array([[8 * r[0], 4 * r[1], 4 * r[2], 2.0],
                          [4 * r[1], 1.0, 0.0, 0.0],
                          [4 * r[2], 0.0, 1.0, 0.0],
                          [2.0, 0.0, 0.0, 0.0]])
        w = vt.T @ np.diag(s) @ vt
        eigval, eigvec = np.linalg.eig(w @ np.linalg.inv(n_mat) @ w)
        order = np.argsort(eigval.real)
        a = np.linalg.solve(w, eigvec[:, order[1]].real)
    if abs(a[0]) < 1e-14:
        raise DegenerateFit("circle fit refused: the points lie on a line (infinite radius)")
    centre = -a[1:3] / (2 * a[0])
    rad2 = a[1] ** 2 + a[2] ** 2 - 4 * a[0] * a[3]
    if rad2 <= 0:
        raise DegenerateFit("circle fit refused: the algebraic fit has no real radius")
    radius = math.sqrt(rad2) / (2 * abs(a[0]))
    cx, cy = centre * scale + centroid
    circle = Circle(float(cx), float(cy), float(radius * scale))
    _check_circle(circle)
    return circle


def _check_circle(circle: Circle) -> None:
    if not all(math.isfinite(v) for v in (circle.cx, circle.cy, circle.r)) or circle.r <= 0:
        raise DegenerateFit(f"circle fit refused: non-finite or non-positive result {circle}")
    if circle.r > 1e7:
        raise DegenerateFit("circle fit refused: radius > 1e7 px (the points are nearly collinear)")


def geometric_fit(points: np.ndarray, start: Circle | None = None,
                  max_iterations: int = 20) -> Circle:
    """Geometric circle fit by Levenberg-Marquardt (Eq. 47-49), started from ``start`` or
    from the Hyper fit. Raises DegenerateFit for < 4, collinear or non-finite input."""
    pts = _check_points(points)
    circle = hyper_fit(pts) if start is None else start
    p = np.array([circle.cx, circle.cy, circle.r])
    x = pts[:, 0]
    y = pts[:, 1]
    lam = 1e-4

    def residuals(par: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        dx = par[0] - x
        dy = par[1] - y
        dist = np.maximum(np.sqrt(dx * dx + dy * dy), 1e-12)
        return dist - par[2], dist, dx, dy

    res, dist, dx, dy = residuals(p)
    cost = float(res @ res)
    for _ in range(max_iterations):
        # Eq. 49: d d_i / d z = (z - x_i) / |x_i - z|, d d_i / d r = -1
        jx = dx / dist
        jy = dy / dist
        sxx, sxy, syy = float(jx @ jx), float(jx @ jy), float(jy @ jy)
        sx, sy, n = -float(jx.sum()), -float(jy.sum()), float(len(x))
        g = (-float(jx @ res), -float(jy @ res), float(res.sum()))  # -gradient
        accepted = False
        step = np.zeros(3)
        for _ in range(8):
            d = 1.0 + lam
            solved = _solve3([[sxx * d, sxy, sx], [sxy, syy * d, sy], [sx, sy, n * d]], g)
            if solved is None:
                raise np.linalg.LinAlgError("geometric circle fit: singular normal equations")
            step = np.array(solved)
            trial = p + step
            t_res, t_dist, t_dx, t_dy = residuals(trial)
            t_cost = float(t_res @ t_res)
            if t_cost <= cost:
                p, res, dist, dx, dy, cost = trial, t_res, t_dist, t_dx, t_dy, t_cost
                lam = max(lam * 0.1, 1e-10)
                accepted = True
                break
            lam *= 10.0
        if not accepted or float(np.abs(step).max()) < 1e-7:
            break
    result = Circle(float(p[0]), float(p[1]), float(abs(p[2])))
    _check_circle(result)
    return result


def circle_rms(circle: Circle, points: np.ndarray) -> float:
    """RMS geometric distance (px) of the points from the circle."""
    d = np.hypot(points[:, 0] - circle.cx, points[:, 1] - circle.cy) - circle.r
    return float(np.sqrt(np.mean(d * d)))


def radius_sigma_px(points: np.ndarray, circle: Circle, rms_px: float) -> float:
    """1-sigma (px) of a geometric circle fit's radius: rms^2 (J'J)^-1 with J the fit's
    Jacobian at ``points``, doubled in variance for the blur's correlation of neighbours."""
    if len(points) < 4 or not math.isfinite(rms_px):
        return math.nan
    v = points - np.array([circle.cx, circle.cy])
    d = np.maximum(np.hypot(v[:, 0], v[:, 1]), 1e-9)
    jac = np.column_stack([v[:, 0] / d, v[:, 1] / d, np.ones(len(points))])
    try:
        cov = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return math.nan
    return float(rms_px * math.sqrt(2.0 * max(cov[2, 2], 0.0)))
