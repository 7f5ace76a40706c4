"""Kinematics of the 5-axis test-cell robot (thesis Eq. 85-86, Program 6).

Axes: x, y, z prismatic (mm), azimuth a about base z (deg), tilt t away from base z (deg).
The chain, base -> flange, is a product of fixed offsets and joint transforms (Eq. 86)::

    T = Trans(L @ (x, y, z)) @ O_linear @ Rz(a + a0) @ O_azimuth @ Ry(t + t0) @ O_tilt

where L (3x3) holds the directions (and scales) of the linear axes in the base frame, O_* are
fixed rigid offsets and a0, t0 are joint zero offsets. The ideal robot has L = I, every
O_* = I, a0 = t0 = 0, so the flange origin is (x, y, z) and the flange rotation is
R = Rz(a) @ Ry(t); hence R @ (0, 0, 1) = tool_axis(a, t).

Every pose here is a 4x4 homogeneous matrix mapping flange coordinates to base coordinates
(mm). The TCP (tool centre point, the pivot) is a point in flange coordinates (mm).
Pure functions only: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pivotd.errors import RobotLimitError
from pivotd.joints import AXIS_NAMES, AXIS_UNITS, Joints


def tool_axis(azimuth_deg: float, tilt_deg: float) -> np.ndarray:
    """Unit tool axis (from tip to flange) in base coordinates: (sin t cos a, sin t sin a, cos t).

    Thesis Program 6 (lines 2-8) with tool length 1.
    """
    a = np.radians(azimuth_deg)
    t = np.radians(tilt_deg)
    return np.array([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])


def rot_x(angle_deg: float) -> np.ndarray:
    """3x3 rotation about x by angle_deg (right hand)."""
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_deg: float) -> np.ndarray:
    """3x3 rotation about y by angle_deg (right hand); tilts +z towards +x."""
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_deg: float) -> np.ndarray:
    """3x3 rotation about z by angle_deg (right hand)."""
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def homogeneous(rotation: np.ndarray, translation_mm: np.ndarray) -> np.ndarray:
    """4x4 homogeneous matrix from a 3x3 rotation and a translation (mm)."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation_mm
    return T


def flange_rotation(azimuth_deg: float, tilt_deg: float) -> np.ndarray:
    """Flange rotation of the ideal robot, Rz(azimuth) @ Ry(tilt) (3x3)."""
    return rot_z(azimuth_deg) @ rot_y(tilt_deg)


@dataclass(frozen=True)
class FixedOffset:
    """A fixed rigid link offset: translation (mm) then rotation Rz(rz) @ Ry(ry) @ Rx(rx) (deg).

    Matrix: Trans(translation_mm) @ Rot. The identity by default.
    """

    translation_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # (rx, ry, rz)

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix of this offset."""
        rx, ry, rz = self.rotation_deg
        return homogeneous(rot_z(rz) @ rot_y(ry) @ rot_x(rx), np.asarray(self.translation_mm))

    @property
    def is_identity(self) -> bool:
        return not any(self.translation_mm) and not any(self.rotation_deg)


_IDENTITY3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


@dataclass(frozen=True)
class RobotGeometry:
    """The kinematic chain of the 5-axis robot (see the module docstring).

    linear_axes: 3x3, column k is the base-frame displacement (mm) of a 1 mm move of linear
        axis k (x, y, z); models misaligned or mis-scaled axes. Identity for the ideal robot.
    after_linear, after_azimuth, after_tilt: fixed offsets after the linear stage, after the
        azimuth joint and after the tilt joint (the last ends at the flange).
    azimuth_zero_deg, tilt_zero_deg: joint zero offsets added to the commanded angles.
    """

    linear_axes: tuple[tuple[float, float, float], ...] = _IDENTITY3
    after_linear: FixedOffset = field(default_factory=FixedOffset)
    after_azimuth: FixedOffset = field(default_factory=FixedOffset)
    after_tilt: FixedOffset = field(default_factory=FixedOffset)
    azimuth_zero_deg: float = 0.0
    tilt_zero_deg: float = 0.0

    def linear_matrix(self) -> np.ndarray:
        """linear_axes as a 3x3 array."""
        return np.asarray(self.linear_axes, dtype=float)

    def orientation_part(self, azimuth_deg: float, tilt_deg: float) -> np.ndarray:
        """4x4: O_linear @ Rz(a + a0) @ O_azimuth @ Ry(t + t0) @ O_tilt (the chain after x,y,z)."""
        Rz = homogeneous(rot_z(azimuth_deg + self.azimuth_zero_deg), np.zeros(3))
        Ry = homogeneous(rot_y(tilt_deg + self.tilt_zero_deg), np.zeros(3))
        return (
            self.after_linear.matrix() @ Rz @ self.after_azimuth.matrix() @ Ry
            @ self.after_tilt.matrix()
        )


IDEAL_GEOMETRY = RobotGeometry()


def _number(value: float) -> str:
    """A joint value for a message: four decimals, or %g when that would print hundreds of
    digits (a target of 1e308 mm is refused in one readable line)."""
    return f"{value:.4f}" if abs(value) < 1e9 else f"{value:g}"


@dataclass(frozen=True)
class RobotLimits:
    """Joint limits (inclusive). Defaults: x, y, z within +-200 mm of the home position,
    azimuth -360..360 deg (one turn either way; a cable-wound axis), tilt -1..61 deg (the
    thesis' robot, Section 6.2). The imaging limit (tilt <= 50 deg) is a separate, tighter
    safety limit applied by the procedure, not a joint limit.
    """

    # In a config file both bounds must name all five axes: a forgotten axis must not become 0.
    lower: Joints = field(
        default=Joints(-200.0, -200.0, -200.0, -360.0, -1.0),
        metadata={"require_all_keys": True},
    )
    upper: Joints = field(
        default=Joints(200.0, 200.0, 200.0, 360.0, 61.0), metadata={"require_all_keys": True}
    )

    def __post_init__(self) -> None:
        lo, hi = self.lower.as_array(), self.upper.as_array()
        for name, a, b in zip(AXIS_NAMES, lo, hi, strict=True):
            if not (np.isfinite(a) and np.isfinite(b)):
                raise ValueError(f"lower.{name}, upper.{name}: {a:g}, {b:g}: limits must be "
                                 "finite numbers")
            if a > b:
                raise ValueError(f"lower.{name}: {a:g} is above upper.{name} {b:g} (the joint "
                                 f"limits of {name} are inverted: lower must be <= upper)")

    def violations(self, joints: Joints) -> list[str]:
        """One message per axis outside its limits (empty if inside)."""
        out: list[str] = []
        lo, hi, v = self.lower.as_array(), self.upper.as_array(), joints.as_array()
        for name, unit, value, a, b in zip(AXIS_NAMES, AXIS_UNITS, v, lo, hi, strict=True):
            if not np.isfinite(value):
                out.append(f"{name} {value} {unit} is not a finite number")
            elif value < a:
                out.append(f"{name} {_number(value)} {unit} is below the lower limit "
                           f"{_number(a)} {unit}")
            elif value > b:
                out.append(f"{name} {_number(value)} {unit} is above the upper limit "
                           f"{_number(b)} {unit}")
        return out

    def contains(self, joints: Joints) -> bool:
        """True if every axis is within its limits."""
        return not self.violations(joints)

    def check(self, joints: Joints) -> None:
        """Raise RobotLimitError naming the axis, the value and the limit if outside."""
        problems = self.violations(joints)
        if problems:
            raise RobotLimitError("joint limit: " + "; ".join(problems))


DEFAULT_LIMITS = RobotLimits()


def forward(joints: Joints, geometry: RobotGeometry = IDEAL_GEOMETRY) -> np.ndarray:
    """Flange pose for a joint position: 4x4 mapping flange coordinates to base (mm)."""
    T = geometry.orientation_part(joints.azimuth, joints.tilt)
    T[:3, 3] += geometry.linear_matrix() @ np.array([joints.x, joints.y, joints.z])
    return T


def pivot_position(
    joints: Joints, tcp_mm: np.ndarray | tuple[float, float, float],
    geometry: RobotGeometry = IDEAL_GEOMETRY,
) -> np.ndarray:
    """Base-frame position (mm, shape (3,)) of the TCP tcp_mm (flange frame, mm) at joints."""
    T = forward(joints, geometry)
    return T[:3, :3] @ np.asarray(tcp_mm, dtype=float) + T[:3, 3]


def reorient_about_point(
    tcp_mm: np.ndarray | tuple[float, float, float],
    point_mm: np.ndarray | tuple[float, float, float],
    azimuth_deg: float,
    tilt_deg: float,
    geometry: RobotGeometry = IDEAL_GEOMETRY,
    limits: RobotLimits | None = None,
) -> Joints:
    """Joints that put the TCP tcp_mm (flange frame) at point_mm (base frame) with the given
    azimuth and tilt (deg).

    Exact for any geometry: the linear axes come first in the chain, so
    L @ (x, y, z) = point - M(a, t) applied to tcp, with M the chain after the linear stage.
    With limits, raises RobotLimitError (naming axis, value, limit) if the result is outside.
    """
    M = geometry.orientation_part(azimuth_deg, tilt_deg)
    tcp = np.asarray(tcp_mm, dtype=float)
    target = np.asarray(point_mm, dtype=float) - (M[:3, :3] @ tcp + M[:3, 3])
    xyz = np.linalg.solve(geometry.linear_matrix(), target)
    joints = Joints(float(xyz[0]), float(xyz[1]), float(xyz[2]), float(azimuth_deg),
                    float(tilt_deg))
    if limits is not None:
        limits.check(joints)
    return joints


def joints_from_pose(pose: np.ndarray, geometry: RobotGeometry = IDEAL_GEOMETRY) -> Joints:
    """Inverse of forward() for the ideal orientation chain (any linear_axes / zero offsets
    with identity fixed offsets): azimuth and tilt from the flange's z axis, x, y, z from the
    translation. Raises ValueError for other geometries or an unreachable rotation (a
    rotation that is not Rz(a) Ry(t)). Tilt is returned in [0, 180); at tilt 0 the azimuth
    is read from the flange x axis.
    """
    if not (geometry.after_linear.is_identity and geometry.after_azimuth.is_identity
            and geometry.after_tilt.is_identity):
        raise ValueError("joints_from_pose supports only geometries without fixed offsets")
    pose = np.asarray(pose, dtype=float)
    R = pose[:3, :3]
    zaxis = R[:, 2]
    t = np.degrees(np.arctan2(np.hypot(zaxis[0], zaxis[1]), zaxis[2]))
    if np.hypot(zaxis[0], zaxis[1]) < 1e-12:
        a = np.degrees(np.arctan2(R[1, 0], R[0, 0]))
    else:
        a = np.degrees(np.arctan2(zaxis[1], zaxis[0]))
    a_cmd = a - geometry.azimuth_zero_deg
    t_cmd = t - geometry.tilt_zero_deg
    R_back = geometry.orientation_part(a_cmd, t_cmd)[:3, :3]
    if not np.allclose(R_back, R, atol=1e-9):
        raise ValueError("pose rotation is not reachable by the 5-axis robot (it has roll)")
    xyz = np.linalg.solve(geometry.linear_matrix(), pose[:3, 3])
    return Joints(float(xyz[0]), float(xyz[1]), float(xyz[2]), float(a_cmd), float(t_cmd))
