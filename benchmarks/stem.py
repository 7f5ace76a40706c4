"""Benchmark: the motion check's stem direction (pivotd/procedure/stem.py) on rendered frames.

The motion check refuses a frame whose tool stem does not point where the commanded orientation
puts it (error 305, `calibration.motion_check.stem_tolerance_deg`); a direction measured
wrongly refuses fresh frames. Grid: every tool of config/scenes/tip-shapes.yaml and the default
stylus, three frame sizes (2448 x 2048 as the scenes, 2448 x 1024 short, 1024 x 1024 small),
the pivot at the reference point and off it (by a quarter of the shorter field of view, in each
image direction; less if the tip ball would leave the frame), ``--orientations`` orientations,
both views; frames rendered with the scenes' noise and blur. Per frame size and offset: the
largest and 95th-percentile |error| (deg) against the predicted direction, and how many frames
the motion check would refuse at its default tolerance (10 deg; 20 deg for a coarse direction,
where the frame clips the edges near the tip). A fourth position puts the tip ball just
inside the frame's edge in image y (the vision still measures such frames).

Methods compared in the same run: ``pca`` (the silhouette's principal axis: the baseline),
``entry`` (the tip -> entry direction alone: measure_stem's first step), ``measure_stem``
(what the motion check uses: entry refined to the edges' midline) and ``measure_stem, tip
window`` (the same on the tip window a camera delivers with ``tip_window.on_camera``: the
window around the tip the vision locates, 30 px of prediction uncertainty; the whole frame
where the window would be too large to ask for, no judgement where the vision refuses the
frame).

Run: .venv/bin/python benchmarks/stem.py [--orientations 12] [--sizes 2448x2048,2448x1024,
     1024x1024] [--tools all]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pivotd.drivers.sim.scene import load_scene  # noqa: E402
from pivotd.drivers.sim.world import SimCell  # noqa: E402
from pivotd.errors import PivotdError  # noqa: E402
from pivotd.kinematics import reorient_about_point  # noqa: E402
from pivotd.procedure import stem  # noqa: E402
from pivotd.procedure.config import TipWindowSettings  # noqa: E402
from pivotd.procedure.motion_check import COARSE_STEM_TOLERANCE_FACTOR as COARSE  # noqa: E402
from pivotd.vision import VisionConfig, locate  # noqa: E402
from pivotd.vision.window import TipPrediction, tip_window  # noqa: E402

SCENES = REPO / "config" / "scenes"
TOLERANCE_DEG = 10.0


def orientations(n: int) -> list[tuple[float, float]]:
    """``n`` (azimuth, tilt) pairs: azimuths spread over the circle, tilts 0-45 deg."""
    out = [(0.0, 0.0)]
    for k in range(1, n):
        out.append((-180.0 + 360.0 * ((k * 0.618034) % 1.0), 5.0 + 40.0 * ((k * 0.41421) % 1.0)))
    return out


def with_refinement(refine):
    """measure_stem's direction (deg) with ``refine`` in place of its refinement."""
    def direction(image: np.ndarray) -> float | None:
        saved = stem._refine
        stem._refine = lambda *args: (refine(*args), True)
        try:
            m = stem.measure_stem(image)
        finally:
            stem._refine = saved
        return None if m is None else (m.angle_deg, True)
    return direction


def measured_direction(image: np.ndarray) -> tuple[float, bool] | None:
    """measure_stem's direction and whether it is refined (else judged at twice the
    tolerance, pivotd.procedure.motion_check.COARSE_STEM_TOLERANCE_FACTOR)."""
    m = stem.measure_stem(image)
    return None if m is None else (m.angle_deg, m.refined)


def windowed_direction(image: np.ndarray, view: str, azimuth_deg: float, tilt_deg: float
                       ) -> tuple[float, bool] | None:
    """measure_stem in the tip window a camera would deliver (``tip_window.on_camera``): the
    window around the located tip (a prediction good to 30 px, as benchmarks/vision.py's),
    reaching ``camera_stem_radii`` tip radii farther along the stem, as the jobs plan it."""
    try:
        circle = locate(image, view, azimuth_deg, tilt_deg, VISION)
    except PivotdError:
        return None  # no tip to put a window around (the vision refuses the frame)
    window = tip_window(TipPrediction(circle.centre_px, circle.radius_px, 30.0), view,
                        azimuth_deg, tilt_deg, image.shape, VISION,
                        stem_px=TipWindowSettings().camera_stem_radii * circle.radius_px)
    if window is None:  # larger than the camera would be asked for: the whole frame
        return measured_direction(image)
    return measured_direction(np.ascontiguousarray(window.crop(image)))


METHODS = {"pca": with_refinement(lambda inside, pts, axis, entry: axis),
           "entry": with_refinement(lambda inside, pts, axis, entry:
                                    stem._entry_axis(pts, axis, entry)),
           "measure_stem": measured_direction,
           # the same on the tip window (the vision's located tip, the window it plans)
           "measure_stem, tip window": windowed_direction}
POSED = {"measure_stem, tip window"}  # methods that need the view and the orientation
VISION = VisionConfig()


def tools(which: str) -> dict[str, object]:
    """name -> Scene with that tool mounted."""
    library = load_scene(SCENES / "tip-shapes.yaml")
    out: dict[str, object] = {"stylus (default)": load_scene(SCENES / "default.yaml")}
    for name in library.tools:
        out[name] = dataclasses.replace(library, tool=library.tools[name], mounted=name)
    if which != "all":
        keep = set(which.split(","))
        out = {k: v for k, v in out.items() if k.split(" ")[0] in keep}
    return out


def with_size(scene, width: int, height: int):
    cams = scene.cameras
    return dataclasses.replace(scene, cameras=dataclasses.replace(
        cams, x=dataclasses.replace(cams.x, width_px=width, height_px=height),
        y=dataclasses.replace(cams.y, width_px=width, height_px=height)))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--orientations", type=int, default=12)
    parser.add_argument("--sizes", default="2448x2048,2448x1024,1024x1024")
    parser.add_argument("--tools", default="all", help="all, or names (comma-separated)")
    args = parser.parse_args()
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    poses = orientations(args.orientations)
    errors: dict[tuple[str, str, str], list[float]] = defaultdict(list)
    worst: dict[tuple[str, str, str], tuple[float, str]] = {}
    missing: dict[tuple[str, str], int] = defaultdict(int)
    refused: dict[tuple[str, str, str], int] = defaultdict(int)
    coarse: dict[tuple[str, str, str], int] = defaultdict(int)
    seconds: dict[str, float] = defaultdict(float)
    frames = 0
    skipped: list[str] = []
    for tool_name, base in tools(args.tools).items():
        for width, height in sizes:
            scene = with_size(base, width, height)
            cell = SimCell(scene)
            tcp = cell.true_tcp_mm
            ppmm = scene.cameras.x.ppmm
            # a quarter of the shorter field of view off centre, the tip ball kept whole
            # (a ball the frame clips is refused by the vision, 401, before any stem check)
            half = min(width, height) / ppmm / 2  # mm
            if 1.2 * scene.tool.tip_radius_mm > half:  # the frame cannot hold the ball
                skipped.append(f"{tool_name} on {width}x{height}")
                continue
            quarter = max(0.0, min(half / 2, half - 1.5 * scene.tool.tip_radius_mm))
            # image x follows robot z, image y robot x (x camera) / y (y camera)
            edge = max(0.0, half - 1.02 * scene.tool.tip_radius_mm)
            offsets = {"centred": (0.0, 0.0, 0.0), "off in image y": (quarter, quarter, 0.0),
                       "off in image x": (0.0, 0.0, -quarter),
                       "at the edge": (edge, edge, 0.0)}
            size = f"{width}x{height}"
            for offset_name, offset in offsets.items():
                for az, tilt in poses:
                    joints = reorient_about_point(tcp, np.asarray(offset), az, tilt,
                                                  cell.geometry)
                    for view in "xy":
                        image = cell.render_view(view, joints).image
                        frames += 1
                        predicted = stem.predicted_stem_deg(view, az, tilt)
                        for method, fn in METHODS.items():
                            started = time.perf_counter()
                            angle = fn(image, view, az, tilt) if method in POSED else fn(image)
                            seconds[method] += time.perf_counter() - started
                            key = (method, size, offset_name)
                            if angle is None:
                                missing[(method, size)] += 1
                                continue
                            angle, refined = angle
                            e = abs(stem.angle_difference_deg(angle, predicted))
                            errors[key].append(e)
                            limit = TOLERANCE_DEG * (1.0 if refined else COARSE)
                            refused[key] += int(e > limit)
                            coarse[key] += int(not refined)
                            if e > worst.get(key, (-1.0, ""))[0]:
                                worst[key] = (e, f"{tool_name} az {az:.0f} tilt {tilt:.0f} "
                                              f"view {view}")
    print(f"Stem direction on rendered frames: {frames} frames ({len(poses)} orientations x "
          f"2 views x 4 pivot positions x {len(sizes)} frame sizes x tools); |error| deg "
          f"against the commanded orientation's prediction; refused = above "
          f"{TOLERANCE_DEG:g} deg")
    if skipped:
        print(f" skipped (tip ball wider than the frame: the vision refuses it, 401): "
              f"{', '.join(skipped)}")
    for method in METHODS:
        print(f" {method} ({1000 * seconds[method] / max(frames, 1):.1f} ms per frame):")
        for width, height in sizes:
            size = f"{width}x{height}"
            for offset_name in ("centred", "off in image y", "off in image x", "at the edge"):
                e = np.asarray(errors[(method, size, offset_name)])
                if e.size == 0:
                    continue
                key = (method, size, offset_name)
                w = worst[key]
                print(f"  {size:>9} {offset_name:<15} max {e.max():6.2f}  p95 "
                      f"{np.percentile(e, 95):6.2f}  median {np.median(e):5.2f}  refused "
                      f"{refused[key]:3d}/{e.size}"
                      + (f"  coarse {coarse[key]}" if coarse[key] else "")
                      + f"  worst: {w[1]}")
            if missing[(method, size)]:
                print(f"  {size:>9} not judged (no stem, or the silhouette meets the frame's "
                      f"edge twice) in {missing[(method, size)]} frames")
    all_current = np.concatenate([np.asarray(v) for k, v in errors.items()
                                  if k[0] == "measure_stem"])
    in_windows = np.concatenate([np.asarray(v) for k, v in errors.items()
                                 if k[0] == "measure_stem, tip window"])
    print(f" ratio |error| in the tip window / on the whole frame (same frames): max "
          f"{in_windows.max() / all_current.max():.3f}, p95 "
          f"{np.percentile(in_windows, 95) / np.percentile(all_current, 95):.3f}")
    for baseline in ("pca", "entry"):
        other = np.concatenate([np.asarray(v) for k, v in errors.items() if k[0] == baseline])
        print(f" ratio |error| measure_stem / {baseline} (baseline, same run): max "
              f"{all_current.max() / other.max():.3f}, p95 "
              f"{np.percentile(all_current, 95) / np.percentile(other, 95):.3f}")
    failed = sum(n for k, n in refused.items() if k[0] == "measure_stem")
    windowed = sum(n for k, n in refused.items() if k[0] == "measure_stem, tip window")
    print(f" measure_stem: {failed} fresh frames refused; in the tip windows: {windowed}")
    return 0 if failed == 0 and windowed == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
