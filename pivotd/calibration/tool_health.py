"""Tool health: what the images of a pivot calibration say about the tool itself.

A pivot calibration sees the tip from eight or more orientations in two calibrated views. Per
view the vision gives the tip circle's radius (px), how far the silhouette's extreme point
lies inside that circle (a worn flat, px) and the body's axis: its image direction and the
tip centre's distance from it (:mod:`pivotd.vision.stemaxis`). From these, in the tool's
(flange) frame, each with its 95 % uncertainty:

* ``tip_radius_um``: the mean of the views' radii / PPMM (the PPMM is known to
  ``SCALE_REL_U95``, a systematic part of its bound);
* ``out_of_roundness_um``: the largest departure of the tip from one sphere: the spread
  (max - min) of the views' radii over the views and orientations, or the flat's depth
  (``flat_um``, the mean inset of the tip point) if larger;
* ``ball_offset_um``: the ball centre's offset o from the body's axis (perpendicular to
  flange z), by least squares over the views: each view sees ``offset_px = ppmm N . R o``
  with R the flange rotation and N the image direction perpendicular to the projected axis
  (base frame);
* ``stem_angle_deg``: the body's axis off the flange z axis, s = z + b (b perpendicular to
  z), by least squares over the views: each sees the projected axis turned by
  ``N . R b / |p| + g_view`` rad (p the projected flange axis; g_view: the camera's own
  rotation about its viewing axis, one unknown per camera: a camera mounted 0.3 deg off
  turns every direction it sees by 0.3 deg, and the orientations' spread tells it from a
  bent stem);
* the change of each since the tool's first calibration (:func:`change_since`).

Vector figures (offset, stem angle) are magnitudes of a 2-D least-squares estimate; their
95 % bound is 2.45 times the larger standard deviation of the estimate (the 95 % radius of a
2-D normal), inflated by the fit's reduced chi^2 when it exceeds 1.

Units: um and deg at the interface; frames: base (robot) and flange.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from pivotd.errors import DegenerateFit

#: 95 % radius of a 2-D standard normal, and the 1-D two-sided 95 % factor
K95_2D = math.sqrt(-2.0 * math.log(0.05))
K95_1D = 1.959964
#: floors of the per-view uncertainties (px, deg): what the edge model and the stem cuts are
#: known to, beyond their statistical sigma (docs/tool-health.md)
RADIUS_FLOOR_PX = 0.02
OFFSET_FLOOR_PX = 0.08
ANGLE_FLOOR_DEG = 0.002
FLAT_FLOOR_PX = 0.05
#: a worn flat's depth is read from the tip point's inset under the edge model's blur, which
#: rounds the flat's corners: on the simulated cell a 10 um flat reads 9.4-9.6 um (2448 x 2048
#: at 360 px/mm, benchmarks/tool_health.py). A systematic relative 95 % allowance for that
FLAT_REL_U95 = 0.08
#: the cameras' PPMM (the cell configuration's) is known to this relative 95 % bound
SCALE_REL_U95 = 0.001
#: the stem angle's systematic 95 % bound from the nominal camera axes: a camera tilted off
#: its axes (up to 0.5 deg about the others than its viewing axis) mixes the axis' depth into
#: the image by a pose-dependent amount (measured on the simulated cell: <= 0.03 deg)
AXES_U95_DEG = 0.03
#: with at least this many views with an axis the cameras' tilts off their nominal axes are
#: solved for as well (two unknowns per camera beside its roll); fewer views (a verify-health
#: check) leave them to AXES_U95_DEG
TILT_MIN_VIEWS = 14
AXES_SOLVED_U95_DEG = 0.005
#: a view's radius beyond this many robust sigmas of the median is an outlier
OUTLIER_K = 6.0


@dataclass(frozen=True)
class HealthView:
    """One view of one pose: the flange rotation ``rotation`` (3x3, flange -> base), the
    camera ``view`` ("x" or "y"), the image axes ``image_u`` / ``image_v`` (unit base
    vectors of image +x / +y), ``ppmm`` (px/mm), the tip circle's ``radius_px`` and its
    1-sigma, the tip point's inset into the circle ``flat_px`` (a worn flat; None: not
    measured), and the body's axis: ``stem_angle_deg`` (image direction tip -> body, deg from
    +x towards +y) and ``stem_offset_px`` (the centre's distance from it along the direction
    turned +90 deg), with their 1-sigma (None: the axis was not measured in this view)."""

    rotation: np.ndarray
    view: str
    image_u: np.ndarray
    image_v: np.ndarray
    ppmm: float
    radius_px: float
    radius_sigma_px: float = 0.0
    flat_px: float | None = None
    stem_angle_deg: float | None = None
    stem_angle_sigma_deg: float = 0.0
    stem_offset_px: float | None = None
    stem_offset_sigma_px: float = 0.0


@dataclass(frozen=True)
class ToolHealth:
    """The tool-health figures of one calibration, each with its 95 % bound (``*_u95``).

    um and deg; ``ball_offset_um_xy`` / ``stem_tilt_deg_xy``: the vector estimates in the
    flange frame (x, y); ``views``: views used (radius), ``axis_views``: views with a
    measured body axis."""

    tip_radius_um: float
    tip_radius_u95_um: float
    out_of_roundness_um: float
    out_of_roundness_u95_um: float
    radius_spread_um: float
    flat_um: float
    ball_offset_um: float
    ball_offset_u95_um: float
    stem_angle_deg: float
    stem_angle_u95_deg: float
    ball_offset_um_xy: tuple[float, float]
    stem_tilt_deg_xy: tuple[float, float]
    views: int
    axis_views: int

    def to_json_dict(self) -> dict[str, object]:
        out = asdict(self)
        out["ball_offset_um_xy"] = list(self.ball_offset_um_xy)
        out["stem_tilt_deg_xy"] = list(self.stem_tilt_deg_xy)
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in out.items()}

    @classmethod
    def from_json_dict(cls, data: dict) -> ToolHealth:
        """The inverse of :meth:`to_json_dict` (a history record's ``health``)."""
        d = dict(data)
        d["ball_offset_um_xy"] = tuple(d["ball_offset_um_xy"])
        d["stem_tilt_deg_xy"] = tuple(d["stem_tilt_deg_xy"])
        return cls(**{k: d[k] for k in cls.__dataclass_fields__})


#: the scalar figures a change is computed for: (figure, its u95)
FIGURES: tuple[tuple[str, str], ...] = (
    ("tip_radius_um", "tip_radius_u95_um"),
    ("out_of_roundness_um", "out_of_roundness_u95_um"),
    ("ball_offset_um", "ball_offset_u95_um"),
    ("stem_angle_deg", "stem_angle_u95_deg"),
)


def _normal(view: HealthView) -> tuple[np.ndarray, float]:
    """(N: base unit vector of the image direction perpendicular to the projected flange
    axis, turned +90 deg from it; |p|: the projected axis' length per unit axis)."""
    z = view.rotation[:, 2]
    p = np.array([z @ view.image_u, z @ view.image_v])
    length = float(np.hypot(*p))
    if length < 1e-6:
        raise DegenerateFit("the flange axis is along a viewing direction")
    n = np.array([-p[1], p[0]]) / length
    return n[0] * view.image_u + n[1] * view.image_v, length


@functools.lru_cache(maxsize=128)
def range_quantile_95(n: int) -> float:
    """The 95 % quantile of the range (max - min) of ``n`` independent standard normal
    values: P(W <= w) = n * integral phi(x) (Phi(x + w) - Phi(x))^(n - 1) dx. 2.772 for
    n = 2 (sqrt(2) * 1.96), 4.474 for 10, 5.008 for 20; 0 for fewer than 2."""
    if n < 2:
        return 0.0
    from scipy import optimize, special

    x = np.linspace(-9.0, 9.0, 3601)  # the integrand is below 1e-17 outside
    dx = x[1] - x[0]
    pdf = np.exp(-0.5 * x * x) / math.sqrt(2.0 * math.pi)

    def cdf(w: float) -> float:
        inner = special.ndtr(x + w) - special.ndtr(x)
        return float(n * np.sum(pdf * inner ** (n - 1)) * dx)

    return float(optimize.brentq(lambda w: cdf(w) - 0.95, 0.5, 30.0, xtol=1e-6))


def _weighted_lsq(rows: np.ndarray, values: np.ndarray, sigmas: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(estimate, covariance) of rows @ x = values with 1-sigma ``sigmas``, the covariance
    inflated by the reduced chi^2 when > 1."""
    w = 1.0 / sigmas
    a = rows * w[:, None]
    b = values * w
    normal = a.T @ a
    if np.linalg.cond(normal) > 1e10:
        raise DegenerateFit("the views do not constrain the tool's axis")
    cov = np.linalg.inv(normal)
    x = cov @ (a.T @ b)
    dof = len(values) - len(x)
    if dof > 0:
        chi2 = float(np.sum((a @ x - b) ** 2)) / dof
        cov = cov * max(chi2, 1.0)
    return x, cov


def _magnitude(x: np.ndarray, cov: np.ndarray) -> tuple[float, float]:
    return float(np.hypot(*x)), float(K95_2D * math.sqrt(max(np.linalg.eigvalsh(cov).max(),
                                                                0.0)))


def tool_health(views: Sequence[HealthView]) -> ToolHealth:
    """The tool-health figures from the views of a pivot calibration (at least 4 views;
    the axis figures need 4 views with a measured axis from at least two orientations).
    Raises DegenerateFit when the views cannot give them."""
    if len(views) < 4:
        raise DegenerateFit(f"tool health needs at least 4 views, got {len(views)}")
    r_mm = np.array([v.radius_px / v.ppmm for v in views])
    r_sig = np.array([math.hypot(v.radius_sigma_px, RADIUS_FLOOR_PX) / v.ppmm for v in views])
    # a view whose circle is far off all the others (a method caught by a flat's corner, a
    # fleck at the arc's end) does not make the tip out of round: beyond OUTLIER_K robust
    # sigmas of the median (at least OUTLIER_K per-view floors) it is left out
    dev = np.abs(r_mm - np.median(r_mm))
    spread_sigma = max(1.4826 * float(np.median(dev)), float(np.median(r_sig)))
    keep = dev <= OUTLIER_K * spread_sigma
    if keep.sum() >= 4:
        r_mm, r_sig = r_mm[keep], r_sig[keep]
    n = r_mm.size
    mean_r = float(r_mm.mean())
    # the mean's 1-sigma: the views' spread (which holds a real out-of-roundness too) or the
    # stated per-view sigma, whichever is larger, and the floor as a bias common to all views
    stat = max(float(r_mm.std(ddof=1)) if n > 1 else 0.0, float(np.sqrt((r_sig ** 2).mean())))
    bias = float(np.mean([RADIUS_FLOOR_PX / v.ppmm for v in views]))
    radius_u95 = math.hypot(K95_1D * math.hypot(stat / math.sqrt(n), bias),
                            SCALE_REL_U95 * mean_r)
    spread = float(r_mm.max() - r_mm.min())
    # the range of n noisy radii exceeds the true spread by up to the 95 % quantile of the
    # range of n standard normals (2.77 sigma for 2 views, 5.0 for 18): the bound of the
    # largest per-view sigma
    spread_u95 = range_quantile_95(n) * float(r_sig.max())
    flats = [(v.flat_px / v.ppmm, math.hypot(FLAT_FLOOR_PX, 0.0) / v.ppmm)
             for v in views if v.flat_px is not None]
    flat = max(float(np.mean([f for f, _ in flats])), 0.0) if flats else 0.0
    flat_u95 = (K95_1D * float(np.mean([s for _, s in flats])) / math.sqrt(len(flats))
                + K95_1D * (float(np.std([f for f, _ in flats])) / math.sqrt(len(flats))
                            if len(flats) > 1 else 0.0)) if flats else 0.0
    flat_u95 = math.hypot(flat_u95, FLAT_REL_U95 * flat)
    if flat > spread:
        roundness, roundness_u95 = flat, flat_u95
    else:
        roundness, roundness_u95 = spread, spread_u95

    axis = [v for v in views if v.stem_angle_deg is not None and v.stem_offset_px is not None]
    offset_xy = np.zeros(2)
    tilt_xy = np.zeros(2)
    offset = offset_u95 = angle = angle_u95 = math.nan
    if len(axis) >= 4:
        off_rows, off_vals, off_sig = [], [], []
        ang_rows, ang_vals, ang_sig = [], [], []
        cameras = sorted({v.view for v in axis})
        for v in axis:
            big_n, plen = _normal(v)
            rx, ry = v.rotation[:, 0], v.rotation[:, 1]
            off_rows.append([v.ppmm * (big_n @ rx), v.ppmm * (big_n @ ry)])
            off_vals.append(float(v.stem_offset_px))
            off_sig.append(math.hypot(v.stem_offset_sigma_px, OFFSET_FLOOR_PX))
            z = v.rotation[:, 2]
            expected = math.atan2(float(z @ v.image_v), float(z @ v.image_u))
            measured = math.radians(float(v.stem_angle_deg))
            delta = math.remainder(measured - expected, 2.0 * math.pi)
            # the camera tilted off its nominal axes by small angles (alpha, beta): its image
            # axes pick up the viewing direction d, u' = u + alpha d, v' = v + beta d, which
            # turns the projected axis by (p_x beta - p_y alpha) (a . d) / |p|^2
            depth = float(z @ np.cross(v.image_u, v.image_v))
            px_, py_ = float(z @ v.image_u), float(z @ v.image_v)
            tilt_cols = []
            if len(axis) >= TILT_MIN_VIEWS:
                for c in cameras:
                    on = 1.0 if v.view == c else 0.0
                    tilt_cols += [-on * py_ * depth / plen ** 2, on * px_ * depth / plen ** 2]
            ang_rows.append([(big_n @ rx) / plen, (big_n @ ry) / plen]
                            + [1.0 if v.view == c else 0.0 for c in cameras] + tilt_cols)
            ang_vals.append(delta)
            ang_sig.append(math.radians(math.hypot(v.stem_angle_sigma_deg, ANGLE_FLOOR_DEG)))
        o, o_cov = _weighted_lsq(np.array(off_rows), np.array(off_vals), np.array(off_sig))
        b, b_cov = _weighted_lsq(np.array(ang_rows), np.array(ang_vals), np.array(ang_sig))
        b, b_cov = b[:2], b_cov[:2, :2]  # the cameras' rotations are not the tool's
        offset_mm, offset_u95_mm = _magnitude(o, o_cov)
        offset, offset_u95 = 1000.0 * offset_mm, 1000.0 * offset_u95_mm
        offset_xy = 1000.0 * o
        tilt, tilt_u95 = _magnitude(b, b_cov)
        angle = math.degrees(math.atan(tilt))
        # the cameras' tilts solved for: what remains of them is second order
        axes = AXES_SOLVED_U95_DEG if len(axis) >= TILT_MIN_VIEWS else AXES_U95_DEG
        angle_u95 = math.hypot(math.degrees(tilt_u95), axes)
        tilt_xy = np.degrees(b)
    return ToolHealth(
        tip_radius_um=1000.0 * mean_r, tip_radius_u95_um=1000.0 * radius_u95,
        out_of_roundness_um=1000.0 * roundness, out_of_roundness_u95_um=1000.0 * roundness_u95,
        radius_spread_um=1000.0 * spread, flat_um=1000.0 * flat,
        ball_offset_um=offset, ball_offset_u95_um=offset_u95,
        stem_angle_deg=angle, stem_angle_u95_deg=angle_u95,
        ball_offset_um_xy=(float(offset_xy[0]), float(offset_xy[1])),
        stem_tilt_deg_xy=(float(tilt_xy[0]), float(tilt_xy[1])),
        views=n, axis_views=len(axis))


def change_since(first: ToolHealth, now: ToolHealth) -> dict[str, dict[str, float]]:
    """Per scalar figure the change ``now - first`` and its 95 % bound (the two bounds in
    quadrature): ``{figure: {"change": c, "u95": u}}``; the vector figures also by vector
    (``ball_offset_um`` and ``stem_angle_deg`` then measure how far the ball / the stem
    moved, not the change of the magnitude)."""
    out: dict[str, dict[str, float]] = {}
    for name, u_name in FIGURES:
        a, b = getattr(first, name), getattr(now, name)
        ua, ub = getattr(first, u_name), getattr(now, u_name)
        out[name] = {"change": float(b - a), "u95": float(math.hypot(ua, ub))}
    moved = np.subtract(now.ball_offset_um_xy, first.ball_offset_um_xy)
    out["ball_offset_um"]["moved"] = float(np.hypot(*moved))
    moved = np.subtract(now.stem_tilt_deg_xy, first.stem_tilt_deg_xy)
    out["stem_angle_deg"]["moved"] = float(np.hypot(*moved))
    return out


def view_axes(view: str, image_y_sign: int) -> tuple[np.ndarray, np.ndarray]:
    """The nominal image axes (base unit vectors of image +x and +y) of camera ``view``:
    image x follows robot +z; image y follows robot x (x camera) or y (y camera) times the
    sign."""
    e_u = np.array([0.0, 0.0, 1.0])
    e_v = np.zeros(3)
    e_v[0 if view == "x" else 1] = float(image_y_sign)
    return e_u, e_v
