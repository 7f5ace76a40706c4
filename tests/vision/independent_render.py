"""An image renderer written independently of pivotd.drivers.sim.render, for the tests.

It shares no code and no geometry model with the project's renderer: the tool is a surface of
revolution given by its radius profile R(s) (mm) along the axis, seen side-on (tilt 0: the
axis lies in the image plane, so the silhouette is exactly the profile), and every pixel that
the silhouette's boundary may cross is rasterised by brute-force supersampling (``ss`` x ``ss``
point samples of the inside test), the rest by one inside test at the pixel centre. Then a
Gaussian PSF, a linear illumination gradient, Gaussian noise and rounding to uint8.

Pencil profile: a sphere of radius r blending tangentially into a cone of half angle
a (the tangent point is at s_t = -r sin a, radius r cos a; s is measured from the ball centre
towards the body), the cone continuing until ``body_radius_mm``, then a cylinder.
"""

from __future__ import annotations

import math

import cv2
import numpy as np


def pencil_profile(r_mm: float, half_angle_deg: float, body_radius_mm: float):
    """R(s) in mm for s (mm, from the ball centre towards the body); NaN ahead of the ball."""
    a = math.radians(half_angle_deg)
    s_t = -r_mm * math.sin(a)
    r_t = r_mm * math.cos(a)

    def radius(s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        sphere = np.sqrt(np.clip(r_mm * r_mm - s * s, 0.0, None))
        cone = np.minimum(r_t + (s - s_t) * math.tan(a), body_radius_mm)
        out = np.where(s < s_t, sphere, cone)
        return np.where(s < -r_mm, -1.0, out)  # -1: nothing there

    return radius


def render_side_on(profile, centre_px: tuple[float, float], ppmm: float = 359.774,
                   size: tuple[int, int] = (1600, 1200), ss: int = 12,
                   blur_sigma_px: float = 1.3, background: float = 220.0, tool: float = 25.0,
                   gradient: float = 0.08, noise_grey: float = 1.5, seed: int = 0
                   ) -> np.ndarray:
    """uint8 H x W image of the tool lying along image +x (tip left, body to the right edge),
    ball centre at ``centre_px`` (image px, origin at the centre of the top-left pixel)."""
    w, h = size
    cx, cy = centre_px

    def inside(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        s = (x - cx) / ppmm
        t = np.abs(y - cy) / ppmm
        return t <= profile(s)

    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    # a boundary pixel: any of the 4 corners or the centre disagrees (the profile varies slowly
    # at the pixel scale; a 1-pixel dilation catches the rest)
    corners = [inside(xx + dx, yy + dy) for dx in (-0.5, 0.5) for dy in (-0.5, 0.5)]
    centre = inside(xx, yy)
    mixed = np.zeros((h, w), bool)
    for c in corners:
        mixed |= c != centre
    mixed = cv2.dilate(mixed.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    cover = centre.astype(np.float64)
    py, px = np.nonzero(mixed)
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    ox, oy = np.meshgrid(offs, offs)
    sx = px[:, None] + ox.ravel()[None, :]
    sy = py[:, None] + oy.ravel()[None, :]
    cover[py, px] = inside(sx, sy).mean(axis=1)
    img = background - (background - tool) * cover
    img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
    img *= 1.0 - gradient * (xx / w)  # illumination falls off to the right
    rng = np.random.default_rng(seed)
    img += noise_grey * rng.standard_normal(img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
