"""The path of a move, as the robot executes it, and the zone checks along it (pure).

A 5-axis move is a straight line in joint space from the current joints q0 to the target q1
(the controller synchronises the axes, docs/robot-register-map.md): q(s) = q0 + s (q1 - q0),
s in [0, 1]. Along it the tool's tip (the nominal TCP, flange frame mm) and the flange move on
curves in the base frame; :func:`sample_path` samples them so finely that no point of the
tool (tip, flange or anything between) moves more than ``max_step_mm`` between two samples.

Zones (base frame, mm): a keep-in (box or sphere) the tip must stay inside, and keep-out boxes
(cameras, backlight, fixtures) that neither the flange nor the tool's segment flange -> tip
may touch. Between two samples a point can stray at most half a sample step off the sampled
polyline, so the keep-in is shrunk and every keep-out grown by that much plus the configured
clearance: a path that passes here is clear at every instant, not only at the samples.

Every comparison is written so that NaN and +-inf fail it (``not (a <= b)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pivotd.joints import Joints
from pivotd.kinematics import IDEAL_GEOMETRY, RobotGeometry

#: the tip moves at most this far between two path samples (mm)
MAX_SAMPLE_STEP_MM = 0.5
#: most samples of one path (a 360 deg swing of a 500 mm tool at 0.5 mm: ~6300)
MAX_SAMPLES = 20000


@dataclass(frozen=True)
class PathSamples:
    """Samples of a joint-space line: ``s`` (N,), ``joints`` (N, 5), ``flange`` (N, 3),
    ``tip`` (N, 3), base frame mm; ``step_mm``: the largest distance any tool point moved
    between two samples (bound)."""

    s: np.ndarray
    joints: np.ndarray
    flange: np.ndarray
    tip: np.ndarray
    step_mm: float


def _rz(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1),
                     np.stack([z, z, o], -1)], -2)


def _ry(t: np.ndarray) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    z, o = np.zeros_like(t), np.ones_like(t)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1),
                     np.stack([-s, z, c], -1)], -2)


def forward_many(joints: np.ndarray, geometry: RobotGeometry = IDEAL_GEOMETRY
                 ) -> np.ndarray:
    """(N, 4, 4) flange poses for (N, 5) joints; the same chain as kinematics.forward."""
    q = np.asarray(joints, dtype=float).reshape(-1, 5)
    n = len(q)
    a = np.radians(q[:, 3] + geometry.azimuth_zero_deg)
    t = np.radians(q[:, 4] + geometry.tilt_zero_deg)
    T = np.zeros((n, 4, 4))
    T[:, 3, 3] = 1.0
    T[:, :3, :3] = _rz(a)
    Ry = np.zeros((n, 4, 4))
    Ry[:, 3, 3] = 1.0
    Ry[:, :3, :3] = _ry(t)
    T = geometry.after_linear.matrix() @ T @ geometry.after_azimuth.matrix() @ Ry \
        @ geometry.after_tilt.matrix()
    T[:, :3, 3] += q[:, :3] @ geometry.linear_matrix().T
    return T


def lever_bound_mm(tcp_mm: np.ndarray, geometry: RobotGeometry) -> float:
    """An upper bound of any tool point's distance from the rotation axes (mm): |tcp| plus
    every fixed offset's translation."""
    extra = sum(float(np.linalg.norm(o.translation_mm))
                for o in (geometry.after_linear, geometry.after_azimuth, geometry.after_tilt))
    return float(np.linalg.norm(tcp_mm)) + extra


def sample_path(start: Joints, end: Joints, tcp_mm: np.ndarray,
                geometry: RobotGeometry = IDEAL_GEOMETRY,
                max_step_mm: float = MAX_SAMPLE_STEP_MM) -> PathSamples:
    """Sample the joint-space line start -> end so that no tool point moves more than
    ``max_step_mm`` between samples (a bound from the joint deltas: |L dxyz| + lever x
    (|da| + |dt|) in rad). Raises ValueError for non-finite input or too long a path."""
    q0, q1 = start.as_array(), end.as_array()
    tcp = np.asarray(tcp_mm, dtype=float)
    if not (np.all(np.isfinite(q0)) and np.all(np.isfinite(q1)) and np.all(np.isfinite(tcp))):
        raise ValueError("path with a non-finite joint or TCP value")
    dq = q1 - q0
    linear = float(np.linalg.norm(geometry.linear_matrix() @ dq[:3]))
    angular = math.radians(abs(dq[3]) + abs(dq[4]))
    travel = linear + lever_bound_mm(tcp, geometry) * angular
    n = int(math.ceil(travel / max_step_mm)) + 1
    if not n <= MAX_SAMPLES:
        raise ValueError(f"path too long to check: {travel:.1f} mm of tool travel")
    s = np.linspace(0.0, 1.0, max(n, 2))
    q = q0[None, :] + s[:, None] * dq[None, :]
    T = forward_many(q, geometry)
    flange = T[:, :3, 3]
    tip = np.einsum("nij,j->ni", T[:, :3, :3], tcp) + flange
    step = travel / (len(s) - 1)
    return PathSamples(s, q, flange, tip, step)


# --- zones --------------------------------------------------------------------------------
def points_in_box(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N,) True where a point lies inside the closed box [lo, hi] (NaN: not inside)."""
    return np.all((points >= lo) & (points <= hi), axis=-1)


def points_outside_keep_in_box(points: np.ndarray, lo: np.ndarray, hi: np.ndarray
                               ) -> np.ndarray:
    """(N,) True where a point is NOT inside [lo, hi]; NaN counts as outside."""
    return ~np.all((points >= lo) & (points <= hi), axis=-1)


def distance_outside_box(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N,) how far each point is outside [lo, hi] (0 inside; NaN: +inf), mm."""
    gap = np.maximum(np.maximum(lo - points, points - hi), 0.0)
    d = np.linalg.norm(gap, axis=-1)
    return np.where(np.isfinite(d), d, np.inf)


def distance_outside_sphere(points: np.ndarray, centre: np.ndarray, radius: float
                            ) -> np.ndarray:
    """(N,) how far each point is outside the ball (0 inside; NaN: +inf), mm."""
    d = np.maximum(np.linalg.norm(points - centre, axis=-1) - radius, 0.0)
    return np.where(np.isfinite(d), d, np.inf)


def points_outside_sphere(points: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """(N,) True where a point is not within ``radius`` of ``centre``; NaN counts outside."""
    d = np.linalg.norm(points - centre, axis=-1)
    return ~(d <= radius)


def segments_hit_box(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray
                     ) -> np.ndarray:
    """(N,) True where the segment a[i] -> b[i] touches the closed box [lo, hi] (slab
    method); a NaN anywhere counts as a hit (it cannot be shown clear)."""
    d = b - a
    t0 = np.zeros(len(a))
    t1 = np.ones(len(a))
    bad = ~(np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            dk = d[:, k]
            par = np.abs(dk) < 1e-12
            # parallel to the slab: inside it or never
            outside = par & ((a[:, k] < lo[k]) | (a[:, k] > hi[k]))
            t1 = np.where(outside, -1.0, t1)
            ta = (lo[k] - a[:, k]) / dk
            tb = (hi[k] - a[:, k]) / dk
            tmin = np.where(par, -np.inf, np.minimum(ta, tb))
            tmax = np.where(par, np.inf, np.maximum(ta, tb))
            t0 = np.maximum(t0, tmin)
            t1 = np.minimum(t1, tmax)
    return bad | (t0 <= t1)


def first_true(mask: np.ndarray) -> int | None:
    """Index of the first True in ``mask`` or None."""
    idx = np.flatnonzero(mask)
    return int(idx[0]) if len(idx) else None
