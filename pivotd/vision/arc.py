"""Where the sphere ends: the spherical arc of the tip between its tangent points.

The outline of a rod tool's tip is a circular arc (the sphere) that turns into the body: a
cone, a needle or a cylinder leaves the arc *tangentially* (the position and the direction are
continuous, only the curvature jumps from 1/r to 0), a thin stem meets the ball in a concave
corner, a wear flat cuts the arc with two convex corners. A circle fitted to points beyond the
tangent point is pulled outwards (a tangent flank lies outside the circle and departs from it
only quadratically, by about r d^2 / 2 at an angle d past the tangent point), so the fit value
of the points cannot tell: the arc must be delimited first.

Method (all image px, the outline ordered along the contour):

1. **Consensus circle.** A seeded RANSAC of 3-point circles over the whole search outline
   (every point within ``arc_search_factor`` r of the tip point): the circle that most
   outline points lie on within ``arc_consensus_px``, refined by a geometric fit to its inliers.
   Only a circle whose centre lies behind the tip point along the projected tool axis and, with
   a tool-table prior, whose radius is within ``arc_prior_tolerance`` of it, may win. The sphere
   is the only part of a rod tool's outline that is a circle, so it wins over flanks (straight),
   stems (straight) and flats (straight).
2. **On-circle runs.** Each outline point's residual from that circle; the noise sigma is the
   robust (MAD) std of the inliers' residuals; a point is *on* when within
   ``max(arc_noise_k sigma, arc_min_band_px)``. Runs of *on* points along the outline (gaps
   shorter than ``arc_gap_px`` bridged: dust on the edge is the selection methods' business) of
   at least ``arc_min_run_deg`` are the candidate arcs.
3. **Tangent points.** At each end of a run, the next ``arc_flank_px`` of outline beyond it is
   fitted with a line (total least squares). If that line is tangent to the circle (its distance
   from the centre equals r within ``arc_tangent_px``) and the points lie on it, the body leaves
   tangentially there, and the exact tangent point is the foot of the perpendicular from the
   centre to the line: the arc ends there (a straight flank is the nominal shape of every cone,
   needle and cylinder in an orthographic view). Otherwise the end is a corner (a stem, a wear
   flat, a ball junction): the arc ends ``arc_corner_guard_px`` before the departure, outside
   the region the optical blur rounds.
4. Steps 1-3 run twice: the second consensus circle is fitted to the first pass's arc only.

The result names every arc by its start and end polar angle (deg) about the circle centre,
measured from the tip direction (the direction from the centre towards the tip, i.e. against
the projected tool axis), positive turning from image +x towards image +y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pivotd.errors import DegenerateFit
from pivotd.vision.circlefit import geometric_fit
from pivotd.vision.robust import robust_sigma
from pivotd.vision.types import Circle


@dataclass(frozen=True)
class ArcSettings:
    """Parameters of :func:`find_sphere_arc` (px unless named otherwise); see the module doc."""

    consensus_px: float = 0.6
    consensus_trials: int = 64
    noise_k: float = 4.0
    min_band_px: float = 0.06
    gap_px: float = 14.0
    min_run_deg: float = 6.0
    flank_px: float = 18.0
    tangent_px: float = 0.6
    corner_guard_px: float = 4.0
    prior_tolerance: float = 0.3
    seed: int = 0


@dataclass(frozen=True)
class SphereArc:
    """The spherical arc(s) of one view.

    ``mask``: bool over the outline points, True on the arc(s). ``circle``: the consensus
    circle (px). ``arcs_deg``: (start, end) polar angle (deg) of every arc about the circle
    centre from the tip direction (see the module doc), ordered along the outline. ``ends``:
    per arc, how each end was found ("tangent", "corner" or "search" when the search region
    ended first). ``sigma_px``: the robust noise of the on-circle points.
    """

    mask: np.ndarray
    circle: Circle
    arcs_deg: tuple[tuple[float, float], ...]
    ends: tuple[tuple[str, str], ...]
    sigma_px: float


def polar_deg(points: np.ndarray, circle: Circle, body_dir: tuple[float, float]) -> np.ndarray:
    """Polar angle (deg) of the points about the circle centre from the tip direction."""
    tx, ty = -body_dir[0], -body_dir[1]
    dx = points[:, 0] - circle.cx
    dy = points[:, 1] - circle.cy
    return np.degrees(np.arctan2(tx * dy - ty * dx, tx * dx + ty * dy))


def _circles_through(p1: np.ndarray, p2: np.ndarray, p3: np.ndarray):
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


def consensus_circle(points: np.ndarray, tip: np.ndarray, body_dir: tuple[float, float],
                     radius_hint_px: float, prior_px: float | None, s: ArcSettings,
                     start: Circle | None = None) -> Circle:
    """The circle most outline points lie on (RANSAC, seeded), refined geometrically.

    Triples are drawn from points along the outline spaced by about a quarter of the hint
    radius of arc length (well-conditioned circles). Candidates whose centre is not within
    r/2 of one radius behind the tip point, or (with ``prior_px``) whose radius is off the
    prior by more than ``prior_tolerance``, do not count.
    """
    if len(points) < 8:
        raise DegenerateFit(f"sphere arc: {len(points)} outline points")
    # at most ~300 points decide the consensus (edge points are ~0.7 px apart: plenty)
    points = points[:: max(len(points) // 300, 1)]
    n = len(points)
    rng = np.random.default_rng(s.seed)
    step = np.hypot(*np.diff(points, axis=0).T)
    arclen = np.concatenate([[0.0], np.cumsum(step)])
    # the triples' spacing: a third of the expected radius of arc length for half of them,
    # scale-free (log-uniform 4 px .. half the outline) for the rest, so that a wrong hint
    # (a radius estimate spoiled by a long stem) cannot hide the sphere
    hint = prior_px if prior_px is not None else radius_hint_px
    trials = s.consensus_trials
    span = np.full(trials, max(0.35 * hint, 4.0))
    top = max(arclen[-1] / 4.0, 5.0)
    span[trials // 2:] = np.exp(rng.uniform(math.log(4.0), math.log(top), trials - trials // 2))
    i = rng.integers(0, n, trials)
    j = np.clip(np.searchsorted(arclen, arclen[i] + span), 0, n - 1)
    k = np.clip(np.searchsorted(arclen, arclen[i] + 2 * span), 0, n - 1)
    ux, uy, r, ok = _circles_through(points[i], points[j], points[k])
    ok &= (j > i) & (k > j)
    ex = tip[0] + r * body_dir[0]
    ey = tip[1] + r * body_dir[1]
    ok &= np.hypot(ux - ex, uy - ey) <= 0.5 * r
    if prior_px is not None:
        ok &= np.abs(r / prior_px - 1.0) <= s.prior_tolerance
    if start is not None:
        ux = np.append(ux, start.cx)
        uy = np.append(uy, start.cy)
        r = np.append(r, start.r)
        ok = np.append(ok, True)
    if not ok.any():
        raise DegenerateFit("sphere arc: no circle behind the tip point fits the outline")
    dist = np.abs(np.hypot(points[None, :, 0] - ux[:, None], points[None, :, 1] - uy[:, None])
                  - r[:, None])
    counts = np.where(ok, (dist <= s.consensus_px).sum(axis=1), -1)
    best = int(np.argmax(counts))
    inl = dist[best] <= s.consensus_px
    circle = Circle(float(ux[best]), float(uy[best]), float(r[best]))
    return geometric_fit(points[inl], start=circle, max_iterations=6)


def _runs(on: np.ndarray, arclen: np.ndarray, gap_px: float) -> list[tuple[int, int]]:
    """Index ranges [i0, i1] of on-points along the outline, gaps < gap_px bridged."""
    idx = np.flatnonzero(on)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(arclen[idx]) > gap_px)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    stops = np.concatenate([idx[breaks], [idx[-1]]])
    return [(int(a), int(b)) for a, b in zip(starts, stops, strict=True)]


def _line_fit(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(point on the line, unit direction, RMS distance) of the TLS line through pts."""
    c = pts.mean(axis=0)
    _, sv, vt = np.linalg.svd(pts - c, full_matrices=False)
    return c, vt[0], float(sv[-1] / math.sqrt(len(pts)))


def _end(points: np.ndarray, arclen: np.ndarray, circle: Circle, run: tuple[int, int],
         side: int, s: ArcSettings, band: float) -> tuple[int, str]:
    """The last arc index at one end of a run (side -1: the run's start, +1: its end)."""
    i_end = run[1] if side > 0 else run[0]
    n = len(points)
    a0 = arclen[i_end]
    if side > 0:
        beyond = np.flatnonzero((arclen > a0) & (arclen <= a0 + s.flank_px))
    else:
        beyond = np.flatnonzero((arclen < a0) & (arclen >= a0 - s.flank_px))
    reach = (arclen[-1] - a0) if side > 0 else a0
    if reach < 0.5 * s.flank_px or beyond.size < 6 or (side > 0 and i_end >= n - 2) or (
            side < 0 and i_end <= 1):
        return i_end, "search"
    c, d, rms = _line_fit(points[beyond])
    centre = np.array([circle.cx, circle.cy])
    off = centre - c
    foot = c + d * (off @ d)
    dist = float(np.hypot(*(centre - foot)))
    if abs(dist - circle.r) <= s.tangent_px and rms <= max(3.0 * band, 0.15):
        # tangent flank: the arc ends at the foot of the perpendicular (the tangent point);
        # keep the run's points on the sphere side of the normal through the foot
        normal_dir = (foot - centre) / max(dist, 1e-12)
        tangent = np.array([-normal_dir[1], normal_dir[0]])
        sgn = np.sign((points[beyond].mean(axis=0) - foot) @ tangent) or 1.0
        along = (points[run[0]:run[1] + 1] - foot) @ tangent * sgn  # > 0: past the tangent
        # point; only this end's half of the run is judged (the far end of a 180 deg arc
        # lies on the tangent line's normal too)
        half = (run[1] - run[0]) // 2
        if side > 0:
            along[:half] = -1.0
        else:
            along[half + 1:] = -1.0
        inside = np.flatnonzero(along <= 0.0)
        if inside.size == 0:
            return i_end, "tangent"
        last = run[0] + int(inside.max()) if side > 0 else run[0] + int(inside.min())
        return last, "tangent"
    # a corner: step back by the guard (the blur rounds a corner over a few px)
    target = a0 - side * s.corner_guard_px
    if side > 0:
        j = int(np.searchsorted(arclen, target, side="right") - 1)
        return max(j, run[0]), "corner"
    j = int(np.searchsorted(arclen, target, side="left"))
    return min(j, run[1]), "corner"


def find_sphere_arc(outline: np.ndarray, tip: np.ndarray, body_dir: tuple[float, float],
                    radius_hint_px: float, prior_px: float | None = None,
                    settings: ArcSettings | None = None) -> SphereArc:
    """The spherical arc(s) of an ordered outline (N x 2 px); raises DegenerateFit when no
    circular arc of at least ``min_run_deg`` is found."""
    s = settings or ArcSettings()
    pts = np.asarray(outline, float)
    step = np.hypot(*np.diff(pts, axis=0).T)
    arclen = np.concatenate([[0.0], np.cumsum(step)])
    circle = consensus_circle(pts, tip, body_dir, radius_hint_px, prior_px, s)
    mask = np.zeros(len(pts), bool)
    arcs: list[tuple[int, int]] = []
    ends: list[tuple[str, str]] = []
    sigma = 0.0
    for _ in range(2):
        res = np.hypot(pts[:, 0] - circle.cx, pts[:, 1] - circle.cy) - circle.r
        inl = np.abs(res) <= s.consensus_px
        sigma = robust_sigma(res[inl]) if inl.sum() >= 8 else s.consensus_px
        band = max(s.noise_k * sigma, s.min_band_px)
        on = np.abs(res) <= band
        phi = polar_deg(pts, circle, body_dir)
        runs = [r for r in _runs(on, arclen, s.gap_px)
                if abs(float(np.unwrap(np.radians(phi[[r[0], r[1]]]))[1]
                             - np.radians(phi[r[0]]))) >= math.radians(s.min_run_deg)
                and r[1] - r[0] >= 6]
        if not runs:
            raise DegenerateFit("sphere arc: no circular arc on the outline")
        mask = np.zeros(len(pts), bool)
        arcs, ends = [], []
        for run in runs:
            lo, how_lo = _end(pts, arclen, circle, run, -1, s, band)
            hi, how_hi = _end(pts, arclen, circle, run, +1, s, band)
            if hi - lo < 6:
                continue
            mask[lo:hi + 1] |= on[lo:hi + 1]
            arcs.append((lo, hi))
            ends.append((how_lo, how_hi))
        if mask.sum() < 8:
            raise DegenerateFit("sphere arc: fewer than 8 points on the arc")
        on_arc = pts[mask]
        # every k-th point (at most ~500): the arc's circle only delimits the arc and starts
        # the methods' own fits
        circle = geometric_fit(on_arc[:: max(len(on_arc) // 500, 1)], start=circle,
                               max_iterations=6)
    phi = polar_deg(pts, circle, body_dir)
    arcs_deg = tuple((float(phi[a]), float(phi[b])) for a, b in arcs)
    return SphereArc(mask, circle, arcs_deg, tuple(ends), float(sigma))
