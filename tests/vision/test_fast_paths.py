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
