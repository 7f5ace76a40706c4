"""The thesis' method comparison (Table 3, §8.2) on rendered data with known truth.

For every case (one view of one current pair differenced against its tool's reference pair,
Program 5), each of the six data-selection methods gives a translation by the circle bottom
and one by the centre, and the fit value (Eq. 98-102) of the current contour moved by it: 12
variants (method x mode). As the thesis does, per tool shape and over all cases:

* **normalised sum**: each case's fit values divided by that case's best, summed over the
  cases, the sums divided by the largest sum (1 = the best variant);
* **rank** of that sum (1 best, of 12);
* **first places**: cases in which the variant has the best fit;
* **>= 0.85 / 0.90 / 0.95**: cases in which the variant's fit is within 85 / 90 / 95 % of
  that case's best (the thesis' rows 8-10, "the most important ones");

and, what the thesis could not measure, the **true error**: the RMS distance (px) of the
variant's translation from the true one (the renderer's truth), and of the pivot's bottom and
centre point.

Two point sets are compared: the tip area as the thesis selects it (``arc_selection=False``:
the methods must reject the body flanks themselves) and pivotd's spherical arc between the
tangent points (the default). Reference at tilt 0, current pairs at tilt 5-50 deg, random
azimuth and sub-pixel position, misaligned cameras, noise, vignetting, dust.

Run: ``.venv/bin/python benchmarks/methods.py`` (``--cases 3`` per shape by default,
``--json`` for machine-readable output).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from vision import CAMERAS, sweep_shapes  # noqa: E402

from pivotd.drivers.sim.render import ImagingConditions, render_pair  # noqa: E402
from pivotd.vision import ALL_METHODS, VisionConfig, difference, make_reference  # noqa: E402

MODES = ("bottom", "centre")
VARIANTS = tuple(f"{m}/{mode}" for mode in MODES for m in ALL_METHODS)


def collect(cfg: VisionConfig, cases: int, seed: int, shapes: dict) -> dict[str, list[dict]]:
    """Per shape: one record per view case with each variant's fit and shift error (px)."""
    rng = np.random.default_rng(seed)
    out: dict[str, list[dict]] = {}
    for name, shape in shapes.items():
        cond = ImagingConditions(second_object=False)
        ref_pair = render_pair(shape, (0.0, 0.0, 0.0), 0.0, 0.0, cond, cameras=CAMERAS,
                               rng=np.random.default_rng(seed))
        refs = tuple(make_reference(rv.image, v, 0.0, 0.0, cfg)
                     for v, rv in zip(("x", "y"), ref_pair, strict=True))
        records = []
        for _ in range(cases):
            tilt = float(rng.uniform(5.0, 50.0))
            az = float(rng.uniform(0.0, 360.0))
            pivot = rng.uniform(-0.03, 0.03, 3)
            cur = render_pair(shape, pivot, az, tilt, cond, cameras=CAMERAS, rng=rng)
            d = difference(refs, (cur[0].image, cur[1].image), az, tilt, config=cfg)
            for view, r, c in zip(("x", "y"), ref_pair, cur, strict=True):
                truth = np.subtract(r.truth.bottom_px, c.truth.bottom_px)
                vd = getattr(d, view)
                rec: dict[str, dict[str, float]] = {}
                for m in ALL_METHODS:
                    ms = vd.methods.get(m)
                    for mode in MODES:
                        shift = None if ms is None else getattr(ms, f"shift_{mode}_px")
                        fit = -1.0 if ms is None else getattr(ms, f"fit_{mode}")
                        err = (float(np.hypot(*np.subtract(shift, truth)))
                               if shift is not None else float("nan"))
                        rec[f"{m}/{mode}"] = {"fit": float(fit), "error_px": err}
                records.append(rec)
        out[name] = records
    return out


def table(records: list[dict]) -> dict[str, dict[str, float]]:
    """Table 3's rows per variant over the given cases, plus the true shift error."""
    fits = np.array([[rec[v]["fit"] for v in VARIANTS] for rec in records])
    errs = np.array([[rec[v]["error_px"] for v in VARIANTS] for rec in records])
    best = fits.max(axis=1, keepdims=True)
    norm = np.where(best > 0, fits / np.where(best > 0, best, 1.0), 0.0)
    sums = norm.sum(axis=0)
    nsum = sums / sums.max()
    ranks = (-nsum).argsort().argsort() + 1
    rows: dict[str, dict[str, float]] = {}
    for k, v in enumerate(VARIANTS):
        e = errs[:, k]
        e = e[np.isfinite(e)]
        rows[v] = {
            "normalised_sum": float(nsum[k]), "rank": int(ranks[k]),
            "first": int((fits[:, k] >= best[:, 0]).sum()),
            "within_0.85": int((norm[:, k] >= 0.85).sum()),
            "within_0.90": int((norm[:, k] >= 0.90).sum()),
            "within_0.95": int((norm[:, k] >= 0.95).sum()),
            "error_rms_px": float(np.sqrt((e ** 2).mean())) if e.size else float("nan"),
        }
    return rows


def print_table(title: str, rows: dict[str, dict[str, float]], cases: int) -> None:
    print(f"{title} ({cases} cases)")
    print("  variant            norm sum  rank  first  >=.85  >=.90  >=.95  shift err RMS px")
    for v, r in rows.items():
        print(f"  {v:18s} {r['normalised_sum']:8.5f}  {r['rank']:4d}  {r['first']:5d}  "
              f"{r['within_0.85']:5d}  {r['within_0.90']:5d}  {r['within_0.95']:5d}  "
              f"{r['error_rms_px']:10.4f}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=3, help="current pairs per tool shape")
    parser.add_argument("--seed", type=int, default=23)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    shapes = sweep_shapes()
    result: dict[str, dict] = {}
    for label, cfg in (("tip area (thesis selection)", VisionConfig(arc_selection=False)),
                       ("sphere arc (pivotd)", VisionConfig())):
        per_shape = collect(cfg, args.cases, args.seed, shapes)
        every = [rec for recs in per_shape.values() for rec in recs]
        result[label] = {"all": table(every),
                         **{name: table(recs) for name, recs in per_shape.items()}}
        if not args.json:
            print_table(f"== {label}: all shapes", result[label]["all"], len(every))
            for name in per_shape:
                rows = result[label][name]
                top = min(rows, key=lambda v: rows[v]["rank"])
                best_err = min(rows, key=lambda v: rows[v]["error_rms_px"])
                bottom = np.mean([rows[f"{m}/bottom"]["error_rms_px"] for m in ALL_METHODS])
                centre = np.mean([rows[f"{m}/centre"]["error_rms_px"] for m in ALL_METHODS])
                print(f"  {name:20s} best by norm sum {top:18s} lowest error {best_err:18s}"
                      f" mean error bottom {bottom:.4f} / centre {centre:.4f} px")
    if args.json:
        print(json.dumps(result, indent=1, allow_nan=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
