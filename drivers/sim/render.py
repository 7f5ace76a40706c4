"""Synthetic backlit silhouettes of a rod tool seen by two orthogonal telecentric cameras.

Pure numpy/OpenCV, no files. Used by the tests and by the cell simulator.

Geometry and conventions
------------------------
* Robot base frame in mm. The tool's pivot is the centre of its (nearly) spherical tip; its
  axis is the unit vector from the tip towards the flange, (sin t cos a, sin t sin a, cos t)
  for azimuth a and tilt t.
* The cameras are orthographic (telecentric): a base point P maps to image pixel
  ``x = (W-1)/2 + ppmm * (P - ref) . e_u``, ``y = (H-1)/2 + ppmm * (P - ref) . e_v``, with
  ``e_u`` the robot +z axis and ``e_v`` the robot x axis ("x" view) or y axis ("y" view) times
  ``image_y_sign``, both rotated by the camera's small misalignment. Image coordinates are
  pixels, x right, y down, origin at the centre of the top-left pixel (OpenCV).
* Every solid part of the tool is a union of spheres centred on its axis (a sphere, a cylinder
  of constant radius, a cone of linearly growing radius), so its orthographic silhouette is
  exactly the union of the projected discs: the signed distance of the silhouette is computed
  analytically per pixel. A wear flat is modelled in the image as a chord perpendicular to the
  projected axis at ``tip_radius - wear_flat`` from the centre (exact when the axis lies in the
  image plane); tip asymmetry as a radius ``r (1 + asymmetry cos 2 phi)`` of the projected tip,
  phi measured from the projected axis (the tip is elongated along the axis).

Image formation
---------------
1. Exact area coverage of each pixel by the silhouette: the edge is locally a straight line at
   the signed distance d with normal n (curvature error < 1e-3 px at R = 180 px), and the
   covered fraction of the unit pixel square is the trapezoidal CDF of n . (x, y). Only the
   8x8-pixel tiles crossed by an edge are evaluated per pixel (the distance is 1-Lipschitz).
2. Optical blur: Gaussian PSF ``blur_sigma_px``.
   Before the blur, an optional bright **halo** just outside the silhouette (the diffraction
   fringe of a backlit edge, or light scattered by a glossy tool): the uncovered part of a
   pixel at distance d >= 0 px outside the edge is brightened by
   ``halo_amplitude * exp(-d / halo_width_px)`` (relative to the background).
3. Vignetting: multiplicative ``1 - vignetting * rho^2``, rho = distance from the image centre
   over the half diagonal (``vignetting`` is the relative fall-off in the corners); an optional
   linear **backlight gradient**: multiplicative ``1 + backlight_gradient * g``, g running
   from -1 to +1 across the frame along the direction ``backlight_gradient_deg`` (image deg
   from +x towards +y).
4. Fixed dust: dark Gaussian blobs at positions drawn from ``dust_seed`` only, so the same
   dust appears in every frame (a bias, not noise).
5. Noise: Gaussian approximation of shot noise (variance proportional to the signal) plus read
   noise; ``noise_sigma_grey`` is the total standard deviation at the background level.
6. Rounding to uint8.

Truth: ``centre_px`` is the projection of the pivot, ``radius_px = tip_radius_mm * ppmm``,
``bottom_px = (cx - r, cy)`` (the circle's extreme point along image -x, i.e. robot -z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike

_TILE = 8  # px; edge tiles are rendered per pixel, the others are uniform

BodyKind = Literal["stylus", "cone", "cylinder", "needle", "pencil"]
BODY_KINDS: tuple[str, ...] = ("stylus", "cone", "cylinder", "needle", "pencil")
_CONES = ("cone", "needle", "pencil")

# Shape-dependent defaults, mm / deg (used when the ToolShape field is None).
_DEFAULT_BODY_RADIUS_MM: dict[str, float] = {"stylus": 0.25, "cone": 1.5, "needle": 0.6,
                                             "pencil": 1.3}
_DEFAULT_CONE_HALF_ANGLE_DEG: dict[str, float] = {"cone": 20.0, "needle": 6.0, "pencil": 10.0}


@dataclass(frozen=True)
class ToolShape:
    """The physical tool, lengths in mm, angles in deg.

    Bodies (all extend from the tip along +axis, out of the image):

    * ``"stylus"``: a ball on a thin cylindrical stem of radius ``body_radius_mm``
      (default 0.25 mm) starting at the ball centre.
    * ``"cone"``: a cone tangent to the ball, half angle ``cone_half_angle_deg`` (default 20),
      widening until ``body_radius_mm`` (default 1.5 mm), then a cylinder.
    * ``"cylinder"``: a rod of the tip's radius with a hemispherical end (body radius ignored).
    * ``"needle"``: a slim cone tangent to the ball (default 6 deg) up to ``body_radius_mm``
      (default 0.6 mm), then a cylinder.
    * ``"pencil"``: a shallow cone tangent to the ball (default 10 deg) up to
      ``body_radius_mm`` (default 1.3 mm): a pencil, pen or stylus point.

    Any cone half angle (0 < a < 60 deg) and any body radius (narrower than the ball: a stem
    that meets it in a concave corner; wider: a shoulder) may be given for every kind.
    ``wear_flat_mm``: depth of a flat ground on the tip along the axis (0: none).
    ``asymmetry``: relative out-of-roundness of the tip (0: a sphere), the projected tip's
    radius ``r (1 + asymmetry cos 2 (phi - asymmetry_angle_deg))``, phi from the projected
    axis (0: elongated along the axis, 45: skewed, 90: flattened along it).

    Faults of the tool's build, in the tool's frame (z: the flange axis, from the tip towards
    the flange; x: the flange x axis, ``frame_x`` of :func:`render_view`):
    ``stem_angle_deg``: the body's axis leaves the ball tilted by this angle off z (a bent
    stem, or a tool clamped crooked: seen from the tip they look alike), towards the
    direction ``stem_angle_azimuth_deg`` about z from x; ``ball_offset_mm``: the ball's
    centre (the pivot) lies this far off the body's axis, perpendicular to it, towards
    ``ball_offset_azimuth_deg`` (an eccentric ball).
    """

    tip_radius_mm: float = 0.5
    body: BodyKind = "stylus"
    body_radius_mm: float | None = None
    cone_half_angle_deg: float | None = None
    wear_flat_mm: float = 0.0
    asymmetry: float = 0.0
    asymmetry_angle_deg: float = 0.0
    stem_angle_deg: float = 0.0
    stem_angle_azimuth_deg: float = 0.0
    ball_offset_mm: float = 0.0
    ball_offset_azimuth_deg: float = 0.0

    def stem_geometry(self, axis: ArrayLike, frame_x: ArrayLike | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """(unit direction of the body's axis from the ball towards the flange, the ball
        centre's offset from that axis, mm), both in the base frame, for a tool whose flange
        axis (tip to flange) is ``axis`` and whose frame x axis is ``frame_x`` (None: a fixed
        perpendicular of ``axis``)."""
        z = np.asarray(axis, dtype=float).reshape(3)
        z = z / np.linalg.norm(z)
        x = _perpendicular(z, frame_x)
        y = np.cross(z, x)
        a = math.radians(self.stem_angle_deg)
        b = math.radians(self.stem_angle_azimuth_deg)
        stem = math.cos(a) * z + math.sin(a) * (math.cos(b) * x + math.sin(b) * y)
        c = math.radians(self.ball_offset_azimuth_deg)
        radial = math.cos(c) * x + math.sin(c) * y
        radial = radial - (radial @ stem) * stem  # perpendicular to the body's axis
        norm = float(np.linalg.norm(radial))
        offset = self.ball_offset_mm * radial / norm if norm > 0 else np.zeros(3)
        return stem, offset

    def __post_init__(self) -> None:
        if self.body not in BODY_KINDS:
            raise ValueError(f"unknown tool body {self.body!r}; known: {', '.join(BODY_KINDS)}")
        if not self.tip_radius_mm > 0:
            raise ValueError(f"tip_radius_mm must be > 0, got {self.tip_radius_mm}")
        if self.body_radius_mm is not None and not self.body_radius_mm > 0:
            raise ValueError(f"body_radius_mm must be > 0, got {self.body_radius_mm}")
        a = self.cone_half_angle_deg
        if a is not None and not 0.0 < a < 60.0:
            raise ValueError(f"cone_half_angle_deg must be within 0..60 deg, got {a}")
        if not 0.0 <= self.wear_flat_mm < self.tip_radius_mm:
            raise ValueError(f"wear_flat_mm must be within 0..tip_radius_mm, got "
                             f"{self.wear_flat_mm}")
        if not abs(self.asymmetry) < 0.2:
            raise ValueError(f"asymmetry must be within -0.2..0.2, got {self.asymmetry}")
        if not 0.0 <= self.stem_angle_deg <= 10.0:
            raise ValueError(f"stem_angle_deg must be within 0..10 deg, got "
                             f"{self.stem_angle_deg}")
        if not 0.0 <= self.ball_offset_mm < self.tip_radius_mm:
            raise ValueError(f"ball_offset_mm must be within 0..tip_radius_mm, got "
                             f"{self.ball_offset_mm}")

    def resolved_body_radius_mm(self) -> float:
        """The body (shaft) radius in mm after applying the shape's default."""
        if self.body == "cylinder":
            return self.tip_radius_mm
        if self.body_radius_mm is not None:
            return float(self.body_radius_mm)
        return _DEFAULT_BODY_RADIUS_MM[self.body]

    def resolved_cone_half_angle_deg(self) -> float:
        """The cone half angle in deg after applying the shape's default (0 for no cone)."""
        if self.body not in _CONES:
            return 0.0
        if self.cone_half_angle_deg is not None:
            return float(self.cone_half_angle_deg)
        return _DEFAULT_CONE_HALF_ANGLE_DEG[self.body]


def _perpendicular(z: np.ndarray, frame_x: ArrayLike | None) -> np.ndarray:
    """``frame_x`` made perpendicular to the unit ``z`` and normalised; None (or parallel to
    z): base x (or base y when z is near x) made perpendicular."""
    if frame_x is not None:
        x = np.asarray(frame_x, dtype=float).reshape(3)
        x = x - (x @ z) * z
        if np.linalg.norm(x) > 1e-9:
            return x / np.linalg.norm(x)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - (ref @ z) * z
    return x / np.linalg.norm(x)


@dataclass(frozen=True)
class CameraModel:
    """An orthographic telecentric camera.

    ``view``: "x" sees the robot x-z plane (image y follows robot x), "y" the y-z plane (image
    y follows robot y); image x follows robot +z in both. ``ppmm``: px per mm.
    ``reference_mm``: base point (mm) imaged at the image centre ((W-1)/2, (H-1)/2).
    ``misalignment_deg``: small rotations (deg) of the camera about base x, y, z (applied in
    that order) off the nominal axes. ``image_y_sign``: +1 if image y increases with the robot
    axis, -1 otherwise.
    """

    view: Literal["x", "y"]
    width_px: int = 2448
    height_px: int = 2048
    ppmm: float = 359.774
    reference_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    misalignment_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    image_y_sign: int = 1

    def image_axes(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit vectors (base frame) along image +x and image +y."""
        if self.view not in ("x", "y"):
            raise ValueError(f"camera view must be 'x' or 'y', got {self.view!r}")
        if self.image_y_sign not in (1, -1):
            raise ValueError(f"image_y_sign must be +1 or -1, got {self.image_y_sign}")
        ax, ay, az = (math.radians(v) for v in self.misalignment_deg)
        cx, sx, cy, sy, cz, sz = (math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay),
                                  math.cos(az), math.sin(az))
        rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
        ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        rot = rz @ ry @ rx
        e_u = rot @ np.array([0.0, 0.0, 1.0])
        robot_axis = np.array([1.0, 0.0, 0.0]) if self.view == "x" else np.array([0.0, 1.0, 0.0])
        e_v = rot @ (self.image_y_sign * robot_axis)
        return e_u, e_v


@dataclass(frozen=True)
class ImagingConditions:
    """Illumination, optics and sensor of a rendered frame.

    Grey levels are 8-bit DN. ``blur_sigma_px``: Gaussian PSF sigma (px).
    ``noise_sigma_grey``: total noise std at the background level (DN), of which
    ``read_noise_grey`` is signal-independent; the rest is shot noise (variance proportional to
    the signal). ``vignetting``: relative brightness fall-off in the corners (0.06 = 6 %).
    Dust: ``dust_count`` dark Gaussian blobs of sigma in ``dust_sigma_px`` (px) and peak
    attenuation up to ``dust_depth``, placed by ``dust_seed`` (fixed across frames).
    ``second_object``: a large dark block in the lower left of the frame (a fixture).
    ``halo_amplitude`` / ``halo_width_px``: a bright fringe outside the silhouette, peak
    relative brightening at the edge and its exponential decay length (px); 0: none.
    ``backlight_gradient`` / ``backlight_gradient_deg``: relative linear fall-off of the
    backlight across the frame (0.15: +-15 %) and the direction (deg in the image, from +x
    towards +y) in which it brightens.
    ``seed``: seed of the noise generator when ``render_view`` gets no ``rng``.
    """

    blur_sigma_px: float = 1.2
    noise_sigma_grey: float = 2.0
    read_noise_grey: float = 1.0
    vignetting: float = 0.06
    background_grey: float = 225.0
    tool_grey: float = 20.0
    dust_count: int = 30
    dust_sigma_px: tuple[float, float] = (1.5, 4.0)
    dust_depth: float = 0.35
    dust_seed: int = 7
    second_object: bool = False
    halo_amplitude: float = 0.0
    halo_width_px: float = 1.5
    backlight_gradient: float = 0.0
    backlight_gradient_deg: float = 0.0
    seed: int | None = None

    def __post_init__(self) -> None:
        if not 0.0 <= self.halo_amplitude <= 2.0:
            raise ValueError(f"halo_amplitude must be within 0..2, got {self.halo_amplitude}")
        if not 0.1 <= self.halo_width_px <= 20.0:
            raise ValueError(f"halo_width_px must be within 0.1..20 px, got "
                             f"{self.halo_width_px}")
        if not 0.0 <= self.backlight_gradient < 1.0:
            raise ValueError(f"backlight_gradient must be within 0..1, got "
                             f"{self.backlight_gradient}")


@dataclass(frozen=True)
class ViewTruth:
    """Ground truth of one view in px: circle centre, bottom (cx - r, cy) and radius."""

    centre_px: tuple[float, float]
    bottom_px: tuple[float, float]
    radius_px: float


@dataclass(frozen=True)
class RenderedView:
    """A rendered frame (uint8, H x W) and its ground truth."""

    image: np.ndarray
    truth: ViewTruth


def project_point(camera: CameraModel, point_mm: ArrayLike) -> tuple[float, float]:
    """Image position (px) of a base-frame point (mm)."""
    p = np.asarray(point_mm, dtype=float).reshape(3) - np.asarray(camera.reference_mm, float)
    e_u, e_v = camera.image_axes()
    x = (camera.width_px - 1) / 2.0 + camera.ppmm * float(p @ e_u)
    y = (camera.height_px - 1) / 2.0 + camera.ppmm * float(p @ e_v)
    return x, y


# --- signed distance of the silhouette ----------------------------------------------------
@dataclass(frozen=True)
class _Cone2D:
    """Union of discs centred on a segment: start (px), unit direction, length L (px), radius
    at the start rho0 (px) growing by k px per px of length (k = 0: a capsule)."""

    x0: float
    y0: float
    dx: float
    dy: float
    length: float
    rho0: float
    k: float


def _cone_sdf(piece: _Cone2D, qx: np.ndarray, qy: np.ndarray):
    """Signed distance (px, > 0 outside) and outward unit normal of a disc-swept segment."""
    rx = qx - piece.x0
    ry = qy - piece.y0
    along = rx * piece.dx + ry * piece.dy
    across = np.abs(-rx * piece.dy + ry * piece.dx)
    k = piece.k
    # f(t) = |q - c(t)| - rho0 - k t is convex in t; its unconstrained minimiser is
    # t = along + k |across| / sqrt(1 - k^2) (for |k| < 1), clipped to the segment.
    if k >= 1.0:
        t = np.full_like(along, piece.length)
    elif k <= -1.0:
        t = np.zeros_like(along)
    else:
        t = np.clip(along + k * across / math.sqrt(1.0 - k * k), 0.0, piece.length)
    cx = piece.x0 + t * piece.dx
    cy = piece.y0 + t * piece.dy
    vx = qx - cx
    vy = qy - cy
    dist = np.sqrt(vx * vx + vy * vy)
    safe = np.maximum(dist, 1e-12)
    return dist - (piece.rho0 + k * t), vx / safe, vy / safe


@dataclass(frozen=True)
class _Scene:
    pieces: tuple[_Cone2D, ...]
    centre: tuple[float, float]
    radius_px: float
    axis_dir: tuple[float, float]  # unit projected axis in the image
    asymmetry: float
    asymmetry_angle_rad: float
    flat_offset_px: float | None  # chord distance from the centre, or None
    block: tuple[float, float, float, float] | None  # cx, cy, half width, half height (px)


def _scene_sdf(scene: _Scene, qx: np.ndarray, qy: np.ndarray):
    """Signed distance (px, > 0 outside the dark region) and outward normal at (qx, qy)."""
    cx, cy = scene.centre
    ux, uy = scene.axis_dir
    # the tip disc, with the optional out-of-roundness
    vx = qx - cx
    vy = qy - cy
    dist = np.sqrt(vx * vx + vy * vy)
    safe = np.maximum(dist, 1e-12)
    nx = vx / safe
    ny = vy / safe
    radius = scene.radius_px
    if scene.asymmetry != 0.0:
        # cos 2 (phi - phi0) from the unit normal n and the axis u, phi measured from u
        cos_phi = nx * ux + ny * uy
        sin_phi = ux * ny - uy * nx
        c2, s2 = 2.0 * cos_phi * cos_phi - 1.0, 2.0 * sin_phi * cos_phi
        p0 = 2.0 * scene.asymmetry_angle_rad
        radius = scene.radius_px * (1.0 + scene.asymmetry * (c2 * math.cos(p0)
                                                             + s2 * math.sin(p0)))
    d = dist - radius
    for piece in scene.pieces:
        dp, px, py = _cone_sdf(piece, qx, qy)
        closer = dp < d
        d = np.where(closer, dp, d)
        nx = np.where(closer, px, nx)
        ny = np.where(closer, py, ny)
    if scene.flat_offset_px is not None:
        # keep the half plane (q - c) . u >= -offset: distance to it, > 0 outside
        d_cut = -((qx - cx) * ux + (qy - cy) * uy) - scene.flat_offset_px
        cut = d_cut > d
        d = np.where(cut, d_cut, d)
        nx = np.where(cut, -ux, nx)
        ny = np.where(cut, -uy, ny)
    if scene.block is not None:
        bx, by, hw, hh = scene.block
        ox = np.abs(qx - bx) - hw
        oy = np.abs(qy - by) - hh
        mx = np.maximum(ox, 0.0)
        my = np.maximum(oy, 0.0)
        out = np.sqrt(mx * mx + my * my)
        d_box = np.where(out > 0, out, np.maximum(ox, oy))
        sx = np.sign(qx - bx)
        sy = np.sign(qy - by)
        out_safe = np.maximum(out, 1e-12)
        bnx = np.where(out > 0, mx / out_safe * sx, np.where(ox > oy, sx, 0.0))
        bny = np.where(out > 0, my / out_safe * sy, np.where(ox > oy, 0.0, sy))
        closer = d_box < d
        d = np.where(closer, d_box, d)
        nx = np.where(closer, bnx, nx)
        ny = np.where(closer, bny, ny)
    return d, nx, ny


def _pixel_coverage(d: np.ndarray, nx: np.ndarray, ny: np.ndarray) -> np.ndarray:
    """Covered fraction of the unit pixel square by the half plane n . (p - q) <= -d.

    The covered fraction is the CDF of n . (x, y) for (x, y) uniform on the square evaluated at
    -d: a trapezoid with plateau width a - b, a = max(|nx|, |ny|), b = min(|nx|, |ny|).
    """
    t = -d
    a = np.maximum(np.abs(nx), np.abs(ny))
    b = np.minimum(np.abs(nx), np.abs(ny))
    half_sum = 0.5 * (a + b)
    half_diff = 0.5 * (a - b)
    linear = 0.5 + t / np.maximum(a, 1e-12)
    b_safe = np.maximum(b, 1e-9)
    lower = (t + half_sum) ** 2 / (2.0 * a * b_safe)
    upper = 1.0 - (half_sum - t) ** 2 / (2.0 * a * b_safe)
    cov = np.where(t <= -half_sum, 0.0, np.where(t >= half_sum, 1.0, linear))
    cov = np.where((t > -half_sum) & (t < -half_diff), lower, cov)
    cov = np.where((t < half_sum) & (t > half_diff), upper, cov)
    return np.clip(cov, 0.0, 1.0)


def _coverage_image(scene: _Scene, width: int, height: int) -> np.ndarray:
    """Exact area coverage (0..1, float32, H x W) of every pixel by the dark silhouette."""
    return _coverage_and_distance(scene, width, height)[0]


def _coverage_and_distance(scene: _Scene, width: int, height: int, halo_reach_px: float = 0.0,
                           ) -> tuple[np.ndarray, np.ndarray | None]:
    """Exact area coverage (0..1, float32, H x W) of every pixel by the dark silhouette and,
    with ``halo_reach_px`` > 0, the distance (px, float32, +inf far away) of every pixel centre
    outside the silhouette within that reach (0 inside)."""
    tiles_x = -(-width // _TILE)
    tiles_y = -(-height // _TILE)
    tcx = (np.arange(tiles_x) * _TILE + (_TILE - 1) / 2.0)[None, :]
    tcy = (np.arange(tiles_y) * _TILE + (_TILE - 1) / 2.0)[:, None]
    tcx, tcy = np.broadcast_arrays(tcx, tcy)
    d_tile, _, _ = _scene_sdf(scene, tcx.astype(float), tcy.astype(float))
    # 1-Lipschitz distance (the asymmetric tip is within a few %): a tile whose centre is
    # farther than its half diagonal plus a margin from the edge is uniform.
    reach = _TILE * math.sqrt(0.5) + 1.5
    inside_tiles = d_tile < -reach
    edge_tiles = (d_tile >= -reach) & (d_tile <= reach + halo_reach_px)
    cov = np.repeat(np.repeat(inside_tiles.astype(np.float32), _TILE, 0), _TILE, 1)
    cov = np.ascontiguousarray(cov[:height, :width])
    dist = None
    if halo_reach_px > 0:
        dist = np.full((height, width), np.inf, np.float32)
        dist[cov > 0] = 0.0
    ty, tx = np.nonzero(edge_tiles)
    if ty.size:
        offs = np.arange(_TILE)
        px = (tx[:, None, None] * _TILE + offs[None, None, :]).astype(float)
        py = (ty[:, None, None] * _TILE + offs[None, :, None]).astype(float)
        px, py = np.broadcast_arrays(px, py)
        valid = (px < width) & (py < height)
        qx = px[valid]
        qy = py[valid]
        d, nx, ny = _scene_sdf(scene, qx, qy)
        iy, ix = qy.astype(np.intp), qx.astype(np.intp)
        cov[iy, ix] = _pixel_coverage(d, nx, ny)
        if dist is not None:
            dist[iy, ix] = np.maximum(d, 0.0)
    return cov, dist


def _build_scene(
    shape: ToolShape, pivot_mm: np.ndarray, axis: np.ndarray, camera: CameraModel,
    conditions: ImagingConditions, frame_x: ArrayLike | None = None,
) -> _Scene:
    e_u, e_v = camera.image_axes()
    cx, cy = project_point(camera, pivot_mm)
    ppmm = camera.ppmm
    stem, offset = shape.stem_geometry(axis, frame_x)
    # the body's axis starts at the ball centre less the ball's offset from it
    bx, by = project_point(camera, pivot_mm - offset)
    u2 = np.array([stem @ e_u, stem @ e_v])  # image displacement per mm along the body, / ppmm
    foreshortening = float(np.hypot(*u2))
    if foreshortening < 1e-6:
        raise ValueError("the tool axis is parallel to the viewing direction")
    ux, uy = u2 / foreshortening
    r_mm = float(shape.tip_radius_mm)
    if r_mm <= 0:
        raise ValueError(f"tip_radius_mm must be > 0, got {r_mm}")
    body_mm = shape.resolved_body_radius_mm()
    far_px = 2.0 * (camera.width_px + camera.height_px + abs(cx) + abs(cy))

    def piece(s0_mm: float, s1_mm: float | None, rho0_mm: float, slope: float) -> _Cone2D:
        start_x = bx + ppmm * s0_mm * foreshortening * ux
        start_y = by + ppmm * s0_mm * foreshortening * uy
        length = far_px if s1_mm is None else ppmm * (s1_mm - s0_mm) * foreshortening
        return _Cone2D(start_x, start_y, ux, uy, length, ppmm * rho0_mm, slope / foreshortening)

    pieces: list[_Cone2D] = []
    if shape.body in ("stylus", "cylinder"):
        pieces.append(piece(0.0, None, body_mm, 0.0))
    elif shape.body in _CONES:
        sin_a = math.sin(math.radians(shape.resolved_cone_half_angle_deg()))
        if body_mm > r_mm and sin_a > 0:
            s1 = (body_mm - r_mm) / sin_a
            pieces.append(piece(0.0, s1, r_mm, sin_a))
            pieces.append(piece(s1, None, body_mm, 0.0))
        else:
            pieces.append(piece(0.0, None, r_mm, 0.0))
    else:
        raise ValueError(f"unknown tool body {shape.body!r}")
    flat = None
    if shape.wear_flat_mm > 0:
        flat = ppmm * (r_mm - shape.wear_flat_mm)
    block = None
    if conditions.second_object:
        w, h = camera.width_px, camera.height_px
        block = (0.08 * w, 0.78 * h, 0.14 * w, 0.12 * h)
    return _Scene(tuple(pieces), (cx, cy), ppmm * r_mm, (float(ux), float(uy)),
                  float(shape.asymmetry), math.radians(shape.asymmetry_angle_deg), flat, block)


@lru_cache(maxsize=4)
def _vignetting_map(width: int, height: int, vignetting: float) -> np.ndarray:
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    xx -= (width - 1) / 2.0
    yy -= (height - 1) / 2.0
    rho2 = (xx * xx + yy * yy) / (((width - 1) / 2.0) ** 2 + ((height - 1) / 2.0) ** 2)
    vmap = (1.0 - vignetting * rho2).astype(np.float32)
    vmap.setflags(write=False)
    return vmap


@lru_cache(maxsize=4)
def _gradient_map(width: int, height: int, gradient: float, angle_deg: float) -> np.ndarray:
    """1 + gradient * g, g linear from -1 to +1 across the frame along ``angle_deg``."""
    a = math.radians(angle_deg)
    ca, sa = math.cos(a), math.sin(a)
    xs = np.arange(width, dtype=np.float32) - (width - 1) / 2.0
    ys = np.arange(height, dtype=np.float32) - (height - 1) / 2.0
    along = ca * xs[None, :] + sa * ys[:, None]
    half = 0.5 * (abs(ca) * (width - 1) + abs(sa) * (height - 1))
    gmap = (1.0 + gradient * along / max(half, 1.0)).astype(np.float32)
    gmap.setflags(write=False)
    return gmap


def _apply_dust(image: np.ndarray, conditions: ImagingConditions) -> None:
    """Multiply fixed dark Gaussian blobs into ``image`` in place."""
    if conditions.dust_count <= 0 or conditions.dust_depth <= 0:
        return
    height, width = image.shape
    drng = np.random.default_rng(conditions.dust_seed)
    xs = drng.uniform(0, width - 1, conditions.dust_count)
    ys = drng.uniform(0, height - 1, conditions.dust_count)
    sigmas = drng.uniform(*conditions.dust_sigma_px, conditions.dust_count)
    depths = drng.uniform(0.3, 1.0, conditions.dust_count) * conditions.dust_depth
    for x, y, s, depth in zip(xs, ys, sigmas, depths, strict=True):
        half = int(math.ceil(4 * s))
        x0, x1 = max(int(x) - half, 0), min(int(x) + half + 1, width)
        y0, y1 = max(int(y) - half, 0), min(int(y) + half + 1, height)
        gx = np.exp(-((np.arange(x0, x1) - x) ** 2) / (2 * s * s))
        gy = np.exp(-((np.arange(y0, y1) - y) ** 2) / (2 * s * s))
        image[y0:y1, x0:x1] *= (1.0 - depth * np.outer(gy, gx)).astype(np.float32)


def render_view(
    shape: ToolShape,
    pivot_mm: ArrayLike,
    axis: ArrayLike,
    camera: CameraModel,
    conditions: ImagingConditions,
    rng: np.random.Generator | None = None,
    frame_x: ArrayLike | None = None,
) -> RenderedView:
    """Render one camera's view of the tool with the pivot at ``pivot_mm`` (base frame, mm).

    ``axis``: vector from the tip towards the flange (normalised here), the flange z axis.
    ``frame_x``: the tool frame's x axis (the flange x axis, base frame) that the shape's
    stem-angle and ball-offset azimuths refer to (None: a fixed perpendicular of ``axis``).
    The noise comes from ``rng`` (default: a generator seeded with ``conditions.seed``); the
    dust is fixed.
    """
    pivot = np.asarray(pivot_mm, dtype=float).reshape(3)
    axis_v = np.asarray(axis, dtype=float).reshape(3)
    norm = float(np.linalg.norm(axis_v))
    if not math.isfinite(norm) or norm < 1e-12:
        raise ValueError("axis must be a finite non-zero 3-vector")
    axis_v = axis_v / norm
    if rng is None:
        rng = np.random.default_rng(conditions.seed)
    width, height = camera.width_px, camera.height_px
    scene = _build_scene(shape, pivot, axis_v, camera, conditions, frame_x)
    halo = conditions.halo_amplitude > 0
    reach = 8.0 * conditions.halo_width_px if halo else 0.0
    coverage, dist = _coverage_and_distance(scene, width, height, reach)
    bg = float(conditions.background_grey)
    fg = float(conditions.tool_grey)
    image = (bg - (bg - fg) * coverage).astype(np.float32)
    if halo and dist is not None:
        # the uncovered part of each pixel is brightened (the fringe lies outside the tool)
        fringe = np.exp(-dist / np.float32(conditions.halo_width_px))
        image += (bg * conditions.halo_amplitude) * fringe * (1.0 - coverage)
    if conditions.blur_sigma_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), conditions.blur_sigma_px,
                                 borderType=cv2.BORDER_REPLICATE)
    if conditions.vignetting:
        image *= _vignetting_map(width, height, float(conditions.vignetting))
    if conditions.backlight_gradient:
        image *= _gradient_map(width, height, float(conditions.backlight_gradient),
                               float(conditions.backlight_gradient_deg))
    _apply_dust(image, conditions)
    if conditions.noise_sigma_grey > 0:
        read2 = min(conditions.read_noise_grey, conditions.noise_sigma_grey) ** 2
        shot_gain = (conditions.noise_sigma_grey ** 2 - read2) / max(bg, 1e-6)
        std = np.sqrt(read2 + shot_gain * np.maximum(image, 0.0))
        image += std * rng.standard_normal(image.shape, dtype=np.float32)
    out = np.clip(image + 0.5, 0, 255).astype(np.uint8)
    r = scene.radius_px
    cx, cy = scene.centre
    truth = ViewTruth(centre_px=(cx, cy), bottom_px=(cx - r, cy), radius_px=r)
    return RenderedView(image=out, truth=truth)


def tool_axis(azimuth_deg: float, tilt_deg: float) -> np.ndarray:
    """Unit vector from tip to flange, (sin t cos a, sin t sin a, cos t)."""
    a = math.radians(azimuth_deg)
    t = math.radians(tilt_deg)
    return np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)])


def render_pair(
    shape: ToolShape,
    pivot_mm: ArrayLike,
    azimuth_deg: float,
    tilt_deg: float,
    conditions: ImagingConditions,
    cameras: tuple[CameraModel, CameraModel] | None = None,
    rng: np.random.Generator | None = None,
) -> tuple[RenderedView, RenderedView]:
    """Render the x and y views of the tool at the given joint angles (deg)."""
    if cameras is None:
        cameras = (CameraModel(view="x"), CameraModel(view="y"))
    if rng is None:
        rng = np.random.default_rng(conditions.seed)
    axis = tool_axis(azimuth_deg, tilt_deg)
    return (render_view(shape, pivot_mm, axis, cameras[0], conditions, rng),
            render_view(shape, pivot_mm, axis, cameras[1], conditions, rng))
