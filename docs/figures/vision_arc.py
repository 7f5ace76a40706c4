"""Draw docs/figures/vision-arc.png: the spherical arc between the tangent points.

Top row: three rendered tips (a pencil at tilt 30, a worn pencil, a ball on a thin stem) with
the searched outline (grey), the arc points the methods chose from (green), the arc ends (red:
tangent, orange: corner), the fitted circle (blue) and its centre. Bottom row: the signed
Menger curvature along the searched outline (step 25 points, Program 9) over 1/r (dashed), the
arc's extent shaded: the curvature jumps from 1/r to 0 at a tangent flank, to negative values
at a stem's concave corner, and a flat shows as a gap of zero curvature between two arcs.

Run: ``.venv/bin/python docs/figures/vision_arc.py`` (OpenCV only, no matplotlib).
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from pivotd.drivers.sim.render import ImagingConditions, ToolShape, render_pair  # noqa: E402
from pivotd.vision import VisionConfig  # noqa: E402
from pivotd.vision.methods import signed_menger_curvature  # noqa: E402
from pivotd.vision.projection import body_direction  # noqa: E402

locate_module = importlib.import_module("pivotd.vision.locate")

CASES = (("pencil 0.74 mm, 10 deg cone, tilt 30", ToolShape(0.74, "pencil"), 30.0),
         ("worn pencil (0.03 mm flat), tilt 20", ToolShape(0.6, "pencil", wear_flat_mm=0.03),
          20.0),
         ("0.5 mm ball on a 0.25 mm stem, tilt 40", ToolShape(0.5, "stylus"), 40.0))
W = 520  # px per panel


def panel(title: str, shape: ToolShape, tilt: float) -> tuple[np.ndarray, np.ndarray]:
    cfg = VisionConfig()
    rv = render_pair(shape, (0.0, 0.0, 0.0), 200.0, tilt, ImagingConditions(),
                     rng=np.random.default_rng(1))[0]
    bd = body_direction("x", 200.0, tilt)
    area = locate_module.find_tip_points(rv.image, bd, cfg)
    pts, index, arcs, ends, circle = locate_module.select_arc(area, bd, cfg)
    m = locate_module.locate(rv.image, "x", 200.0, tilt, cfg)
    outline = area.outline
    lo = outline.min(axis=0) - 20
    hi = outline.max(axis=0) + 20
    scale = W / float(max(hi - lo))
    crop = rv.image[int(lo[1]):int(hi[1]), int(lo[0]):int(hi[0])]
    img = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    canvas = np.full((W, W, 3), 255, np.uint8)
    canvas[:img.shape[0], :img.shape[1]] = img[:W, :W]

    def to_px(p: np.ndarray) -> np.ndarray:
        return np.rint((p - lo) * scale).astype(int)

    for q in to_px(outline):
        cv2.circle(canvas, tuple(int(v) for v in q), 1, (150, 150, 150), -1)
    for q in to_px(pts):
        cv2.circle(canvas, tuple(int(v) for v in q), 2, (0, 170, 0), -1)
    c = to_px(np.array([m.centre_px]))[0]
    cv2.circle(canvas, tuple(int(v) for v in c), int(round(m.radius_px * scale)), (220, 90, 0), 1,
               cv2.LINE_AA)
    cv2.drawMarker(canvas, tuple(int(v) for v in c), (220, 90, 0), cv2.MARKER_CROSS, 14, 2)
    full_index = np.flatnonzero(np.isin(np.arange(len(outline)), index))
    runs = np.split(full_index, np.flatnonzero(np.diff(full_index) > 40) + 1)
    for run, how in zip(runs, ends, strict=False):
        for i, kind in ((run[0], how[0]), (run[-1], how[1])):
            colour = (0, 0, 230) if kind == "tangent" else (0, 140, 255)
            cv2.drawMarker(canvas, tuple(int(v) for v in to_px(outline[i:i + 1])[0]), colour,
                           cv2.MARKER_TILTED_CROSS, 22, 3)
    err = np.hypot(*np.subtract(m.centre_px, rv.truth.centre_px))
    arcs_txt = ", ".join(f"{a:+.1f}..{b:+.1f}" for a, b in m.arcs_deg)
    for k, text in enumerate((title, f"arc(s) {arcs_txt} deg", f"centre error {err:.4f} px")):
        cv2.putText(canvas, text, (8, 20 + 20 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                    cv2.LINE_AA)
    # curvature along the outline
    kappa = signed_menger_curvature(outline, 25, area.inside) * m.radius_px  # in units of 1/r
    plot = np.full((260, W, 3), 255, np.uint8)
    n = len(outline)
    xs = np.linspace(10, W - 10, n).astype(int)

    def ky(v: float) -> int:
        return int(230 - (np.clip(v, -0.6, 1.4) + 0.6) / 2.0 * 200)

    for run in runs:
        cv2.rectangle(plot, (xs[run[0]], 30), (xs[run[-1]], 230), (215, 245, 215), -1)
    for level, style in ((1.0, (220, 90, 0)), (0.0, (0, 0, 0))):
        for x in range(10, W - 10, 8):
            cv2.line(plot, (x, ky(level)), (x + 4, ky(level)), style, 1)
    ok = np.isfinite(kappa)
    pts_plot = np.column_stack([xs[ok], [ky(v) for v in kappa[ok]]]).astype(np.int32)
    cv2.polylines(plot, [pts_plot], False, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(plot, "signed Menger curvature x r along the outline (1 dashed)", (8, 18),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(plot, "green: the sphere arc(s)", (8, 252), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (0, 120, 0), 1, cv2.LINE_AA)
    return canvas, plot


def main() -> int:
    cols = [np.vstack(panel(*case)) for case in CASES]
    sep = np.full((cols[0].shape[0], 6, 3), 255, np.uint8)
    out = np.hstack([cols[0], sep, cols[1], sep, cols[2]])
    path = Path(__file__).resolve().parent / "vision-arc.png"
    cv2.imwrite(str(path), out, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
