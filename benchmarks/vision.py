"""Vision benchmark: speed of `locate` against the naive full-frame floor, and accuracy.

Prints, in one run and single-threaded:
 (a) median time of `locate` on both views of a 2448x2048 pair with the default methods;
 (b) the floor: OpenCV 5x5 blur + Otsu + 5x5 opening + findContours on the same two frames;
 (c) the ratio (a) / (b);
 (d) centre error RMS and max, bottom error RMS, against the renderer's truth over a set of
     rendered pairs (4 tool shapes, tilt 0-50 deg, azimuths all round, sub-pixel offsets);
     noise sigma 2 grey, blur 1.2 px, 6 % vignetting, fixed dust, half with a second object;
 (e) repeatability: radial std of the centre over 20 noise realisations of one pose;
 (f) difference: error of the winning shift (by bottom) against the truth, reference at
     tilt 0, current pairs at random azimuth/tilt and position;
 and the same accuracy figures with the thesis's pixel contour (``edges="pixel"``);
 (g) the tip-shape sweep: every tool of config/scenes/tip-shapes.yaml (tangent
     cones of 3-30 deg, needle, cylinder, balls of 0.25-1.5 mm on thin stems, a wide body, a
     worn flat, an out-of-round tip) plus the four classic shapes, tilts 0-50 deg, random
     azimuths, misaligned cameras, noise, vignetting, dust: centre RMS/max and bottom RMS per
     shape and over all (targets: centre RMS <= 0.02 px, max <= 0.05 px, bottom RMS <= 0.05 px);
 (h) images from a renderer independent of the project's (tests/vision/independent_render.py:
     a pencil profile rasterised by supersampling, tilt 0) over tip radii and cone angles.
(i) the tip window (pivotd/vision/window.py): (a) again with each view located in the window
    around a prediction (the located centre moved by up to 15 px, uncertainty 30 px; the
    window's pixels copied out first, as a camera delivers them), its ratio to the floor
    (target <= 0.25) and the pixels it holds; and, on every view of (d) and (g), the largest
    centre difference between the window's result and the full frame's (target <= 0.002 px)
    and the fallbacks to the full frame.
 (j) the geometric edge: radius error beside centre error over edge profiles (a bright halo
     outside the silhouette of 15-50 %, a +-15 % backlight gradient, low contrast 150/70 grey,
     blur up to 3 px, combinations), 1280x1024 and 2448x2048 frames, tilts 0-50 deg, with the
     fitted edge model (default) against the mid-level edge (the baseline, same images)
     (targets: radius error max <= 0.05 px, centre RMS <= 0.02 px).
Every pair is rendered with the cameras slightly off the robot axes (``CAMERAS``: 0.2-0.4 deg
about each base axis); the pipeline is not told.

Run: ``.venv/bin/python benchmarks/vision.py`` (``--quick`` for a smaller set, ``--sweep-only``
for (g) and (h) alone, ``--edges-only`` for (j) alone).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pivotd.drivers.sim.render import (  # noqa: E402
    CameraModel,
    ImagingConditions,
    ToolShape,
    render_pair,
)
from pivotd.vision import VisionConfig, difference, locate, make_reference  # noqa: E402
from pivotd.vision.window import (  # noqa: E402
    TipPrediction,
    WindowMiss,
    locate_in_window,
    locate_with_fallback,
    tip_window,
)

#: the windowed figures: the prediction is off by up to WINDOW_OFFSET_PX, claimed good to
#: WINDOW_UNCERTAINTY_PX
WINDOW_OFFSET_PX = 15.0
WINDOW_UNCERTAINTY_PX = 30.0
#: the window's result against the full frame's, every view (px)
SAME_AS_FULL_PX = 0.002

SHAPES = ("stylus", "cone", "cylinder", "needle")
ROOT = Path(__file__).resolve().parents[1]
TIP_SHAPES_SCENE = ROOT / "config" / "scenes" / "tip-shapes.yaml"
# the cameras slightly off the robot axes: rotations about base x, y, z (deg); the
# truth comes from the renderer, so the accuracy stays measurable
CAMERAS = (CameraModel("x", misalignment_deg=(0.3, -0.2, 0.4)),
           CameraModel("y", misalignment_deg=(-0.25, 0.35, -0.3)))


def floor(image: np.ndarray) -> None:
    blurred = cv2.GaussianBlur(image, (5, 5), 0)
    _, mask = cv2.threshold(blurred, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)


def poses(n: int, rng: np.random.Generator):
    for i in range(n):
        shape = ToolShape(body=SHAPES[i % len(SHAPES)])
        tilt = float(rng.uniform(0.0, 50.0))
        azimuth = float(rng.uniform(0.0, 360.0))
        # sub-pixel offsets of the pivot (mm), a few px around the image centre
        pivot = rng.uniform(-0.05, 0.05, 3)
        yield shape, pivot, azimuth, tilt, bool(i % 2)


class WindowCheck:
    """(i): the window's result against the full frame's, view by view."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.max_diff = 0.0  # cut in memory (the frame's coarse threshold)
        self.max_diff_camera = 0.0  # the window's pixels alone, as a camera delivers them
        self.views = 0
        self.fallbacks = 0
        self.camera_misses = 0

    def prediction(self, m) -> TipPrediction:  # noqa: ANN001 - a ViewMeasurement
        off = self.rng.uniform(-WINDOW_OFFSET_PX, WINDOW_OFFSET_PX, 2)
        return TipPrediction((m.centre_px[0] + off[0], m.centre_px[1] + off[1]), m.radius_px,
                             WINDOW_UNCERTAINTY_PX)

    def check(self, image: np.ndarray, m, view: str, az: float, tilt: float,  # noqa: ANN001
              cfg: VisionConfig) -> None:
        pred = self.prediction(m)
        window = tip_window(pred, view, az, tilt, image.shape, cfg)
        got = locate_with_fallback(image, window, view, az, tilt, cfg, pred)
        self.views += 1
        self.fallbacks += got.fallback is not None or got.window is None
        self.max_diff = max(self.max_diff, float(np.hypot(
            *np.subtract(got.measurement.centre_px, m.centre_px))))
        if window is None:
            return
        try:
            alone = locate_in_window(np.ascontiguousarray(window.crop(image)), window,
                                     image.shape, view, az, tilt, cfg, pred)
        except WindowMiss:
            self.camera_misses += 1
            return
        self.max_diff_camera = max(self.max_diff_camera, float(np.hypot(
            *np.subtract(alone.centre_px, m.centre_px))))


def accuracy(cfg: VisionConfig, n: int, seed: int,
             windows: WindowCheck | None = None) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    centre_err: list[float] = []
    bottom_err: list[float] = []
    winners: dict[str, int] = {}
    for shape, pivot, az, tilt, second in poses(n, rng):
        cond = ImagingConditions(second_object=second)
        pair = render_pair(shape, pivot, az, tilt, cond, cameras=CAMERAS, rng=rng)
        for view, rv in zip(("x", "y"), pair, strict=True):
            m = locate(rv.image, view, az, tilt, cfg)
            if windows is not None:
                windows.check(rv.image, m, view, az, tilt, cfg)
            centre_err.append(float(np.hypot(*(np.subtract(m.centre_px, rv.truth.centre_px)))))
            bottom_err.append(float(np.hypot(*(np.subtract(m.bottom_px, rv.truth.bottom_px)))))
            winners[m.method] = winners.get(m.method, 0) + 1
    c = np.array(centre_err)
    b = np.array(bottom_err)
    return {"centre_rms": float(np.sqrt((c ** 2).mean())), "centre_max": float(c.max()),
            "bottom_rms": float(np.sqrt((b ** 2).mean())), "bottom_max": float(b.max()),
            "views": len(c), "winners": winners}


def repeatability(cfg: VisionConfig, repeats: int = 20) -> dict[str, float]:
    shape = ToolShape(body="stylus")
    out = []
    for k in range(repeats):
        cond = ImagingConditions(second_object=True)
        pair = render_pair(shape, (0.013, -0.021, 0.007), 30.0, 20.0, cond, cameras=CAMERAS,
                           rng=np.random.default_rng(1000 + k))
        out.append([locate(rv.image, v, 30.0, 20.0, cfg).centre_px
                    for v, rv in zip(("x", "y"), pair, strict=True)])
    arr = np.array(out)  # repeats x 2 views x 2
    stds = np.sqrt(arr.var(axis=0).sum(axis=1))
    return {"x": float(stds[0]), "y": float(stds[1])}


def difference_accuracy(cfg: VisionConfig, n: int, seed: int) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    errors: list[float] = []
    refs: dict[str, tuple] = {}
    for shape, pivot, az, tilt, second in poses(n, rng):
        cond = ImagingConditions(second_object=second)
        if shape.body not in refs:
            ref_pair = render_pair(shape, (0.0, 0.0, 0.0), 0.0, 0.0, cond, cameras=CAMERAS,
                                   rng=rng)
            refs[shape.body] = (ref_pair, tuple(
                make_reference(rv.image, v, 0.0, 0.0, cfg)
                for v, rv in zip(("x", "y"), ref_pair, strict=True)))
        ref_pair, built = refs[shape.body]
        cur = render_pair(shape, pivot, az, tilt, cond, cameras=CAMERAS, rng=rng)
        d = difference(built, (cur[0].image, cur[1].image), az, tilt, config=cfg)
        for view, r, c in zip(("x", "y"), ref_pair, cur, strict=True):
            truth = np.subtract(r.truth.bottom_px, c.truth.bottom_px)
            errors.append(float(np.hypot(*np.subtract(getattr(d, view).shift_px, truth))))
    e = np.array(errors)
    return {"rms": float(np.sqrt((e ** 2).mean())), "max": float(e.max()), "views": len(e)}


def timing(repeats: int, pairs: int) -> tuple[float, float, float, float]:
    """Medians (s) of locate on both full frames, of locate in both tip windows, of the
    floor on both full frames, and the windows' mean share of the frames' pixels."""
    rng = np.random.default_rng(5)
    t_locate: list[float] = []
    t_window: list[float] = []
    t_floor: list[float] = []
    shares: list[float] = []
    cfg = VisionConfig()
    check = WindowCheck(7)
    for shape, pivot, az, tilt, second in poses(pairs, rng):
        pair = render_pair(shape, pivot, az, tilt, ImagingConditions(second_object=second),
                           cameras=CAMERAS, rng=rng)
        images = [rv.image for rv in pair]
        located = [locate(im, v, az, tilt, cfg) for im, v in zip(images, "xy", strict=True)]
        predictions = [check.prediction(m) for m in located]
        windows = [tip_window(p, v, az, tilt, im.shape, cfg)
                   for p, v, im in zip(predictions, "xy", images, strict=True)]
        # the windows' bytes as a camera delivers them (the copy is not timed)
        cuts = [np.ascontiguousarray(w.crop(im)) for w, im in zip(windows, images, strict=True)]
        shares += [w.width * w.height / im.size for w, im in zip(windows, images, strict=True)]
        for _ in range(repeats):
            t0 = time.perf_counter()
            floor(images[0])
            floor(images[1])
            t1 = time.perf_counter()
            locate(images[0], "x", az, tilt, cfg)
            locate(images[1], "y", az, tilt, cfg)
            t2 = time.perf_counter()
            for cut, w, v, p, im in zip(cuts, windows, "xy", predictions, images, strict=True):
                locate_in_window(cut, w, im.shape, v, az, tilt, cfg, p)
            t3 = time.perf_counter()
            t_floor.append(t1 - t0)
            t_locate.append(t2 - t1)
            t_window.append(t3 - t2)
    return (float(np.median(t_locate)), float(np.median(t_window)), float(np.median(t_floor)),
            float(np.mean(shares)))


def sweep_shapes() -> dict[str, ToolShape]:
    """The tip shapes of real tools (config/scenes/tip-shapes.yaml) and the four classic ones."""
    from pivotd.drivers.sim.scene import load_scene

    scene = load_scene(TIP_SHAPES_SCENE)
    shapes = {name: tool.shape() for name, tool in scene.tools.items()}
    shapes.update({f"{name} (4 classic)": ToolShape(body=name) for name in SHAPES})
    return shapes


def sweep(cfg: VisionConfig, per_shape: int, seed: int,
          windows: WindowCheck | None = None) -> dict[str, dict[str, float]]:
    """(g): centre and bottom errors per shape over tilts 0-50 deg (evenly, ends included)."""
    rng = np.random.default_rng(seed)
    out: dict[str, dict[str, float]] = {}
    every_c: list[float] = []
    every_b: list[float] = []
    round_c: list[float] = []
    round_b: list[float] = []
    for name, shape in sweep_shapes().items():
        c_err, b_err = [], []
        for tilt in np.linspace(0.0, 50.0, per_shape):
            az = float(rng.uniform(0.0, 360.0))
            pivot = rng.uniform(-0.05, 0.05, 3)
            cond = ImagingConditions(second_object=bool(rng.integers(0, 2)))
            pair = render_pair(shape, pivot, az, float(tilt), cond, cameras=CAMERAS, rng=rng)
            for view, rv in zip(("x", "y"), pair, strict=True):
                m = locate(rv.image, view, az, float(tilt), cfg)
                if windows is not None:
                    windows.check(rv.image, m, view, az, float(tilt), cfg)
                c_err.append(float(np.hypot(*np.subtract(m.centre_px, rv.truth.centre_px))))
                b_err.append(float(np.hypot(*np.subtract(m.bottom_px, rv.truth.bottom_px))))
        c, b = np.array(c_err), np.array(b_err)
        out[name] = {"centre_rms": float(np.sqrt((c ** 2).mean())), "centre_max": float(c.max()),
                     "bottom_rms": float(np.sqrt((b ** 2).mean())), "views": len(c),
                     "radius_mm": shape.tip_radius_mm}
        every_c += c_err
        every_b += b_err
        if shape.asymmetry == 0.0:
            round_c += c_err
            round_b += b_err
    for label, cc, bb in (("all", every_c, every_b), ("round tips", round_c, round_b)):
        c, b = np.array(cc), np.array(bb)
        out[label] = {"centre_rms": float(np.sqrt((c ** 2).mean())),
                      "centre_max": float(c.max()), "bottom_rms": float(np.sqrt((b ** 2).mean())),
                      "views": len(c)}
    return out


def independent(cfg: VisionConfig) -> dict[str, float]:
    """(h): the pencil profile of an independent renderer, tilt 0, over sizes and angles."""
    sys.path.insert(0, str(ROOT / "tests" / "vision"))
    from independent_render import pencil_profile, render_side_on

    rng = np.random.default_rng(3)
    errs, berrs = [], []
    for r_mm, half, body in ((0.74, 10.0, 1.3), (1.0, 12.0, 2.0), (0.5, 20.0, 1.5),
                             (0.3, 5.0, 0.6), (1.2, 30.0, 3.0), (0.6, 3.0, 0.8)):
        for k in range(2):
            centre = (700.0 + rng.uniform(0, 1), 600.0 + rng.uniform(0, 1))
            img = render_side_on(pencil_profile(r_mm, half, body), centre, seed=k)
            m = locate(img, "x", 0.0, 0.0, cfg)
            errs.append(float(np.hypot(*np.subtract(m.centre_px, centre))))
            bottom = (centre[0] - r_mm * 359.774, centre[1])
            berrs.append(float(np.hypot(*np.subtract(m.bottom_px, bottom))))
    e, b = np.array(errs), np.array(berrs)
    return {"centre_rms": float(np.sqrt((e ** 2).mean())), "centre_max": float(e.max()),
            "bottom_rms": float(np.sqrt((b ** 2).mean())), "views": len(e)}


EDGE_CASES: dict[str, dict[str, float]] = {
    "plain": {},
    "halo 30 % / 1.5 px": {"halo_amplitude": 0.3, "halo_width_px": 1.5},
    "halo 15 % / 0.8 px": {"halo_amplitude": 0.15, "halo_width_px": 0.8},
    "halo 50 % / 3 px, blur 2": {"halo_amplitude": 0.5, "halo_width_px": 3.0,
                                 "blur_sigma_px": 2.0},
    "gradient +-15 %": {"backlight_gradient": 0.15, "backlight_gradient_deg": 35.0},
    "low contrast 150/70": {"background_grey": 150.0, "tool_grey": 70.0},
    "blur 3 px": {"blur_sigma_px": 3.0},
    "halo, gradient, 150/70": {"halo_amplitude": 0.25, "halo_width_px": 1.5,
                               "backlight_gradient": 0.15, "backlight_gradient_deg": 200.0,
                               "background_grey": 150.0, "tool_grey": 70.0},
    "halo, gradient, blur 3": {"halo_amplitude": 0.3, "halo_width_px": 2.0,
                               "backlight_gradient": 0.15, "backlight_gradient_deg": 120.0,
                               "blur_sigma_px": 3.0},
}
SMALL_CAMERAS = (CameraModel("x", width_px=1280, height_px=1024, ppmm=180.0,
                             misalignment_deg=(0.3, -0.2, 0.4)),
                 CameraModel("y", width_px=1280, height_px=1024, ppmm=180.0,
                             misalignment_deg=(-0.25, 0.35, -0.3)))


def edge_cases(per_case: int, seed: int) -> dict[str, dict[str, dict[str, float]]]:
    """(j): per edge case, for the edge model and the mid-level edge, radius error (mean,
    max |.|) and centre error (RMS, max), px, over ``per_case`` pairs (both views)."""
    rng = np.random.default_rng(seed)
    configs = {"model": VisionConfig(), "mid-level": VisionConfig(edge_position="mid-level")}
    out: dict[str, dict[str, dict[str, float]]] = {}
    every: dict[str, dict[str, list[float]]] = {k: {"r": [], "c": []} for k in configs}
    for name, keys in EDGE_CASES.items():
        errs: dict[str, dict[str, list[float]]] = {k: {"r": [], "c": []} for k in configs}
        for i in range(per_case):
            shape = ToolShape(body=SHAPES[i % len(SHAPES)])
            tilt = float(np.linspace(0.0, 50.0, per_case)[i]) if per_case > 1 else 20.0
            az = float(rng.uniform(0.0, 360.0))
            cams = SMALL_CAMERAS if i % 2 else CAMERAS
            cond = ImagingConditions(**keys)
            pair = render_pair(shape, rng.uniform(-0.05, 0.05, 3), az, tilt, cond, cameras=cams,
                               rng=rng)
            for view, rv in zip(("x", "y"), pair, strict=True):
                for label, cfg in configs.items():
                    m = locate(rv.image, view, az, tilt, cfg)
                    dr = m.radius_px - rv.truth.radius_px
                    dc = float(np.hypot(*np.subtract(m.centre_px, rv.truth.centre_px)))
                    for bucket in (errs[label], every[label]):
                        bucket["r"].append(dr)
                        bucket["c"].append(dc)
        out[name] = {label: _edge_figures(e) for label, e in errs.items()}
    out["all"] = {label: _edge_figures(e) for label, e in every.items()}
    return out


def _edge_figures(e: dict[str, list[float]]) -> dict[str, float]:
    r, c = np.array(e["r"]), np.array(e["c"])
    return {"radius_mean": float(r.mean()), "radius_max": float(np.abs(r).max()),
            "centre_rms": float(np.sqrt((c ** 2).mean())), "centre_max": float(c.max()),
            "views": len(r)}


def report_edges(per_case: int) -> bool:
    res = edge_cases(per_case, seed=23)
    print(f"(j) geometric edge, {per_case} pairs per case (4 shapes, tilts 0-50 deg, half on "
          "1280x1024 frames), both views; radius error mean / max |.|, centre RMS / max, px:")
    print("    case                        edge model                          "
          "mid-level edge (baseline)")
    for name, r in res.items():
        m, b = r["model"], r["mid-level"]
        print(f"    {name[:26]:26s}  r {m['radius_mean']:+.3f} / {m['radius_max']:.3f}  "
              f"c {m['centre_rms']:.4f} / {m['centre_max']:.4f}    "
              f"r {b['radius_mean']:+.3f} / {b['radius_max']:.3f}  "
              f"c {b['centre_rms']:.4f} / {b['centre_max']:.4f}")
    a = res["all"]
    ratio = a["model"]["radius_max"] / max(a["mid-level"]["radius_max"], 1e-9)
    met = a["model"]["radius_max"] <= 0.05 and a["model"]["centre_rms"] <= 0.02
    print(f"    radius error max ratio model / mid-level {ratio:.3f}; targets (radius error max "
          f"<= 0.05 px, centre RMS <= 0.02 px): {'met' if met else 'MISSED'}")
    return met


def report_sweep(per_shape: int, windows: WindowCheck | None = None) -> bool:
    cfg = VisionConfig()
    res = sweep(cfg, per_shape, seed=17, windows=windows)
    print(f"(g) tip-shape sweep, tilts 0-50 deg, {per_shape} poses per shape, both views:")
    print("    shape                r mm   views  centre RMS   max     bottom RMS")
    for name, r in res.items():
        rad = f"{r['radius_mm']:5.2f}" if "radius_mm" in r else "     "
        print(f"    {name[:19]:19s} {rad} {r['views']:6d}   {r['centre_rms']:.4f}   "
              f"{r['centre_max']:.4f}   {r['bottom_rms']:.4f}")
    ok = res["round tips"]
    met = ok["centre_rms"] <= 0.02 and ok["centre_max"] <= 0.05 and ok["bottom_rms"] <= 0.05
    print(f"    targets (round tips: centre RMS <= 0.02, max <= 0.05, bottom RMS <= 0.05 px): "
          f"{'met' if met else 'MISSED'}")
    ind = independent(cfg)
    print(f"(h) independent renderer (pencil profiles, tilt 0), {ind['views']} views: centre RMS "
          f"{ind['centre_rms']:.4f} px, max {ind['centre_max']:.4f} px; bottom RMS "
          f"{ind['bottom_rms']:.4f} px")
    return met


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer pairs (for a smoke run)")
    parser.add_argument("--sweep-only", action="store_true", help="only (g) and (h)")
    parser.add_argument("--timing-only", action="store_true", help="only (a)-(c)")
    parser.add_argument("--edges-only", action="store_true", help="only (j)")
    parser.add_argument("--per-shape", type=int, default=6, help="poses per shape in (g)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    if args.sweep_only:
        return 0 if report_sweep(3 if args.quick else args.per_shape) else 1
    if args.edges_only:
        return 0 if report_edges(2 if args.quick else 8) else 1
    n_pairs = 8 if args.quick else 40
    t_loc, t_win, t_floor, share = timing(repeats=5 if args.quick else 9,
                                          pairs=4 if args.quick else 8)
    print("vision benchmark (single thread, 2448x2048 pairs)")
    print(f"(a) locate, both views, all six methods: median {t_loc * 1e3:7.2f} ms")
    print(f"(b) floor, blur+Otsu+open+findContours on both full frames: {t_floor * 1e3:7.2f} ms")
    print(f"(c) ratio (a)/(b): {t_loc / t_floor:.3f}  (target <= 1.0)")
    print(f"(i) locate in the tip windows ({100 * share:.0f} % of the frames' pixels), both "
          f"views: median {t_win * 1e3:7.2f} ms; ratio to (b): {t_win / t_floor:.3f} "
          f"(target <= 0.25)")
    if args.timing_only:
        return 0 if t_loc <= t_floor else 1
    windows = WindowCheck(19)
    for label, cfg in (("sub-pixel edges (default)", VisionConfig()),
                       ("pixel contour (thesis)", VisionConfig(edges="pixel"))):
        acc = accuracy(cfg, n_pairs, seed=11, windows=windows)
        print(f"(d) {label}, {acc['views']} views: centre error RMS {acc['centre_rms']:.4f} px, "
              f"max {acc['centre_max']:.4f} px; bottom RMS {acc['bottom_rms']:.4f} px, "
              f"max {acc['bottom_max']:.4f} px; winners {acc['winners']}")
        rep = repeatability(cfg, 20)
        print(f"(e) {label}: repeatability (radial std of the centre, 20 noise draws) "
              f"x {rep['x']:.4f} px, y {rep['y']:.4f} px")
        dif = difference_accuracy(cfg, n_pairs // 2, seed=13)
        print(f"(f) {label}: difference (bottom shift) error over {dif['views']} views: "
              f"RMS {dif['rms']:.4f} px, max {dif['max']:.4f} px")
    met = report_sweep(3 if args.quick else args.per_shape, windows)
    same = windows.max_diff <= SAME_AS_FULL_PX
    print(f"(i) tip window against the full frame over {windows.views} views of (d) and (g): "
          f"largest centre difference {windows.max_diff:.2g} px (target <= {SAME_AS_FULL_PX:g}:"
          f" {'met' if same else 'MISSED'}), {windows.fallbacks} fallbacks to the full frame; "
          f"the window's pixels alone (a camera's window, its own coarse threshold): "
          f"{windows.max_diff_camera:.5f} px, {windows.camera_misses} window misses")
    edges = report_edges(2 if args.quick else 8)
    return 0 if met and same and edges else 1


if __name__ == "__main__":
    raise SystemExit(main())
