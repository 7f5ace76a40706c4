"""Camera-to-robot mapping: PPMM (thesis Eq. 94) and the 3-D affine transform (Eq. 50-54, 95).

Pure functions, no I/O.

Image coordinates are pixels, x (u) right, y (v) down, origin at the centre of the top-left
pixel. Both images' x follows robot +z; the x-camera's image y follows robot x and the
y-camera's image y follows robot y (signs configurable in the nominal mapping).

Camera coordinates ("3D camera coordinate system", thesis 6.1/7.1), in x-camera pixels:

    camera = (v_x, s v_y, w u_x + (1 - w) s u_y)

with w = z_weight_x (the weight of the x-image's z) and s = y_scale = ppmm_x / ppmm_y, which
expresses y-image pixels in x-image pixels (1 when both cameras have the same PPMM, as in the
thesis). The z choice: both images see z; pivotd averages them (w = 0.5) for the affine fit,
which halves the variance of independent z noise, and lets the servo pass another weight per
measurement (w = 1 or 0 selects the image whose difference had the better normalised fit, as
thesis Program 5 line 26 does). The affine fit absorbs the scale and small rotations/skews of
the camera system, so its z row applies to any w as long as both images agree on z, which the
fit itself checks through its residuals.

The affine transform maps homogeneous camera coordinates (px) to robot coordinates (mm):
robot = M @ (x_c, y_c, z_c, 1), M 3x4 (Eq. 95 with 1/PPMM absorbed into M).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pivotd.errors import DegenerateFit


def ppmm_from_width(width_px: float, width_mm: float) -> float:
    """Pixels per millimetre from a known width (Eq. 94): width_px / width_mm."""
    if not (np.isfinite(width_px) and np.isfinite(width_mm)) or width_px <= 0 or width_mm <= 0:
        raise ValueError(
            f"PPMM needs a positive width in px and mm, got {width_px} px and {width_mm} mm"
        )
    return float(width_px) / float(width_mm)


def camera_points(
    x_image_px: np.ndarray, y_image_px: np.ndarray, z_weight_x: float = 0.5,
    y_scale: float = 1.0,
) -> np.ndarray:
    """Camera coordinates (N, 3) or (3,) in px from x-image points (u_x, v_x) and y-image
    points (u_y, v_y), each (N, 2) or (2,). See the module docstring for w and s.
    """
    if not 0.0 <= z_weight_x <= 1.0:
        raise ValueError(f"z_weight_x must be within 0..1, got {z_weight_x}")
    xi = np.asarray(x_image_px, dtype=float)
    yi = np.asarray(y_image_px, dtype=float) * y_scale
    z = z_weight_x * xi[..., 0] + (1.0 - z_weight_x) * yi[..., 0]
    return np.stack([xi[..., 1], yi[..., 1], z], axis=-1)


class _AffineMapping:
    """Shared interface of the calibrated and the nominal mapping: subclasses provide
    ``matrix`` (3x4, robot mm from homogeneous camera px)."""

    matrix: np.ndarray

    def apply(self, camera_px: np.ndarray) -> np.ndarray:
        """Robot coordinates (mm) of camera points (px), shape (N, 3) or (3,)."""
        c = np.asarray(camera_px, dtype=float)
        return c @ self.matrix[:, :3].T + self.matrix[:, 3]

    def camera_to_robot_delta(
        self, x_shift_px: np.ndarray | tuple[float, float],
        y_shift_px: np.ndarray | tuple[float, float],
        z_weight_x: float = 0.5, y_scale: float = 1.0,
    ) -> np.ndarray:
        """Robot displacement (dx, dy, dz) mm of the pivot that shows as the image shifts
        x_shift_px = (du, dv) in the x-image and y_shift_px = (du, dv) in the y-image
        (current - reference). The move that brings the pivot back is its negative.
        """
        d = camera_points(np.asarray(x_shift_px), np.asarray(y_shift_px), z_weight_x, y_scale)
        return self.matrix[:, :3] @ d

    def robot_to_camera_delta(self, delta_mm: np.ndarray) -> np.ndarray:
        """Camera-coordinate shift (px) of a robot displacement (mm): the inverse of the
        linear part (least squares, pseudo-inverse)."""
        return np.linalg.pinv(self.matrix[:, :3]) @ np.asarray(delta_mm, dtype=float)


@dataclass(frozen=True, eq=False)
class CameraToRobot(_AffineMapping):
    """A fitted 3x4 affine map, robot mm from homogeneous camera px.

    residuals_mm (N, 3): robot point - mapped camera point, per correspondence.
    rms_mm: sqrt(mean |residual|^2) (3-D RMS per point); max_residual_mm: the largest |residual|.
    ppmm: the measured px/mm of the (x, y) camera (pivotd.calibration.ppmm), None if not
    measured; y_scale: the ppmm_x / ppmm_y the camera points of the fit were built with.
    """

    matrix: np.ndarray
    residuals_mm: np.ndarray
    rms_mm: float
    max_residual_mm: float
    ppmm: tuple[float, float] | None = None
    y_scale: float | None = None

    @property
    def mm_per_px(self) -> np.ndarray:
        """Scale of each camera axis in mm/px (column norms of the linear part)."""
        return np.linalg.norm(self.matrix[:, :3], axis=0)


@dataclass(frozen=True)
class NominalCameraMapping(_AffineMapping):
    """The mapping from the cell configuration alone: robot x = s_x v_x / PPMM,
    robot y = s_y v_y / PPMM, robot z = u / PPMM (image x follows +z), no offset, so it is
    meaningful for displacements (the servo) only. image_y_sign_x / image_y_sign_y: +1 if
    image y grows with robot x (x-camera) / robot y (y-camera), -1 if it shrinks.
    """

    ppmm: float
    image_y_sign_x: int = 1
    image_y_sign_y: int = 1

    def __post_init__(self) -> None:
        if not np.isfinite(self.ppmm) or self.ppmm <= 0:
            raise ValueError(f"ppmm must be positive, got {self.ppmm}")
        if self.image_y_sign_x not in (1, -1) or self.image_y_sign_y not in (1, -1):
            raise ValueError("image y signs must be +1 or -1")

    @property
    def matrix(self) -> np.ndarray:  # type: ignore[override]
        m = np.zeros((3, 4))
        m[0, 0] = self.image_y_sign_x / self.ppmm
        m[1, 1] = self.image_y_sign_y / self.ppmm
        m[2, 2] = 1.0 / self.ppmm
        return m


def fit_camera_to_robot(camera_px: np.ndarray, robot_mm: np.ndarray) -> CameraToRobot:
    """Least-squares 3x4 affine map from camera points (N, 3; px) to robot points (N, 3; mm).

    Eq. 51-54 stack the 12 unknowns of B in a 3N x 12 system; it is block diagonal (one block
    per robot axis, each the N x 4 matrix [x_c y_c z_c 1]), so it is solved as one N x 4
    least-squares problem with three right-hand sides: the same solution.
    Needs at least 4 points that are not coplanar (DegenerateFit otherwise).
    """
    c = np.asarray(camera_px, dtype=float)
    r = np.asarray(robot_mm, dtype=float)
    if c.ndim != 2 or c.shape[1] != 3 or r.shape != c.shape:
        raise DegenerateFit(
            f"camera and robot points must both have shape (N, 3), got {c.shape} and {r.shape}"
        )
    n = c.shape[0]
    if n < 4:
        raise DegenerateFit(f"{n} point pairs given; the affine fit needs at least 4")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(r))):
        raise DegenerateFit("camera or robot points contain NaN or infinite values")
    centred = c - c.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] == 0.0 or sv[-1] < 1e-9 * sv[0]:
        raise DegenerateFit(
            "camera points are coplanar (or collinear): singular values of the centred points "
            f"{', '.join(f'{v:.3g}' for v in sv)}; move the tool along all three robot axes"
        )
    # centring and scaling the columns keeps the least-squares problem well conditioned
    scale = sv[0] / np.sqrt(n)
    X = np.hstack([centred / scale, np.ones((n, 1))])
    sol, *_ = np.linalg.lstsq(X, r, rcond=None)  # (4, 3)
    linear = (sol[:3] / scale).T
    offset = sol[3] - linear @ c.mean(axis=0)
    matrix = np.hstack([linear, offset[:, None]])
    residuals = r - (c @ linear.T + offset)
    dist = np.linalg.norm(residuals, axis=1)
    return CameraToRobot(matrix, residuals, float(np.sqrt(np.mean(dist**2))), float(dist.max()))


def axis_move_offsets(step_mm: float = 0.5, steps: int = 1) -> np.ndarray:
    """Robot displacements (mm) for gathering correspondences: the start point, then
    +-k step_mm along x, y and z for k = 1..steps; (1 + 6 steps, 3), non-coplanar."""
    if step_mm <= 0 or steps < 1:
        raise ValueError("step_mm must be positive and steps at least 1")
    out = [np.zeros(3)]
    for k in range(1, steps + 1):
        for axis in range(3):
            for sign in (1.0, -1.0):
                d = np.zeros(3)
                d[axis] = sign * k * step_mm
                out.append(d)
    return np.array(out)
