"""Fit value of a translated contour against a reference (thesis Eq. 98-102, Program 10).

The thesis draws the translated contour into a binary image (Eq. 98) and sums its product
with a signed target image (Eq. 102). Here the target is built once per reference (a k-d tree
of the reference contour, its circle and an ROI around the reference tip) and a candidate is
scored by evaluating the target exactly at its translated edge points: the same sum over the
contour's points, without full-frame images. Target (values as in the thesis):

* ``100 exp(-t) + 5`` within ``N`` px of the reference contour (Eq. 100, t = distance px);
* inside the reference circle, a negative plateau ascending towards the centre (Eq. 99),
  from -101 at ``R = r_ref - N`` to ``-100 / (R - r + 1) - 1`` at ``r = (r_ref - N) / 2``
  (= R / 2) and flat inside r (the plateau);
* -105 everywhere else, including outside the ROI (Eq. 101's irrelevant regions).

Only the contour points on the tip sphere (within ``fit_inlier_px`` of the view's winning
circle) enter the target and the score: the sphere is the only part of the silhouette that
does not change with the tool's orientation (a cone flank or a stem does), so including the
rest would reward the wrong translation.

Scores are normalised by 105 times the number of points: 1 is a perfect overlap, -1 all
points in the penalised region.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from pivotd.vision.types import Circle

_PENALTY = -105.0


def ring_value(t: np.ndarray, ring_px: float) -> np.ndarray:
    """Eq. 100 reward at distance ``t`` (px) from the reference contour, -105 beyond N."""
    return np.where(t < ring_px, 100.0 * np.exp(-t) + 5.0, _PENALTY)


def self_fit(points: np.ndarray, circle: Circle, ring_px: float) -> float:
    """Normalised fit (-1..1) of edge points against their own circle used as the target."""
    t = np.abs(np.hypot(points[:, 0] - circle.cx, points[:, 1] - circle.cy) - circle.r)
    return float(ring_value(t, ring_px).mean() / -_PENALTY)


def _eq99(d: np.ndarray, circle: Circle, ring_px: float) -> np.ndarray:
    """Eq. 99 at distance ``d`` (px) from the reference centre: -101 at R = r_ref - N,
    ascending linearly to the plateau -100 / (R - r + 1) - 1 at r = (r_ref - N) / 2 and flat
    inside r; -105 beyond R (then Eq. 100's ring and Eq. 101's regions take over)."""
    r_big = max(circle.r - ring_px, 1.0)
    r_small = 0.5 * r_big
    slope = 100.0 / (r_big - r_small + 1.0)
    out = np.full(d.shape, _PENALTY)
    out = np.where(d <= r_small, -slope - 1.0, out)
    return np.where((d > r_small) & (d <= r_big), -slope * (d - r_small + 1.0) - 1.0, out)


@dataclass(frozen=True)
class FitTarget:
    """The fit target of one reference: its densified sphere contour (a k-d tree), its circle
    and the ROI (x0, y0, x1, y1 px) outside which every point scores -105."""

    circle: Circle
    ring_px: float
    roi: tuple[float, float, float, float]
    tree: cKDTree = field(repr=False, compare=False)

    def values(self, points: np.ndarray) -> np.ndarray:
        """Target value (Eq. 99-101) at each point (N x 2, image px)."""
        x0, y0, x1, y1 = self.roi
        inside = ((points[:, 0] >= x0) & (points[:, 0] <= x1)
                  & (points[:, 1] >= y0) & (points[:, 1] <= y1))
        out = np.full(len(points), _PENALTY)
        if not inside.any():
            return out
        p = points[inside]
        d = np.hypot(p[:, 0] - self.circle.cx, p[:, 1] - self.circle.cy)
        v = _eq99(d, self.circle, self.ring_px)
        t, _ = self.tree.query(p, distance_upper_bound=self.ring_px)
        near = np.isfinite(t)
        v[near] = ring_value(t[near], self.ring_px)
        out[inside] = v
        return out

    def score(self, points: np.ndarray) -> float:
        """Normalised fit value (-1..1) of the points (N x 2, image px): the mean target value
        at the points divided by 105 (Eq. 102 over the contour's points)."""
        if len(points) == 0:
            return -1.0
        return float(self.values(np.asarray(points, float)).mean() / -_PENALTY)


def build_target(ref_points: np.ndarray, ref_circle: Circle, ring_px: float,
                 margin_px: int, image_shape: tuple[int, int]) -> FitTarget:
    """The target of a reference from its sphere edge points (N x 2 px, ordered) and circle.

    The target is evaluated exactly at the candidate's points (distance to the reference
    contour from a k-d tree of the contour densified 4x, edge points being ~0.8 px apart),
    not sampled on a pixel grid: a grid would blur the sharp reward peak of Eq. 100 and hide
    shift differences of a tenth of a pixel.
    """
    h_img, w_img = image_shape
    lo = ref_points.min(axis=0) - ring_px - margin_px
    hi = ref_points.max(axis=0) + ring_px + margin_px
    roi = (max(float(lo[0]), 0.0), max(float(lo[1]), 0.0),
           min(float(hi[0]), w_img - 1.0), min(float(hi[1]), h_img - 1.0))
    steps = np.diff(ref_points, axis=0)
    gaps = np.hypot(steps[:, 0], steps[:, 1])
    frac = np.arange(4)[None, :, None] / 4.0
    seg = ref_points[:-1, None, :] + frac * steps[:, None, :]
    dense = np.vstack([seg[gaps < 3.0].reshape(-1, 2), ref_points[-1:]])
    return FitTarget(ref_circle, float(ring_px), roi, cKDTree(dense))
