"""The fast paths of the pipeline give what the plain computations give: the Bayesian ridge
against scikit-learn's BayesianRidge, the sub-pixel edges in the band's rectangle against the
band over the whole ROI (the accuracy benchmarks are rerun by benchmarks/vision.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.linear_model import BayesianRidge

from pivotd.vision.methods import bayesian_ridge
from pivotd.vision.subpixel import subpixel_edges


@settings(max_examples=40, deadline=None)
@given(n=st.integers(3, 400), degree=st.integers(1, 6), noise=st.floats(1e-3, 2.0),
       curve=st.floats(-1.0, 1.0), seed=st.integers(0, 2**31))
def test_bayesian_ridge_is_scikit_learns(n: int, degree: int, noise: float, curve: float,
                                         seed: int) -> None:
    rng = np.random.default_rng(seed)
    s = np.sort(rng.uniform(-1.0, 1.0, n))
    y = curve * s ** 2 + rng.normal(0.0, noise, n)
    design = np.vander(s, degree + 1, increasing=True)[:, 1:]
    model = BayesianRidge(fit_intercept=True).fit(design, y)
    want_pred, want_std = model.predict(design, return_std=True)
    pred, std = bayesian_ridge(design, y)
    np.testing.assert_allclose(pred, want_pred, rtol=0, atol=1e-9 * max(1.0, np.abs(y).max()))
    np.testing.assert_allclose(std, want_std, rtol=1e-9)


def _disc_roi(h: int = 160, w: int = 220, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A dark blurred disc cut by the right ROI edge on a vignetted backlight (uint8) and
    its mask."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    light = 220.0 - 0.1 * (xx - w / 2) + 0.05 * (yy - h / 2)
    disc = np.hypot(xx - 170.3, yy - 80.6) < 60.0
    img = np.where(disc, 30.0, light)
    img = cv2.GaussianBlur(img, (0, 0), 1.3) + rng.normal(0.0, 2.0, img.shape)
    roi = np.clip(img, 0, 255).astype(np.uint8)
    return roi, (disc * 255).astype(np.uint8)


@pytest.mark.parametrize("sigma", [0.0, 0.7, 1.0, 2.5])
def test_subpixel_edges_in_the_band_rectangle_equal_the_whole_roi(sigma: float) -> None:
    roi, mask = _disc_roi()
    edge = cv2.morphologyEx(mask, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    band = cv2.dilate(edge.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    whole = subpixel_edges(roi, mask, band, sigma, mask)
    ys, xs = np.nonzero(band)
    x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
    assert x1 == roi.shape[1]  # the rectangle reaches the ROI edge (the replicated border)
    part = subpixel_edges(roi, mask, band[y0:y1, x0:x1], sigma, mask, band_origin=(x0, y0))
    assert len(whole) > 300
    # the same crossings; OpenCV's vectorised float blur rounds differently by position in
    # the row (a few 1e-7 px)
    def ordered(p: np.ndarray) -> np.ndarray:
        return p[np.lexsort((p[:, 0].round(3), p[:, 1]))]

    assert part.shape == whole.shape
    np.testing.assert_allclose(ordered(part), ordered(whole), rtol=0, atol=1e-5)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), scale=st.floats(1e-3, 1e4))
def test_the_circle_fits_3x3_solve_is_numpys(seed: int, scale: float) -> None:
    from pivotd.vision.circlefit import _solve3

    rng = np.random.default_rng(seed)
    j = rng.normal(size=(50, 3)) * scale
    a = j.T @ j + np.diag(rng.uniform(0.0, 1.0, 3))  # the LM's normal equations: SPD
    b = rng.normal(size=3) * scale
    got = _solve3(a.tolist(), b.tolist())
    assert got is not None
    np.testing.assert_allclose(got, np.linalg.solve(a, b), rtol=1e-7,
                               atol=1e-9 * np.abs(np.linalg.solve(a, b)).max())
    assert _solve3([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 1.0]], [1.0, 2.0, 3.0]) is None


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), spread=st.floats(0.0, 10.0), n=st.integers(4, 60))
def test_the_collinearity_check_is_numpys_eigenvalue_ratio(seed: int, spread: float,
                                                          n: int) -> None:
    """_check_points refuses exactly where the scatter matrix's eigenvalue ratio (numpy's
    eigvalsh) is below 1e-12 (away from the boundary itself)."""
    from pivotd.errors import DegenerateFit
    from pivotd.vision.circlefit import _check_points

    rng = np.random.default_rng(seed)
    t = rng.uniform(-50.0, 50.0, n)
    pts = np.column_stack([t, 0.3 * t + 10.0 ** -spread * rng.normal(size=n)])
    c = pts - pts.mean(axis=0)
    eig = np.linalg.eigvalsh(c.T @ c)
    ratio = eig[0] / eig[1]
    if 1e-13 < ratio < 1e-11:
        return  # rounding decides right at the boundary
    if ratio < 1e-12:
        with pytest.raises(DegenerateFit, match="collinear"):
            _check_points(pts)
    else:
        _check_points(pts)


@settings(max_examples=80, deadline=None)
@given(values=st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=1, max_size=300))
def test_the_median_is_numpys(values: list[float]) -> None:
    from pivotd.vision.robust import median, robust_sigma

    a = np.array(values)
    assert median(a) == float(np.median(a))
    assert robust_sigma(a) == pytest.approx(
        float(1.4826 * np.median(np.abs(a - np.median(a)))), rel=1e-12, abs=1e-300)
