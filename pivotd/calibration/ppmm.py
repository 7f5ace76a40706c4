"""PPMM calibration (thesis §6.3, Eq. 94): each camera's px per mm, measured, not assumed.

The thesis measures the PPMM from one image of a tool of known width (Eq. 94: width px /
width mm). pivotd measures it from the camera-to-robot job's grid of robot moves, which it
makes anyway: each camera sees the pivot's displacement d (robot mm, from the reported joints)
as an image shift s (px). A telecentric camera maps d to s linearly, s = P R d + b, with R the
2 x 3 matrix of the camera's (orthonormal) image axes in the base frame and P the PPMM, so the
least-squares 2 x 3 map A of s over d has both singular values equal to P: the PPMM is their
mean, and their ratio tells whether the pixels are square (or the robot's axes scaled). A
robot's linear axes are good to a few um over a 1 mm grid (0.3 %, ten times better than a tip
radius known to 2.5 um on 0.5 mm), and the grid needs no extra tool or image.

The width method of Eq. 94 is kept as a cross-check: with the tool table's tip radius, each
reference view's fitted radius gives ``ppmm_from_width(2 r_px, 2 r_mm)``; it is reported
beside the measured value, never used in its place (a nominal radius is not a gauge).

Pure functions, no I/O. Image px, robot base frame mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pivotd.calibration.camera_transform import ppmm_from_width
from pivotd.errors import DegenerateFit


@dataclass(frozen=True)
class CameraPpmm:
    """One camera's measured scale: ``ppmm`` (px/mm, the mean of the two singular values of
    the image-shift-over-robot-move map), ``anisotropy`` (ratio of the singular values minus
    1: 0 for square pixels), ``rms_px`` (RMS residual of the linear fit, px) and
    ``width_ppmm`` (Eq. 94 cross-check from the tip width, px/mm, or None)."""

    ppmm: float
    anisotropy: float
    rms_px: float
    width_ppmm: float | None = None

    def as_dict(self) -> dict:
        return {"ppmm": round(self.ppmm, 6), "anisotropy": round(self.anisotropy, 8),
                "rms_px": round(self.rms_px, 6),
                "width_ppmm": None if self.width_ppmm is None else round(self.width_ppmm, 6)}


@dataclass(frozen=True)
class PpmmCalibration:
    """Both cameras' PPMM (x camera, y camera) and ``y_scale`` = ppmm_x / ppmm_y (the factor
    that expresses y-image px in x-image px, see camera_transform.camera_points)."""

    x: CameraPpmm
    y: CameraPpmm

    @property
    def ppmm(self) -> tuple[float, float]:
        return (self.x.ppmm, self.y.ppmm)

    @property
    def y_scale(self) -> float:
        return self.x.ppmm / self.y.ppmm

    def as_dict(self) -> dict:
        return {"x": self.x.as_dict(), "y": self.y.as_dict(), "y_scale": round(self.y_scale, 9)}


def camera_ppmm(shifts_px: np.ndarray, robot_mm: np.ndarray,
                width_ppmm: float | None = None) -> CameraPpmm:
    """PPMM of one camera from its image shifts (N x 2 px) of robot displacements (N x 3 mm).

    Sign conventions do not matter (a reversed axis or reference - current shifts change the
    map's orientation, not its singular values). Needs at least 4 displacements spanning the
    camera's two image axes (DegenerateFit otherwise).
    """
    s = np.asarray(shifts_px, dtype=float)
    d = np.asarray(robot_mm, dtype=float)
    if s.ndim != 2 or s.shape[1] != 2 or d.shape != (len(s), 3):
        raise DegenerateFit(f"PPMM needs N x 2 shifts and N x 3 moves, got {s.shape}, {d.shape}")
    if len(s) < 4 or not (np.all(np.isfinite(s)) and np.all(np.isfinite(d))):
        raise DegenerateFit(f"PPMM needs at least 4 finite moves, got {len(s)}")
    design = np.column_stack([d, np.ones(len(d))])
    coef, *_ = np.linalg.lstsq(design, s, rcond=None)
    a = coef[:3].T  # 2 x 3: px per mm
    sv = np.linalg.svd(a, compute_uv=False)
    if sv[1] <= 1e-9 * max(sv[0], 1e-300):
        raise DegenerateFit("PPMM: the moves do not span the camera's two image axes")
    res = s - design @ coef
    return CameraPpmm(float(sv.mean()), float(sv[0] / sv[1] - 1.0),
                      float(np.sqrt((res ** 2).sum(axis=1).mean())), width_ppmm)


def ppmm_from_moves(x_shifts_px: np.ndarray, y_shifts_px: np.ndarray, robot_mm: np.ndarray,
                    tip_radius_mm: float | None = None,
                    reference_radius_px: tuple[float, float] | None = None
                    ) -> PpmmCalibration:
    """Both cameras' PPMM from the grid's shifts (x image, y image; N x 2 px each) and the
    robot displacements (N x 3 mm); with the tool table's tip radius (mm) and the reference
    views' fitted radii (px) the Eq. 94 width cross-check is filled in."""
    widths: list[float | None] = [None, None]
    if tip_radius_mm is not None and reference_radius_px is not None:
        widths = [ppmm_from_width(2.0 * r, 2.0 * tip_radius_mm) for r in reference_radius_px]
    return PpmmCalibration(camera_ppmm(x_shifts_px, robot_mm, widths[0]),
                           camera_ppmm(y_shifts_px, robot_mm, widths[1]))


def measure_grid_ppmm(points: list[dict], robot_mm: list[np.ndarray],
                      tip_radius_mm: float | None, reference_circles
                      ) -> tuple[PpmmCalibration, list[np.ndarray]]:
    """The camera-to-robot job's PPMM step: the PPMM from the grid points' image shifts
    (``points[i]["shift_px"]`` = (x-image shift, y-image shift), px; the key is removed from
    each point record and ``camera_px`` rewritten) and robot displacements (mm), and the
    camera points (px) rebuilt with the measured y_scale, z averaged over both images.
    ``reference_circles``: the reference pair's circles (x, y; with ``radius_px``) for the
    Eq. 94 cross-check with the tool table's ``tip_radius_mm`` (None: no cross-check)."""
    from pivotd.calibration.camera_transform import camera_points

    shifts = [p.pop("shift_px") for p in points]
    xs = np.array([s[0] for s in shifts], dtype=float)
    ys = np.array([s[1] for s in shifts], dtype=float)
    radii = None
    if reference_circles is not None:
        r = [getattr(c, "radius_px", None) for c in reference_circles]
        radii = None if any(v is None or not np.isfinite(v) for v in r) else (r[0], r[1])
    cal = ppmm_from_moves(xs, ys, np.asarray(robot_mm, dtype=float), tip_radius_mm, radii)
    cam = [camera_points(x, y, 0.5, cal.y_scale) for x, y in zip(xs, ys, strict=True)]
    for p, c in zip(points, cam, strict=True):
        p["camera_px"] = [round(float(v), 4) for v in c]
    return cal, cam


def measured_cell(cell, transform):
    """The jobs' CellSetup with the stored measured PPMM (``transform.ppmm``, ``y_scale``)
    instead of the configured nominal one; the cell unchanged without a measurement."""
    import dataclasses

    from pivotd.calibration.camera_transform import NominalCameraMapping

    ppmm = getattr(transform, "ppmm", None)
    if ppmm is None:
        return cell
    nominal = cell.mapping
    mapping = NominalCameraMapping(float(ppmm[0]), nominal.image_y_sign_x,
                                   nominal.image_y_sign_y)
    y_scale = getattr(transform, "y_scale", None) or float(ppmm[0]) / float(ppmm[1])
    return dataclasses.replace(cell, mapping=mapping, y_scale=float(y_scale))


def vision_with_tip_prior(vision, tip_radius_mm: float | None, ppmm: float):
    """The VisionConfig with ``tip_radius_px`` = the tool table's tip radius (mm) times the
    PPMM (px/mm) when the config leaves it unset (the arc search's radius prior)."""
    import dataclasses

    if vision is None or tip_radius_mm is None or getattr(vision, "tip_radius_px", 0) is not None:
        return vision
    return dataclasses.replace(vision, tip_radius_px=float(tip_radius_mm) * float(ppmm))
