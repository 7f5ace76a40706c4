"""Tool-health benchmark: each figure's error against the simulated truth, the coverage of its
stated 95 % bound, and detection at the documented limits.

Per run: a tool (good, or with one fault: a worn flat, a bent stem, an eccentric ball, a
crooked mounting, a worn-down ball) is rendered by drivers/sim/render.py at a pivot
calibration's orientations (the reference at tilt 0 and 8 orientations, tilts 15-50 deg, all
azimuths), in both cameras slightly off the robot axes (the pipeline is not told), with noise,
dust, vignetting and, in every other run, a bright halo and a backlight gradient; every view
is located by the real vision and the figures come from pivotd/calibration/tool_health.py,
exactly as the pivot job computes them. Printed:

 (a) per figure: error RMS / max against the truth, and the fraction of runs whose error is
     within the stated 95 % bound (target 95 +- 5 %);
 (b) detection at the limits of docs/tool-health.md (tip radius +- 3 um, out-of-roundness
     5 um, ball offset 5 um, stem angle 0.1 deg): every faulty tool flagged by its own figure,
     no good tool flagged (false alarms: target 0);
 (c) the baseline in the same run: the tip radius with the mid-level edge
     (``edge_position: mid-level``) on the same images.

Run: ``.venv/bin/python benchmarks/tool_health.py`` (40 runs, 2448x2048; ``--quick``: 12 runs
on 1280x1024 frames at 180 px/mm).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pivotd.calibration.tool_health import tool_health  # noqa: E402
from pivotd.calibration.tool_limits import ToolLimits, judge  # noqa: E402
from pivotd.drivers.sim.render import (  # noqa: E402
    CameraModel,
    ImagingConditions,
    ToolShape,
    render_view,
)
from pivotd.joints import Joints  # noqa: E402
from pivotd.kinematics import forward  # noqa: E402
from pivotd.procedure.health import health_views  # noqa: E402
from pivotd.procedure.vision_measurer import _circle  # noqa: E402
from pivotd.vision import VisionConfig, locate  # noqa: E402

ORIENTATIONS = [(0.0, 0.0)] + [(float(a), float(t)) for a, t in zip(
    np.linspace(0.0, 315.0, 8), (15, 30, 45, 20, 35, 50, 25, 40), strict=True)]
#: the documented detection limits (docs/tool-health.md), mm and deg
LIMIT_RADIUS_TOL_MM = 0.003
LIMIT_ROUNDNESS_MM = 0.005
LIMIT_OFFSET_MM = 0.005
LIMIT_ANGLE_DEG = 0.1
#: (name, shape changes, the figure it must trip or None for a good tool)
FAULTS = (
    ("good", {}, None),
    ("worn flat 10 um", {"wear_flat_mm": 0.010}, "out_of_roundness_um"),
    ("bent stem 0.2 deg", {"stem_angle_deg": 0.2}, "stem_angle_deg"),
    ("good", {}, None),
    ("eccentric ball 10 um", {"ball_offset_mm": 0.010}, "ball_offset_um"),
    ("crooked mount 0.15 deg", {"stem_angle_deg": 0.15}, "stem_angle_deg"),
    ("good", {}, None),
    ("worn-down ball -5 um", {"tip_radius_delta_mm": -0.005}, "tip_radius_um"),
)
BODIES = ("stylus", "cone", "pencil", "needle")


def _cameras(small: bool) -> dict[str, CameraModel]:
    size = dict(width_px=1280, height_px=1024, ppmm=180.0) if small else {}
    return {"x": CameraModel("x", misalignment_deg=(0.3, -0.2, 0.4), **size),
            "y": CameraModel("y", misalignment_deg=(-0.25, 0.35, -0.3), **size)}


def one_run(k: int, rng: np.random.Generator, small: bool) -> dict:
    name, changes, trips = FAULTS[k % len(FAULTS)]
    changes = dict(changes)
    nominal_r = float(rng.choice([0.3, 0.5, 0.75, 1.0]))
    r = nominal_r + changes.pop("tip_radius_delta_mm", 0.0)
    body = BODIES[k % len(BODIES)]
    az_fault = float(rng.uniform(-180.0, 180.0))
    if "stem_angle_deg" in changes:
        changes["stem_angle_azimuth_deg"] = az_fault
    if "ball_offset_mm" in changes:
        changes["ball_offset_azimuth_deg"] = az_fault
    shape = ToolShape(tip_radius_mm=r, body=body, **changes)
    cams = _cameras(small)
    ppmm = cams["x"].ppmm
    cond = ImagingConditions(halo_amplitude=0.25 if k % 2 else 0.0,
                             backlight_gradient=0.15 if k % 2 else 0.0,
                             backlight_gradient_deg=float(rng.uniform(0, 360)))
    cfg = VisionConfig(min_tool_area_px=5000.0 if small else 20000.0, stem_axis=True)
    mid = VisionConfig(min_tool_area_px=cfg.min_tool_area_px, edge_position="mid-level",
                       stem_axis=False)
    obs = []
    mid_radii = []
    for az, tilt in ORIENTATIONS:
        pose = forward(Joints(0.0, 0.0, 120.0, az, tilt))
        rot = pose[:3, :3]
        circles = []
        for v in "xy":
            rv = render_view(shape, rng.uniform(-0.02, 0.02, 3), rot[:, 2], cams[v], cond, rng,
                             frame_x=rot[:, 0])
            circles.append(_circle(locate(rv.image, v, az, tilt, cfg)))
            mid_radii.append(locate(rv.image, v, az, tilt, mid).radius_px / ppmm)
        obs.append((pose, *circles))
    h = tool_health(health_views(obs, ppmm, ppmm))
    limits = ToolLimits(nominal_r if "tip_radius_delta_mm" not in FAULTS[k % len(FAULTS)][1]
                        else nominal_r, LIMIT_RADIUS_TOL_MM, LIMIT_ROUNDNESS_MM,
                        LIMIT_ANGLE_DEG, LIMIT_OFFSET_MM)
    verdict = judge(h, limits)
    truth = {"tip_radius_um": 1000.0 * r,
             "out_of_roundness_um": 1000.0 * shape.wear_flat_mm,
             "ball_offset_um": 1000.0 * shape.ball_offset_mm,
             "stem_angle_deg": shape.stem_angle_deg}
    return {"name": name, "trips": trips, "health": h, "truth": truth,
            "flagged": {o.figure for o in verdict.out},
            "mid_radius_err_um": 1000.0 * (float(np.mean(mid_radii)) - r)}


FIGURES = (("tip_radius_um", "tip_radius_u95_um", "um"),
           ("out_of_roundness_um", "out_of_roundness_u95_um", "um"),
           ("ball_offset_um", "ball_offset_u95_um", "um"),
           ("stem_angle_deg", "stem_angle_u95_deg", "deg"))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="12 runs on small frames")
    parser.add_argument("--runs", type=int, default=None, help="number of runs (default 40)")
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    runs = args.runs or (12 if args.quick else 40)
    rng = np.random.default_rng(args.seed)
    results = [one_run(k, rng, args.quick) for k in range(runs)]
    print(f"tool-health benchmark: {runs} runs, {len(ORIENTATIONS)} orientations x 2 views "
          f"each, {'1280x1024 at 180 px/mm' if args.quick else '2448x2048 at 360 px/mm'}")
    print("(a) figure                 error RMS    max     within stated u95   mean u95")
    coverage_ok = True
    for key, u_key, unit in FIGURES:
        err = np.array([getattr(r["health"], key) - r["truth"][key] for r in results])
        u95 = np.array([getattr(r["health"], u_key) for r in results])
        inside = float(np.mean(np.abs(err) <= u95))
        coverage_ok &= inside >= 0.90
        digits = 4 if unit == "deg" else 3
        print(f"    {key:22s} {math.sqrt(float(np.mean(err ** 2))):8.{digits}f} "
              f"{float(np.abs(err).max()):8.{digits}f} {unit:3s}  {100 * inside:5.1f} %"
              f"            {float(u95.mean()):.{digits}f}")
    faulty = [r for r in results if r["trips"]]
    good = [r for r in results if not r["trips"]]
    detected = sum(r["trips"] in r["flagged"] for r in faulty)
    false_alarms = sum(bool(r["flagged"]) for r in good)
    wrong_figure = sum(bool(r["flagged"] - {r["trips"]}) for r in faulty)
    print(f"(b) limits: radius +-{LIMIT_RADIUS_TOL_MM * 1000:g} um, roundness "
          f"{LIMIT_ROUNDNESS_MM * 1000:g} um, ball offset {LIMIT_OFFSET_MM * 1000:g} um, stem "
          f"angle {LIMIT_ANGLE_DEG:g} deg: faulty tools detected {detected}/{len(faulty)}, "
          f"another figure flagged too {wrong_figure}, false alarms {false_alarms}/{len(good)}")
    for name in dict.fromkeys(r["name"] for r in results):
        rs = [r for r in results if r["name"] == name]
        print(f"      {name:24s} runs {len(rs):2d}  flagged "
              f"{sorted({f for r in rs for f in r['flagged']}) or '-'}")
    model = np.array([r["health"].tip_radius_um - r["truth"]["tip_radius_um"] for r in results])
    base = np.array([r["mid_radius_err_um"] for r in results])
    print(f"(c) tip radius error mean / max |.|: edge model {model.mean():+.3f} / "
          f"{np.abs(model).max():.3f} um; mid-level edge (baseline) {base.mean():+.3f} / "
          f"{np.abs(base).max():.3f} um")
    met = coverage_ok and detected == len(faulty) and false_alarms == 0
    print(f"    targets (coverage >= 90 % here, every fault detected, 0 false alarms): "
          f"{'met' if met else 'MISSED'}")
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
